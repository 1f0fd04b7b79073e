"""One render process per core.

llvmpipe renders fastest with its rasteriser in the calling thread (``LP_NUM_THREADS=0``) and one such process
per core (``bench/bench_render.py`` measures it). A :class:`RenderPool` holds one :class:`Renderer` per worker
process and returns the same bytes as one renderer would.
"""

from __future__ import annotations

import os

import numpy as np

from jaxpose._progress import progress_bar
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.render.renderer import Renderer
from jaxpose.render.scene import Model

__all__ = ["RenderPool", "render_many"]


_worker: Renderer | None = None


def _init_worker(model, camera, kwargs):
    global _worker
    os.environ.setdefault("LP_NUM_THREADS", "0")
    _worker = Renderer(model, camera, **kwargs)


def _render_chunk(args):
    q, t, sun = args
    return _worker.render(q, t, sun=sun)


class RenderPool:
    """Worker processes (default: one per core), each holding a :class:`Renderer` of the same model.

    ``render`` splits a batch into chunks and returns the same bytes as one renderer would. Use as a context
    manager; workers start once and serve every call.
    """

    def __init__(self, model: Model, camera: Camera = PAPER_CAMERA, *, processes: int | None = None, **kwargs):
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        self.camera = camera
        self.processes = processes or len(os.sched_getaffinity(0))
        if self.processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes!r}")
        self._pool = ProcessPoolExecutor(
            self.processes,
            mp_context=get_context("spawn"),
            initializer=_init_worker,
            initargs=(model, camera, kwargs),
        )

    def render(
        self,
        q: np.ndarray,
        t: np.ndarray,
        *,
        sun: np.ndarray | None = None,
        chunk: int = 128,
        progress: bool = False,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        t = np.atleast_2d(np.asarray(t, dtype=np.float64))
        n = len(q)
        if len(t) != n:
            raise ValueError(f"render needs q (N, 4) and t (N, 3) with the same N, got {q.shape} and {t.shape}")
        sun_arr = None if sun is None else np.broadcast_to(np.asarray(sun, dtype=np.float64), (n, 3))
        out = np.empty((n, self.camera.height, self.camera.width), np.uint8) if out is None else out
        starts = range(0, n, chunk)
        jobs = [(q[s : s + chunk], t[s : s + chunk], None if sun is None else sun_arr[s : s + chunk]) for s in starts]
        bar = progress_bar(progress, total=n, unit="img", desc=f"render x{self.processes}")
        for s, images in zip(starts, self._pool.map(_render_chunk, jobs), strict=True):
            out[s : s + len(images)] = images
            bar.update(len(images))
        bar.close()
        return out

    def close(self) -> None:
        self._pool.shutdown()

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
