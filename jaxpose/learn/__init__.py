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
``evaluation``     :func:`evaluate`, :func:`score_probs`: the paper's metrics of a run
``metrics``        accuracy, F-measure, E_R, E_T, confidence
=================  ==============================================================================
"""

import importlib

# Names resolve on first use (PEP 562), so that ``jaxpose.learn.config`` or ``jaxpose.learn.metrics`` can be
# imported without loading flax, optax and orbax.
_WHERE = {
    "TRUNKS": "config",
    "TrainConfig": "config",
    "TrainingError": "config",
    "evaluate": "evaluation",
    "score_probs": "evaluation",
    "cached_features": "features",
    "dataset_digest": "features",
    "EndToEnd": "heads",
    "Head": "heads",
    "build_model": "heads",
    "train": "loop",
    "Run": "run",
    "RunFolder": "run",
    "load_run": "run",
    "predict": "run",
    "Trunk": "trunks",
    "make_trunk": "trunks",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f"jaxpose.learn.{_WHERE[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxpose.learn' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
