"""Spawned worker processes that fail loudly: the pool of the renderer and of the refinement.

Workers are spawned, not forked (a fork copies the caller's OpenGL, XLA and thread state). A spawned worker
imports the caller's main script again, so a script that starts a pool from its top level, outside
``if __name__ == "__main__":``, kills every worker while it starts. Python's ``multiprocessing.Pool`` then starts
new workers forever, and a ``ProcessPoolExecutor`` whose start-up data is more than a pipe holds waits forever to
write it. Here the pool is a ``ProcessPoolExecutor``, what a worker needs travels as a file or a few short
arguments, and a worker that dies raises :class:`WorkerProcessError`, which says what to do.
"""

from __future__ import annotations

from concurrent.futures.process import BrokenProcessPool, ProcessPoolExecutor

__all__ = ["BrokenProcessPool", "WorkerProcessError", "spawned_pool", "stop", "worker_died"]


class WorkerProcessError(RuntimeError):
    """A worker process exited or failed to start; the message says how to fix the usual cause."""


def spawned_pool(processes: int, initializer, initargs: tuple) -> ProcessPoolExecutor:
    """``processes`` spawned workers, each running ``initializer(*initargs)`` once (keep ``initargs`` short)."""
    from multiprocessing import get_context

    return ProcessPoolExecutor(processes, mp_context=get_context("spawn"), initializer=initializer, initargs=initargs)


def worker_died(what: str, err: BaseException, serial: str) -> str:
    """The message for ``BrokenProcessPool`` ``err`` in a pool of ``what`` workers; ``serial``: how to do without."""
    return (
        f"a {what} worker process exited before it finished ({err}). Its own error, printed above, says why. "
        "The usual cause: workers are spawned, so each imports the main script again, and a script that starts "
        "them from its top level must put that code under `if __name__ == '__main__':`. "
        f"{serial}"
    )


def stop(pool: ProcessPoolExecutor) -> None:
    """Stop at once: cancel what has not started and end the workers (an interrupted job, not a finished one)."""
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()
