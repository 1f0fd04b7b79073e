"""``jaxpose reproduce``: the paper's Type 1 and Type 2 experiments end to end, and their report.

Builds whatever datasets are missing (reusing those in ``$JAXPOSE_CACHE/datasets``), trains net1..net8 (and net8
under the literal 15000-label reading), evaluates them as the paper does, and writes ``OUT/report.md`` with every
table next to the paper's numbers, the figures as PNG, ``OUT/results.json`` with every number, the commands, the
settings, the trunk and its weights source, the software versions and the time of each step.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from jaxpose import datasets, learn
from jaxpose._files import atomic_write_bytes
from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.learn.config import CENTRED_TRUNKS
from jaxpose.paper import figures
from jaxpose.paper.nets import (
    NETS,
    PAPER,
    PAPER_TRAIN,
    PLAIN_VIEW,
    REFINED,
    SCALES,
    TYPE1_TESTS,
    WHOLE_SETS,
    Scale,
)
from jaxpose.paper.report import render_report
from jaxpose.render import scene

__all__ = ["reproduce"]


def _count_at_scale(recipe: str, paper_count: int | None, ds: store.Dataset) -> int | None:
    if paper_count is None:
        return None
    n_train = len(ds.split_ids("train"))
    return max(1, min(n_train, int(round(paper_count / PAPER_TRAIN[recipe] * n_train))))


def _train_net(
    net, trunk: str, trunk_weights, scale_cfg: Scale, ds: dict, run_dir: Path, progress: bool, head: str | None = None
):
    """Train ``net`` at scale ``scale_cfg`` on ``trunk`` into ``run_dir`` (resuming it): ``(summary, the jaxpose train
    line that does the same)``. The model is selected on the first training set's val split. ``head``: a preset of
    :data:`~jaxpose.learn.config.HEADS` (None: jaxpose's head at the scale's widths)."""
    from jaxpose.learn.config import HEADS

    trunk = CENTRED_TRUNKS[trunk] if net.centred else trunk
    sources = [(ds[r], _count_at_scale(r, c, ds[r])) for r, c in net.train]
    shape = {"hidden": scale_cfg.hidden} if head is None else {**HEADS[head], "hidden": scale_cfg.paper_head}
    config = learn.TrainConfig(
        level=net.level,
        trunk=trunk,
        trunk_weights=trunk_weights,
        epochs=scale_cfg.epochs,
        batch_size=scale_cfg.batch_size,
        flip=net.flip,
        soft_deg=net.soft_deg,
        factored=net.factored,
        **shape,
    )
    summary = learn.train(sources, [(sources[0][0], None)], config, run_dir, progress=progress)
    counts = " ".join("all" if c is None else str(c) for _, c in sources)
    return summary, (
        f"jaxpose train {' '.join(_cached(d.path) for d, _ in sources)} --level {net.level} --trunk {trunk} "
        + (f"--trunk-weights {trunk_weights} " if trunk_weights else "")
        + f"--epochs {scale_cfg.epochs} --batch-size {scale_cfg.batch_size} "
        + ("" if head is None else f"--head {head} ")
        + f"--hidden {' '.join(map(str, config.hidden))} "
        + f"--max-train {counts}"
        + (" --flip" if net.flip else "")
        + (f" --soft-deg {net.soft_deg:g}" if net.soft_deg else "")
        + (" --factored" if net.factored else "")
        # the model is selected on the first training set's val split (net5: clean, not gaussian-1)
        + (f" --val {_cached(sources[0][0].path)}" if len(sources) > 1 else "")
        + f" --out {run_dir}"
    )


def _versions() -> dict:
    import flax
    import jax
    import moderngl
    import optax
    import orbax.checkpoint
    import sklearn

    import jaxpose

    return {
        "jaxpose": jaxpose.__version__,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "orbax-checkpoint": orbax.checkpoint.__version__,
        "moderngl": moderngl.__version__,
        "scikit-learn": sklearn.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
    }


def _datasets(scale_cfg: Scale, nets, progress: bool, commands: list[str]) -> dict[str, store.Dataset]:
    """Stage 1: every dataset the nets train or test on, built where missing (resumable)."""
    needed = sorted({r for n in nets for r, _ in NETS[n].train} | {r for n in nets for r in NETS[n].tests})
    model = scene.tango() if needed else None
    ds: dict[str, store.Dataset] = {}
    for recipe in needed:
        s = scale_cfg.scale_of(recipe)
        path = datasets.default_out(datasets.get_recipe(recipe), s, 0, model)
        datasets.synthesize(recipe, path, scale=s, model=model, progress=progress)
        ds[recipe] = store.Dataset(path)
        commands.append(f"jaxpose synth {recipe} --scale {s:g} --out {_cached(path)}")
    return ds


def _evaluate_nets(nets, ds, out: Path, results: dict) -> None:
    """Stage 3: each net on its test sets (Type 1 at 6 labels, Type 2 above), the t-SNE and imitation figures."""
    for name in nets:
        net = NETS[name]
        run = learn.load_run(out / "runs" / name, ds[net.train[0][0]])
        for recipe in net.tests:
            r, ids, feats = _score_on(run, net, ds[recipe], recipe)
            if net.level == "6":
                results["type1"].setdefault(name, {})[recipe] = {k: r[k] for k in ("accuracy", "macro_f1")}
            else:
                results["type2"].setdefault(name, {})[recipe] = r
            if name == "net6":
                r["test_attitudes_in_train"] = _shared_attitudes(ds[recipe])
                figures.tsne_by_range(
                    feats, ds[recipe].poses["range"][ids], out / "net6_tsne.png", title="net6 on clean-18 (test)"
                )
                results["figures"].append("net6_tsne.png")
            if recipe == "imitation-25" and name == "net8":
                results["figures"] += _imitation_montages(r, ds[recipe], out)


def _score_on(run, net, d: store.Dataset, recipe: str):
    """``(every metric, ids, penultimate features)`` of a trained ``run`` of ``net`` on its test split of ``d``
    (flight-like sets: every image)."""
    split = "all" if recipe in WHOLE_SETS else "test"
    probs, ids, feats = run.predict(d, split)
    return learn.score_probs(probs, ids, d, net.level, split), ids, feats


def _shared_attitudes(ds: store.Dataset) -> float:
    """The share of ``ds``'s test images whose attitude (q or -q, to 1e-6) is also a training image's: the
    paper's protocol draws the same camera directions on every sphere, so a test view is often seen in training
    at another range."""

    def keys(ids):
        q = ds.poses["q"][ids].astype(np.float64)
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)  # one of q, -q
        return [tuple(k) for k in np.round(q, 6)]

    train, test = set(keys(ds.split_ids("train"))), keys(ds.split_ids("test"))
    return float(np.mean([k in train for k in test])) if test else float("nan")


#: The label levels whose E_R floor the report gives on each Type 2 and flight-like set.
FLOOR_LEVELS = {"clean-648": ("648",), "clean-3k": ("3000", "15000")}


def _discretisation(scale_cfg: Scale, ds, out: Path, results: dict) -> None:
    """Stage 3: every label grid with its E_R floors (as ``jaxpose grids``), the arg-max floor on each Type 2
    test split (the mean angle from its true attitudes to the nearest label attitude), and the paper's
    discretisation figures."""
    from jaxpose.pose.posegrid import PRESETS, PoseGrid, grid_floors, nearest_grid_attitude

    samples = 100_000 if scale_cfg.name != "tiny" else 2_000
    results["grids"] = {"samples": samples, "rows": [grid_floors(name, samples=samples) for name in PRESETS]}
    results["floors"] = {}
    for recipe in (r for r in ds if r in FLOOR_LEVELS or r in WHOLE_SETS):
        split = "all" if recipe in WHOLE_SETS else "test"
        q = ds[recipe].poses["q"][ds[recipe].split_ids(split)]
        for level in FLOOR_LEVELS.get(recipe, ("648", "3000", "15000")):
            _, ang = nearest_grid_attitude(q, PoseGrid.preset(level))
            results["floors"].setdefault(recipe, {})[level] = float(np.degrees(np.asarray(ang, np.float64)).mean())
    locations, labels = scale_cfg.figure_sphere
    figures.discretisation(out / "discretisation.png", locations=locations, labels=labels)
    results["figures"].append("discretisation.png")
    if "clean-648" in ds:
        results["figures"].append(_label_montage(ds["clean-648"], "clean-648", "648", out / "clean648_labels.png"))


def _label_montage(d: store.Dataset, recipe: str, level: str, path: Path, labels: int = 4, per_label: int = 5) -> str:
    """The paper's montage of images from four labels: the ``labels`` labels with the most images, each a row."""
    y = d.labels(level)
    counts = np.bincount(y, minlength=1)
    chosen = np.sort(np.argsort(-counts, kind="stable")[:labels])
    per_label = int(min(per_label, counts[chosen].min()))  # rows of equal length
    ids, caps = [], []
    for lab in chosen:
        mine = d.poses["id"][y == lab][:per_label]
        for i in mine:
            ids.append(int(i))
            caps.append(f"label {lab}  #{i}\nr = {np.linalg.norm(d.poses['t'][i]):.1f} m")
    figures.montage(
        d.images(np.array(ids)),
        caps,
        path,
        cols=per_label,
        crop=64,
        title=f"images of {len(chosen)} {recipe} labels (one label per row)",
    )
    return path.name


def _compare_trunks(trunk, scale_cfg: Scale, ds, out: Path, results: dict, commands: list[str], progress: bool) -> None:
    """Stage 4: net6's protocol on each of the scale's other trunks."""
    runs = results["runs"]
    results["trunks"][trunk] = {
        "accuracy": results["type2"]["net6"]["clean-18"]["accuracy"],
        "weights": runs["net6"]["trunk"]["weights"] if runs["net6"]["trunk"] else "end to end",
    }
    for other in scale_cfg.compare_trunks:
        if other == trunk:
            continue
        run_dir = out / "runs" / f"net6-{other}"
        summ, command = _train_net(NETS["net6"], other, None, scale_cfg, ds, run_dir, progress)
        commands.append(command)
        commands.append(f"jaxpose eval {run_dir} {_cached(ds['clean-18'].path)} --split test")
        probs, ids = learn.predict(run_dir, ds["clean-18"], "test")
        acc = metrics.accuracy(ds["clean-18"].labels("18")[ids], probs.argmax(1))
        results["trunks"][other] = {"accuracy": acc, "weights": summ["trunk"]["weights"]}


#: The suffix of the run folders trained with the paper's head.
PAPER_HEAD = "paperhead"


def _compare_heads(
    nets, heads, trunk, trunk_weights, scale_cfg: Scale, ds, out: Path, results: dict, commands, progress
):
    """Stage 6: each net trained again with the paper's head (fc 2048-2048 with dropout 0.5, no LayerNorm) into
    ``runs/<net>-paperhead``, and both heads measured on each of the net's test sets."""
    results["heads"] = {}
    results["heads_skipped"] = [n for n in nets if n not in heads]
    for name in (n for n in nets if n in heads):
        net = NETS[name]
        run_dir = out / "runs" / f"{name}-{PAPER_HEAD}"
        summ, command = _train_net(net, trunk, trunk_weights, scale_cfg, ds, run_dir, progress, head="paper")
        commands.append(command)
        run = learn.load_run(run_dir, ds[net.train[0][0]])
        row = {
            "config": summ["config"],
            "best_epoch": summ["best_epoch"],
            "best_val_accuracy": summ["best_val_accuracy"],
            "sets": {},
        }
        for recipe in net.tests:
            r, _, _ = _score_on(run, net, ds[recipe], recipe)
            mine = (results["type1"] if net.level == "6" else results["type2"]).get(name, {}).get(recipe, {})
            row["sets"][recipe] = {"paper": _head_numbers(r, net.level), "jaxpose": _head_numbers(mine, net.level)}
        results["heads"][name] = row


def _head_numbers(r: dict, level: str) -> dict | None:
    """Accuracy, macro F-measure and (above 6 labels) the arg-max E_R of one evaluation (None: not evaluated)."""
    if not r:
        return None
    out = {k: r[k] for k in ("accuracy", "macro_f1") if k in r}
    if level != "6":
        out["E_R_deg"] = r["argmax"]["E_R_deg"]["mean"]
    return out


def _epoch_seconds(runs_dir: Path) -> dict:
    """Each run's own epochs and training seconds, from its ``metrics.jsonl`` (also for runs reused from an
    earlier call, which cost almost nothing in the step times)."""
    rows = {run.name: learn.RunFolder(run).metrics() for run in sorted(runs_dir.iterdir())}
    return {k: {"epochs": len(v), "seconds": sum(r["seconds"] for r in v)} for k, v in rows.items() if v}


def default_nets(scale_cfg: Scale, trunk: str) -> tuple[str, ...]:
    """The nets a reproduction at ``scale_cfg`` runs unless told which: all but the scale's ``skip``, and a net on
    the centred view only where ``trunk`` has one (:data:`~jaxpose.learn.config.CENTRED_TRUNKS`; named, it must)."""
    return tuple(n for n in NETS if n not in scale_cfg.skip and (not NETS[n].centred or trunk in CENTRED_TRUNKS))


def reproduce(
    scale: str | Scale = "small",
    out: str | Path = "results/small",
    *,
    trunk: str | None = None,
    trunk_weights: str | None = None,
    nets: tuple[str, ...] | None = None,
    paper_head: tuple[str, ...] | None = None,
    refine: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict:
    """Run the experiments at ``scale`` (tiny / small / paper) into ``out``; returns the results dictionary.
    ``paper_head``: the nets trained again with the paper's head (None: all but the scale's ``paper_head_skip``);
    ``refine``: the nets whose top-k labels are refined on their :data:`REFINED` sets (None: all of them)."""
    if isinstance(scale, str) and scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; choose one of {', '.join(SCALES)}")
    scale_cfg = SCALES[scale] if isinstance(scale, str) else scale
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trunk = trunk or scale_cfg.trunk
    chosen = bool(nets)
    nets = nets or default_nets(scale_cfg, trunk)
    heads = tuple(n for n in nets if n not in scale_cfg.paper_head_skip) if paper_head is None else paper_head
    refined = tuple(n for n in REFINED if n in nets and (refine is None or n in refine))
    unknown = [n for n in (*nets, *heads, *(refine or ())) if n not in NETS]
    if unknown:
        raise ValueError(f"unknown network(s) {', '.join(unknown)}; choose from {', '.join(NETS)}")
    uncentred = [n for n in (*nets, *heads) if NETS[n].centred and trunk not in CENTRED_TRUNKS]
    if uncentred:
        raise ValueError(
            f"{', '.join(dict.fromkeys(uncentred))} train on a trunk's centred view, and trunk {trunk!r} has none "
            f"(those that have: {', '.join(CENTRED_TRUNKS)})"
        )
    steps: dict[str, float] = {}
    commands = [
        f"jaxpose reproduce --scale {scale_cfg.name} --out {out}"
        + (f" --trunk {trunk}" if trunk != scale_cfg.trunk else "")
        + (f" --trunk-weights {trunk_weights}" if trunk_weights else "")
        + (f" --nets {' '.join(nets)}" if chosen else "")
        + ("" if paper_head is None else " --paper-head" + "".join(f" {n}" for n in paper_head))
        + ("" if refine is None else " --refine-nets" + "".join(f" {n}" for n in refine))
    ]

    t0 = time.perf_counter()
    ds = _datasets(scale_cfg, nets, progress, commands)
    steps["datasets"] = time.perf_counter() - t0

    runs: dict[str, dict] = {}
    for name in nets:  # stage 2: training (each run resumes its folder)
        t0 = time.perf_counter()
        runs[name], command = _train_net(NETS[name], trunk, trunk_weights, scale_cfg, ds, out / "runs" / name, progress)
        steps[f"train {name}"] = time.perf_counter() - t0
        commands.append(command)

    results: dict = {
        "scale": scale_cfg.name,
        "trunk": trunk,
        "paper": PAPER,
        "runs": runs,
        "type1": {},
        "type2": {},
        "figures": [],
        "skipped": [n for n in NETS if n not in nets],
        "trunks": {},
    }
    t0 = time.perf_counter()
    _evaluate_nets(nets, ds, out, results)
    steps["evaluation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _discretisation(scale_cfg, ds, out, results)
    steps["discretisation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if "net6" in nets:
        _compare_trunks(trunk, scale_cfg, ds, out, results, commands, progress)
    steps["trunk comparison"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _compare_heads(nets, heads, trunk, trunk_weights, scale_cfg, ds, out, results, commands, progress)
    steps["head comparison"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _refine_nets(refined, ds, out, results, commands, scale_cfg, progress)
    results["refine_skipped"] = [n for n in REFINED if n in nets and n not in refined]
    steps["refinement"] = time.perf_counter() - t0

    if results["type1"]:
        values = {
            recipe: {n: results["type1"][n][recipe]["accuracy"] for n in results["type1"]} for recipe in TYPE1_TESTS
        }
        figures.bar_chart(values, out / "type1_accuracy.png", title="Type 1: accuracy per test set and network")
        results["figures"].append("type1_accuracy.png")
    results["datasets"] = {
        r: {"path": str(d.path), "images": len(d), "scale": scale_cfg.scale_of(r), "splits": d.manifest["splits"]}
        for r, d in ds.items()
    }
    results["commands"] = commands
    results["steps_seconds"] = steps
    results["epoch_seconds"] = _epoch_seconds(out / "runs")
    results["versions"] = _versions()
    results["date"] = time.strftime("%Y-%m-%d")
    atomic_write_bytes(out / "results.json", (json.dumps(_strip(results), indent=1) + "\n").encode())
    atomic_write_bytes(out / "report.md", render_report(results).encode())
    return results


def _strip(results: dict) -> dict:
    """results.json without the per-image lists (kept in the runs' own files)."""

    def clean(obj):
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items() if k not in ("per_image", "ids", "predicted", "ratio")}
        return obj

    return clean(results)


#: How a report names the cache folder, so that its commands rerun on any machine (the shell expands it).
CACHE = "${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}"


def _cached(path: Path) -> str:
    """``path`` under the cache written as :data:`CACHE`/..., other paths as they are."""
    from jaxpose._files import cache_root

    try:
        return f"{CACHE}/{Path(path).resolve().relative_to(cache_root().resolve()).as_posix()}"
    except ValueError:
        return str(path)


def _refine_nets(nets, ds, out: Path, results: dict, commands: list[str], scale_cfg: Scale, progress: bool) -> None:
    """Stage 4: the top-k labels of the nets of :data:`REFINED` refined into continuous poses (jaxpose.refine) on
    their own test split (a fixed random subset at most ``refine_limit`` large) and on the flight-like sets; the
    outline montage."""
    from jaxpose.pipeline import refine_split
    from jaxpose.refine import CENTRE_BEYOND, RefineConfig

    results["refined"] = {}
    for name in (n for n in REFINED if n in nets):
        for recipe in REFINED[name]:
            split = "all" if recipe in WHOLE_SETS else "test"
            folder = out / "refine" / f"{name}-{recipe}"
            limit = scale_cfg.refine_limit
            plain = (name, recipe) in PLAIN_VIEW
            s = refine_split(
                out / "runs" / name,
                ds[recipe],
                folder,
                split,
                k=scale_cfg.refine_k,
                limit=limit,
                progress=progress,
                config=RefineConfig() if scale_cfg.refine_fallbacks else RefineConfig().without_fallbacks(),
                centre=None if plain else CENTRE_BEYOND,
            )
            results["refined"].setdefault(name, {})[recipe] = s
            commands.append(
                f"jaxpose refine {out / 'runs' / name} {_cached(ds[recipe].path)} --split {split} "
                f"--top-k {scale_cfg.refine_k}"
                + (f" --limit {limit}" if limit else "")
                + ("" if scale_cfg.refine_fallbacks else " --no-fallbacks")
                + (" --no-centre" if plain else "")
                + f" --out {folder}"
            )
            if name == "net8" and recipe == "imitation-25":
                results["figures"].append(_refined_montage(s, ds[recipe], out))


def _refined_montage(summary: dict, ds: store.Dataset, out: Path) -> str:
    """imitation-25 images with the refined pose's silhouette outlined, and each image's errors."""
    from jaxpose.datasets.origin import dataset_camera, dataset_lighting, dataset_model
    from jaxpose.pipeline import RECORDS, read_records
    from jaxpose.render import Renderer

    folder = Path(summary["records"]).parent
    recs = read_records(folder / RECORDS)
    ids = np.array(summary["per_image"]["id"][:12])
    q = np.array([recs[int(i)]["q"] for i in ids], np.float64)
    t = np.array([recs[int(i)]["t"] for i in ids], np.float64)
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1)
    with Renderer(dataset_model(ds), dataset_camera(ds), lighting=dataset_lighting(ds), samples=0) as r:
        depth = r.depth(np.where(ok[:, None], q, [1.0, 0, 0, 0]), np.where(ok[:, None], t, [0, 0, 1e3]))
    masks = np.isfinite(depth) & ok[:, None, None]
    e_r = dict(zip(summary["per_image"]["id"], summary["per_image"]["E_R_deg"], strict=True))
    e_t = dict(zip(summary["per_image"]["id"], summary["per_image"]["E_T_m"], strict=True))
    caps = [f"#{i} score {recs[int(i)]['score']:.2f}\nE_R {e_r[int(i)]:.2f} deg E_T {e_t[int(i)]:.3f} m" for i in ids]
    fig = "imitation_refined.png"
    figures.montage(
        ds.images(ids),
        caps,
        out / fig,
        cols=6,
        outlines=masks,
        crop=48,
        title="net8 + refinement on imitation-25 (stand-in): refined silhouette in green",
    )
    return fig


def _imitation_montages(r: dict, ds: store.Dataset, out: Path) -> list[str]:
    ratio = np.asarray(r["confidence"]["ratio"])
    ids = np.asarray(r["ids"])
    e_r = np.asarray(r["argmax"]["per_image"]["E_R_deg"])
    e_t = np.asarray(r["argmax"]["per_image"]["E_T_m"])
    high = ratio > metrics.HIGH_CONFIDENCE
    written = []
    for name, sel in (("high", np.flatnonzero(high)), ("low", np.flatnonzero(~high))):
        if len(sel) == 0:
            continue
        sel = sel[:12]
        caps = [f"#{ids[i]} ratio {ratio[i]:.1f}\nE_R {e_r[i]:.1f} deg E_T {e_t[i]:.2f} m" for i in sel]
        fig = f"imitation_{name}_confidence.png"
        figures.montage(
            ds.images(ids[sel]),
            caps,
            out / fig,
            cols=6,
            crop=64,
            title=f"net8 on imitation-25 (stand-in): {name}-confidence",
        )
        written.append(fig)
    return written
