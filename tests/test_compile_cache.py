"""The ``jaxpose`` command keeps its compiled programs in $JAXPOSE_CACHE/xla/<machine>, and reads them back."""

import json
import os
import subprocess
import sys

from jaxpose import compile_cache


def _env(cache, **extra):
    """The tests' environment without the JAX cache settings of tests/conftest.py, so that the command chooses."""
    return {**compile_cache.without_jax_cache(os.environ), "JAXPOSE_CACHE": str(cache), **extra}


def _grids(env) -> list[dict]:
    cmd = [sys.executable, "-m", "jaxpose.cli", "grids", "6", "--samples", "500", "--json"]
    rows = json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout)
    for row in rows:
        row.pop("seconds")
    return rows


def _programs(folder) -> dict[str, int]:
    """Each compiled program's file in ``folder`` and the time it was last written (ns)."""
    return {p.name: p.stat().st_mtime_ns for p in folder.glob("*-cache")}


def test_a_second_command_reads_the_programs_the_first_wrote(tmp_path):
    folder = tmp_path / "xla" / compile_cache.machine_tag()
    first = _grids(_env(tmp_path))
    written = _programs(folder)
    assert written, f"nothing written to {folder}"
    # a program that was not read back would be compiled again and written anew
    assert _grids(_env(tmp_path)) == first
    assert _programs(folder) == written


def test_the_callers_choice_is_kept(tmp_path, monkeypatch):
    for name in set(os.environ) - set(compile_cache.without_jax_cache(os.environ)):
        monkeypatch.delenv(name)
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    before = dict(os.environ)
    monkeypatch.setenv("JAXPOSE_COMPILE_CACHE", "off")
    assert compile_cache.enable() is None
    assert dict(os.environ) == {**before, "JAXPOSE_COMPILE_CACHE": "off"}  # nothing set
    monkeypatch.delenv("JAXPOSE_COMPILE_CACHE")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "own"))
    assert compile_cache.enable() == tmp_path / "own"
    assert dict(os.environ) == {**before, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "own")}  # nothing else set
    assert not (tmp_path / "xla").exists()


def test_the_machine_tag_is_the_processors_flags_in_any_order(monkeypatch):
    import builtins

    real_open = builtins.open

    def cpuinfo(flags):
        def fake(path, *args, **kwargs):
            if str(path) == "/proc/cpuinfo":
                import io

                return io.StringIO(f"processor\t: 0\nmodel name\t: x\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
            return real_open(path, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", fake)
        return compile_cache.machine_tag()

    avx2 = cpuinfo("fpu sse2 avx avx2")
    assert avx2 == cpuinfo("avx2 avx fpu sse2")
    assert avx2 != cpuinfo("fpu sse2 avx avx2 avx512f")
    assert len(avx2) == 16 and int(avx2, 16) >= 0


def test_without_filelock_the_cache_works_uncapped(tmp_path):
    """JAX's size cap needs the filelock package: without it JAX would fail every read and write with a warning, so
    the cache is left uncapped, and programs are written and read back without a warning."""
    code = """
import json, os, sys, warnings
sys.modules["filelock"] = None  # not installed
from jaxpose import compile_cache
folder = compile_cache.enable()
import jax, jax.numpy as jnp
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    y = jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0))
print(json.dumps({"folder": str(folder), "cap": os.environ.get("JAX_COMPILATION_CACHE_MAX_SIZE"),
                  "warnings": [str(w.message) for w in caught], "y": [float(v) for v in y]}))
"""
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=_env(tmp_path), capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        runs.append(json.loads(out.stdout.splitlines()[-1]))
        if len(runs) == 1:
            written = _programs(tmp_path / "xla" / compile_cache.machine_tag())
    for got in runs:
        assert got["folder"] == str(tmp_path / "xla" / compile_cache.machine_tag())
        assert got["cap"] is None and got["warnings"] == []
        assert got["y"] == runs[0]["y"]
    assert written and _programs(tmp_path / "xla" / compile_cache.machine_tag()) == written  # read back, not rewritten


def test_enabled_after_jax_was_imported_it_still_keeps_the_programs(tmp_path):
    """A script that imported JAX (through jaxpose.refine, say) and then calls enable() before its first computation:
    JAX read its environment at import, so enable() sets its config as well. An empty JAX_COMPILATION_CACHE_DIR is no
    choice of a folder: the cache goes where it would without it."""
    code = """
import jax, jax.numpy as jnp
from jaxpose import compile_cache
compile_cache.enable()
jax.jit(lambda x: jnp.cos(x) + 1.0)(jnp.arange(4.0)).block_until_ready()
"""
    env = _env(tmp_path, JAX_COMPILATION_CACHE_DIR="")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
    assert _programs(tmp_path / "xla" / compile_cache.machine_tag())
