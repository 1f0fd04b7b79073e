"""Pose refinement: from a classifier's top-k labels to a continuous 6-DoF pose, with a render-and-compare score.

Edges of renders of each hypothesis are fitted to sub-pixel edges of the image by Levenberg-Marquardt over SE(3)
in JAX (jit, vmap over hypotheses); a depth render of each estimate (the moderngl renderer) says which edges are
hidden. Needs ``pip install 'jaxpose[render]'``. See ``docs/refinement.md`` and, for where each piece lives,
``docs/architecture.md``.

The modules, one idea each: :mod:`~jaxpose.refine.config` (every setting), :mod:`~jaxpose.refine.edges` (image
edges), :mod:`~jaxpose.refine.sensor` (the noise model), :mod:`~jaxpose.refine.masks`, :mod:`~jaxpose.refine.score`
(render and compare, pure numpy), :mod:`~jaxpose.refine.lighting` (an image's lighting, fitted at each
hypothesis, for images whose lighting the refiner is not told), :mod:`~jaxpose.refine.background` (the target
cut out of a sky that is not black), :mod:`~jaxpose.refine.solver` (the JAX
Levenberg-Marquardt), :mod:`~jaxpose.refine.passes` (the staged pass), :mod:`~jaxpose.refine.strategies` and
:mod:`~jaxpose.refine.search` (the pieces after it), :mod:`~jaxpose.refine.refiner` (the :class:`Refiner` that runs
them), :mod:`~jaxpose.refine.views` and :mod:`~jaxpose.refine.ranging` (what a classifier is shown).
"""

from jaxpose.refine.config import (
    DEFAULT_STAGES,
    BackgroundConfig,
    ConvergedConfig,
    EdgeConfig,
    FlipConfig,
    LightingConfig,
    PolishConfig,
    RefineConfig,
    ResponseConfig,
    ScoreConfig,
    SearchConfig,
)
from jaxpose.refine.edges import ImageEdges, Ridges, image_edges, ridges, target_centroid, target_foreground
from jaxpose.refine.hypotheses import Hypotheses, Refinement
from jaxpose.refine.lighting import Relighting, estimate_lighting
from jaxpose.refine.passes import Fitter, Observation, staged_pass
from jaxpose.refine.ranging import extent_constant, range_zoom, target_extent
from jaxpose.refine.refiner import Refiner, intensities, refine, starts_from_labels
from jaxpose.refine.response import Response, fit_response
from jaxpose.refine.search import GlobalSearch
from jaxpose.refine.strategies import FlipRetry, Polish, Repass
from jaxpose.refine.views import (
    CENTRE_BEYOND,
    VIEWS,
    ViewChange,
    centred,
    classifier_view,
    turned_view,
    view_change,
    view_turn,
)

__all__ = [
    "CENTRE_BEYOND",
    "DEFAULT_STAGES",
    "BackgroundConfig",
    "ConvergedConfig",
    "EdgeConfig",
    "Fitter",
    "FlipConfig",
    "LightingConfig",
    "FlipRetry",
    "GlobalSearch",
    "Hypotheses",
    "ImageEdges",
    "Observation",
    "PolishConfig",
    "Polish",
    "RefineConfig",
    "Refinement",
    "Relighting",
    "Refiner",
    "Repass",
    "Response",
    "ResponseConfig",
    "Ridges",
    "ScoreConfig",
    "SearchConfig",
    "VIEWS",
    "ViewChange",
    "centred",
    "classifier_view",
    "estimate_lighting",
    "extent_constant",
    "fit_response",
    "image_edges",
    "intensities",
    "range_zoom",
    "refine",
    "ridges",
    "staged_pass",
    "starts_from_labels",
    "target_centroid",
    "target_extent",
    "target_foreground",
    "turned_view",
    "view_change",
    "view_turn",
]
