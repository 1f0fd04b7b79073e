"""Batches of one shape: shuffled epochs, padding to a fixed batch size, and a function mapped over padded
batches (one compilation whatever the input's length)."""

from __future__ import annotations

import numpy as np

__all__ = ["epoch_batches", "in_batches", "pad"]


def epoch_batches(n: int, batch_size: int, rng: np.random.Generator):
    """Index arrays of one epoch: a permutation of ``range(n)`` from ``rng`` in batches (the last may be short)."""
    order = rng.permutation(n)
    for s in range(0, n, batch_size):
        yield order[s : s + batch_size]


def pad(x: np.ndarray, size: int) -> np.ndarray:
    """``x`` with zero rows appended up to ``size`` rows (one compiled shape for every batch)."""
    pad = size - len(x)
    return x if pad == 0 else np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)])


def in_batches(f, x, batch_size: int, outputs: int):
    """``f`` over ``x`` in batches padded to one shape (one compilation), the padding cut off again; ``f``
    returns ``outputs`` arrays per batch, concatenated here (empty ``x``: (0, 1) arrays)."""
    parts = [[] for _ in range(outputs)]
    for s in range(0, len(x), batch_size):
        n = min(batch_size, len(x) - s)
        for acc, y in zip(parts, f(pad(np.asarray(x[s : s + n]), batch_size)), strict=True):
            acc.append(np.asarray(y)[:n])
    return [np.concatenate(a) if a else np.zeros((0, 1)) for a in parts]
