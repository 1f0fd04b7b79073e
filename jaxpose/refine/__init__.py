"""Pose refinement: from a classifier's top-k labels to a continuous 6-DoF pose, with a render-and-compare score.

Edges of the model (from its mesh) are fitted to sub-pixel edges of the image by Levenberg-Marquardt over SE(3)
in JAX (jit, vmap over hypotheses); a depth render of each estimate (the moderngl renderer) says which edges are
hidden. Needs ``pip install 'jaxpose[render]'``. See ``docs/refinement.md``.
"""

from jaxpose.refine.features import (
    CENTRE_BEYOND,
    ImageEdges,
    Ridges,
    centred,
    image_edges,
    ridges,
    target_centroid,
    turned_view,
)
from jaxpose.refine.ranging import (
    VIEWS,
    ViewChange,
    classifier_view,
    extent_constant,
    range_zoom,
    target_extent,
    view_change,
)
from jaxpose.refine.refiner import DEFAULT_STAGES, Refinement, Refiner, intensities, refine, starts_from_labels

__all__ = [
    "CENTRE_BEYOND",
    "DEFAULT_STAGES",
    "ImageEdges",
    "Ridges",
    "Refinement",
    "Refiner",
    "VIEWS",
    "ViewChange",
    "centred",
    "classifier_view",
    "extent_constant",
    "image_edges",
    "intensities",
    "refine",
    "range_zoom",
    "ridges",
    "starts_from_labels",
    "target_centroid",
    "target_extent",
    "turned_view",
    "view_change",
]
