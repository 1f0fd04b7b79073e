"""``conv_jit``: ``jax.jit`` for convolution-heavy functions, with XLA:CPU's Eigen convolutions.

XLA:CPU hands convolutions to YNNPACK by default. On a 2-core x86 CPU Eigen's convolutions are faster for the
trunks jaxpose runs (``bench/bench_train.py --trunk-only`` prints both; the README's benchmark table has the
numbers). Dots stay with YNNPACK, which is faster for the heads.

The option is set per function (``compiler_options``), never through the process-wide ``XLA_FLAGS``, so other
JAX code in the same process keeps XLA's defaults. It applies only on the CPU backend, only where this jaxlib
knows the option, and ``JAXPOSE_CPU_CONV=xla`` turns it off (XLA's default convolutions)."""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

__all__ = ["EIGEN_CONV", "conv_jit", "conv_options", "supported"]

#: The compiler options of Eigen's convolutions: YNNPACK keeps dot fusions only, so convolutions fall back to
#: XLA's Eigen convolution thunk.
EIGEN_CONV = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}


@functools.cache
def supported(backend: str) -> bool:
    """Whether this jaxlib on ``backend`` compiles with :data:`EIGEN_CONV` (the CPU only; cached per backend)."""
    if backend != "cpu":
        return False
    try:
        jax.jit(lambda x: x + 1, compiler_options=EIGEN_CONV).lower(np.float32(0)).compile()
    except Exception:  # an older or newer jaxlib without the option: keep XLA's default
        return False
    return True


def conv_options() -> dict[str, str] | None:
    """The compiler options :func:`conv_jit` uses here, or None where XLA's defaults stay."""
    choice = os.environ.get("JAXPOSE_CPU_CONV", "eigen")
    if choice not in ("eigen", "xla"):
        raise ValueError(f"JAXPOSE_CPU_CONV must be 'eigen' (the default) or 'xla', got {choice!r}")
    if choice == "xla" or not supported(jax.default_backend()):
        return None
    return dict(EIGEN_CONV)


def conv_jit(fn=None, **jit_kwargs):
    """``jax.jit(fn, **jit_kwargs)`` with :func:`conv_options`; usable as ``@conv_jit`` or ``conv_jit(fn, ...)``."""
    if fn is None:
        return functools.partial(conv_jit, **jit_kwargs)
    return jax.jit(fn, compiler_options=conv_options(), **jit_kwargs)
