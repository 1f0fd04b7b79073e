"""Training: a frozen trunk's features cached on disk, a fully connected head trained on them, Orbax checkpoints.

The paper freezes AlexNet's convolutional layers and trains the fully connected ones. A frozen trunk is a fixed
function, so its features are computed once per (dataset, trunk weights, flip) and cached under
``$JAXPOSE_CACHE/features/``; every epoch and every experiment reuses them. ``train_trunk=True`` trains the
whole network end to end from the images instead (for a trunk without ImageNet weights).

The step is functional (``nnx.split`` once, a plain ``jax.jit`` step that differentiates only the trainable
parameters and donates the old state); dropout draws from ``fold_in(seed, step)``, batches come in a
permutation of ``(seed, epoch)``, so a run is a function of its config. Every epoch is checkpointed with Orbax
(``ckpt/last``) and the best validation accuracy kept (``ckpt/best``); the same command after ``kill -9``
continues from the last epoch with the same next loss. A non-finite loss stops with :class:`TrainingError`,
leaving the last good checkpoint. Batches are sharded over every device JAX sees (``jax.sharding``).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxpose._files import check_memory
from jaxpose._progress import progress_bar
from jaxpose.datasets import store
from jaxpose.learn import checkpoints
from jaxpose.learn.batching import epoch_batches, in_batches, pad
from jaxpose.learn.config import SOFT_NEIGHBOURS, TrainConfig, TrainingError
from jaxpose.learn.features import cached_features, dataset_digest
from jaxpose.learn.heads import build_model
from jaxpose.learn.run import RunFolder
from jaxpose.learn.steps import forward_fn

__all__ = ["train", "make_steps"]


def _mesh():
    return Mesh(np.array(jax.devices()), ("data",))


def _schedule(config: TrainConfig, steps_per_epoch: int):
    total = config.epochs * steps_per_epoch
    warm = min(config.warmup_epochs * steps_per_epoch, max(total - 1, 0))
    return optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, max(warm, 1), max(total, 2))


def _optimizer(config: TrainConfig, steps_per_epoch: int):
    """AdamW on the schedule; with ``tune_blocks`` the tuned blocks (the model's ``tail``) learn at
    ``tune_lr_scale`` times the head's rate."""
    schedule = _schedule(config, steps_per_epoch)
    if not config.tune_blocks or config.tune_lr_scale == 1.0:
        return optax.adamw(schedule, weight_decay=config.weight_decay)
    scale = float(config.tune_lr_scale)
    tail = optax.adamw(lambda step: scale * schedule(step), weight_decay=config.weight_decay)

    def labels(params):
        return jax.tree_util.tree_map_with_path(lambda path, _: "tail" if path[0].key == "tail" else "head", params)

    return optax.multi_transform(
        {"tail": tail, "head": optax.adamw(schedule, weight_decay=config.weight_decay)}, labels
    )


def make_steps(graphdef, tx, other_state, conv: bool = False):
    """Jitted train and logits functions; ``other_state`` is the non-parameter state (never differentiated). ``conv``:
    the model has convolutions (end-to-end training), so its forward-only logits compile with
    :func:`jaxpose.learn.conv.conv_jit`; the train step keeps XLA's default (with Eigen's convolutions an AlexNet
    end-to-end step was no faster: the backward convolutions lose what the forward ones gain)."""

    def loss_fn(params, x, y, w, key):
        """``y``: labels (B,), or soft targets (labels (B, K), weights (B, K)) whose first label is the image's."""
        model = nnx.merge(graphdef, params, other_state)
        logits = model(x, key)
        if isinstance(y, tuple):
            labels, weights = y
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits), labels, axis=-1)
            ce, y = -jnp.sum(weights * logp, axis=-1), labels[:, 0]
        else:
            ce = optax.softmax_cross_entropy_with_integer_labels(logits, y)
        loss = jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1.0)
        correct = jnp.sum(w * (jnp.argmax(logits, -1) == y))
        return loss, correct

    def train_step(params, opt_state, x, y, w, key):
        (loss, correct), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, x, y, w, key)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, correct

    logits_fn = forward_fn(graphdef, other_state, conv=conv)  # one program per model structure (learn.steps)

    return jax.jit(train_step, donate_argnums=(0, 1)), logits_fn


def _evaluate(logits_fn, params, x, y, batch_size, sharding):
    """Accuracy, mean loss and probabilities of inputs ``x`` (features or images) against labels ``y``."""
    (p,) = in_batches(lambda xb: (jax.nn.softmax(logits_fn(params, jax.device_put(xb, sharding))),), x, batch_size, 1)
    loss = float(-np.mean(np.log(np.maximum(p[np.arange(len(y)), y], 1e-30)))) if len(y) else float("nan")
    acc = float(np.mean(p.argmax(1) == y)) if len(y) else float("nan")
    return acc, loss, p


def soft_targets(q: np.ndarray, labels: np.ndarray, level: str, soft_deg: float, k: int = SOFT_NEIGHBOURS):
    """Soft pose targets of images with true attitudes ``q`` (N, 4) and labels ``labels`` (N,) at ``level``:
    labels (N, k) int32, each image's own first and then the ``k - 1`` label attitudes of its range nearest its
    attitude, and weights (N, k) float32 summing to 1, ``exp(-angle^2 / (2 soft_deg^2))`` of each label attitude's
    angle from the image's attitude (q and -q alike)."""
    from jaxpose.pose.posegrid import PoseGrid

    grid = PoseGrid.preset(level)
    att = np.asarray(grid.attitudes(), np.float64)
    per = grid.attitudes_per_range
    q, labels = np.asarray(q, np.float64), np.asarray(labels, np.int64)
    k = min(int(k), per)
    out_l, out_w = np.empty((len(q), k), np.int32), np.empty((len(q), k), np.float32)
    for s in range(0, len(q), 4096):
        qq, y = q[s : s + 4096], labels[s : s + 4096]
        angle = 2.0 * np.degrees(np.arccos(np.clip(np.abs(qq @ att.T), 0.0, 1.0)))  # (n, per)
        own = y % per
        mine = np.take_along_axis(angle, own[:, None], axis=1)
        np.put_along_axis(angle, own[:, None], -1.0, axis=1)  # the image's own label first, whatever its angle
        near = np.argsort(angle, axis=1, kind="stable")[:, :k]
        d = np.take_along_axis(angle, near, axis=1)
        d[:, 0] = mine[:, 0]
        w = np.exp(-0.5 * (d**2 - d.min(axis=1, keepdims=True) ** 2) / soft_deg**2)  # no underflow to 0 / 0
        out_l[s : s + 4096] = (y // per)[:, None] * per + near
        out_w[s : s + 4096] = w / w.sum(axis=1, keepdims=True)
    return out_l, out_w


def _inputs(sources, trunk, config, split, progress):
    """Stack (features or images, labels) of ``split`` from ``(dataset, max_count)`` sources; with
    ``config.soft_deg`` the training split's labels are soft targets (labels (N, K), weights (N, K))."""
    xs, flipped, ys, held = [], [], [], 0.0
    for ds, count in sources:
        ids = ds.split_ids(split)
        if count is not None:
            ids = ids[: int(count)]
        y = ds.labels(config.level)[ids]
        if config.soft_deg > 0 and split == "train":
            y = soft_targets(ds.poses["q"][ids], y, config.level, config.soft_deg)
        if config.train_trunk:
            xs.append(ds.check().images(ids))
        else:
            cached = cached_features(ds, trunk, progress=progress)
            held += 4.0 * len(ids) * cached.shape[1] * (2 if config.flip and split == "train" else 1)
            # in memory twice over (the rows, then their concatenation): refused before the copy, not by the OS
            check_memory(2 * held, f"the features of {sum(len(a) for a in xs) + len(ids)} {split} images")
            xs.append(np.asarray(cached[ids]))
            if config.flip and split == "train":
                flipped.append(np.asarray(cached_features(ds, trunk, flip=True, progress=progress)[ids]))
        ys.append(y)
    x = np.concatenate(xs)
    if ys and isinstance(ys[0], tuple):
        y = (np.concatenate([a for a, _ in ys]).astype(np.int32), np.concatenate([b for _, b in ys]))
    else:
        y = np.concatenate(ys).astype(np.int32)
    return x, (np.concatenate(flipped) if flipped else None), y


def _score(row: dict) -> float:
    """Validation accuracy, then lower validation loss to break ties; training loss when there is no val split."""
    if math.isfinite(row["val_accuracy"]):
        return row["val_accuracy"] - 1e-6 * min(row["val_loss"], 1e5)
    return -row["train_loss"]


def run_identity(config: TrainConfig, trunk, train_sources, val_sources) -> dict:
    """What makes a run this run (``run.json``): its config, the digests of its data and its trunk's identity."""
    return {
        "config": config.to_json(),
        "train": [[dataset_digest(d), c] for d, c in train_sources],
        "val": [[dataset_digest(d), c] for d, c in val_sources],
        "trunk": None if trunk is None else trunk.identity,
    }


class _NonFinite(Exception):
    def __init__(self, epoch: int, step: int, value: float):
        super().__init__(epoch, step, value)
        self.epoch, self.step, self.value = epoch, step, value


def _batch_of(y, idx, bs):
    """Rows ``idx`` of labels (N,) or of soft targets (labels (N, K), weights (N, K)), padded to ``bs`` rows."""
    return tuple(pad(a[idx], bs) for a in y) if isinstance(y, tuple) else pad(y[idx], bs)


def _run_epoch(epoch, state, data, config, train_step, key, steps_per_epoch, sharding):
    """One epoch of steps over the training data: ``(params, opt_state)`` and the epoch's loss / accuracy."""
    params, opt_state = state
    x_tr, x_tr_flip, y_tr = data
    bs = config.batch_size
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, epoch]))
    flip_mask = rng.random(len(x_tr)) < 0.5 if x_tr_flip is not None else None
    losses, corrects, sizes = [], [], []  # device scalars: read once per epoch, so steps queue up
    for k, idx in enumerate(epoch_batches(len(x_tr), bs, rng)):
        xb = np.asarray(x_tr[idx])
        if flip_mask is not None:
            xb = np.where(flip_mask[idx][:, None], np.asarray(x_tr_flip[idx]), xb)
        w = pad(np.ones(len(idx), np.float32), bs)
        step_key = jax.random.fold_in(key, (epoch - 1) * steps_per_epoch + k)
        params, opt_state, loss, correct = train_step(
            params,
            opt_state,
            jax.device_put(pad(xb, bs), sharding),
            jax.device_put(_batch_of(y_tr, idx, bs), sharding),
            jax.device_put(w, sharding),
            step_key,
        )
        losses.append(loss)
        corrects.append(correct)
        sizes.append(len(idx))
    losses, corrects = np.asarray(jax.device_get(losses)), np.asarray(jax.device_get(corrects))
    bad = np.flatnonzero(~np.isfinite(losses))
    if bad.size:
        raise _NonFinite(epoch, int(bad[0]), float(losses[bad[0]]))
    seen = int(np.sum(sizes))
    return (params, opt_state), float(np.dot(losses, sizes)) / seen, float(np.sum(corrects)) / seen, seen


def train(
    train_sources: Sequence[tuple[store.Dataset, int | None]],
    val_sources: Sequence[tuple[store.Dataset, int | None]],
    config: TrainConfig,
    out: str | Path,
    *,
    progress: bool = True,
) -> dict:
    """Train a classifier of ``config.level`` labels; resumes ``out`` if it holds a run of the same config.

    ``train_sources``: (dataset, at most this many of its train-split images); validation uses the val split.
    Returns the run summary (also ``out/summary.json``); per-epoch metrics are in ``out/metrics.jsonl``. One
    process at a time trains into ``out``: a second is refused (:meth:`RunFolder.writing`).
    """
    with RunFolder(out).writing() as folder:
        return _train(folder, train_sources, val_sources, config, progress)


def _train(folder: RunFolder, train_sources, val_sources, config: TrainConfig, progress: bool) -> dict:
    num_classes, trunk, model = build_model(config, train_sources[0][0])
    folder.claim(run_identity(config, trunk, train_sources, val_sources))

    t_feat = time.perf_counter()
    data = _inputs(train_sources, trunk, config, "train", progress)
    x_va, _, y_va = _inputs(val_sources, trunk, config, "val", progress)
    feature_seconds = time.perf_counter() - t_feat
    n_train = len(data[0])
    if n_train == 0:
        raise TrainingError("no training images: the train splits are empty")

    graphdef, params, other_state = nnx.split(model, nnx.Param, ...)
    bs = config.batch_size
    # a padded batch, its device copy, activations and gradients: refused before any step when it cannot fit
    check_memory(6.0 * bs * (np.prod(data[0].shape[1:]) * 4 + 4 * max(config.hidden, default=0)), f"batch_size {bs}")
    n_dev = len(jax.devices())
    if bs % n_dev:
        raise TrainingError(f"batch_size {bs} is not a multiple of the {n_dev} devices")
    steps_per_epoch = -(-n_train // bs)
    tx = _optimizer(config, steps_per_epoch)
    opt_state = tx.init(params)
    mesh = _mesh()
    data_sharding, replicated = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    state = (jax.device_put(params, replicated), jax.device_put(opt_state, replicated))
    train_step, logits_fn = make_steps(graphdef, tx, other_state, conv=config.train_trunk or config.tune_blocks > 0)

    last, best = checkpoints.managers(folder.path)
    try:
        start_epoch = 0
        if last.latest_step() is not None:
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"params": state[0], "opt_state": state[1]})
            checkpoints.verify_checksum(last, last.latest_step())
            restored = last.restore(last.latest_step(), args=checkpoints.restore_args(abstract))
            state = (restored["params"], restored["opt_state"])
            start_epoch = int(last.latest_step())
        # keep the metrics of the epochs the checkpoint holds, drop any written after it
        kept = folder.keep_metrics_through(start_epoch)
        if [r["epoch"] for r in kept] != list(range(1, start_epoch + 1)):
            warnings.warn(
                f"{folder.metrics_jsonl}: rows for epochs {[r['epoch'] for r in kept]}, but the checkpoint holds "
                f"epoch {start_epoch} (a run of an older jaxpose killed between its checkpoint and its row)",
                stacklevel=2,
            )
        best_score = max((_score(r) for r in kept), default=-math.inf)
        key = jax.random.key(config.seed)
        bar = progress_bar(progress, total=config.epochs, initial=start_epoch, unit="epoch", desc="train")
        for epoch in range(start_epoch + 1, config.epochs + 1):
            t0 = time.perf_counter()
            try:
                state, train_loss, train_acc, seen = _run_epoch(
                    epoch, state, data, config, train_step, key, steps_per_epoch, data_sharding
                )
            except _NonFinite as bad:  # this epoch is not saved: the last checkpoint is the previous epoch's
                checkpoints.record_checksum(last)
                raise TrainingError(
                    f"loss became {bad.value} at epoch {bad.epoch}, step {bad.step}; stopped. The last good "
                    f"checkpoint (epoch {last.latest_step()}) is intact in {folder.path / 'ckpt' / 'last'}; lower "
                    f"learning_rate (now {config.learning_rate:g}) or check the inputs for NaN"
                ) from None
            val_acc, val_loss, _ = _evaluate(logits_fn, state[0], x_va, y_va, bs, data_sharding)
            dt = time.perf_counter() - t0
            row = {
                "epoch": epoch,
                "train_loss": train_loss,
                "train_accuracy": train_acc,
                "val_loss": val_loss,
                "val_accuracy": val_acc,
                "seconds": dt,
                "examples_per_s": seen / dt,
            }
            # The row first, then the checkpoint: a run killed in between resumes from the previous checkpoint and
            # drops this row (keep_metrics_through), so a row and its checkpoint are kept together or not at all.
            folder.append_metrics(row)
            checkpoints.record_checksum(last)  # the previous epoch's save, finished by now (a new save waits anyway)
            last.save(epoch, args=ocp.args.PyTreeSave({"params": state[0], "opt_state": state[1]}))
            if _score(row) > best_score:  # model selection on the validation split
                best_score = _score(row)
                checkpoints.record_checksum(best)
                best.save(epoch, args=ocp.args.PyTreeSave({"params": state[0]}), metrics={"score": best_score})
            bar.set_postfix(
                loss=f"{train_loss:.3f}", acc=f"{train_acc:.3f}", val=f"{val_acc:.3f}", ex_s=f"{seen / dt:.0f}"
            )
            bar.update(1)
        bar.close()
        checkpoints.record_checksum(last)
        checkpoints.record_checksum(best)
        history = folder.metrics()
        summary = {
            "config": config.to_json(),
            "trunk": None if trunk is None else {"name": trunk.name, "weights": trunk.weights_source, "dim": trunk.dim},
            "num_classes": num_classes,
            "train_images": int(n_train),
            "val_images": int(len(y_va)),
            "best_epoch": int(best.best_step()) if best.best_step() is not None else config.epochs,
            "best_val_accuracy": max((h["val_accuracy"] for h in history), default=float("nan")),
            "feature_seconds": feature_seconds,
            "devices": [str(d) for d in jax.devices()],
        }
        folder.write_summary(summary)
    finally:
        last.close()
        best.close()
    return summary
