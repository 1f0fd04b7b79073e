"""One render process per core.

llvmpipe renders fastest with its rasteriser in the calling thread (``LP_NUM_THREADS=0``) and one such process
per core (``bench/bench_render.py`` measures it). A :class:`RenderPool` holds one :class:`Renderer` per worker
process and returns the same bytes as one renderer would.

Workers are spawned through :mod:`jaxpose._spawn`, which says why a dead worker could hang its parent. The model
reaches them as a file in a private temporary folder, not through the pipe that starts them (a textured model is
hundreds of kilobytes, more than a pipe holds), and a worker that dies raises :class:`RenderPoolError`.
"""

from __future__ import annotations

import os
import pickle
import shutil
import tempfile
import weakref
from pathlib import Path

import numpy as np

from jaxpose._progress import progress_bar
from jaxpose._spawn import BrokenProcessPool, WorkerProcessError, spawned_pool, worker_died
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.render.renderer import Renderer
from jaxpose.render.scene import Model

__all__ = ["RenderPool", "RenderPoolError", "render_many"]


class RenderPoolError(WorkerProcessError):
    """A render worker process exited or failed to start; the message says how to fix the usual cause."""


_worker: Renderer | None = None


def _init_worker(setup: str):
    """Read the model, camera and renderer options from ``setup`` (a pickle :class:`RenderPool` wrote into its own
    private temporary folder) and build this worker's renderer."""
    global _worker
    os.environ.setdefault("LP_NUM_THREADS", "0")
    with open(setup, "rb") as f:
        model, camera, kwargs = pickle.load(f)
    _worker = Renderer(model, camera, **kwargs)


def _render_chunk(args):
    q, t, sun, appearance = args
    return _worker.render(q, t, sun=sun, appearance=appearance)


class RenderPool:
    """Worker processes (default: one per core), each holding a :class:`Renderer` of the same model.

    ``render`` splits a batch into chunks and returns the same bytes as one renderer would. Use as a context
    manager; workers start once and serve every call.
    """

    def __init__(self, model: Model, camera: Camera = PAPER_CAMERA, *, processes: int | None = None, **kwargs):
        self.camera = camera
        self.processes = processes or len(os.sched_getaffinity(0))
        if self.processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes!r}")
        folder = tempfile.mkdtemp(prefix="jaxpose-render-")  # mode 0700: only this user reads the setup
        self._cleanup = weakref.finalize(self, shutil.rmtree, folder, ignore_errors=True)
        setup = Path(folder) / "setup.pkl"
        setup.write_bytes(pickle.dumps((model, camera, kwargs), protocol=pickle.HIGHEST_PROTOCOL))
        self._pool = spawned_pool(self.processes, _init_worker, (str(setup),))

    def render(
        self,
        q: np.ndarray,
        t: np.ndarray,
        *,
        sun: np.ndarray | None = None,
        chunk: int = 128,
        progress: bool = False,
        out: np.ndarray | None = None,
        appearance=None,
    ) -> np.ndarray:
        """:meth:`Renderer.render <jaxpose.render.Renderer.render>` split over the workers (``sun`` and
        ``appearance`` as there), the same bytes."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        t = np.atleast_2d(np.asarray(t, dtype=np.float64))
        n = len(q)
        if len(t) != n:
            raise ValueError(f"render needs q (N, 4) and t (N, 3) with the same N, got {q.shape} and {t.shape}")
        sun_arr = None if sun is None else np.broadcast_to(np.asarray(sun, dtype=np.float64), (n, 3))
        out = np.empty((n, self.camera.height, self.camera.width), np.uint8) if out is None else out
        starts = range(0, n, chunk)
        if appearance is not None and len(appearance) != n:
            raise ValueError(f"appearance must hold {n} images (one per pose), got {len(appearance)}")
        jobs = [
            (
                q[s : s + chunk],
                t[s : s + chunk],
                None if sun is None else sun_arr[s : s + chunk],
                None if appearance is None else appearance[s : s + chunk],
            )
            for s in starts
        ]
        bar = progress_bar(progress, total=n, unit="img", desc=f"render x{self.processes}")
        try:
            for s, images in zip(starts, self._pool.map(_render_chunk, jobs), strict=True):
                out[s : s + len(images)] = images
                bar.update(len(images))
        except BrokenProcessPool as e:
            raise RenderPoolError(worker_died("render", e, "A `Renderer` renders in this process instead.")) from e
        finally:
            bar.close()
        return out

    def close(self) -> None:
        self._pool.shutdown()
        self._cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def render_many(
    model: Model,
    q: np.ndarray,
    t: np.ndarray,
    camera: Camera = PAPER_CAMERA,
    *,
    processes: int | None = None,
    chunk: int = 128,
    progress: bool = True,
    **kwargs,
) -> np.ndarray:
    """Like :func:`render` across worker processes (a :class:`RenderPool`); identical bytes to one process."""
    sun = kwargs.pop("sun", None)
    with RenderPool(model, camera, processes=processes, **kwargs) as pool:
        return pool.render(q, t, sun=sun, chunk=chunk, progress=progress)
