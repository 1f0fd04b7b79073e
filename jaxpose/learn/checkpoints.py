"""Orbax checkpoints of a run: ``ckpt/last`` (every epoch, for resuming) and ``ckpt/best`` (model selection).

Each finished checkpoint's bytes are recorded in ``<manager>/checksums.json`` (one sha256 over its files) and
checked before it is restored, so a damaged or altered checkpoint is refused instead of used.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import orbax.checkpoint as ocp

from jaxpose._files import atomic_write_bytes, hash_file, json_bytes, read_json
from jaxpose.learn.config import TrainingError

__all__ = ["managers", "record_checksum", "restore_args", "verify_checksum"]


def _digest(step_dir: Path) -> str:
    """One sha256 over a checkpoint folder: each file's relative name, then its bytes, in sorted order."""
    h = hashlib.sha256()
    for f in sorted(p for p in step_dir.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(step_dir)).encode() + b"\0")
        hash_file(h, f)
    return h.hexdigest()


def _sums_path(manager) -> Path:
    return Path(str(manager.directory)) / "checksums.json"


def _step_dir(manager, step) -> Path:
    return Path(str(manager.directory)) / str(step)


def record_checksum(manager) -> None:
    """Wait for ``manager``'s saves, then record the checksum of its latest checkpoint (old steps' entries go)."""
    manager.wait_until_finished()
    step = manager.latest_step()
    if step is None:
        return
    path = _sums_path(manager)
    sums = read_json(path, error=TrainingError) if path.exists() else {}
    kept = {str(s) for s in manager.all_steps()}
    sums = {k: v for k, v in sums.items() if k in kept}
    sums[str(step)] = _digest(_step_dir(manager, step))
    atomic_write_bytes(path, json_bytes(sums))


def verify_checksum(manager, step: int) -> None:
    """Refuse checkpoint ``step`` of ``manager`` if its bytes differ from the recorded checksum (checkpoints
    written before checksums were recorded are restored unchecked)."""
    path = _sums_path(manager)
    want = (read_json(path, error=TrainingError) if path.exists() else {}).get(str(step))
    if want is not None and _digest(_step_dir(manager, step)) != want:
        raise TrainingError(
            f"{_step_dir(manager, step)}: the checkpoint's bytes differ from {path} (damaged or "
            "altered); delete it to train again from the previous state"
        )


def _pytree_handler():
    """The handler of every checkpoint of a run: the standard layout (OCDBT, zarr3) without zstd, since trained
    float32 weights barely compress (39 of 44 MB) and compressing them every epoch took about half of a small run's
    training time."""
    return ocp.PyTreeCheckpointHandler(use_ocdbt=True, use_zarr3=True, use_compression=False)


def check_fits(manager, step: int, abstract) -> None:
    """Raise ``ValueError`` naming the first tensor of ``abstract`` (a pytree of ``ShapeDtypeStruct``'s) that
    checkpoint ``step`` of ``manager`` lacks or holds with another shape or dtype: read from the checkpoint's
    metadata, before any array is read (a restore that fails part-way leaves Orbax's other reads pending)."""
    import jax

    try:
        meta = _pytree_handler().metadata(_step_dir(manager, step) / "default")
    except (OSError, ValueError, KeyError, TypeError):
        return  # no metadata to read (another layout): the restore itself is the check

    def named(tree) -> dict:  # a dict key, an index and an attribute alike, as Orbax stores them: a/0/value
        flat = jax.tree_util.tree_flatten_with_path(tree)[0]
        return {jax.tree_util.keystr(k, simple=True, separator="/"): v for k, v in flat}

    held, need = named(getattr(meta, "tree", meta)), named(abstract)
    if not held:
        return  # metadata without arrays (another layout): the restore itself is the check
    missing = sorted(set(need) - set(held))
    if missing:
        raise ValueError(f"the checkpoint has no {missing[0]}")
    for key, want in need.items():
        got = held[key]
        if getattr(got, "shape", None) is None:
            continue  # not an array's metadata: the restore checks it
        if tuple(got.shape) != tuple(want.shape) or str(got.dtype) != str(want.dtype):
            raise ValueError(
                f"{key}: the checkpoint holds {tuple(got.shape)} {got.dtype}, the model needs "
                f"{tuple(want.shape)} {want.dtype}"
            )


def managers(out: Path):
    """``(last, best)`` Orbax ``CheckpointManager``'s of the run folder ``out``."""
    # Asynchronous: an epoch's save overlaps the next epoch; a save cut short by kill -9 is never finalised.
    opts = dict(create=True, enable_async_checkpointing=True)

    def registry():
        handler = _pytree_handler()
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
