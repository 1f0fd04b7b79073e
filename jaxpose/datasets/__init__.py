"""Datasets: the paper's recipes, the on-disk store (numpy + JSON shards, checksummed, resumable), SPEED-format
exchange, flight-like relative trajectories and boresight-roll augmentation (``augment``).

Reading a dataset needs numpy only; making one needs the renderer (``pip install 'jaxpose[render]'``).
"""

from jaxpose.datasets import augment, recipes, speed, store, trajectory
from jaxpose.datasets.recipes import (
    ALIASES,
    MAX_SPHERE_POINTS,
    RECIPES,
    Recipe,
    check_scale,
    default_out,
    get_recipe,
    model_digest,
    recipe_poses,
    scaled_n,
    synthesize,
)
from jaxpose.datasets.store import Dataset, StoreError

__all__ = [
    "ALIASES",
    "MAX_SPHERE_POINTS",
    "RECIPES",
    "Dataset",
    "Recipe",
    "StoreError",
    "check_scale",
    "default_out",
    "get_recipe",
    "model_digest",
    "augment",
    "recipe_poses",
    "recipes",
    "scaled_n",
    "speed",
    "store",
    "synthesize",
    "trajectory",
]
