"""A pytest plugin: how much of a test run is JAX tracing, lowering and XLA compilation, per test module.

    PYTHONPATH=bench .venv/bin/python -m pytest -q -p pytest_compile_time -n auto --maxprocesses 4 --dist loadscope

Each process (each xdist worker) adds up ``jax.monitoring``'s compile durations under the module of the test that
is running, and the wall time of that module's tests (setup, call, teardown), and writes them to
``$COMPILE_TIME_DIR`` (default ``.compile-time/``) when it ends; the process that started the run prints the sum over
every process's file, and then the programs whose XLA compilation took longest in all (how many times each was
compiled, and the seconds): a program compiled many times is one to give fewer shapes. Subprocesses that tests start
are not counted.
"""

from __future__ import annotations

import collections
import json
import os
import time
from pathlib import Path

import jax.monitoring
import pytest

#: The compile stages, as ``jax.monitoring`` names their durations.
STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}

_module = "(outside tests)"
_seconds: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
#: XLA compilations per program name (``jit(f)``): how many, and their seconds.
_programs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
#: How many programs the summary lists.
TOP = 15


def _listen(event: str, duration: float, fun_name: str = "?", **_) -> None:
    if event in STAGES:
        _seconds[_module][STAGES[event]] += duration
        if STAGES[event] == "compile":
            _programs[fun_name].update(count=1, seconds=duration)


jax.monitoring.register_event_duration_secs_listener(_listen)


def _folder() -> Path:
    return Path(os.environ.get("COMPILE_TIME_DIR", ".compile-time"))


def pytest_sessionstart(session):
    if not hasattr(session.config, "workerinput"):  # the process that started the run: a fresh folder
        _folder().mkdir(parents=True, exist_ok=True)
        for f in _folder().glob("*.json"):
            f.unlink()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    global _module
    _module = item.nodeid.split("::")[0]
    t0 = time.perf_counter()
    yield
    _seconds[_module]["wall"] += time.perf_counter() - t0


def pytest_sessionfinish(session, exitstatus):
    record = {
        "modules": {m: dict(c) for m, c in _seconds.items()},
        "programs": {p: dict(c) for p, c in _programs.items()},
    }
    (_folder() / f"{os.getpid()}.json").write_text(json.dumps(record))


def pytest_terminal_summary(terminalreporter):
    total: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    programs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for f in _folder().glob("*.json"):
        record = json.loads(f.read_text())
        for m, c in record["modules"].items():
            total[m].update(c)
        for p, c in record["programs"].items():
            programs[p].update(c)
    rows = sorted(total.items(), key=lambda kv: -kv[1]["wall"])
    w = terminalreporter.write_line
    w("\ncompile time per test module (s): wall of its tests | trace | lower | compile | share")
    for m, c in [*rows, ("all", sum((c for _, c in rows), collections.Counter()))]:
        spent = c["trace"] + c["lower"] + c["compile"]
        share = f"{100 * spent / c['wall']:.0f} %" if c["wall"] else "-"
        w(f"{m:45s} {c['wall']:7.1f} | {c['trace']:6.1f} | {c['lower']:6.1f} | {c['compile']:7.1f} | {share}")
    w(f"\nthe {TOP} programs whose XLA compilation took longest (s): seconds | compilations | program")
    for p, c in sorted(programs.items(), key=lambda kv: -kv[1]["seconds"])[:TOP]:
        w(f"{c['seconds']:7.1f} | {c['count']:5d} | {p}")
