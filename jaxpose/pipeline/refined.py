"""A trained run's top-k labels refined into continuous poses, image by image, measured with the ESA score.

:func:`refine_split` is what ``jaxpose refine RUN DATA`` runs. Each image's top-``k`` labels (the run's class
probabilities on the :class:`ClassifierView` of the image) become ``k`` starts
(:func:`jaxpose.refine.starts_from_labels`: the label's attitude and range, put on the ray of the target's image
centroid), which :class:`jaxpose.refine.Refiner` refines; its best fit is the answer. One JSON line per image goes
to ``records.jsonl`` in the output folder as soon as it is done, so an interrupted run resumes where it stopped;
the images are spread over worker processes, each with its own renderer and one frozen :class:`WorkerSettings`.
Each record keeps its starts: a resume refines again an image whose record came from other starts than the run
gives it (a run trained again, another ``k``), the old record appended to ``records.replaced.jsonl``. The folder's
``settings.json`` keeps the refiner's settings (the whole :class:`~jaxpose.refine.RefineConfig`): a resume under
other settings sets every record aside the same way, as it does a record with no usable result (a quaternion that is
not unit, a score outside 0..1: :func:`jaxpose.pipeline.records.fault`).
``summary.json`` holds the errors' statistics and the ESA scores.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from jaxpose._files import as_json, atomic_write_bytes, json_bytes, read_json
from jaxpose._progress import progress_bar
from jaxpose._spawn import BrokenProcessPool, WorkerProcessError, spawned_pool, stop, worker_died
from jaxpose.datasets import store
from jaxpose.datasets.origin import dataset_lighting, dataset_model
from jaxpose.learn import metrics
from jaxpose.pipeline.records import FIELDS, RECORD_FORMAT, fault, read_records
from jaxpose.pose import estimate
from jaxpose.refine import CENTRE_BEYOND, VIEWS, RefineConfig

__all__ = [
    "ClassifierView",
    "WorkerSettings",
    "answers",
    "range_constant",
    "refine_split",
    "refined_labels",
    "same_starts",
    "start_coverage",
    "starts_fields",
    "subset_ids",
    "summarise",
    "turned_attitudes",
]

RECORDS = "records.jsonl"
#: Records set aside because they were refined from other starts than the run now gives (appended, never cut).
REPLACED = "records.replaced.jsonl"
SUMMARY = "summary.json"
#: The refiner's settings every record of the folder was made under (written with the folder's first record).
SETTINGS = "settings.json"
#: A start within this angle of the true attitude is inside the solver's basin (``bench_refine --seed-deg``).
START_WITHIN_DEG = 20.0


@dataclasses.dataclass(frozen=True)
class ClassifierView:
    """The view a classifier trained on boresight-centred images at its grid's ranges is shown of an image: the
    target lying further than ``beyond`` (a share of the width) off centre brought onto it (``kind`` ``"shift"``
    moves the pixels, ``"turn"`` turns the camera onto it) and, with ``+range``, zoomed to the grid's ``radii``
    with the extent ``constant`` (:func:`range_constant`). Call it on an image for the view
    (:meth:`jaxpose.learn.Run.inputs` does); :meth:`change` says how one image's view was made."""

    kind: str
    camera: object
    beyond: float = CENTRE_BEYOND
    constant: float | None = None
    radii: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.kind not in VIEWS:
            raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {self.kind!r}")
        if "+range" in self.kind and (self.constant is None or self.radii is None):
            raise ValueError(f"view {self.kind!r} needs the extent constant and the grid's radii (range_constant)")

    @property
    def name(self) -> str:
        return self.kind

    def __call__(self, image: np.ndarray) -> np.ndarray:
        from jaxpose.refine import classifier_view

        return classifier_view(image, self.camera, self.kind, **self._args())[0]

    def change(self, image: np.ndarray, centroid=None):
        """How the view of ``image`` is made (:func:`jaxpose.refine.view_change`), without resampling it."""
        from jaxpose.refine import view_change

        return view_change(image, self.camera, self.kind, centroid=centroid, **self._args())

    def _args(self) -> dict:
        return {"beyond": self.beyond, "constant": self.constant, "radii": self.radii}


@dataclasses.dataclass(frozen=True)
class WorkerSettings:
    """All that a refinement worker is given: the dataset's folder, the model's file (None: the Tango, or a Model
    object in the parent's own process), the refiner's config, the classifier's view (None: the images as they
    are) and the parent's JAX precision (its records are one process's)."""

    dataset: str
    model_path: str | None
    config: RefineConfig
    view: ClassifierView | None
    x64: bool = False


# ---------------------------------------------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(settings: WorkerSettings) -> None:
    import jax

    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_enable_x64", settings.x64)
    ds = store.Dataset(settings.dataset)
    _local_init(ds, dataset_model(ds, settings.model_path), settings)


def _local_init(ds: store.Dataset, model, settings: WorkerSettings) -> None:
    from jaxpose.refine import Refiner

    refiner = Refiner(model, ds.camera(), lighting=dataset_lighting(ds), config=settings.config)
    _WORKER.update(ds=ds, refiner=refiner, settings=settings)


def _refine_chunk(jobs) -> list[dict]:
    return [_refine_one(job) for job in jobs]


def _unordered(pool, jobs, chunk: int):
    """The records of ``jobs`` refined in ``pool``, ``chunk`` jobs per task, as the tasks finish."""
    from concurrent.futures import as_completed

    tasks = [pool.submit(_refine_chunk, jobs[i : i + chunk]) for i in range(0, len(jobs), chunk)]
    for task in as_completed(tasks):
        yield from task.result()


def _refine_one(job) -> dict:
    from jaxpose.refine import image_edges, starts_from_labels

    image_id, q_label, r_label = job
    ds, refiner, view = _WORKER["ds"], _WORKER["refiner"], _WORKER["settings"].view
    t0 = time.perf_counter()
    image = ds.images(np.array([image_id]))[0]
    feats = image_edges(image, config=refiner.config.edges)
    # how the view the classifier saw was made (the same rule, on the same centroid, as Run.inputs applied)
    change = None
    if view is not None:
        change = view.change(image, centroid=feats.centroid)
        # a zoomed view showed the target `zoom` times nearer than it is: the label's range, times the zoom
        r_label = r_label * change.zoom
    if feats.found:
        q0, t0_ = starts_from_labels(q_label, r_label, feats.centroid, refiner.camera, refiner.centre)
        out = refiner.refine(image, q0, t0_, recentre=False, features=feats)
    else:
        out = refiner.refine(image, q_label, np.stack([np.zeros_like(r_label)] * 2 + [r_label], 1), features=feats)
    centroid = [float(c) for c in feats.centroid] if feats.found else None  # the line of sight the starts turn onto
    return {
        "id": int(image_id),
        **out.as_record(),
        "view": "as-is" if change is None else view.kind,
        "view_shift": None if change is None or change.shift is None else list(change.shift),
        "view_turn": None if change is None or change.turn is None else list(change.turn),
        "view_zoom": 1.0 if change is None else change.zoom,
        "centroid": centroid,
        "seconds": time.perf_counter() - t0,
    }


def _current(fields: dict) -> dict:
    """A record in the current format (:mod:`~jaxpose.pipeline.records`) of a refinement that recorded every field."""
    return {**{name: fields[name] for name in FIELDS}, "format": RECORD_FORMAT, "unrecorded": []}


def _common_view(records: list[dict]) -> str | None:
    """The view every record came from (``"as-is"`` or one of :data:`jaxpose.refine.VIEWS`), ``"mixed"`` when they
    differ, None for none."""
    kinds = {r["view"] for r in records}
    return kinds.pop() if len(kinds) == 1 else ("mixed" if kinds else None)


def _moved(rec: dict) -> bool:
    """Whether the classifier's view moved the record's target (a non-zero shift, a turn or a zoom)."""
    turn = rec["view_turn"]
    moved = any(rec["view_shift"] or ()) or (isinstance(turn, list) and turn[0] != 1.0)
    return moved or rec["view_zoom"] != 1.0


def starts_fields(attitudes, ranges) -> dict:
    """What a record keeps of the starts it was refined from: the top-k attitude indices
    (:func:`jaxpose.pose.estimate.topk_attitude_ids`) and the labels' ranges (m, before any zoom of the view)."""
    return {"start_attitudes": [int(a) for a in attitudes], "start_ranges": [float(x) for x in ranges]}


def same_starts(rec: dict, attitudes, ranges) -> bool:
    """Whether record ``rec`` was refined from these starts (true for a record whose starts were not recorded, one
    migrated from before records kept them: it cannot be checked, and the summary counts it as unchecked)."""
    if rec["start_attitudes"] is None:
        return True
    kept_r = np.asarray(rec["start_ranges"], np.float64)
    return rec["start_attitudes"] == [int(a) for a in attitudes] and (
        kept_r.shape == np.shape(ranges) and bool(np.allclose(kept_r, ranges, rtol=1e-4, atol=0.0))
    )


def _set_aside(path: Path, records: list[dict]) -> None:
    """Append ``records`` to ``path`` (each with the UTC time it was set aside), flushed to disk before the records
    file is rewritten without them."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(path, "a") as f:
        f.write("".join(json.dumps({**rec, "replaced_at": stamp}) + "\n" for rec in records))
        f.flush()
        os.fsync(f.fileno())


def _by_fallbacks(records: list[dict], e_r: np.ndarray) -> dict:
    """Images, mean seconds and mean E_R for each set of fallbacks that ran (``"none"``, ``"flips"``,
    ``"flips+search"``; ``"unknown"`` for records that did not record them)."""
    keys = np.array(["unknown" if r["tried"] is None else "+".join(r["tried"]) or "none" for r in records])
    seconds = np.array([r["seconds"] for r in records], np.float64)
    return {
        key: {
            "images": int(np.sum(keys == key)),
            "seconds_mean": float(seconds[keys == key].mean()),
            "E_R_mean": float(e_r[keys == key].mean()),
        }
        for key in sorted(set(keys))
    }


def answers(records: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ids, attitudes (N, 4) and translations (N, 3) of refined records, in their order, and which are answers
    (finite): an image without an answer holds the identity and the origin, the worst answer the metrics score
    (180 deg, and the whole range off)."""
    ids = np.array([r["id"] for r in records], int)
    q = np.array([r["q"] for r in records], np.float64).reshape(-1, 4)
    t = np.array([r["t"] for r in records], np.float64).reshape(-1, 3)
    found = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1)
    return ids, np.where(found[:, None], q, [1.0, 0.0, 0.0, 0.0]), np.where(found[:, None], t, 0.0), found


def summarise(records: list[dict], ds: store.Dataset) -> dict:
    """Errors of refined poses against the dataset's truth: E_R statistics (mean, median, p90, shares below 1, 2,
    5 deg), E_T (m and relative), the ESA score in every variant, the converged share and the errors on it."""
    records = sorted(records, key=lambda r: r["id"])
    ids, q_eval, t_eval, found = answers(records)
    conv = np.array([r["converged"] for r in records], bool)
    q_true, t_true = ds.poses["q"][ids], ds.poses["t"][ids]
    e_r = metrics.rotation_error_deg(q_true, q_eval)
    e_r = np.where(found, e_r, 180.0)
    e_t = metrics.translation_error_m(t_true, t_eval)
    rel = e_t / np.linalg.norm(t_true, axis=1)
    out = {
        "images": int(len(ids)),
        "answered": float(found.mean()) if len(ids) else 0.0,
        "converged": float(conv.mean()) if len(ids) else 0.0,
        "E_R_deg": metrics.angle_summary(e_r),
        "E_T_m": metrics.summary(e_t),
        "E_T_relative": metrics.summary(rel),
        "esa": {
            v: {k: x for k, x in metrics.esa_score(q_eval, t_eval, q_true, t_true, v).items() if k != "per_image"}
            for v in metrics.ESA_VARIANTS
        },
        "converged_only": {"E_R_deg": metrics.angle_summary(e_r[conv]), "E_T_m": metrics.summary(e_t[conv])},
        "seconds_per_image": float(np.mean([r["seconds"] for r in records])) if records else float("nan"),
        "by_fallbacks": _by_fallbacks(records, e_r),
        "per_image": {
            "id": ids.tolist(),
            "E_R_deg": e_r.tolist(),
            "E_T_m": e_t.tolist(),
            "score": [r["score"] for r in records],
        },
    }
    return out


def subset_ids(ids: np.ndarray, limit: int | None, seed: int = 0) -> np.ndarray:
    """A fixed random ``limit`` of image ids ``ids`` (drawn with ``seed``, in their order): the images
    ``jaxpose refine --limit`` refines; all of them when ``limit`` is None or not smaller."""
    if limit is None or limit >= len(ids):
        return ids
    return ids[np.sort(np.random.default_rng(seed).choice(len(ids), size=limit, replace=False))]


def refine_split(
    run: str | Path,
    ds: store.Dataset,
    out: str | Path,
    split: str = "test",
    *,
    k: int = 5,
    limit: int | None = None,
    seed: int = 0,
    model=None,
    processes: int | None = None,
    progress: bool = True,
    config: RefineConfig | None = None,
    centre: float | None = CENTRE_BEYOND,
    view: str = "shift",
) -> dict:
    """Refine the top-``k`` labels of run ``run`` on ``split`` of ``ds`` (a fixed random ``limit`` of its images
    when given, drawn with ``seed``) into folder ``out``; returns :func:`summarise` of every image done.
    ``config``: the refiner's settings (:class:`jaxpose.refine.RefineConfig`; its ``without_fallbacks()`` for quick
    checks). ``centre``: the classifier sees each target that lies further than this share of the width off centre
    brought onto the centre (None: the images as they are, as the Type 2 tables see them); ``view``: how
    (:class:`ClassifierView`: ``"shift"``,
    :func:`jaxpose.refine.centred`; ``"turn"``, :func:`jaxpose.refine.turned_view`; with ``"+range"`` zoomed to
    the grid's ranges, the constant from :func:`range_constant`, and each start's range the label's times the
    zoom)."""
    from jaxpose.learn.run import load_run
    from jaxpose.pose.posegrid import PoseGrid

    config = RefineConfig() if config is None else config
    if not isinstance(config, RefineConfig):
        raise ValueError(f"config must be a RefineConfig, got {config!r}")

    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"--top-k must be a positive integer, got {k!r}")
    if view not in VIEWS:
        raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    ds.check()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dataset_model(ds, model)  # a wrong model stops here, before any prediction
    r = load_run(run, ds)
    grid = PoseGrid.preset(r.config.level)
    constants = {}

    def seen(kind: str, beyond: float | None = CENTRE_BEYOND) -> ClassifierView | None:  # None: "as-is"
        if kind == "as-is" or beyond is None:
            return None
        if "+range" in kind and "value" not in constants:  # the extent constant of a +range view, rendered once
            constants["value"] = range_constant(ds, r.config.level, model)
        ranged = "+range" in kind
        return ClassifierView(kind, ds.camera(), beyond, constants.get("value") if ranged else None, grid.radii)

    ids = subset_ids(ds.split_ids(split), limit, seed)
    this_view = seen(view, centre)
    probs, ids, _ = r.predict(ds, ids=ids, view=this_view, progress=progress and centre is not None)
    k = min(k, grid.attitudes_per_range)
    current = "as-is" if centre is None else view
    path = out / RECORDS
    done = read_records(path)
    # a record is resumed only if it holds a usable result and was made under these settings
    broken = {i: why for i, rec in done.items() if (why := fault(rec)) is not None}
    settings_now = {"format": 1, "refine_config": as_json(config)}
    settings_path = out / SETTINGS
    settings_then = read_json(settings_path, error=ValueError) if settings_path.exists() else None
    other = settings_then is not None and settings_then != settings_now
    aside = sorted(done) if other else sorted(broken)
    if aside:
        _set_aside(out / REPLACED, [done.pop(i) for i in aside])
        if progress:
            why = (
                f"were refined under other settings than these ({settings_path} differs)"
                if other
                else f"hold no usable result (record {aside[0]}: {broken[aside[0]]})"
            )
            print(
                f"refine: {len(aside)} records in {path} {why}; refining them again, the old ones kept in "
                f"{out / REPLACED}",
                file=sys.stderr,
            )
    # a folder whose records predate settings.json cannot be checked: they are resumed, and the summary says so
    unchecked_settings = settings_then is None and bool(done)
    if not unchecked_settings:
        atomic_write_bytes(settings_path, json_bytes(settings_now))

    def seen_by(kind: str, kids: np.ndarray) -> np.ndarray:  # the classifier's output on view `kind` of images kids
        return r.predict(ds, ids=kids, view=seen(kind))[0]

    def tops(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # top-k attitude ids, attitudes, ranges
        q, rr, _ = (np.asarray(x, np.float64) for x in estimate.topk_attitudes(p, grid, k))
        return np.asarray(estimate.topk_attitude_ids(p, grid, k)), q, rr

    a_top, q_top, r_top = tops(probs)
    # each image's output on the view its record came from (this call's view for an image without a record): a
    # record is resumed only if it was refined from the starts that this output gives
    probs_seen = probs.copy()
    views = np.array([done[int(i)]["view"] if int(i) in done else current for i in ids])
    for kind in sorted(set(views) - {current}):
        probs_seen[views == kind] = seen_by(kind, ids[views == kind])
    a_seen, q_seen, r_seen = tops(probs_seen) if np.any(views != current) else (a_top, q_top.copy(), r_top)
    stale = [j for j, i in enumerate(ids) if int(i) in done and not same_starts(done[int(i)], a_seen[j], r_seen[j])]
    if stale:
        _set_aside(out / REPLACED, [done.pop(int(ids[j])) for j in stale])
        probs_seen[stale], q_seen[stale] = probs[stale], q_top[stale]  # refined again from this call's view
        if progress:
            print(
                f"refine: {len(stale)} records in {path} were refined from other starts than this run gives their "
                f"images (the run, --top-k or the view changed since); refining them again, the old ones kept in "
                f"{out / REPLACED}",
                file=sys.stderr,
            )
    if path.exists():  # rewrite without a torn line (or the records set aside) before appending
        atomic_write_bytes(path, "".join(json.dumps(done[i]) + "\n" for i in sorted(done)).encode())
    starts = {int(i): starts_fields(a_top[j], r_top[j]) for j, i in enumerate(ids)}
    jobs = [(int(i), q_top[j], r_top[j]) for j, i in enumerate(ids) if int(i) not in done]
    model_path = str(model) if isinstance(model, str | Path) else None
    workers = max(1, min(processes or len(os.sched_getaffinity(0)), len(jobs)))
    if model is not None and model_path is None:
        workers = 1  # a Model object does not travel to worker processes; a path does
    settings = WorkerSettings(str(ds.path), model_path, config, this_view)
    bar = progress_bar(progress, total=len(ids), initial=len(ids) - len(jobs), unit="img", desc="refine")
    with open(path, "a") as f:
        if workers == 1 or len(jobs) < 8:
            _local_init(ds, dataset_model(ds, model), settings)
            results = map(_refine_one, jobs)
            pool = None
        else:
            import jax

            x64 = bool(jax.config.jax_enable_x64)  # the parent's precision: its records are one process's
            pool = spawned_pool(workers, _worker_init, (dataclasses.replace(settings, x64=x64),))
            results = _unordered(pool, jobs, chunk=4)
        try:
            for rec in results:
                rec = {
                    **{k: {**rec, **starts[rec["id"]]}[k] for k in FIELDS},
                    "format": RECORD_FORMAT,
                    "unrecorded": [],
                }
                f.write(json.dumps(rec) + "\n")
                f.flush()
                done[rec["id"]] = rec
                bar.update(1)
            if pool is not None:
                pool.shutdown()
                pool = None
        except BrokenProcessPool as e:
            raise WorkerProcessError(
                worker_died(
                    "refinement", e, f"processes=1 refines in this process; the {len(done)} records done are kept."
                )
            ) from e
        finally:
            bar.close()
            if pool is not None:
                stop(pool)
            if "refiner" in _WORKER:
                _WORKER.pop("refiner").close()
    wanted = [done[int(i)] for i in ids if int(i) in done]
    summary = summarise(wanted, ds)
    # the arg-max and the starts' coverage of the view each record's starts came from (its "view")
    probs, q_top = probs_seen, q_seen
    # the arg-max label's errors on the very same images: the column the refined errors are compared with
    q_arg, t_arg = (np.asarray(x, np.float64) for x in estimate.argmax_pose(probs, grid))
    summary["argmax"] = {
        "E_R_deg": metrics.angle_summary(metrics.rotation_error_deg(ds.poses["q"][ids], q_arg)),
        "E_T_m": metrics.summary(metrics.translation_error_m(ds.poses["t"][ids], t_arg)),
    }
    # the starts the solver was given: the label attitudes turned onto each target's line of sight
    centroids, camera = _centroids(ds, ids, done), ds.camera()
    q_turned = np.stack([turned_attitudes(q_top[j], centroids[j], camera) for j in range(len(ids))])
    summary["starts"] = start_coverage(ds.poses["q"][ids], q_turned)
    summary["starts"]["label_attitudes"] = start_coverage(ds.poses["q"][ids], q_top)
    if r.config.level in ds.levels:
        summary["labels"] = refined_labels(wanted, ds, r.config.level, ids, probs.argmax(axis=1))
    summary.update(
        {
            "run": str(run),
            "dataset": str(ds.path),
            "split": split,
            "top_k": k,
            "limit": limit,
            "seed": seed,
            "records": str(path),
            "fallbacks": config.flips.below is not None or config.search.below is not None,
            "centre": centre,
            # the view the records' starts came from (resumed records keep theirs)
            "view": _common_view(wanted),
            # the extent constant (m px) of a +range view's zoom (None: no +range view)
            "range_constant": constants.get("value"),
            # records say how the classifier's view was made
            "centred_images": sum(1 for r in wanted if _moved(r)),
            "zoomed_images": sum(1 for r in wanted if r["view_zoom"] != 1.0),
            # records set aside by this call because their starts were not this run's (kept in REPLACED), and
            # records resumed unchecked because their starts were not recorded (migrated from format 1)
            "records_replaced": len(stale) + len(aside),
            # records resumed without their settings checked: the folder's records predate settings.json
            "settings_checked": not unchecked_settings,
            "records_unchecked": sum(1 for r in wanted if r["start_attitudes"] is None),
        }
    )
    atomic_write_bytes(out / SUMMARY, json_bytes(summary))
    return summary


def refined_labels(records: list[dict], ds: store.Dataset, level: str, ids: np.ndarray, argmax: np.ndarray) -> dict:
    """The classifier's task scored on the refined poses: each refined pose's label at ``level`` (Algorithm 1,
    the rule that labelled the dataset) against the dataset's label, beside the arg-max label's accuracy on the
    same images (``ids``, ``argmax`` the classifier's labels of them). An image without an answer counts as an
    error."""
    import jax

    from jaxpose.pose.posegrid import PoseGrid, assign_labels

    position = {int(i): k for k, i in enumerate(ids)}
    records = [r for r in records if int(r["id"]) in position]
    ids, q, t, found = answers(records)
    argmax = np.asarray(argmax)[[position[int(i)] for i in ids]].reshape(-1)
    with jax.enable_x64(True):
        # an image without an answer is an error whatever its label: any positive range will do for it
        ranges = np.where(found, np.linalg.norm(t, axis=1), 1.0)
        label = np.asarray(assign_labels(q, ranges, PoseGrid.preset(level)))
    truth = ds.labels(level)[ids]
    right = found & (label == truth)
    return {
        "level": str(level),
        "images": int(len(ids)),
        "refined_accuracy": float(right.mean()) if len(ids) else 0.0,
        "refined_errors": int(len(ids) - right.sum()),
        "argmax_accuracy": float(np.mean(argmax == truth)) if len(ids) else 0.0,
        "argmax_errors": int(np.sum(argmax != truth)),
    }


def _centroids(ds: store.Dataset, ids: np.ndarray, done: dict[int, dict]) -> np.ndarray:
    """Each image's target centroid (N, 2) (NaN where none was seen): the record's, or found in the image where the
    record did not record it."""
    from jaxpose.refine import target_centroid

    out = np.full((len(ids), 2), np.nan)
    for j, i in enumerate(ids):
        rec = done.get(int(i))
        if rec is None or "centroid" in rec["unrecorded"]:
            out[j] = target_centroid(ds.images(np.array([i]))[0])
        else:
            out[j] = np.nan if rec["centroid"] is None else rec["centroid"]
    return out


def turned_attitudes(q_label, centroid, camera) -> np.ndarray:
    """The attitudes (k, 4) of the starts the solver gets from label attitudes ``q_label`` (k, 4) for a target whose
    image centroid is ``centroid`` (u, v): turned onto its line of sight as
    :func:`jaxpose.refine.starts_from_labels` turns them (unchanged where no target was seen: NaN centroid)."""
    from jaxpose.refine import starts_from_labels

    q_label = np.asarray(q_label, np.float64)
    if not np.all(np.isfinite(centroid)):
        return q_label
    return starts_from_labels(q_label, np.ones(len(q_label)), centroid, camera)[0]


def start_coverage(q_true, q_starts, within_deg: float = START_WITHIN_DEG) -> dict:
    """How often the classifier gives the refinement a start in its basin: the share of images whose true attitude
    ``q_true`` (N, 4) lies within ``within_deg`` of one of the first 5 and of all k start attitudes ``q_starts``
    (N, k, 4), most probable first (:func:`refine_split` reports it for the solver's starts, the label attitudes
    turned onto each target's line of sight, and under ``label_attitudes`` for the label attitudes as they are)."""
    q_true, q_starts = np.asarray(q_true, np.float64), np.asarray(q_starts, np.float64)
    if q_starts.ndim != 3 or q_true.shape != (len(q_starts), 4) or q_starts.shape[-1] != 4:
        raise ValueError(
            f"start_coverage needs q_true (N, 4) and q_starts (N, k, 4), got {q_true.shape} and {q_starts.shape}"
        )
    nearest = metrics.rotation_error_deg(q_true[:, None, :], q_starts)  # (N, k)
    return {
        "within_deg": float(within_deg),
        "top5": float(np.mean(nearest[:, :5].min(axis=1) <= within_deg)) if len(nearest) else float("nan"),
        "topk": float(np.mean(nearest.min(axis=1) <= within_deg)) if len(nearest) else float("nan"),
        "k": int(q_starts.shape[1]),
    }


def range_constant(ds: store.Dataset, level: str, model=None) -> float:
    """The extent constant (m px) of the ``+range`` views of a dataset's images for a classifier of ``level``:
    :func:`jaxpose.refine.extent_constant` on renders of the dataset's model, camera and lighting at the level's
    grid ranges (the images' truth is not used)."""
    from jaxpose.pose.posegrid import PoseGrid
    from jaxpose.refine import extent_constant

    radii = PoseGrid.preset(level).radii
    return extent_constant(dataset_model(ds, model), ds.camera(), radii, lighting=dataset_lighting(ds))
