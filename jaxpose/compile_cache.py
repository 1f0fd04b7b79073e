"""JAX's persistent compilation cache for the ``jaxpose`` command and the worker processes it starts.

Every process compiles its own XLA programs. The refinement's worker processes compile about 165 small ones each
(the renders' edge look-ups, the solver at each stage's shape, the scores): 16-19 s per process before its first
image, again in every ``jaxpose refine`` and in each of its workers. With the cache on, the first process
writes each program to disk and the others read it back (docs/timings.md, "Compiled programs kept on disk", has the
measurement).

:func:`enable` turns it on. The ``jaxpose`` command calls it before its first computation, and so can code of your
own (JAX imported or not). It changes nothing where the caller already chose:

- ``JAX_COMPILATION_CACHE_DIR`` set: JAX's own settings stay as they are (the tests use this).
- ``JAXPOSE_COMPILE_CACHE=off``: no cache.

Otherwise the cache lives in ``$JAXPOSE_CACHE/xla/<machine>``. ``<machine>`` is a hash of the processor's
instruction-set flags. XLA compiles for the processor it runs on, and JAX's cache key does not name the processor,
so a home folder shared by machines of different kinds gets one folder per kind rather than programs another kind
cannot run. The folder is capped at :data:`MAX_BYTES`, JAX evicting the least recently used programs. The cap
needs the ``filelock`` package (a dependency); where it is missing the folder is not capped, since JAX would
otherwise fail every read and write with a warning.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path

__all__ = ["MAX_BYTES", "apply", "enable", "machine_tag", "without_jax_cache"]

#: The cache folder's size cap (JAX's ``jax_compilation_cache_max_size``).
MAX_BYTES = 1 << 30
_OFF = ("0", "off", "false", "no")


def machine_tag() -> str:
    """16 hex digits naming this machine's kind: its architecture and processor feature flags."""
    flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):  # x86, Arm
                    flags = " ".join(sorted(value.split()))
                    break
    except OSError:
        pass
    if not flags:
        flags = platform.processor()
    return hashlib.sha256(f"{platform.machine()}|{flags}".encode()).hexdigest()[:16]


def apply(settings: dict) -> None:
    """Give JAX's options ``settings`` (name: value) to this process and the processes it starts: each goes into the
    environment unless the caller exported a value (an empty one is no choice), and into JAX's config where JAX is
    imported already (it read its environment then)."""
    for name, value in settings.items():
        if not os.environ.get(name.upper()):
            os.environ[name.upper()] = str(value)
    if "jax" in sys.modules:
        import jax

        for name, value in settings.items():
            jax.config.update(name, type(value)(os.environ[name.upper()]))


def without_jax_cache(env) -> dict:
    """``env`` (an environment mapping) without JAX's compilation-cache variables: a process started with it
    has its cache chosen by :func:`enable`."""
    return {k: v for k, v in env.items() if not k.startswith(("JAX_COMPILATION_CACHE_", "JAX_PERSISTENT_CACHE_"))}


def enable() -> Path | None:
    """Turn the cache on for this process and the processes it starts (through the environment); returns its
    folder, or None where ``JAXPOSE_COMPILE_CACHE`` turns it off. See the module's docstring."""
    if os.environ.get("JAXPOSE_COMPILE_CACHE", "").strip().lower() in _OFF:
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    from jaxpose._files import cache_root

    folder = cache_root() / "xla" / machine_tag()
    settings = {
        "jax_compilation_cache_dir": str(folder),
        # the refinement's programs take 0.05-0.2 s each to compile: below JAX's default 1 s threshold
        "jax_persistent_cache_min_compile_time_secs": 0.0,
    }
    try:  # JAX's cap needs the filelock package (a dependency of jaxpose); without it every read and write fails
        import filelock  # noqa: F401

        settings["jax_compilation_cache_max_size"] = MAX_BYTES
    except ImportError:
        pass
    apply(settings)
    return folder
