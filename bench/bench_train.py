"""Training speed: jaxpose (frozen trunk cached once, jit head steps) against the usual PyTorch fine-tuning loop.

    .venv/bin/python bench/bench_train.py [--scale 0.1] [--epochs 20]

Same machine, same run, same images, same random torchvision-layout AlexNet trunk (no ImageNet weights here):
1. trunk feature extraction, images/s: jaxpose (both AlexNet variants, EfficientNet-Lite0; each also under XLA's
   default convolutions) and PyTorch (NCHW and channels_last);
2. head training, samples/s: 9216 -> 1024 -> 18 with dropout, AdamW, batch 64, on precomputed features;
3. a complete net6-style run on clean-18 at ``--scale`` (train on its train split, select on val, evaluate on
   test): jaxpose computes the frozen trunk once and trains the head on the cache; the PyTorch loop recomputes
   the frozen trunk for every batch of every epoch, as a standard ``requires_grad=False`` fine-tuning loop does.
   Rendering the dataset is the same for both and reported apart.
PyTorch runs with ``torch.set_num_threads(<cores>)`` under ``inference_mode`` for the trunk.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import torch
from bench_head import TorchHead, jax_step, rate, torch_step  # bench/ is the script's folder, first on sys.path

from jaxpose import datasets, learn
from jaxpose.datasets import store


def torch_alexnet_trunk():
    nn = torch.nn
    return nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
    ).eval()  # fmt: skip


MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def torch_input(images: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(images).float().div_(255.0)[:, None].expand(-1, 3, -1, -1)
    return (x - MEAN) / STD


BATCHES = (16, 32, 64)


def torch_run(ds, epochs, batch=64):
    """The usual loop: frozen trunk (requires_grad False) recomputed every batch, head trained with AdamW."""
    torch.manual_seed(0)
    trunk, head = torch_alexnet_trunk(), TorchHead(18, None, (1024,), 0.5, True, 9216)
    for p in trunk.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-4)
    tr, va, te = (ds.split_ids(s) for s in ("train", "val", "test"))
    y = torch.from_numpy(ds.labels("18").astype(np.int64))

    def accuracy(ids):
        head.eval()
        correct = 0
        with torch.inference_mode():
            for s in range(0, len(ids), batch):
                b = ids[s : s + batch]
                correct += int((head(trunk(torch_input(ds.images(b))).flatten(1)).argmax(1) == y[b]).sum())
        return correct / len(ids)

    best = -1.0
    rng = np.random.default_rng(0)
    for _ in range(epochs):
        head.train()
        for s in range(0, len(tr), batch):
            b = rng.permutation(tr)[s : s + batch]
            with torch.inference_mode():
                f = trunk(torch_input(ds.images(b))).flatten(1)
            loss = torch.nn.functional.cross_entropy(head(f.clone()), y[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
        best = max(best, accuracy(va))
    return best, accuracy(te)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.1)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--trunk-only", action="store_true", help="only the trunk extraction table")
    parser.add_argument("--trunk-images", type=int, default=64, help="images per trunk timing (default 64)")
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    os.environ.setdefault("JAXPOSE_CACHE", tempfile.mkdtemp(prefix="jaxpose-bench-cache-"))
    images = np.random.default_rng(0).integers(0, 256, (args.trunk_images, 227, 227), dtype=np.uint8)

    print(f"{cores} cores, jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__}")
    print(f"\n| trunk extraction, 227 x 227 gray, {len(images)} images | batch | images/s |")
    print("|---|---|---|")

    def batched(fn, b):
        return lambda: [fn(images[s : s + b]) for s in range(0, len(images), b)]

    best = {}
    for name in ("alexnet-torchvision", "alexnet", "efficientnet"):
        # jaxpose's trunks compile with Eigen's convolutions (jaxpose.learn.conv.conv_jit); "XLA default" is the
        # same trunk under XLA:CPU's default (YNNPACK) convolutions, JAXPOSE_CPU_CONV=xla.
        for conv in ("eigen", "xla"):
            os.environ["JAXPOSE_CPU_CONV"] = conv
            tr = learn.make_trunk(name)
            label = name if conv == "eigen" else f"{name}, XLA default convolutions"
            for b in BATCHES:
                r = rate(batched(lambda x, tr=tr: np.asarray(tr.apply(x)), b), len(images))
                best[label] = max(best.get(label, 0), r)
                print(f"| jaxpose {label} | {b} | {r:.0f} |")
        os.environ.pop("JAXPOSE_CPU_CONV")
    tt = torch_alexnet_trunk()
    r_torch = {}
    for layout in ("NCHW", "channels_last"):
        if layout == "channels_last":
            tt = tt.to(memory_format=torch.channels_last)

        def prep(x, layout=layout):
            x = torch_input(x)
            return x.contiguous(memory_format=torch.channels_last) if layout == "channels_last" else x

        for b in BATCHES:
            with torch.inference_mode():
                r = rate(batched(lambda x, prep=prep: tt(prep(x)).numpy(), b), len(images))
            r_torch[layout] = max(r_torch.get(layout, 0), r)
            print(f"| PyTorch torchvision-layout AlexNet, {layout} | {b} | {r:.0f} |")
    ours, xla = best["alexnet-torchvision"], best["alexnet-torchvision, XLA default convolutions"]
    print(
        f"\nbest batch each: jaxpose alexnet-torchvision {ours:.0f} images/s; PyTorch NCHW (the usual loop) "
        f"{r_torch['NCHW']:.0f}: {ours / r_torch['NCHW']:.2f}x; PyTorch channels_last {r_torch['channels_last']:.0f}: "
        f"{ours / r_torch['channels_last']:.2f}x; the same trunk under XLA's default convolutions {xla:.0f}: "
        f"{ours / xla:.2f}x"
    )
    if args.trunk_only:
        return

    print("\n| head training on features (9216 -> 1024 -> 18, batch 64) | samples/s |")
    print("|---|---|")
    x = np.random.default_rng(1).normal(size=(64, 9216)).astype(np.float32)
    y = np.random.default_rng(2).integers(0, 18, 64).astype(np.int32)
    r_j = rate(jax_step(18, None, (1024,), 0.5, True, x, y), 64, repeat=30)
    r_t = rate(torch_step(18, None, (1024,), 0.5, True, x, y), 64, repeat=30)
    print(f"| jaxpose jit step | {r_j:.0f} |\n| PyTorch loop | {r_t:.0f} |")

    root = Path(tempfile.mkdtemp(prefix="jaxpose-bench-"))
    t0 = time.perf_counter()
    path = datasets.synthesize("clean-18", root / "clean-18", scale=args.scale, progress=False)
    t_render = time.perf_counter() - t0
    ds = store.Dataset(path)
    # the same head as the PyTorch loop: 1024 units, dropout 0.5
    cfg = learn.TrainConfig(
        level="18", trunk="alexnet-torchvision", epochs=args.epochs, batch_size=64, hidden=(1024,), dropout=0.5
    )
    t0 = time.perf_counter()
    summary = learn.train([(ds, None)], [(ds, None)], cfg, root / "run", progress=False)
    res = learn.evaluate(root / "run", ds, "test")
    t_jax = time.perf_counter() - t0
    t0 = time.perf_counter()
    best_val, test_acc = torch_run(ds, args.epochs)
    t_torch = time.perf_counter() - t0
    n = len(ds)
    print(
        f"\nnet6-style run: clean-18 at scale {args.scale:g} ({n} images, {summary['train_images']} train), "
        f"{args.epochs} epochs; rendering {t_render:.1f} s (same for both)"
    )
    print("| | wall time | val acc | test acc |")
    print("|---|---|---|---|")
    print(
        f"| jaxpose (trunk once, cache, jit head) | {t_jax:.1f} s | {summary['best_val_accuracy']:.3f} | "
        f"{res['accuracy']:.3f} |"
    )
    print(f"| PyTorch loop (trunk every epoch) | {t_torch:.1f} s | {best_val:.3f} | {test_acc:.3f} |")
    print(f"| ratio | {t_torch / t_jax:.1f}x | | |")


if __name__ == "__main__":
    main()
