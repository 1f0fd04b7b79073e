"""Tests run in float64 (jax_enable_x64), cache derived files in a temporary folder, and share XLA's compiled programs.

The compiled programs go to JAX's persistent compilation cache in that folder. The test processes (one per xdist
worker) and the processes they start (the CLI, spawned render and refinement workers, a killed run and its resume)
inherit the folder through the environment, so a program that one of them compiled is read back by the others
instead of compiled again. The cache has no size cap: a cap makes every write list the whole folder under a lock,
which made the suite twice as slow. A process that reads an entry while another still writes it gets JAX's warning
and compiles the program itself.
"""

import os
import tempfile

os.environ.setdefault("JAXPOSE_CACHE", tempfile.mkdtemp(prefix="jaxpose-test-cache-"))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.environ["JAXPOSE_CACHE"], "xla"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402  (after the environment that configures it)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
