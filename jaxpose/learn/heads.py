"""The trained part: a fully connected head on frozen features, or AlexNet and a head trained end to end."""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from jaxpose.datasets import store
from jaxpose.learn.alexnet import AlexNet
from jaxpose.learn.config import TrainConfig, TrainingError
from jaxpose.learn.trunks import Trunk, make_trunk

__all__ = ["EndToEnd", "Head", "Tuned", "build_model", "label_factors", "lecun_normal", "num_classes"]


def lecun_normal(key, shape, dtype=jnp.float32):
    """``flax.nnx.initializers.lecun_normal()``, the default kernel of ``nnx.Linear``, to the bit, for a 2-D kernel
    ``(fan_in, fan_out)``: the truncated normal is drawn for the next power of two of its size and cut to it.

    JAX's random bits of an element depend on its flat index alone (``jax_threefry_partitionable``, on by default),
    so the cut draw equals the draw of the shape; and the draw, whose compilation costs a few tenths of a second per
    size here, is compiled once per power of two instead of once per kernel shape."""
    if len(shape) != 2:
        raise ValueError(f"lecun_normal: a (fan_in, fan_out) kernel, got shape {tuple(shape)}")
    n = math.prod(shape)
    bucket = 1 << max(n - 1, 0).bit_length()
    draw = jax.random.truncated_normal(key, -2, 2, (bucket,), dtype)[:n].reshape(shape)
    # as jax.nn.initializers.variance_scaling(1, "fan_in", "truncated_normal") scales it: 0.8796... is the standard
    # deviation of a standard normal cut at +-2
    stddev = jnp.sqrt(jnp.array(1.0 / shape[0], dtype=dtype)) / jnp.array(0.87962566103423978, dtype)
    return draw * stddev


class Head(nnx.Module):
    """Fully connected classifier: LayerNorm (``norm``), ``hidden`` ReLU layers with dropout, then the logits.

    ``factors=(R, A)``: the ``R * A`` labels are (range, attitude) pairs in the grids' order (label ``r * A + a``),
    and the label layer has ``R + A`` units, a logit per range and one per attitude: label ``r * A + a`` gets their
    sum, so its softmax is the product of a softmax over the ranges and one over the attitudes (the range and the
    attitude independent given the image). At 15,000 labels (5 ranges, 3000 attitudes) the layer shrinks from
    30.7 million weights to 6.2 million, and each attitude's units learn from the images of all five ranges.
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int],
        num_classes: int,
        dropout: float,
        *,
        norm: bool = True,
        factors: tuple[int, int] | None = None,
        rngs: nnx.Rngs,
    ):
        dims = [in_dim, *hidden]
        if factors is not None:
            ranges, attitudes = (int(f) for f in factors)
            if ranges < 1 or attitudes < 1 or ranges * attitudes != num_classes:
                raise ValueError(f"Head factors {tuple(factors)} are not ranges x attitudes of {num_classes} labels")
            factors = (ranges, attitudes)
        self.factors = factors
        self.norm = nnx.LayerNorm(in_dim, rngs=rngs) if norm else None
        self.layers = nnx.List(
            [nnx.Linear(a, b, kernel_init=lecun_normal, rngs=rngs) for a, b in zip(dims[:-1], dims[1:], strict=True)]
        )
        classes = num_classes if factors is None else sum(factors)
        self.out = nnx.Linear(dims[-1], classes, kernel_init=lecun_normal, rngs=rngs)
        self.rate = dropout

    def _drop(self, x, key):
        if key is None or self.rate == 0:
            return x
        keep = jax.random.bernoulli(key, 1 - self.rate, x.shape)
        return jnp.where(keep, x / (1 - self.rate), 0.0)

    def __call__(self, x, key=None, return_hidden=False):
        if self.norm is not None:
            x = self.norm(x)
        for i, layer in enumerate(self.layers):
            x = self._drop(jax.nn.relu(layer(x)), None if key is None else jax.random.fold_in(key, i))
        logits = self.out(x)
        if self.factors is not None:
            r = self.factors[0]
            pair = logits[..., :r, None] + logits[..., None, r:]  # (..., R, A): range logit + attitude logit
            logits = pair.reshape(*pair.shape[:-2], -1)
        return (logits, x) if return_hidden else logits


class EndToEnd(nnx.Module):
    """AlexNet's convolutional trunk and a :class:`Head`, trained together from gray images."""

    def __init__(self, num_classes: int, hidden, dropout, *, norm: bool = True, factors=None, rngs: nnx.Rngs):
        self.trunk = AlexNet("original", num_classes=1, hidden=1, rngs=rngs)
        self.head = Head(9216, hidden, num_classes, dropout, norm=norm, factors=factors, rngs=rngs)

    def __call__(self, images, key=None, return_hidden=False):
        f = self.trunk.features_gray(images)
        return self.head(jnp.transpose(f, (0, 3, 1, 2)).reshape(f.shape[0], -1), key, return_hidden)


class Tuned(nnx.Module):
    """A cut trunk's last blocks (:class:`jaxpose.learn.trunks.Tail`) and a :class:`Head`, trained together on the
    cached maps before those blocks (``TrainConfig.tune_blocks``)."""

    def __init__(self, tail: nnx.Module, head: Head):
        self.tail, self.head = tail, head

    def __call__(self, x, key=None, return_hidden=False):
        return self.head(self.tail(x), key, return_hidden)


def build_model(config: TrainConfig, first: store.Dataset) -> tuple[int, Trunk | None, nnx.Module]:
    """``(num_classes, trunk, model)`` of a config on the dataset that sets its label count and image size
    (``trunk`` is None when the model trains end to end)."""
    classes = num_classes(first, config.level)
    trunk = (
        None
        if config.train_trunk
        else make_trunk(config.trunk, config.trunk_weights, config.seed, first.image_shape, config.tune_blocks)
    )
    rngs = nnx.Rngs(config.seed)
    factors = label_factors(config.level) if config.factored else None
    if config.train_trunk:
        model = EndToEnd(classes, config.hidden, config.dropout, norm=config.norm, factors=factors, rngs=rngs)
    else:
        model = Head(
            trunk.head_dim, config.hidden, classes, config.dropout, norm=config.norm, factors=factors, rngs=rngs
        )
        if trunk.tail is not None:
            model = Tuned(trunk.tail(), model)
    return classes, trunk, model


def label_factors(level: str) -> tuple[int, int]:
    """``(ranges, attitudes per range)`` of ``level``'s grid, whose labels are their pairs (:class:`Head` checks
    that they multiply to the dataset's label count)."""
    from jaxpose.pose.posegrid import PoseGrid

    grid = PoseGrid.preset(level)
    return len(grid.radii), grid.attitudes_per_range


def num_classes(ds: store.Dataset, level: str) -> int:
    """How many labels ``ds`` has at ``level`` (from its manifest)."""
    levels = ds.manifest.get("levels", {})
    if level not in levels:
        raise TrainingError(f"{ds.path} has no labels at level {level!r}; it has {sorted(levels)} (see --level)")
    return int(levels[level]["num_labels"])
