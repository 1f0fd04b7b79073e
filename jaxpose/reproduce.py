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

from jaxpose import datasets, figures, metrics, store, train
from jaxpose.experiments import NETS, PAPER_TRAIN, SCALES, TYPE1_TESTS, Scale

__all__ = ["reproduce", "PAPER"]

#: The paper's numbers (PAPER_NOTES.md, "Results to reproduce").
PAPER = {
    "net6_accuracy": 0.994,
    "net7_clean648": {"E_R_deg": 22.91, "E_T_m": 0.53, "accuracy": 0.833},
    "net8_clean3k": {"E_R_deg": 11.94, "E_T_m": 0.12, "accuracy": 0.35},
    "net8_imitation": {"E_R_deg": 30.75, "E_T_m": 1.12},
    "net8_imitation_high": {"E_R_deg": 14.35, "E_T_m": 0.83, "availability": 0.68},
    "svd_high": {"E_R_deg": 2.76, "E_T_m": 0.53, "availability": 0.20},
    "epnp_ransac": {"E_R_deg": 140.71, "E_T_m": 1.45},
}


def _count_at_scale(recipe: str, paper_count: int | None, ds: store.Dataset) -> int | None:
    if paper_count is None:
        return None
    n_train = len(ds.split_ids("train"))
    return max(1, min(n_train, int(round(paper_count / PAPER_TRAIN[recipe] * n_train))))


def _train_net(net, trunk: str, trunk_weights, sc: Scale, ds: dict, run_dir: Path, progress: bool):
    """Train ``net`` at scale ``sc`` on ``trunk`` into ``run_dir`` (resuming it): ``(summary, the jaxpose train
    line that does the same)``. The model is selected on the first training set's val split."""
    sources = [(ds[r], _count_at_scale(r, c, ds[r])) for r, c in net.train]
    config = train.TrainConfig(
        level=net.level,
        trunk=trunk,
        trunk_weights=trunk_weights,
        epochs=sc.epochs,
        batch_size=sc.batch_size,
        hidden=sc.hidden,
        flip=net.flip,
    )
    summary = train.train(sources, [(sources[0][0], None)], config, run_dir, progress=progress)
    counts = " ".join("all" if c is None else str(c) for _, c in sources)
    return summary, (
        f"jaxpose train {' '.join(str(d.path) for d, _ in sources)} --level {net.level} --trunk {trunk} "
        + (f"--trunk-weights {trunk_weights} " if trunk_weights else "")
        + f"--epochs {sc.epochs} --batch-size {sc.batch_size} --hidden {' '.join(map(str, sc.hidden))} "
        f"--max-train {counts}"
        + (" --flip" if net.flip else "")
        # the model is selected on the first training set's val split (net5: clean, not gaussian-1)
        + (f" --val {sources[0][0].path}" if len(sources) > 1 else "")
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


def reproduce(
    scale: str | Scale = "small",
    out: str | Path = "results/small",
    *,
    trunk: str | None = None,
    trunk_weights: str | None = None,
    nets: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict:
    """Run the experiments at ``scale`` (tiny / small / paper) into ``out``; returns the results dictionary."""
    if isinstance(scale, str) and scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; choose one of {', '.join(SCALES)}")
    sc = SCALES[scale] if isinstance(scale, str) else scale
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trunk = trunk or sc.trunk
    chosen = bool(nets)
    nets = nets or tuple(n for n in NETS if n not in sc.skip)
    unknown = [n for n in nets if n not in NETS]
    if unknown:
        raise ValueError(f"unknown network(s) {', '.join(unknown)}; choose from {', '.join(NETS)}")
    steps: dict[str, float] = {}
    commands = [
        f"jaxpose reproduce --scale {sc.name} --out {out}"
        + (f" --trunk {trunk}" if trunk != sc.trunk else "")
        + (f" --trunk-weights {trunk_weights}" if trunk_weights else "")
        + (f" --nets {' '.join(nets)}" if chosen else "")
    ]

    # 1. datasets
    t0 = time.perf_counter()
    needed = sorted({r for n in nets for r, _ in NETS[n].train} | {r for n in nets for r in NETS[n].tests})
    model = None
    ds: dict[str, store.Dataset] = {}
    for recipe in needed:
        s = sc.scale_of(recipe)
        if model is None:
            from jaxpose import scene

            model = scene.tango()
        path = datasets.default_out(datasets.get_recipe(recipe), s, 0, model)
        datasets.synthesize(recipe, path, scale=s, model=model, progress=progress)
        ds[recipe] = store.Dataset(path)
        commands.append(f"jaxpose synth {recipe} --scale {s:g} --out {path}")
    steps["datasets"] = time.perf_counter() - t0

    # 2. training
    runs: dict[str, dict] = {}
    for name in nets:
        net = NETS[name]
        t0 = time.perf_counter()
        runs[name], command = _train_net(net, trunk, trunk_weights, sc, ds, out / "runs" / name, progress)
        steps[f"train {name}"] = time.perf_counter() - t0
        commands.append(command)

    # 3. evaluation
    t0 = time.perf_counter()
    results: dict = {
        "scale": sc.name,
        "trunk": trunk,
        "paper": PAPER,
        "runs": runs,
        "type1": {},
        "type2": {},
        "figures": [],
        "skipped": [n for n in NETS if n not in nets],
    }
    loaded = {name: train.load_run(out / "runs" / name, ds[NETS[name].train[0][0]]) for name in nets}
    for name in nets:
        net = NETS[name]
        for recipe in net.tests:
            split = "all" if recipe == "imitation-25" else "test"
            probs, ids, feats = train.predict_loaded(loaded[name], ds[recipe], split)
            r = train.score_probs(probs, ids, ds[recipe], net.level, split)
            if net.level == "6":
                results["type1"].setdefault(name, {})[recipe] = {k: r[k] for k in ("accuracy", "macro_f1")}
            else:
                results["type2"].setdefault(name, {})[recipe] = r
            if name == "net6":
                figures.tsne_by_range(
                    feats, ds[recipe].poses["range"][ids], out / "net6_tsne.png", title="net6 on clean-18 (test)"
                )
                results["figures"].append("net6_tsne.png")
            if recipe == "imitation-25" and name == "net8":
                results["figures"] += _imitation_montages(r, ds[recipe], out)
    steps["evaluation"] = time.perf_counter() - t0

    # 4. trunks compared on net6
    t0 = time.perf_counter()
    results["trunks"] = {}
    if "net6" in nets:
        results["trunks"][trunk] = {
            "accuracy": results["type2"]["net6"]["clean-18"]["accuracy"],
            "weights": runs["net6"]["trunk"]["weights"] if runs["net6"]["trunk"] else "end to end",
        }
        for other in sc.compare_trunks:
            if other == trunk:
                continue
            run_dir = out / "runs" / f"net6-{other}"
            summ, command = _train_net(NETS["net6"], other, None, sc, ds, run_dir, progress)
            commands.append(command)
            commands.append(f"jaxpose eval {run_dir} {ds['clean-18'].path} --split test")
            probs, ids = train.predict(run_dir, ds["clean-18"], "test")
            acc = metrics.accuracy(ds["clean-18"].labels("18")[ids], probs.argmax(1))
            results["trunks"][other] = {"accuracy": acc, "weights": summ["trunk"]["weights"]}
    steps["trunk comparison"] = time.perf_counter() - t0

    if results["type1"]:
        values = {
            recipe: {n: results["type1"][n][recipe]["accuracy"] for n in results["type1"]} for recipe in TYPE1_TESTS
        }
        figures.bar_chart(values, out / "type1_accuracy.png", title="Type 1: accuracy per test set and network")
        results["figures"].append("type1_accuracy.png")
    results["datasets"] = {
        r: {"path": str(d.path), "images": len(d), "scale": sc.scale_of(r), "splits": d.manifest["splits"]}
        for r, d in ds.items()
    }
    results["commands"] = commands
    results["steps_seconds"] = steps
    results["epoch_seconds"] = {}  # each run's own training time, also for runs reused from an earlier call
    for run in sorted(p for p in (out / "runs").iterdir() if (p / "metrics.jsonl").exists()):
        rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
        results["epoch_seconds"][run.name] = {"epochs": len(rows), "seconds": sum(r["seconds"] for r in rows)}
    results["versions"] = _versions()
    results["date"] = time.strftime("%Y-%m-%d")
    (out / "results.json").write_text(json.dumps(_strip(results), indent=1) + "\n")
    (out / "report.md").write_text(render_report(results))
    return results


def _strip(results: dict) -> dict:
    """results.json without the per-image lists (kept in the runs' own files)."""

    def clean(obj):
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items() if k not in ("per_image", "ids", "predicted", "ratio")}
        return obj

    return clean(results)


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
            ds.images(ids[sel]), caps, out / fig, cols=6, title=f"net8 on imitation-25 (stand-in): {name}-confidence"
        )
        written.append(fig)
    return written


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _f(x, d=2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def render_report(res: dict) -> str:
    """The Markdown report of a results dictionary (every number comes from it)."""
    L = []
    L.append(f"# jaxpose reproduction of Sharma, Beierle & D'Amico (2018), scale `{res['scale']}`\n")
    L.append(f"Date {res['date']}; {res['versions']['platform']}; devices {', '.join(res['versions']['devices'])}.\n")
    t = res["trunk"]
    weights = next((r["trunk"]["weights"] for r in res["runs"].values() if r.get("trunk")), "end to end")
    L.append(
        f"**Trunk:** `{t}` with weights: {weights}. The paper's ImageNet AlexNet weights are not available on this "
        "machine (no model hub), so every number below comes from this trunk, not from the paper's AlexNet; "
        "the trunk comparison at the end shows the others that ran.\n"
    )
    L.append(
        "**Data:** rendered by jaxpose (procedural Tango, moderngl EGL), not the paper's renderer; "
        "`imitation-25` is a stand-in for the PRISMA flight images (simulated HCW trajectory).\n"
    )
    if res["type1"]:
        L.append("## Type 1: classification accuracy [%] (6 labels) on each test split\n")
        nets = list(res["type1"])
        L.append("| net | " + " | ".join(TYPE1_TESTS) + " |")
        L.append("|---" * (len(TYPE1_TESTS) + 1) + "|")
        for n in nets:
            L.append(f"| {n} | " + " | ".join(_pct(res["type1"][n][d]["accuracy"]) for d in TYPE1_TESTS) + " |")
        L.append("\nMacro F-measure [%]:\n")
        L.append("| net | " + " | ".join(TYPE1_TESTS) + " |")
        L.append("|---" * (len(TYPE1_TESTS) + 1) + "|")
        for n in nets:
            L.append(f"| {n} | " + " | ".join(_pct(res["type1"][n][d]["macro_f1"]) for d in TYPE1_TESTS) + " |")
        L.append("\n![Type 1 accuracy](type1_accuracy.png)\n")
        L.append(
            "The paper's figure shows accuracy falling with noise, net5 (trained with some noise) holding up best "
            "on the noisy sets, and more training images helping (net1 > net4).\n"
        )
    t2 = res["type2"]
    if "net6" in t2:
        a = t2["net6"]["clean-18"]
        L.append("## net6 on clean-18 (18 labels)\n")
        L.append("| | jaxpose | paper |\n|---|---|---|")
        L.append(f"| accuracy [%] | {_pct(a['accuracy'])} | {_pct(PAPER['net6_accuracy'])} |")
        L.append(f"| macro F-measure [%] | {_pct(a['macro_f1'])} | - |\n")
        L.append("![t-SNE of net6's penultimate layer by range](net6_tsne.png)\n")
    rows = []
    for name, recipe, paper in (
        ("net7", "clean-648", PAPER["net7_clean648"]),
        ("net8", "clean-3k", PAPER["net8_clean3k"]),
        ("net8-15000", "clean-3k", PAPER["net8_clean3k"]),
    ):
        if name in t2 and recipe in t2[name]:
            r = t2[name][recipe]
            top = next(k for k in r if k.startswith("top"))
            rows.append(
                f"| {name} on {recipe} | {_pct(r['accuracy'])} | {_f(r['argmax']['E_R_deg']['mean'])} | "
                f"{_f(r['argmax']['E_T_m']['mean'], 3)} | {_f(r[top]['E_R_deg']['mean'])} | "
                f"{_f(r[top]['E_T_m']['mean'], 3)} | {_pct(paper['accuracy'])} / {_f(paper['E_R_deg'])} / "
                f"{_f(paper['E_T_m'], 2)} |"
            )
    if rows:
        L.append("## Type 2: pose accuracy on the test splits\n")
        L.append(
            "| net on set | accuracy [%] | E_R arg-max [deg] | E_T arg-max [m] | E_R top-5 mean [deg] | "
            "E_T top-5 mean [m] | paper: acc / E_R / E_T |"
        )
        L.append("|---|---|---|---|---|---|---|")
        L += rows
        L.append(
            "\nArg-max is the paper's estimate (the most probable label's pose); the top-5 mean is jaxpose's "
            "(probability-weighted quaternion mean and expected range of the five most probable labels).\n"
        )
    im_rows = []
    for name in ("net7", "net8", "net8-15000"):
        if name in t2 and "imitation-25" in t2[name]:
            r = t2[name]["imitation-25"]
            top = next(k for k in r if k.startswith("top"))
            for est in ("argmax", top):
                e_r, e_t = r[est]["E_R_deg"], r[est]["E_T_m"]
                im_rows.append(
                    f"| {name} {est} | {_f(e_r['mean'])} | {_f(e_r['min'])} | {_f(e_r['max'])} | {_f(e_r['std'])} "
                    f"| {_f(e_t['mean'], 3)} | {_f(e_t['min'], 3)} | {_f(e_t['max'], 3)} | {_f(e_t['std'], 3)} "
                    f"| 100.0 |"
                )
                hc = r[est]["high_confidence"]
                im_rows.append(
                    f"| {name} {est}, high confidence | {_f(hc['E_R_deg']['mean'])} | {_f(hc['E_R_deg']['min'])} | "
                    f"{_f(hc['E_R_deg']['max'])} | {_f(hc['E_R_deg']['std'])} | {_f(hc['E_T_m']['mean'], 3)} | "
                    f"{_f(hc['E_T_m']['min'], 3)} | {_f(hc['E_T_m']['max'], 3)} | {_f(hc['E_T_m']['std'], 3)} | "
                    f"{_pct(r['confidence']['high_fraction'])} |"
                )
    if im_rows:
        L.append("## imitation-25 (stand-in for the flight images): the paper's comparison table\n")
        L.append(
            "| method | E_R mean | E_R min | E_R max | E_R std | E_T mean | E_T min | E_T max | E_T std | "
            "available [%] |"
        )
        L.append("|---" * 10 + "|")
        L += im_rows
        p = PAPER
        L.append(
            f"| paper net8 | {_f(p['net8_imitation']['E_R_deg'])} | | | | {_f(p['net8_imitation']['E_T_m'])} "
            "| | | | 100 |"
        )
        L.append(
            f"| paper net8 high confidence | {_f(p['net8_imitation_high']['E_R_deg'])} | | | | "
            f"{_f(p['net8_imitation_high']['E_T_m'])} | | | | {_pct(p['net8_imitation_high']['availability'])} |"
        )
        L.append(
            f"| paper SVD (features), high confidence | {_f(p['svd_high']['E_R_deg'])} | | | | "
            f"{_f(p['svd_high']['E_T_m'])} | | | | {_pct(p['svd_high']['availability'])} |"
        )
        L.append(
            f"| paper EPnP + RANSAC | {_f(p['epnp_ransac']['E_R_deg'])} | | | | {_f(p['epnp_ransac']['E_T_m'])} "
            "| | | | |\n"
        )
        for kind in ("high", "low"):
            fig = f"imitation_{kind}_confidence.png"
            if fig in res["figures"]:
                L.append(f"![net8 {kind}-confidence solutions]({fig})\n")
            elif "imitation-25" in t2.get("net8", {}):
                L.append(f"net8 gave no {kind}-confidence solution on imitation-25.\n")
    if res.get("skipped"):
        L.append(f"**Not run in this report:** {', '.join(res['skipped'])}.\n")
    if res.get("trunks"):
        L.append("## Trunks compared (net6 protocol, clean-18 test accuracy)\n")
        L.append("| trunk | weights | accuracy [%] |\n|---|---|---|")
        for k, v in res["trunks"].items():
            L.append(f"| {k} | {v['weights']} | {_pct(v['accuracy'])} |")
        L.append("")
    L.append("## Datasets\n")
    L.append("| recipe | scale | images | train / val / test |\n|---|---|---|---|")
    for r, d in res["datasets"].items():
        s = d["splits"]
        L.append(f"| {r} | {d['scale']:g} | {d['images']} | {s['train']} / {s['val']} / {s['test']} |")
    L.append("\n## Settings\n")
    first = next(iter(res["runs"].values()))["config"]
    L.append(
        "Every net: "
        + ", ".join(f"{k} = {v}" for k, v in first.items() if k not in ("level", "flip"))
        + "; flip augmentation for net1..net5 only. Per-net training images:\n"
    )
    L.append("| net | labels | training images | best epoch | best val accuracy [%] |\n|---|---|---|---|---|")
    for n, r in res["runs"].items():
        L.append(
            f"| {n} | {r['num_classes']} | {r['train_images']} | {r['best_epoch']} | {_pct(r['best_val_accuracy'])} |"
        )
    L.append("\n## Commands\n\n```sh\n" + "\n".join(res["commands"]) + "\n```\n")
    L.append("## Time per step\n\n| step | seconds |\n|---|---|")
    for k, v in res["steps_seconds"].items():
        L.append(f"| {k} | {v:.1f} |")
    if res.get("epoch_seconds"):
        L.append(
            "\nEach run's own epochs, from its `metrics.jsonl` (whenever they ran: a run reused from an earlier "
            "`reproduce` costs almost nothing in the table above):\n\n| run | epochs | seconds |\n|---|---|---|"
        )
        for k, v in res["epoch_seconds"].items():
            L.append(f"| {k} | {v['epochs']} | {v['seconds']:.1f} |")
    L.append("\n## Software\n\n" + ", ".join(f"{k} {v}" for k, v in res["versions"].items() if k != "devices") + "\n")
    return "\n".join(L) + "\n"
