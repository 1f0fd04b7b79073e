"""The paper's eight networks (Table "Description of the eight networks") and the scales they run at.

=====  ======  ==========================================  =========================================
net    labels  training images (paper scale)               tested on
=====  ======  ==========================================  =========================================
net1   6       873 clean                                   clean, gaussian-1/5/10, uncentered-1/2/3
net2   6       728 clean                                   same
net3   6       582 clean                                   same
net4   6       436 clean                                   same
net5   6       873 clean + 436 gaussian-1                  same
net6   18      2619 clean-18                               clean-18 (+ t-SNE by range)
net7   648     24581 clean-648 (its whole 60 % split)      clean-648, imitation-25
net8   3000    75000 clean-3k (its whole 60 % split)       clean-3k, imitation-25 (presets 3000, 15000)
=====  ======  ==========================================  =========================================

jaxpose's variants, each reported next to the net it varies: ``net8-15000`` (the 3000-label row read literally),
``net7-soft`` and ``net8-soft`` (soft pose labels), ``net8-factored`` and ``net8-15000-factored`` (a factored label
layer: a logit per range plus one per attitude, ``TrainConfig.factored``), ``net8-15000-factored-centred`` (the
latter on the trunk's centred view, ``Net.centred``) and ``net5-noise`` (net5 with 436 images of each test noise,
gaussian-1, -5 and -10, beside its 873 clean ones).

At a smaller scale the datasets shrink (``Scale.dataset_scale``) and each training count shrinks with its
dataset's train split, so net1..net4 keep the paper's ratios (91 %, 76 %, 61 %, 45 % of clean's train split).
"""

from __future__ import annotations

import dataclasses

__all__ = [
    "Net",
    "NETS",
    "PAPER",
    "PAPER_TRAIN",
    "PLAIN_VIEW",
    "REFINED",
    "Scale",
    "SCALES",
    "TYPE1_TESTS",
    "VARIANTS",
    "WHOLE_SETS",
]


@dataclasses.dataclass(frozen=True)
class Net:
    name: str
    level: str
    train: tuple[tuple[str, int | None], ...]  # (recipe, paper-scale count; None: the whole train split)
    flip: bool
    tests: tuple[str, ...]
    soft_deg: float = 0.0  # soft pose labels (TrainConfig.soft_deg); 0: one-hot, the paper's protocol
    factored: bool = False  # a range logit plus an attitude logit per label (TrainConfig.factored); the paper's: off
    centred: bool = False  # the trunk's centred view (CENTRED_TRUNKS: each target's centroid moved onto the centre)


TYPE1_TESTS = ("clean", "gaussian-1", "gaussian-5", "gaussian-10", "uncentered-1", "uncentered-2", "uncentered-3")

NET7_TESTS = ("clean-648", "imitation-25", "flight-1k")
NET8_TESTS = ("clean-3k", "imitation-25", "flight-1k")

NETS: dict[str, Net] = {
    "net1": Net("net1", "6", (("clean", 873),), True, TYPE1_TESTS),
    "net2": Net("net2", "6", (("clean", 728),), True, TYPE1_TESTS),
    "net3": Net("net3", "6", (("clean", 582),), True, TYPE1_TESTS),
    "net4": Net("net4", "6", (("clean", 436),), True, TYPE1_TESTS),
    "net5": Net("net5", "6", (("clean", 873), ("gaussian-1", 436)), True, TYPE1_TESTS),
    "net6": Net("net6", "18", (("clean-18", 2619),), False, ("clean-18",)),
    "net7": Net("net7", "648", (("clean-648", None),), False, NET7_TESTS),
    "net8": Net("net8", "3000", (("clean-3k", None),), False, NET8_TESTS),
    # The paper's 3000-label row read literally (n = 300, m = 10: 15000 labels); see docs/paper_readings.md.
    "net8-15000": Net("net8-15000", "15000", (("clean-3k", None),), False, NET8_TESTS),
    # jaxpose's variants beside the paper's protocol: net7 and net8 trained on soft pose labels (Gaussian of the
    # angle over the 5 nearest label attitudes, about the grid's arg-max floor wide: 7.3 and 13.9 deg)
    "net7-soft": Net("net7-soft", "648", (("clean-648", None),), False, NET7_TESTS, soft_deg=8.0),
    "net8-soft": Net("net8-soft", "3000", (("clean-3k", None),), False, NET8_TESTS, soft_deg=15.0),
    # net8 and net8-15000 with a factored label layer: 5 range units and 600 (3000) attitude units, each attitude's
    # units trained by the images of all five ranges (at small scale net8 23.5 % -> 88.5 %, README)
    "net8-factored": Net("net8-factored", "3000", (("clean-3k", None),), False, NET8_TESTS, factored=True),
    "net8-15000-factored": Net("net8-15000-factored", "15000", (("clean-3k", None),), False, NET8_TESTS, factored=True),
    # net8-15000-factored on the trunk's centred view, in training and after: a flight image's target off centre
    # looks as a boresight training target does (docs/classifier.md, "Flight-like training images and a centred view")
    "net8-15000-factored-centred": Net(
        "net8-15000-factored-centred", "15000", (("clean-3k", None),), False, NET8_TESTS, factored=True, centred=True
    ),
    # net5's protocol with the noise of every test set in training: its clean images and gaussian-1's, and as many
    # of gaussian-5's and gaussian-10's train splits (other poses than the test splits'); selected on clean's val
    "net5-noise": Net(
        "net5-noise",
        "6",
        (("clean", 873), ("gaussian-1", 436), ("gaussian-5", 436), ("gaussian-10", 436)),
        True,
        TYPE1_TESTS,
    ),
}
#: The variants that are not the paper's protocol (each reported next to the net it varies).
VARIANTS = (
    "net8-15000",
    "net7-soft",
    "net8-soft",
    "net8-factored",
    "net8-15000-factored",
    "net8-15000-factored-centred",
    "net5-noise",
)

#: Sets whose every image is a test image (the flight-like sets: nothing trains on them).
WHOLE_SETS = ("imitation-25", "flight-1k")
#: The nets whose top-k labels ``reproduce`` refines (jaxpose.refine), and on which sets.
REFINED = {
    "net1": ("uncentered-1", "uncentered-2", "uncentered-3", "gaussian-1"),
    # not net7 on flight-1k: its 648 labels have no roll (m = 1), so on a free-roll set every start is off by the
    # roll and the row would measure the global search alone (about 4 s an image), not net7's starts
    "net7": ("clean-648", "imitation-25"),
    "net8": ("clean-3k", "imitation-25", "flight-1k"),
    # its top-5 holds the truth within 20 deg on more flight-1k images than net8's (95.3 against 88.3 %,
    # docs/classifier.md, "The factored label layer"): the same sets, so that the rows compare the starts like for like
    "net8-15000-factored": ("clean-3k", "imitation-25", "flight-1k"),
    # the same net on the centred view: the same sets again, so that its rows compare with the two above
    "net8-15000-factored-centred": ("clean-3k", "imitation-25", "flight-1k"),
}

#: Refined sets whose classifier sees the images as they are (``jaxpose refine --no-centre``), not the
#: centred view: gaussian-1's targets lie on the boresight at 3 m, as net1's training images do, and at that range
#: the lit centroid of most of them lies more than 10 px off centre, the attitude's doing (the centred view moved
#: 294 of the 320 test images and net1's arg-max mean E_R rose from 68.3 to 79.7 deg).
PLAIN_VIEW = (("net1", "gaussian-1"),)

#: Paper-scale train-split sizes (60 %) of the recipes the nets train on: counts scale with them.
PAPER_TRAIN = {
    "clean": 961,
    "gaussian-1": 961,
    "gaussian-5": 961,
    "gaussian-10": 961,
    "clean-18": 2882,
    "clean-648": 24581,
    "clean-3k": 75000,
}


@dataclasses.dataclass(frozen=True)
class Scale:
    """How big a reproduction is: dataset scales per recipe, epochs, the trunk and which trunks to compare."""

    name: str
    dataset_scale: dict
    epochs: int
    trunk: str
    compare_trunks: tuple[str, ...]
    batch_size: int = 64
    hidden: tuple[int, ...] = (2048,)
    skip: tuple[str, ...] = ()  # nets not run at this scale (the report says so)
    refine_limit: int | None = None  # refined images per set: a fixed random subset of this size (None: all)
    refine_k: int = 10  # distinct top-k attitudes refined per image
    refine_fallbacks: bool = True  # the refiner's flip retry and global search (off: a quick check only)
    paper_head: tuple[int, ...] = (2048, 2048)  # the paper's head's hidden widths at this scale (its fc6, fc7)
    paper_head_skip: tuple[str, ...] = VARIANTS  # nets not trained again with the paper's head here
    # the discretisation figure's camera locations and labels (the paper's: 10242 and 162)
    figure_sphere: tuple[int, int] = (10242, 162)

    def scale_of(self, recipe: str) -> float:
        return float(self.dataset_scale.get(recipe, self.dataset_scale["default"]))


SCALES: dict[str, Scale] = {
    # For tests: every table and figure, in well under a minute, on raw pixels.
    "tiny": Scale(
        "tiny",
        # n = 16 camera locations for every recipe: one solver compilation for all of them
        {"default": 0.01, "clean-18": 0.01, "clean-648": 0.0016, "clean-3k": 0.032},
        epochs=3,
        trunk="pixels",
        compare_trunks=(),
        batch_size=16,
        hidden=(64,),
        refine_limit=2,
        refine_k=2,
        refine_fallbacks=False,
        paper_head=(64, 64),
        figure_sphere=(642, 42),  # 10242 Thomson points take half a minute to relax from nothing
    ),
    # The README's main job (EfficientNet-Lite0 ImageNet features): about 10 min on a 2-core CPU before the
    # refinement stage, which adds up to about 18 min where no committed record is reused (docs/timings.md).
    "small": Scale(
        "small",
        {"default": 0.25, "clean-18": 0.4, "clean-648": 0.1, "clean-3k": 0.04},
        epochs=40,
        trunk="efficientnet",
        # the random AlexNet (its features and net6 on them: 2.6 min of a 16.6 min main job from an empty cache on
        # 2026-12-18) and efficientnet-zoom (83 s) are left to the paper scale, which compares both
        compare_trunks=("pixels",),
        # 15000 labels on 3000 training images (0.2 per label) teach a one-unit-per-label head nothing and cost most
        # of the time budget; the factored one learns them (83.9 %, docs/classifier.md) but would add about 2.5 min to
        # the main job, as would the soft-label variants (the paper scale has them all)
        # (net5-noise and net8-factored are cheap and stay)
        skip=("net8-15000", "net7-soft", "net8-soft", "net8-15000-factored", "net8-15000-factored-centred"),
        # the paper's head on 648 and 3000 labels would add about 10 min to the main job, and on net2..net5 (subsets
        # of net1's data, or net1's plus noise) 1.7 min; net1 and net6 show it at 6 and 18 labels (the paper scale
        # has every net)
        paper_head_skip=("net2", "net3", "net4", "net5", "net7", "net8", *VARIANTS),
        refine_limit=100,
        # the figure's 10242 camera locations are relaxed for it alone here (clean-648 has n = 1024 at this scale):
        # 31 s from nothing, against 9 s for 2562 (bench/bench_sphere_points.py --ns 2562 10242, 2026-12-21); the
        # paper scale draws 10242
        figure_sphere=(2562, 162),
    ),
    "paper": Scale(
        "paper",
        {"default": 1.0},
        epochs=40,
        trunk="efficientnet",
        compare_trunks=("efficientnet-zoom", "alexnet", "pixels"),
        refine_limit=1000,
    ),
}

#: The paper's numbers (its result tables; docs/paper_readings.md).
PAPER = {
    "net6_accuracy": 0.994,
    "net7_clean648": {"E_R_deg": 22.91, "E_T_m": 0.53, "accuracy": 0.833},
    "net8_clean3k": {"E_R_deg": 11.94, "E_T_m": 0.12, "accuracy": 0.35},
    "net8_imitation": {"E_R_deg": 30.75, "E_T_m": 1.12},
    "net8_imitation_high": {"E_R_deg": 14.35, "E_T_m": 0.83, "availability": 0.68},
    "svd_high": {"E_R_deg": 2.76, "E_T_m": 0.53, "availability": 0.20},
    "epnp_ransac": {"E_R_deg": 140.71, "E_T_m": 1.45},
    # The paper's comparison table on its Imitation-25 (its own renders at 25 PRISMA flight poses, not flight
    # images; its net7 / net8 / SVD / EPnP columns): E_R and E_T as mean, min, max, std; availability [%]. Not
    # rerun here: the poses are not public.
    "flight_table": {
        "net7": {"E_R_deg": (82.18, 19.16, 174.98, 55.04), "E_T_m": (1.79, 0.28, 5.04, 1.39), "available": 100},
        "net8": {"E_R_deg": (30.75, 5.05, 175.05, 48.62), "E_T_m": (1.12, 0.34, 3.06, 0.77), "available": 100},
        "net8, high confidence": {
            "E_R_deg": (14.35, 5.05, 38.32, 9.99),
            "E_T_m": (0.83, 0.34, 2.20, 0.52),
            "available": 68,
        },
        "SVD (features), high confidence": {
            "E_R_deg": (2.76, 0.67, 4.94, 1.98),
            "E_T_m": (0.53, 0.14, 0.71, 0.10),
            "available": 20,
        },
        "EPnP + RANSAC": {"E_R_deg": (140.71, 22.9, 215.9, 54.9), "E_T_m": (1.45, 0.19, 5.01, 1.25), "available": 100},
    },
}

#: Other systems' published numbers, for context only: each on its own test set, never this report's.
PEERS = {
    "spec2019_winner_score": 0.0094,  # SPEC2019 (SPEED synthetic test set), the winning ESA score
    "spnv2_prisma25": {"E_R_deg": 5.20, "E_T_m": 1.57},  # SPNv2 on the 25 real PRISMA flight images
}
