"""Learning: frozen trunks (EfficientNet-Lite0, AlexNet, raw pixels) and their weight import, the feature cache,
fully connected heads, the training loop with Orbax checkpoints, run folders, evaluation and metrics.

Install with ``pip install 'jaxpose[learn]'`` (flax, optax, orbax-checkpoint, scikit-learn).

=================  ==============================================================================
module             holds
=================  ==============================================================================
``config``         :class:`TrainConfig`, the trunk names, :class:`TrainingError`
``trunks``         :func:`make_trunk`: a frozen trunk and the identity that keys its features
``alexnet``        Flax NNX AlexNet (the paper's and torchvision's layouts), weight import
``efficientnet``   Flax NNX EfficientNet-Lite0 with the packaged ImageNet weights
``pth``            a restricted reader of PyTorch ``.pth`` files (no code from the file ever runs)
``features``       :func:`cached_features`: the resumable feature cache
``heads``          :class:`Head`, :class:`EndToEnd`, :func:`build_model`
``batching``       shuffled epochs, padding, a function over padded batches
``checkpoints``    the Orbax managers of a run (``ckpt/last``, ``ckpt/best``)
``loop``           :func:`train`: the functional jit step, resume, the NaN stop, model selection
``run``            :class:`RunFolder` (the files of a run), :class:`Run` and :func:`load_run` (its best model)
``evaluate``       :func:`evaluate`, :func:`score_probs`: the paper's metrics of a run
``metrics``        accuracy, F-measure, E_R, E_T, confidence
=================  ==============================================================================
"""

from jaxpose.learn.config import TRUNKS, TrainConfig, TrainingError
from jaxpose.learn.evaluate import evaluate, score_probs
from jaxpose.learn.features import cached_features, dataset_digest
from jaxpose.learn.heads import EndToEnd, Head, build_model
from jaxpose.learn.loop import train
from jaxpose.learn.run import Run, RunFolder, load_run, predict
from jaxpose.learn.trunks import Trunk, make_trunk

__all__ = [
    "TRUNKS",
    "EndToEnd",
    "Head",
    "Run",
    "RunFolder",
    "TrainConfig",
    "Trunk",
    "TrainingError",
    "build_model",
    "cached_features",
    "dataset_digest",
    "evaluate",
    "load_run",
    "make_trunk",
    "predict",
    "score_probs",
    "train",
]
