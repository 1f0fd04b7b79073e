"""The settings of a training run, the trunks it may use, and the error a run stops with."""

from __future__ import annotations

import dataclasses
import math

from jaxpose._files import as_json

__all__ = [
    "CENTRED_TRUNKS",
    "EFFICIENTNET_TRUNKS",
    "HEADS",
    "SOFT_NEIGHBOURS",
    "TRUNKS",
    "TUNABLE_BLOCKS",
    "TrainConfig",
    "TrainingError",
]

#: With ``soft_deg``: how many labels each training image's target spreads over (its own and the nearest others).
SOFT_NEIGHBOURS = 5

#: Frozen trunks: EfficientNet-Lite0 (ImageNet weights); the same with a second, target-centred and brightened view
#: of each image and its scale (``efficientnet-zoom``, :func:`jaxpose.learn.trunks.zoomed` and ``zoom_scale``: twice
#: the features and 21 more, meant for noise-free images); the same on each image shifted so that its target's
#: centroid lies on the centre (``efficientnet-centred``, :func:`jaxpose.learn.trunks.centroid_centred`: a view
#: that does not depend on where the target was, for off-centre flight images; noise-free images too); AlexNet as
#: the paper draws it (random or a weights file), torchvision's AlexNet layout, and raw 32 x 32 pixels (a baseline),
#: as they are or centred the same way (``pixels-centred``).
TRUNKS = (
    "efficientnet",
    "efficientnet-zoom",
    "efficientnet-centred",
    "alexnet",
    "alexnet-torchvision",
    "pixels",
    "pixels-centred",
)
#: Each trunk that has a centred view, and the trunk that is that view (the same network on each image moved so
#: that its target's centroid lies on the centre, :func:`jaxpose.learn.trunks.centroid_centred`).
CENTRED_TRUNKS = {"efficientnet": "efficientnet-centred", "pixels": "pixels-centred"}
#: The trunks built on EfficientNet-Lite0 (their last blocks can train: ``tune_blocks``).
EFFICIENTNET_TRUNKS = ("efficientnet", "efficientnet-zoom", "efficientnet-centred")

#: How many EfficientNet-Lite0 blocks lie before the end of stage 5, whose map the efficientnet trunks pool: the
#: most ``tune_blocks`` can train (stage 5 itself has 3).
TUNABLE_BLOCKS = 11

#: The fully connected heads a run can train (``jaxpose train --head``): jaxpose's default, and the paper's
#: (AlexNet's fc6, fc7 and the label layer: two 2048-unit ReLU layers with dropout 0.5, no normalisation).
HEADS = {
    "jaxpose": {"norm": True, "hidden": (2048,), "dropout": 0.1},
    "paper": {"norm": False, "hidden": (2048, 2048), "dropout": 0.5},
}


class TrainingError(RuntimeError):
    """Training cannot go on (a non-finite loss, a run folder of another config); the message says why."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run; the paper gives none of the optimiser's, so these are our defaults."""

    level: str = "18"
    trunk: str = "efficientnet"  # one of TRUNKS
    trunk_weights: str | None = None  # AlexNet .pth / .npy; None: ImageNet for efficientnet, random for alexnet
    # One wide hidden layer, light dropout: on cached EfficientNet features the paper's dropout 0.5 underfits
    # many-label levels (clean-648 at small scale: 0.5 % validation accuracy with 0.5, 45 % with 2048 units, 0).
    hidden: tuple[int, ...] = (2048,)
    dropout: float = 0.1
    norm: bool = True  # LayerNorm on the features before the first layer (the paper's head has none)
    epochs: int = 40
    batch_size: int = 64
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_epochs: int = 2
    flip: bool = False  # horizontal-flip augmentation (the paper's net1..net5)
    # Soft pose labels (deg; 0: one-hot, the paper's): each training image's target spreads over its own label
    # and the SOFT_NEIGHBOURS - 1 label attitudes of its range nearest its true attitude, weighted by a Gaussian
    # of the angle with this width (SPN's and UrsoNet's soft orientation classes): the output becomes a
    # distribution over nearby poses, whose top-k mean can fall below the grid's floor.
    soft_deg: float = 0.0
    # A factored label layer (Head's ``factors``): a logit per range and one per attitude, summed for each label, in
    # place of one per label (5 + 3000 units at 15,000 labels, not 15,000). Off: the paper's one unit per label.
    factored: bool = False
    train_trunk: bool = False
    # Partial fine-tuning (efficientnet trunks): the last this-many MBConv blocks before the pooled stage train with
    # the head, from their ImageNet weights (batch norm statistics kept); the cache holds the map before them.
    tune_blocks: int = 0
    tune_lr_scale: float = 1.0  # the tuned blocks' learning rate, as a share of the head's
    seed: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrainConfig {name} must be a positive integer, got {v!r}")
        if not (isinstance(self.hidden, tuple) and all(isinstance(h, int) and h >= 1 for h in self.hidden)):
            raise ValueError(f"TrainConfig hidden must be a tuple of layer widths >= 1, got {self.hidden!r}")
        if not (isinstance(self.warmup_epochs, int) and self.warmup_epochs >= 0):
            raise ValueError(f"TrainConfig warmup_epochs must be an integer >= 0, got {self.warmup_epochs!r}")
        if not (
            isinstance(self.weight_decay, int | float) and math.isfinite(self.weight_decay) and self.weight_decay >= 0
        ):
            raise ValueError(f"TrainConfig weight_decay must be finite and >= 0, got {self.weight_decay!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"TrainConfig seed must be an integer >= 0, got {self.seed!r}")
        if not (0 <= self.dropout < 1):
            raise ValueError(f"TrainConfig dropout must be in [0, 1), got {self.dropout!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"TrainConfig learning_rate must be positive, got {self.learning_rate!r}")
        for name in ("norm", "factored"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TrainConfig {name} must be True or False, got {getattr(self, name)!r}")
        if self.trunk not in TRUNKS:
            raise ValueError(f"unknown trunk {self.trunk!r}; choose one of {', '.join(TRUNKS)}")
        if not (isinstance(self.soft_deg, int | float) and math.isfinite(self.soft_deg) and self.soft_deg >= 0):
            raise ValueError(f"TrainConfig soft_deg must be finite and >= 0 degrees, got {self.soft_deg!r}")
        if self.soft_deg > 0 and self.flip:
            raise ValueError("TrainConfig soft_deg needs flip=False: a flipped image shows another attitude")
        if self.train_trunk and self.trunk != "alexnet":
            raise ValueError("train_trunk=True trains AlexNet end to end; set trunk='alexnet'")
        if not (isinstance(self.tune_blocks, int) and 0 <= self.tune_blocks <= TUNABLE_BLOCKS):
            raise ValueError(
                f"TrainConfig tune_blocks must be an integer from 0 to {TUNABLE_BLOCKS} (the EfficientNet blocks "
                f"before its pooled stage), got {self.tune_blocks!r}"
            )
        if not (
            isinstance(self.tune_lr_scale, int | float) and math.isfinite(self.tune_lr_scale) and self.tune_lr_scale > 0
        ):
            raise ValueError(f"TrainConfig tune_lr_scale must be finite and > 0, got {self.tune_lr_scale!r}")
        if self.tune_blocks and self.trunk not in EFFICIENTNET_TRUNKS:
            raise ValueError(
                f"TrainConfig tune_blocks={self.tune_blocks} fine-tunes EfficientNet blocks; trunk {self.trunk!r} "
                "has none (use one of " + ", ".join(EFFICIENTNET_TRUNKS) + ", or train_trunk for AlexNet)"
            )

    @property
    def head(self) -> str:
        """The name of the preset in :data:`HEADS` this config's head is, or ``"custom"``."""
        mine = {"norm": self.norm, "hidden": self.hidden, "dropout": self.dropout}
        return next((name for name, h in HEADS.items() if h == mine), "custom")

    def to_json(self) -> dict:
        return as_json(self)

    @classmethod
    def from_json(cls, cfg: dict) -> TrainConfig:
        """The config of a ``run.json`` (a field it lacks, from an older jaxpose, takes its default)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
