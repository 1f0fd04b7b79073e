"""The feature cache: a frozen trunk's features of a dataset, computed once and kept on disk, resumably.

A frozen trunk is a fixed function, so its features are computed once per (dataset, trunk weights, flip) and
cached under ``$JAXPOSE_CACHE/features/``; every epoch and every experiment reuses them.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from jaxpose._files import atomic_write_bytes, cache_dir, check_disk, checksum_holds, record_checksum
from jaxpose._progress import progress_bar
from jaxpose.datasets import store
from jaxpose.learn.batching import pad
from jaxpose.learn.trunks import Trunk

__all__ = ["cached_features", "dataset_digest"]


def dataset_digest(ds: store.Dataset) -> str:
    """16 hex digits of the dataset's pose table and shard checksums: its part of every cache key and run id.

    The checksums are the manifest's, and :meth:`~jaxpose.datasets.store.Dataset.check` makes them the bytes'
    (once per process): a copy with one altered byte is refused instead of keying its features as the genuine
    dataset's."""
    ds.check()
    h = hashlib.sha256(ds.manifest["poses"]["sha256"].encode())
    for s in ds.manifest["shards"]:
        h.update(s["sha256"].encode())
    return h.hexdigest()[:16]


def cached_features(
    ds: store.Dataset,
    trunk: Trunk,
    *,
    flip: bool = False,
    batch_size: int = 16,
    progress: bool = True,
    save_every: int = 64,
) -> np.ndarray:
    """The trunk's features of every image of ``ds`` (N, D) float32, from the cache or computed once and cached.

    Batches of 16 run as fast as any on a 2-core CPU (``bench/bench_train.py --trunk-only`` sweeps the batch
    size); the next batch is read while the last one computes.

    Resumable: rows go into ``<key>.partial.npy`` as they come, and every ``save_every`` batches the count of
    rows on disk is recorded in ``<key>.partial.json`` (after a flush). An interrupted extraction (Ctrl-C,
    ``kill -9``, a full disk) restarts from the last recorded row; the cache file itself only appears, by a
    rename, once every row is there."""
    path = cache_dir("features") / f"{dataset_digest(ds)}-{trunk.identity}-{'flip' if flip else 'noflip'}.npy"
    shape = (len(ds), trunk.dim)
    cached = _load_features(path, shape)
    if cached is not None:
        return cached
    # one extraction per cache entry at a time: a second process waits here, then finds the finished file
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cached = _load_features(path, shape)
        if cached is not None:
            return cached
        _extract(ds, trunk, path, shape, flip, batch_size, progress, save_every)
    return np.load(path, mmap_mode="r")


def _load_features(path: Path, shape) -> np.ndarray | None:
    """The cache entry, or None where it is missing, of another shape, unreadable or not the bytes recorded when
    it was written (a damaged entry is recomputed, never used)."""
    if path.exists():
        try:
            arr = np.load(path, mmap_mode="r")
            if arr.shape == shape and checksum_holds(path):
                return arr
        except (ValueError, OSError):
            pass
    return None


def _extract(ds, trunk, path: Path, shape, flip, batch_size, progress, save_every) -> None:
    """Fill ``path`` through ``<key>.partial.npy``, resuming from the row count ``<key>.partial.json`` holds."""
    part, mark = path.with_suffix(".partial.npy"), path.with_suffix(".partial.json")
    out, done = None, 0
    try:
        rec = json.loads(mark.read_text())
        out = np.lib.format.open_memmap(part, mode="r+")
        if tuple(rec["shape"]) == shape and out.shape == shape and out.dtype == np.float32:
            done = min(int(rec["done"]), shape[0])
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        pass  # no partial extraction, or one that cannot be trusted: start over
    if done == 0:
        out = None  # close a partial file that does not fit before it is recreated
        # refused before any image is read: a sparse file of this size would only fail once the disk is full
        check_disk(
            4.0 * shape[0] * shape[1],
            path.parent,
            f"{trunk.name}'s features of {ds.path} ({shape[0]} x {shape[1]} float32)",
        )
        out = np.lib.format.open_memmap(part, mode="w+", dtype=np.float32, shape=shape)

    def record(n):
        out.flush()
        atomic_write_bytes(mark, json.dumps({"done": n, "shape": list(shape)}).encode())

    ids = np.arange(shape[0])
    bar = progress_bar(progress, total=shape[0], initial=done, unit="img", desc=f"{trunk.name} features")
    pending, stored = None, done  # pending (ids, device array): JAX runs it while the next batch is read

    def collect():
        nonlocal stored
        b, y = pending
        out[b] = np.asarray(y)[: len(b)]
        stored = int(b[-1]) + 1
        bar.update(len(b))

    for k, s in enumerate(range(done, shape[0], batch_size)):
        b = ids[s : s + batch_size]
        images = ds.images(b)
        if flip:
            images = images[:, :, ::-1]
        y = trunk.apply(pad(images, batch_size))
        if pending is not None:
            collect()
            if k % save_every == 0:
                record(stored)
        pending = (b, y)
    if pending is not None:
        collect()
    bar.close()
    out.flush()
    out = None  # unmap before the rename
    os.replace(part, path)
    record_checksum(path)
    mark.unlink(missing_ok=True)
