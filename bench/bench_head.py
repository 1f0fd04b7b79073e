"""The paper-scale heads' training speed: jaxpose's jit step against the same head and AdamW in PyTorch.

    .venv/bin/python bench/bench_head.py [--batches 64 256 1024] [--steps 2048]

Where a paper-scale ``jaxpose reproduce`` spends its hours: training fully connected heads on cached trunk
features (the default trunk's 1792 EfficientNet-Lite0 features), 40 epochs of clean-3k's 75,000 training images
for each 3000- or 15,000-label net, of clean-648's 24,581 for net7. The heads are jaxpose's default (LayerNorm,
one 2048-unit ReLU layer, dropout 0.1) and the paper's (2048, 2048, dropout 0.5, no LayerNorm).

First table, each head's arithmetic: the flops of one sample's forward and backward passes (2 per multiply-add;
the optimiser's update, once per batch, left out) and the time 40 epochs of its split would take at this machine's
dense matmul rate (a 2048 x 2048 float32 product, the better of jax and PyTorch, measured first): a floor on what
a training loop at that rate would take on these cores.

Second table, for each head and batch size: one training step's rate in samples/s for jaxpose
(``jaxpose.learn.loop.make_steps``, the step every ``jaxpose train`` runs) and for PyTorch (the same layers,
``torch.optim.AdamW``, ``torch.set_num_threads(<cores>)``), their ratio, and 40 epochs of the split at jaxpose's
rate (the epochs' validation passes and checkpoints come on top). The reported runs use batch 64
(``--batch-size 64``); the larger batches say what a larger batch would buy, not what those runs did.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
import optax
import torch
from flax import nnx

from jaxpose import learn
from jaxpose.learn import loop

DIM = 1792  # EfficientNet-Lite0's stage-5 map (112 channels) pooled to 4 x 4: the default trunk's head_dim
EPOCHS = 40  # the paper scale's epochs
CLEAN_648, CLEAN_3K = 24_581, 75_000  # the training splits at paper scale (60 % of 40,968 and of 125,000 images)

#: (net, classes, factors, hidden, dropout, LayerNorm, training images): the report's clean-648 and clean-3k heads
HEADS = (
    ("net7 (648 labels)", 648, None, (2048,), 0.1, True, CLEAN_648),
    ("net8 (3000 labels)", 3000, None, (2048,), 0.1, True, CLEAN_3K),
    ("net8-paperhead (3000 labels, the paper's head)", 3000, None, (2048, 2048), 0.5, False, CLEAN_3K),
    ("net8-15000 (15,000 labels)", 15000, None, (2048,), 0.1, True, CLEAN_3K),
    ("net8-15000-factored (5 + 3000 units)", 15000, (5, 3000), (2048,), 0.1, True, CLEAN_3K),
)


class TorchHead(torch.nn.Module):
    """The PyTorch twin of :class:`jaxpose.learn.Head`: LayerNorm (``norm``), ReLU layers with dropout, the label
    layer, and with ``factors=(R, A)`` its R + A units summed pairwise into R * A logits."""

    def __init__(self, classes, factors, hidden, dropout, norm, dim=DIM):
        super().__init__()
        nn = torch.nn
        layers, d = ([nn.LayerNorm(dim)] if norm else []), dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU(), nn.Dropout(dropout)]
            d = h
        layers.append(nn.Linear(d, classes if factors is None else sum(factors)))
        self.net, self.factors = nn.Sequential(*layers), factors

    def forward(self, x):
        z = self.net(x)
        if self.factors is None:
            return z
        r = self.factors[0]
        return (z[:, :r, None] + z[:, None, r:]).reshape(len(x), -1)


def rate(fn, n, repeat=3):
    """Items/s of ``fn``, which handles ``n`` items a call, over ``repeat`` calls after a warm-up call (the compile)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return repeat * n / (time.perf_counter() - t0)


def flops_per_sample(classes, factors, hidden, norm) -> float:
    """Floating-point operations of one training sample's matrix products: the forward product (2 per multiply-add),
    the weights' gradient (2) and the inputs' gradient (2) of every layer whose input has trainable parameters
    behind it: all but the first, and the first too behind a LayerNorm. (XLA's own count for the compiled gradient,
    ``cost_analysis()["flops"]``, is 0.06 to 0.3 % above this for the five heads: the elementwise rest.)"""
    dims = [DIM, *hidden, classes if factors is None else sum(factors)]
    macs = [a * b for a, b in zip(dims[:-1], dims[1:], strict=True)]
    return 4.0 * sum(macs) + 2.0 * sum(macs if norm else macs[1:])


def matmul_rate(n: int = 2048, repeat: int = 10) -> dict:
    """Dense float32 (n x n) @ (n x n) flops/s of jax (jit) and PyTorch on this machine."""
    a = np.random.default_rng(0).normal(size=(n, n)).astype(np.float32)
    mm = jax.jit(lambda x, y: x @ y)
    ja = jax.device_put(a)
    ta = torch.from_numpy(a)
    out = {}
    for name, f in (("jax", lambda: mm(ja, ja).block_until_ready()), ("PyTorch", lambda: torch.mm(ta, ta))):
        f()
        t0 = time.perf_counter()
        for _ in range(repeat):
            f()
        out[name] = 2.0 * n**3 * repeat / (time.perf_counter() - t0)
    return out


def jax_step(classes, factors, hidden, dropout, norm, x, y):
    """One jaxpose training step of a fresh head on the batch ``x`` (B, dim), ``y`` (B,), as a no-argument call."""
    head = learn.Head(x.shape[1], hidden, classes, dropout, norm=norm, factors=factors, rngs=nnx.Rngs(0))
    graphdef, params, other = nnx.split(head, nnx.Param, ...)
    tx = optax.adamw(1e-3, weight_decay=1e-4)
    step, _ = loop.make_steps(graphdef, tx, other)
    state = {"p": params, "o": tx.init(params)}
    w = np.ones(len(y), np.float32)

    def run():
        state["p"], state["o"], loss, _ = step(state["p"], state["o"], x, y, w, jax.random.key(0))
        float(loss)  # waits for the step, as reading the loss does

    return run


def torch_step(classes, factors, hidden, dropout, norm, x, y):
    """The same step in PyTorch: the head's twin, AdamW at the same settings, the loss read back."""
    torch.manual_seed(0)
    head = TorchHead(classes, factors, hidden, dropout, norm, x.shape[1])
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-4)
    tx, ty = torch.from_numpy(x), torch.from_numpy(y.astype(np.int64))

    def run():
        loss = torch.nn.functional.cross_entropy(head(tx), ty)
        opt.zero_grad()
        loss.backward()
        opt.step()
        float(loss.detach())

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 256, 1024])
    parser.add_argument("--steps", type=int, default=2048, help="samples per timing (default 2048)")
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    print(f"{cores} cores, jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__}")
    print(f"{DIM} features in; {EPOCHS} epochs of each net's paper-scale training split")
    peak = matmul_rate()
    best = max(peak.values())
    print(", ".join(f"{k} {v / 1e9:.0f} GFLOP/s" for k, v in peak.items()) + " on a 2048 x 2048 float32 matmul\n")
    print("| head | training images | GFLOP per sample | 40 epochs at the matmul rate |")
    print("|---|---|---|---|")
    for name, classes, factors, hidden, _, norm, images in HEADS:
        f = flops_per_sample(classes, factors, hidden, norm)
        print(f"| {name} | {images:,} | {f / 1e9:.3f} | {EPOCHS * images * f / best / 60:.0f} min |")
    print("\n| head | batch | jaxpose samples/s | PyTorch samples/s | ratio | 40 epochs at jaxpose's rate |")
    print("|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for name, classes, factors, hidden, dropout, norm, images in HEADS:
        for b in args.batches:
            x = rng.normal(size=(b, DIM)).astype(np.float32)
            y = rng.integers(0, classes, b).astype(np.int32)
            calls = max(args.steps // b, 3)  # at least --steps samples a timing
            r_j = rate(jax_step(classes, factors, hidden, dropout, norm, x, y), b, calls)
            r_t = rate(torch_step(classes, factors, hidden, dropout, norm, x, y), b, calls)
            minutes = EPOCHS * images / r_j / 60
            print(f"| {name} | {b} | {r_j:.0f} | {r_t:.0f} | {r_j / r_t:.2f}x | {minutes:.0f} min |", flush=True)


if __name__ == "__main__":
    main()
