"""A run folder and the trained model it holds.

A run folder ``OUT`` has ``run.json`` (what the run is: its config, the digests of its data, its trunk),
``metrics.jsonl`` (one row per finished epoch), ``summary.json`` (written at the end) and the Orbax checkpoints
``ckpt/last`` (every epoch, for resuming) and ``ckpt/best`` (the epoch model selection chose).
:class:`RunFolder` reads and writes those files; :func:`load_run` gives the :class:`Run` of the best checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from jaxpose._files import atomic_write_bytes, json_bytes, read_json
from jaxpose._progress import progress_bar
from jaxpose.datasets import store
from jaxpose.learn import checkpoints
from jaxpose.learn.batching import in_batches
from jaxpose.learn.config import TrainConfig, TrainingError
from jaxpose.learn.features import cached_features
from jaxpose.learn.heads import build_model
from jaxpose.learn.steps import forward_fn
from jaxpose.learn.trunks import Trunk

__all__ = ["Run", "RunFolder", "load_run", "predict"]


def _normal(identity):
    """``identity`` with its config's missing fields at their defaults, so that a run written before a field
    existed is still the same run."""
    if not (isinstance(identity, dict) and isinstance(identity.get("config"), dict)):
        return identity
    try:
        return {**identity, "config": TrainConfig.from_json(identity["config"]).to_json()}
    except (TypeError, ValueError):
        return identity


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """The files of one training run under ``path``."""

    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))

    @property
    def run_json(self) -> Path:
        return self.path / "run.json"

    @property
    def metrics_jsonl(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def summary_json(self) -> Path:
        return self.path / "summary.json"

    @contextlib.contextmanager
    def writing(self):
        """Hold this folder for one writer (an advisory lock on ``.lock`` inside it, released when the writer ends
        or dies); a second writer is refused at once with :class:`TrainingError`, so two runs never interleave
        their metrics and checkpoints."""
        import fcntl

        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.path / ".lock", "a+") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                lock.seek(0)
                holder = lock.read().strip() or "?"
                raise TrainingError(
                    f"{self.path}: another process (pid {holder}) is training into this run folder; wait for it to "
                    "finish or use another --out"
                ) from None
            lock.seek(0)
            lock.truncate()
            lock.write(str(os.getpid()))
            lock.flush()
            try:
                yield self
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def claim(self, identity: dict) -> None:
        """Make this folder the run ``identity``: write ``run.json``, or check that it already holds this run."""
        self.path.mkdir(parents=True, exist_ok=True)
        if self.run_json.exists():
            if _normal(read_json(self.run_json, error=TrainingError)) != _normal(identity):
                raise TrainingError(
                    f"{self.path} holds a run of another config or data; use another --out or delete it"
                )
        else:
            atomic_write_bytes(self.run_json, json_bytes(identity))

    def identity(self) -> dict:
        if not self.run_json.exists():
            raise TrainingError(f"{self.path}: no run.json, so not a training run folder (train one with --out)")
        identity = read_json(self.run_json, error=TrainingError)
        if not isinstance(identity, dict) or not isinstance(identity.get("config"), dict):
            raise TrainingError(f"{self.run_json}: not a run description (no 'config' object)")
        return identity

    def config(self) -> TrainConfig:
        """The :class:`TrainConfig` the run was trained with."""
        cfg = self.identity()["config"]
        try:
            return TrainConfig.from_json(cfg)
        except (TypeError, ValueError) as e:
            raise TrainingError(f"{self.run_json}: its config is not a TrainConfig ({e})") from None

    def metrics(self) -> list[dict]:
        """The rows of ``metrics.jsonl``, one per finished epoch."""
        if not self.metrics_jsonl.exists():
            return []
        rows = []
        for k, line in enumerate(self.metrics_jsonl.read_text().splitlines(), 1):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise TrainingError(f"{self.metrics_jsonl}: line {k} is not valid JSON ({e.msg})") from None
            except RecursionError:
                raise TrainingError(f"{self.metrics_jsonl}: line {k} is JSON nested too deeply to read") from None
        return rows

    def keep_metrics_through(self, epoch: int) -> list[dict]:
        """Drop the rows after ``epoch`` (the checkpoint a run resumes from) and return those kept."""
        rows = [r for r in self.metrics() if r["epoch"] <= epoch]
        atomic_write_bytes(self.metrics_jsonl, "".join(json.dumps(r) + "\n" for r in rows).encode())
        return rows

    def append_metrics(self, row: dict) -> None:
        with open(self.metrics_jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")

    def write_summary(self, summary: dict) -> None:
        atomic_write_bytes(self.summary_json, (json.dumps(summary, indent=1) + "\n").encode())


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """The best checkpoint of a run, ready to predict: its config, trunk (None: end to end) and label count."""

    folder: RunFolder
    config: TrainConfig
    trunk: Trunk | None
    num_classes: int
    logits_and_hidden: Callable  # inputs (B, D) features or (B, H, W) images -> (logits, penultimate activations)

    def probs(self, x, hidden: bool = False):
        """Class probabilities (B, L) of a batch of inputs; with ``hidden`` also the penultimate layer (B, H)."""
        logits, h = self.logits_and_hidden(x)
        probs = np.asarray(jax.nn.softmax(logits))
        return (probs, np.asarray(h)) if hidden else probs

    def inputs(self, ds: store.Dataset, ids: np.ndarray, progress: bool = False, view=None) -> np.ndarray:
        """What the model reads for images ``ids`` of ``ds``: cached trunk features, or the images (end to end).

        ``view``: a function of one image to the image the classifier is shown instead (None: the images as they
        are). :class:`jaxpose.pipeline.ClassifierView` is the one jaxpose uses: each target lying off the image's
        centre brought onto it, the view a classifier trained on boresight-centred images knows, and zoomed to the
        run's grid ranges. Those inputs are computed, not cached."""
        if view is None or len(ids) == 0:
            if self.config.train_trunk:
                return ds.check().images(ids)
            return np.asarray(cached_features(ds, self.trunk, progress=progress)[ids])
        if not callable(view):
            raise ValueError(f"view must be a function of one image (or None), got {view!r}")
        ds.check()
        parts, chunk = [], 256
        bar = progress_bar(progress, total=len(ids), unit="img", desc=f"{getattr(view, 'name', 'classifier')} views")
        for s in range(0, len(ids), chunk):
            images = np.stack([view(im) for im in ds.images(ids[s : s + chunk])])
            if not self.config.train_trunk:
                images = in_batches(lambda x: (self.trunk.apply(x),), images, 16, 1)[0]
            parts.append(images)
            bar.update(len(images))
        bar.close()
        return np.concatenate(parts)

    def predict(
        self,
        ds: store.Dataset,
        split: str = "test",
        batch_size: int = 64,
        progress: bool = False,
        *,
        ids: np.ndarray | None = None,
        view=None,
    ):
        """Probabilities (N, L), ids and penultimate activations (N, H) of a split of ``ds`` (or of images ``ids``);
        ``view``: see :meth:`inputs`."""
        ids = ds.split_ids(split) if ids is None else np.asarray(ids, np.int64)
        x = self.inputs(ds, ids, progress, view)
        probs, feats = in_batches(lambda xb: self.probs(xb, hidden=True), x, batch_size, 2)
        return probs, ids, feats


def load_run(out: str | Path, first: store.Dataset) -> Run:
    """The :class:`Run` of the best checkpoint in run folder ``out``; ``first`` sets the label count and image
    size (the run's first training set, or any dataset of the same level and image size)."""
    folder = RunFolder(out)
    config = folder.config()
    num_classes, trunk, model = build_model(config, first)
    graphdef, params, other_state = nnx.split(model, nnx.Param, ...)
    _, best = checkpoints.managers(folder.path)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"params": params})
    try:
        if best.best_step() is None:
            raise TrainingError(f"{folder.path}: no checkpoint yet (train it first)")
        checkpoints.verify_checksum(best, best.best_step())
        checkpoints.check_fits(best, best.best_step(), abstract)  # names the tensor, before any read
        params = best.restore(best.best_step(), args=checkpoints.restore_args(abstract))["params"]
    except (ValueError, KeyError) as e:
        raise TrainingError(
            f"{folder.path / 'ckpt' / 'best'}: checkpoint does not fit a {num_classes}-label model on "
            f"{first.path} ({e})"
        ) from None
    finally:
        best.close()
    # one compiled program per model structure and batch shape, whichever run it is (learn.steps)
    logits_fn = forward_fn(graphdef, other_state, conv=bool(config.train_trunk or config.tune_blocks), hidden=True)
    return Run(folder, config, trunk, num_classes, lambda x: logits_fn(params, x))


def predict(
    out: str | Path,
    ds: store.Dataset,
    split: str = "test",
    batch_size: int = 64,
    progress: bool = False,
    hidden: bool = False,
):
    """Class probabilities (N, L) of a split of ``ds`` under the run's best checkpoint, and the ids; with
    ``hidden`` also the penultimate layer's activations (N, H), the features of the paper's t-SNE figure."""
    probs, ids, feats = load_run(out, ds).predict(ds, split, batch_size, progress)
    return (probs, ids, feats) if hidden else (probs, ids)
