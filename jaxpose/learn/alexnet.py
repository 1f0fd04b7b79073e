"""AlexNet in Flax NNX, in the paper's form and torchvision's, with safe weight import.

Variants (``docs/paper_readings.md``, "Networks"):

- ``"original"``: Krizhevsky et al. / Caffe ``bvlc_alexnet``: 96-256-384-384-256
  channels, local response normalisation after conv1 and conv2, grouped
  conv2/4/5 (2 groups), no padding on conv1; fc6 -> ReLU -> dropout ->
  fc7 -> ReLU -> dropout -> fc8.
- ``"torchvision"``: 64-192-384-256-256, no LRN, no groups; dropout -> fc6 ->
  ReLU -> dropout -> fc7 -> ReLU -> fc8.

Input is NHWC, 227 x 227 x 3. Both give a 6 x 6 x 256 pool5 map; the head
flattens it in channel-major (NCHW) order, the order of torchvision's and
Caffe's fc6 weights, so imported fc6 weights need no reordering.

Weights load without executing code from the file: torchvision ``.pth``
through :mod:`jaxpose.learn.pth` (a restricted unpickler; no PyTorch needed), and the ``bvlc_alexnet.npy`` dump
(a pickled dict of layer name to ``[weights, biases]``, TensorFlow layout:
HWIO kernels, fc6 rows in HWC order) read structurally: its pickle may name
only numpy's array and dtype constructors, which are answered with records of
their arguments, and the arrays are then built here from plain numeric bytes
(no numpy constructor ever sees the file's values). A missing key, an extra key or a wrong shape
stops with a message naming the tensor.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

__all__ = [
    "TRUNK",
    "AlexNet",
    "WeightsError",
    "load_bvlc_npy",
    "load_torchvision_pth",
    "local_response_norm",
    "preprocess",
    "set_weights",
    "torchvision_to_params",
    "bvlc_to_params",
]

_SPECS = {
    # channels, groups, conv padding, LRN
    "original": ((96, 256, 384, 384, 256), (1, 2, 1, 2, 2), (0, 2, 1, 1, 1), True),
    "torchvision": ((64, 192, 384, 256, 256), (1, 1, 1, 1, 1), (2, 2, 1, 1, 1), False),
}
_KERNELS = (11, 5, 3, 3, 3)
LAYERS = ("conv1", "conv2", "conv3", "conv4", "conv5", "fc6", "fc7", "fc8")

# Per-channel normalisation of inputs in [0, 1] for each weight convention (RGB order;
# a grayscale image replicated to three channels is the same in BGR).
NORMALISATION = {
    "torchvision": (np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])),
    "caffe": (np.array([123.68, 116.779, 103.939]) / 255.0, np.full(3, 1.0 / 255.0)),
}


class WeightsError(ValueError):
    """A weights file that does not fit the network: names the tensor and the fault."""


def local_response_norm(x: jax.Array, size: int = 5, alpha: float = 1e-4, beta: float = 0.75, k: float = 1.0):
    """Across-channel LRN (Caffe, torch): ``x / (k + alpha / size * sum_window x^2) ** beta``, NHWC."""
    sq = jnp.pad(x * x, [(0, 0)] * (x.ndim - 1) + [(size // 2, (size - 1) // 2)])
    window = sum(sq[..., i : i + x.shape[-1]] for i in range(size))
    return x / (k + (alpha / size) * window) ** beta


def _max_pool(x):
    """3 x 3 max pool, stride 2, no padding (NHWC): the maximum of nine strided slices, which XLA:CPU fuses
    into one loop (faster than its ``reduce_window``; equal values)."""
    h, w = (x.shape[1] - 3) // 2 + 1, (x.shape[2] - 3) // 2 + 1
    out = x[:, : 2 * h - 1 : 2, : 2 * w - 1 : 2]
    for i in range(3):
        for j in range(3):
            if i or j:
                out = jnp.maximum(out, x[:, i : i + 2 * h - 1 : 2, j : j + 2 * w - 1 : 2])
    return out


def grouped_conv(x: jax.Array, k: jax.Array, groups: int, padding) -> jax.Array:
    """A stride-1 NHWC/HWIO convolution with ``groups`` groups, as one convolution per group, concatenated (the
    same sums, and faster than ``feature_group_count`` on XLA:CPU: ``bench/bench_trunk_layers.py`` times both)."""
    c, o = x.shape[-1] // groups, k.shape[-1] // groups
    parts = [
        jax.lax.conv_general_dilated(
            x[..., i * c : (i + 1) * c],
            k[..., i * o : (i + 1) * o],
            (1, 1),
            padding,
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        for i in range(groups)
    ]
    return jnp.concatenate(parts, axis=-1)


def _conv(conv: nnx.Conv, x: jax.Array) -> jax.Array:
    """A stride-1 conv layer; a grouped one through :func:`grouped_conv`."""
    g = conv.feature_group_count
    if g == 1:
        return conv(x)
    dtype = jnp.result_type(x, conv.kernel[...])  # promote as nnx.Conv does
    return grouped_conv(x.astype(dtype), conv.kernel[...].astype(dtype), g, conv.padding) + conv.bias[...]


class AlexNet(nnx.Module):
    """AlexNet: ``features`` (the convolutional trunk, to pool5) and ``head`` (fc6-fc8)."""

    def __init__(
        self,
        variant: str = "original",
        num_classes: int = 1000,
        hidden: int = 4096,
        dropout: float = 0.5,
        *,
        rngs: nnx.Rngs,
    ):
        if variant not in _SPECS:
            raise ValueError(f"unknown AlexNet variant {variant!r}; choose one of {sorted(_SPECS)}")
        if num_classes < 1 or hidden < 1:
            raise ValueError(f"num_classes and hidden must be >= 1, got {num_classes} and {hidden}")
        channels, groups, pads, lrn = _SPECS[variant]
        self.variant, self.lrn = variant, lrn
        c_in = 3
        for i, (c, g, p, kern) in enumerate(zip(channels, groups, pads, _KERNELS, strict=True)):
            conv = nnx.Conv(
                c_in,
                c,
                (kern, kern),
                strides=4 if i == 0 else 1,
                padding=[(p, p), (p, p)],
                feature_group_count=g,
                rngs=rngs,
            )
            setattr(self, f"conv{i + 1}", conv)
            c_in = c
        self.fc6 = nnx.Linear(channels[-1] * 36, hidden, rngs=rngs)
        self.fc7 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.fc8 = nnx.Linear(hidden, num_classes, rngs=rngs)
        self.dropout = nnx.Dropout(dropout, rngs=rngs)

    def features(self, x: jax.Array) -> jax.Array:
        """``(N, 227, 227, 3)`` normalised images to pool5 ``(N, 6, 6, C)``."""
        return self._after_conv1(self.conv1(x))

    def features_gray(self, images, convention: str = "torchvision") -> jax.Array:
        """Grayscale ``(N, H, W)`` images (uint8, or float in [0, 1]) to pool5: the same numbers as
        ``features(preprocess(images, convention))`` (to float rounding), a third of conv1's work.

        A gray image replicated to three channels and normalised per channel, ``(x - m_c) / s_c``, meets conv1's
        kernel ``k_c`` as ``x * sum_c k_c / s_c - sum_c k_c m_c / s_c``: a one-channel convolution of ``x``
        minus a constant map. Where conv1 pads, the padding is zero *after* normalisation, so the constant is the
        convolution of an all-ones image with ``sum_c k_c m_c / s_c`` (smaller at the border), computed per
        call from the current kernel (differentiable, so end-to-end training uses this path too).
        """
        mean, std = _norm(convention)
        x = _unit(images)[..., None]
        k = self.conv1.kernel[...]
        gray = jnp.sum(k / std[:, None], axis=2, keepdims=True)  # HWIO kernel: the input channel is axis 2
        offset = jnp.sum(k * (mean / std)[:, None], axis=2, keepdims=True)
        pad = self.conv1.padding

        def conv(z, kern):
            return jax.lax.conv_general_dilated(z, kern, (4, 4), pad, dimension_numbers=("NHWC", "HWIO", "NHWC"))

        y = conv(x, gray) - conv(jnp.ones((1, *x.shape[1:]), x.dtype), offset) + self.conv1.bias[...]
        return self._after_conv1(y)

    def _after_conv1(self, x: jax.Array) -> jax.Array:
        relu = jax.nn.relu
        x = relu(x)
        if self.lrn:
            x = local_response_norm(x)
        x = _max_pool(x)
        x = relu(_conv(self.conv2, x))
        if self.lrn:
            x = local_response_norm(x)
        x = _max_pool(x)
        x = relu(_conv(self.conv3, x))
        x = relu(_conv(self.conv4, x))
        x = _max_pool(relu(_conv(self.conv5, x)))
        return x

    def head(self, pool5: jax.Array, return_hidden: bool = False):
        """pool5 ``(N, 6, 6, C)`` to logits; with ``return_hidden`` also the fc7 activations."""
        x = jnp.transpose(pool5, (0, 3, 1, 2)).reshape(pool5.shape[0], -1)  # channel-major, as torch
        relu = jax.nn.relu
        if self.variant == "original":
            x = self.dropout(relu(self.fc6(x)))
            h = self.dropout(relu(self.fc7(x)))
        else:
            x = relu(self.fc6(self.dropout(x)))
            h = relu(self.fc7(self.dropout(x)))
        logits = self.fc8(h)
        return (logits, h) if return_hidden else logits

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.head(self.features(x))


def preprocess(images, convention: str = "torchvision") -> jax.Array:
    """Grayscale ``(N, H, W)`` (uint8, or float in [0, 1]) to normalised ``(N, H, W, 3)`` float32."""
    mean, std = _norm(convention)
    x = _unit(images)
    if x.ndim == 3:
        x = jnp.repeat(x[..., None], 3, axis=-1)
    return (x - mean) / std


def _norm(convention: str) -> tuple[jax.Array, jax.Array]:
    if convention not in NORMALISATION:
        raise ValueError(f"unknown normalisation {convention!r}; choose one of {sorted(NORMALISATION)}")
    mean, std = NORMALISATION[convention]
    return jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32)


def _unit(images) -> jax.Array:
    x = jnp.asarray(images)
    return x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)


# --- weight import -------------------------------------------------------------------------


def _expected_shapes(model: AlexNet) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    return {name: (getattr(model, name).kernel.shape, getattr(model, name).bias.shape) for name in LAYERS}


TRUNK = LAYERS[:5]


def _check_names(found, required, known, source: str) -> None:
    """Stop on a required tensor that ``found`` lacks, or on one no layer takes."""
    missing = sorted(k for k in required if k not in found)
    extra = sorted(k for k in found if k not in known)
    if missing:
        raise WeightsError(f"{source}: missing tensor(s) {', '.join(missing)}")
    if extra:
        raise WeightsError(f"{source}: unexpected tensor(s) {', '.join(extra)}")


def set_weights(
    model: AlexNet,
    params: Mapping[str, tuple[np.ndarray, np.ndarray]],
    source: str = "weights",
    layers: tuple[str, ...] = LAYERS,
) -> None:
    """Copy ``{layer: (kernel, bias)}`` in Flax layout into ``model``, checking every name and shape.

    ``layers`` picks what to copy: ``alexnet.TRUNK`` takes only conv1..conv5,
    for a head of another width or number of labels.
    """
    shapes = _expected_shapes(model)
    want = {k: shapes[k] for k in layers}
    _check_names(params, want, shapes, source)
    for name, (k_shape, b_shape) in want.items():
        kernel, bias = params[name]
        for what, arr, shape in (("weight", kernel, k_shape), ("bias", bias, b_shape)):
            if tuple(np.shape(arr)) != tuple(shape):
                raise WeightsError(
                    f"{source}: tensor {name}.{what} has shape {tuple(np.shape(arr))}, the network needs {shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise WeightsError(f"{source}: tensor {name}.{what} holds NaN or infinite values")
    for name in want:
        layer = getattr(model, name)
        layer.kernel[...] = jnp.asarray(params[name][0], layer.kernel.dtype)
        layer.bias[...] = jnp.asarray(params[name][1], layer.bias.dtype)


_TORCHVISION_KEYS = {
    "conv1": "features.0",
    "conv2": "features.3",
    "conv3": "features.6",
    "conv4": "features.8",
    "conv5": "features.10",
    "fc6": "classifier.1",
    "fc7": "classifier.4",
    "fc8": "classifier.6",
}


def torchvision_to_params(state_dict: Mapping[str, np.ndarray], source: str = "state dict"):
    """torchvision ``alexnet`` state dict (OIHW kernels, (out, in) matrices) to Flax layout."""
    sd = {k: np.asarray(v) for k, v in state_dict.items()}
    want = {f"{v}.{w}" for v in _TORCHVISION_KEYS.values() for w in ("weight", "bias")}
    _check_names(sd, want, want, source)
    params = {}
    for name, key in _TORCHVISION_KEYS.items():
        w, b = sd[f"{key}.weight"], sd[f"{key}.bias"]
        if name.startswith("conv"):
            if w.ndim != 4:
                raise WeightsError(f"{source}: tensor {key}.weight has shape {w.shape}, expected a 4-D conv kernel")
            w = np.transpose(w, (2, 3, 1, 0))  # OIHW -> HWIO
        else:
            if w.ndim != 2:
                raise WeightsError(f"{source}: tensor {key}.weight has shape {w.shape}, expected a matrix")
            w = w.T
        params[name] = (w, b)
    return params


def bvlc_to_params(layers: Mapping[str, list], source: str = "bvlc_alexnet.npy"):
    """The ``bvlc_alexnet.npy`` dict (HWIO kernels, (in, out) matrices, fc6 rows in HWC order) to Flax layout."""
    _check_names(layers, LAYERS, LAYERS, source)
    params = {}
    for name in LAYERS:
        entry = layers[name]
        if len(entry) != 2:
            raise WeightsError(f"{source}: {name} must hold [weights, biases], got {len(entry)} arrays")
        for a in entry:
            if not (isinstance(a, np.ndarray) and a.dtype.kind in "fiu"):
                raise WeightsError(f"{source}: {name} must hold numeric arrays, got {type(a).__name__}")
        w, b = entry
        if name == "fc6":
            if w.ndim != 2 or w.shape[0] % 36:
                raise WeightsError(f"{source}: tensor fc6.weight has shape {w.shape}, expected (6*6*C, out)")
            c = w.shape[0] // 36
            w = w.reshape(6, 6, c, -1).transpose(2, 0, 1, 3).reshape(36 * c, -1)  # HWC rows -> CHW rows
        params[name] = (w, b)
    return params


def load_torchvision_pth(path: str | Path) -> dict[str, np.ndarray]:
    """Tensors of a torchvision ``.pth`` state dict, read by :func:`jaxpose.learn.pth.load_pth` (no code from the
    file runs, and PyTorch need not be installed)."""
    from jaxpose.learn.pth import PthError, load_pth

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file")
    try:
        return load_pth(path)
    except PthError as err:
        raise WeightsError(f"{path}: not a readable PyTorch weights file ({err})") from err


#: Most bytes one ``bvlc_alexnet.npy`` may hold in its arrays together (the real file holds 244 MB).
BVLC_MAX_BYTES = 4 << 30
#: The array element types a weights file may hold: numbers only.
_NUMERIC = {"f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8"}
#: How numpy names the element type of an array of Python objects (only the file's one outer 0-d array is one).
_OBJECT = ("O", "O4", "O8")


class _Stand:
    """What the file's pickle builds instead of numpy objects: the call's arguments and the ``BUILD`` state, kept
    as plain data. No numpy constructor, ``__setstate__`` or object array is ever reached with the file's values
    (numpy's ``dtype.__setstate__`` accepts any flags, and a dtype flagged as holding objects turns an array's
    bytes, which the file chose, into pointers: a segfault or worse)."""

    def __init__(self, kind: str, *args):
        self.kind, self.args, self.state = kind, args, None

    def __setstate__(self, state):
        self.state = state


class _StructuralUnpickler(pickle.Unpickler):
    """Admits the names numpy pickles an array with, each answered by a :class:`_Stand` recording the call."""

    _NAMES = {
        ("numpy.core.multiarray", "_reconstruct"): "array",
        ("numpy._core.multiarray", "_reconstruct"): "array",
        ("numpy", "ndarray"): "ndarray",
        ("numpy", "dtype"): "dtype",
        ("numpy.core.multiarray", "scalar"): "scalar",
        ("numpy._core.multiarray", "scalar"): "scalar",
    }

    def find_class(self, module, name):
        kind = self._NAMES.get((module, name))
        if kind is None:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        return lambda *args: _Stand(kind, *args)


def _numeric_dtype(stand, where: str) -> np.dtype:
    """The plain numeric dtype a pickled ``numpy.dtype`` stand-in describes, or :class:`ValueError`."""
    if not isinstance(stand, _Stand) or stand.kind != "dtype" or not stand.args:
        raise ValueError(f"{where}: the element type is not a numpy dtype")
    spec, state = stand.args[0], stand.state
    if not isinstance(spec, str) or spec not in _NUMERIC:
        raise ValueError(f"{where}: element type {spec!r} is not a number type")
    # numpy's state: (version, byte order, subarray, names, fields, item size, alignment, flags)
    if not (isinstance(state, tuple) and len(state) in (8, 9) and state[1] in ("<", ">", "|", "=")):
        raise ValueError(f"{where}: element type {spec!r} has an unreadable state")
    if state[2] is not None or state[3] is not None or state[4] is not None or state[7] != 0:
        raise ValueError(f"{where}: element type {spec!r} carries fields, a subarray or flags")
    return np.dtype(spec).newbyteorder(state[1] if state[1] != "|" else "=")


def _plain(obj, where: str, budget: list):
    """The file's pickled structure as dicts, lists and numeric arrays, built here from the recorded bytes."""
    if isinstance(obj, dict):
        return {key: _plain(value, f"{where}[{key!r}]", budget) for key, value in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(value, f"{where}[{i}]", budget) for i, value in enumerate(obj)]
    if isinstance(obj, str | bytes | int | float | bool) or obj is None:
        return obj
    if not isinstance(obj, _Stand) or obj.kind != "array" or not isinstance(obj.state, tuple):
        raise ValueError(f"{where}: not an array, list or dict")
    state = obj.state
    if len(state) != 5:
        raise ValueError(f"{where}: an array with an unreadable state")
    _, shape, dtype, fortran, data = state
    if not (isinstance(shape, tuple) and all(isinstance(n, int) and 0 <= n < 1 << 40 for n in shape)):
        raise ValueError(f"{where}: an array of shape {shape!r}")
    count = int(np.prod(shape, dtype=object))
    spec = dtype.args[0] if isinstance(dtype, _Stand) and dtype.kind == "dtype" and dtype.args else None
    if spec in _OBJECT:  # an array of Python objects: numpy pickles its items as a list (the file's outer 0-d array)
        if not (isinstance(data, list) and len(data) == count and shape == ()):
            raise ValueError(f"{where}: an object array other than the file's one outer item")
        return _plain(data[0], where, budget)
    dt = _numeric_dtype(dtype, where)
    if not isinstance(data, bytes) or len(data) != count * dt.itemsize:
        raise ValueError(f"{where}: {count} values of {dt} need {count * dt.itemsize} bytes, the file holds others")
    budget[0] -= len(data)
    if budget[0] < 0:
        raise ValueError(f"the arrays hold more than {BVLC_MAX_BYTES} bytes together")
    array = np.frombuffer(data, dt).reshape(shape, order="F" if fortran else "C")
    return np.ascontiguousarray(array.astype(dt.newbyteorder("="), copy=False))


def load_bvlc_npy(path: str | Path) -> dict[str, list[np.ndarray]]:
    """The ``bvlc_alexnet.npy`` dict, read structurally (no code from the file runs, and no numpy object is built
    from its values: only numeric arrays, lists and dicts come out, :data:`BVLC_MAX_BYTES` at most)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file")
    with open(path, "rb") as f:
        try:
            major, _ = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            _, _, dtype = read_header(f, max_header_size=1 << 20)
        except ValueError as err:
            raise WeightsError(f"{path}: not a .npy file ({err})") from err
        if dtype != np.dtype(object):
            raise WeightsError(f"{path}: expected a pickled dict of layers, found a {dtype} array")
        try:
            raw = _StructuralUnpickler(io.BytesIO(f.read()), encoding="latin1").load()
            obj = _plain(raw, "the layer dict", [BVLC_MAX_BYTES])
        except RecursionError:
            raise WeightsError(f"{path}: unreadable or unsafe contents (nested too deeply)") from None
        except Exception as err:  # a damaged pickle fails in many ways (opcodes, lengths, types): all are the file's
            raise WeightsError(f"{path}: unreadable or unsafe contents ({type(err).__name__}: {err})") from err
    if not isinstance(obj, dict):
        raise WeightsError(f"{path}: expected a dict of layer name to [weights, biases], found {type(obj).__name__}")
    return obj
