"""Orbax checkpoints of a run: ``ckpt/last`` (every epoch, for resuming) and ``ckpt/best`` (model selection)."""

from __future__ import annotations

from pathlib import Path

import orbax.checkpoint as ocp

__all__ = ["managers", "restore_args"]


def managers(out: Path):
    """``(last, best)`` Orbax ``CheckpointManager``'s of the run folder ``out``."""
    # Asynchronous: an epoch's save overlaps the next epoch; a save cut short by kill -9 is never finalised.
    opts = dict(create=True, enable_async_checkpointing=True)

    def registry():
        # The standard layout (OCDBT, zarr3) without zstd: trained float32 weights barely compress (39 of 44 MB)
        # and compressing them every epoch took about half of a small run's training time.
        handler = ocp.PyTreeCheckpointHandler(use_ocdbt=True, use_zarr3=True, use_compression=False)
        reg = ocp.handlers.DefaultCheckpointHandlerRegistry()
        reg.add(None, ocp.args.PyTreeSave, handler)
        reg.add(None, ocp.args.PyTreeRestore, handler)
        return reg

    last = ocp.CheckpointManager(
        (out / "ckpt" / "last").absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts),
        handler_registry=registry(),
    )
    best = ocp.CheckpointManager(
        (out / "ckpt" / "best").absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=1, best_fn=lambda m: m["score"], best_mode="max", **opts),
        handler_registry=registry(),
    )
    return last, best


def restore_args(abstract):
    """Orbax restore arguments for a pytree of ``ShapeDtypeStruct``'s."""
    return ocp.args.PyTreeRestore(abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(abstract))
