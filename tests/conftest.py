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
#: JAX's options for the shared cache, by name and type: set in the environment (which the processes the tests
#: start inherit) unless already there, then given to this process's JAX, which a plugin may have imported first
CACHE_OPTIONS = {
    "jax_compilation_cache_dir": (str, os.path.join(os.environ["JAXPOSE_CACHE"], "xla")),
    "jax_persistent_cache_min_compile_time_secs": (float, 0),
    "jax_persistent_cache_min_entry_size_bytes": (int, 0),
}
for _name, (_, _value) in CACHE_OPTIONS.items():
    os.environ.setdefault(_name.upper(), str(_value))

import jax  # noqa: E402  (after the environment that configures it)

jax.config.update("jax_enable_x64", True)
for _name, (_kind, _) in CACHE_OPTIONS.items():
    jax.config.update(_name, _kind(os.environ[_name.upper()]))
