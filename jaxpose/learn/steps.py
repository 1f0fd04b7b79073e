"""A model's forward pass compiled once per model structure and batch shape, whichever run's parameters it reads.

The model's structure (its ``nnx.GraphDef``) is a static argument and its parameters and non-parameter state are
arguments, not constants closed over in a fresh ``jax.jit`` of a lambda. So evaluating a run on several sets, or
several runs whose models have the same structure (net1..net5 at one label level), compiles the forward pass once.
``jaxpose reproduce --scale tiny`` from an empty cache, run with ``JAX_LOG_COMPILES=1``, compiled forward passes 62
times before (a closure per run in training, one per evaluation) and 22 times with this. The program is the one a
closure gives, so the logits are the same bits: that run's results.json was unchanged.

Training steps stay compiled per run (``jaxpose.learn.loop.make_steps``): their optax schedule's step counts are
constants in the program, and a schedule made an argument rounds a learning rate differently in its last bit at
some steps, which would change every trained number.
"""

from __future__ import annotations

import functools

import jax
from flax import nnx

from jaxpose.learn.conv import conv_jit, conv_options

__all__ = ["forward_fn", "shared_program"]


def _call(params, x, other_state, *, graphdef, hidden):
    return nnx.merge(graphdef, params, other_state)(x, return_hidden=hidden)


def _jit(conv: bool):
    return conv_jit if conv else jax.jit


@functools.cache
def shared_program(conv: bool, options: str):
    """The one compiled forward program of every model structure (a static argument) for ``conv`` and the compiler
    ``options`` (:func:`~jaxpose.learn.conv.conv_options`, read when the program is made: a cache key here)."""
    return _jit(conv)(_call, static_argnames=("graphdef", "hidden"))


def forward_fn(graphdef, other_state, *, conv: bool = False, hidden: bool = False):
    """``f(params, x)``: the model's logits of a batch (and its penultimate activations, with ``hidden``); ``conv``:
    compiled with :func:`jaxpose.learn.conv.conv_jit` (a model with convolutions).

    A structure that cannot be hashed (flax's ``nnx.Conv`` keeps explicit padding as a list, as AlexNet's layers
    have it) cannot be a static argument: its ``f`` is a program of its own, as a closure's was."""
    try:
        hash(graphdef)
    except TypeError:
        program = _jit(conv)(functools.partial(_call, graphdef=graphdef, hidden=hidden))
    else:
        program = functools.partial(shared_program(bool(conv), str(conv_options())), graphdef=graphdef, hidden=hidden)

    def f(params, x):
        return program(params, x, other_state)

    return f
