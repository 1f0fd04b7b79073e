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

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # before jaxpose's modules are imported

from jaxpose import compile_cache  # noqa: E402

# in the environment (which the processes the tests start inherit) unless exported there, and in this process's JAX
compile_cache.apply(
    {
        "jax_compilation_cache_dir": os.path.join(os.environ["JAXPOSE_CACHE"], "xla"),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": 0,
    }
)
