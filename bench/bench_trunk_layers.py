"""Per-layer convolution speed of the AlexNet trunk: XLA:CPU's two convolution paths against PyTorch's.

    .venv/bin/python bench/bench_trunk_layers.py [--batch 32]

For conv2..conv5 of the torchvision-layout AlexNet (227 x 227 input), at one batch size, in one run:
- jaxpose's path, Eigen's convolutions (``jaxpose.learn.conv.conv_jit``);
- XLA:CPU's default, YNNPACK's convolutions (plain ``jax.jit``);
- PyTorch 2.13 CPU (oneDNN), NCHW and channels_last.
Then the paper's grouped conv2 (96 -> 256, 2 groups) as ``feature_group_count`` against one convolution per
group (``jaxpose.learn.alexnet._conv``) under both XLA paths. Prints milliseconds and GFLOP/s (2 x multiply-adds).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
import torch

from jaxpose.learn.alexnet import grouped_conv
from jaxpose.learn.conv import conv_jit

# (name, input side, in channels, out channels, kernel, padding) of the torchvision layout at 227 x 227
LAYERS = [
    ("conv2", 27, 64, 192, 5, 2),
    ("conv3", 13, 192, 384, 3, 1),
    ("conv4", 13, 384, 256, 3, 1),
    ("conv5", 13, 256, 256, 3, 1),
]


def best_ms(fn, repeat=5, inner=5) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t) / inner)
    return best * 1e3


def jax_conv(groups: int = 1, split: bool = False, pad: int = 1):
    """``feature_group_count`` (XLA's grouped convolution), or jaxpose's one convolution per group."""
    padding = [(pad, pad)] * 2
    if split:
        return lambda x, w: grouped_conv(x, w, groups, padding)
    dn = ("NHWC", "HWIO", "NHWC")
    return lambda x, w: jax.lax.conv_general_dilated(
        x, w, (1, 1), padding, dimension_numbers=dn, feature_group_count=groups
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    b = args.batch
    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    rng = np.random.default_rng(0)
    print(f"{cores} cores, jax {jax.__version__}, torch {torch.__version__}, batch {b}\n")
    print("| layer | Eigen (jaxpose) | YNNPACK (XLA default) | PyTorch NCHW | PyTorch channels_last |")
    print("|---|---|---|---|---|")

    def cell(ms, flops):
        return f"{ms:.1f} ms, {flops / ms / 1e6:.0f} GFLOP/s"

    for name, h, c, o, k, p in LAYERS:
        x = rng.normal(size=(b, h, h, c)).astype(np.float32)
        w = (rng.normal(size=(k, k, c, o)) * 0.05).astype(np.float32)
        flops = 2 * b * h * h * c * o * k * k
        f = jax_conv(pad=p)
        eig, ynn = conv_jit(f), jax.jit(f)
        np.testing.assert_allclose(np.asarray(eig(x, w)), np.asarray(ynn(x, w)), rtol=1e-3, atol=1e-3)
        t_e = best_ms(lambda eig=eig, x=x, w=w: eig(x, w).block_until_ready())
        t_y = best_ms(lambda ynn=ynn, x=x, w=w: ynn(x, w).block_until_ready())
        conv = torch.nn.Conv2d(c, o, k, padding=p).eval()
        xt = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
        with torch.inference_mode():
            t_n = best_ms(lambda conv=conv, xt=xt: conv(xt))
            cl = torch.channels_last
            conv_cl, xt_cl = conv.to(memory_format=cl), xt.contiguous(memory_format=cl)
            t_c = best_ms(lambda conv=conv_cl, xt=xt_cl: conv(xt))
        print(f"| {name} | {cell(t_e, flops)} | {cell(t_y, flops)} | {cell(t_n, flops)} | {cell(t_c, flops)} |")

    print("\n| the paper's conv2, 96 -> 256, 2 groups | Eigen (jaxpose) | YNNPACK (XLA default) |")
    print("|---|---|---|")
    x = rng.normal(size=(b, 27, 27, 96)).astype(np.float32)
    w = (rng.normal(size=(5, 5, 48, 256)) * 0.05).astype(np.float32)
    flops = 2 * b * 27 * 27 * 48 * 256 * 25
    for label, split in (("feature_group_count=2", False), ("one convolution per group", True)):
        f = jax_conv(groups=2, split=split, pad=2)
        t_e = best_ms(lambda f=conv_jit(f): f(x, w).block_until_ready())
        t_y = best_ms(lambda f=jax.jit(f): f(x, w).block_until_ready())
        print(f"| {label} | {cell(t_e, flops)} | {cell(t_y, flops)} |")


if __name__ == "__main__":
    main()
