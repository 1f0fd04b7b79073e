"""Read a PyTorch ``.pth`` state dict (zip format) into numpy arrays without PyTorch and without running its code.

The pickle inside a ``.pth`` names a few torch callables to rebuild tensors; a restricted unpickler maps exactly
those to numpy and refuses any other global, so a malicious file cannot execute code (as
``torch.load(weights_only=True)`` guarantees, but without needing torch installed).
"""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["load_pth", "PthError"]

_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class PthError(ValueError):
    """A .pth file that is not a plain state dict of tensors."""


class _Storage:
    def __init__(self, dtype):
        self.dtype = dtype


class _Deferred:
    """A tensor of the legacy format, whose storage bytes follow the pickle in the file."""

    def __init__(self, storage, args):
        self.storage, self.args = storage, args

    def materialize(self):
        return _rebuild_tensor_v2((self.storage[0], self.storage[1]), *self.args)


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    if isinstance(storage, list) and storage[0] is None:  # legacy: bytes not read yet
        return _Deferred(storage, (offset, size, stride))
    data, dtype = storage
    item = np.dtype(dtype).itemsize
    if not size:
        return np.array(np.frombuffer(data, dtype=dtype, count=1, offset=offset * item)[0])
    flat = np.frombuffer(data, dtype=dtype, offset=offset * item)
    view = np.lib.stride_tricks.as_strided(flat, shape=tuple(size), strides=tuple(s * item for s in stride))
    return np.array(view)  # own the memory, contiguous


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, archive: zipfile.ZipFile, prefix: str, path):
        super().__init__(file)
        self._archive, self._prefix, self._path = archive, prefix, path

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch" and name in _DTYPES:
            return _Storage(_DTYPES[name])
        raise PthError(f"{self._path}: refuses to load {module}.{name} (not a plain tensor state dict)")

    def persistent_load(self, pid):
        kind, storage, key = pid[0], pid[1], pid[2]
        if kind != "storage" or not isinstance(storage, _Storage):
            raise PthError(f"{self._path}: unexpected persistent id {pid!r}")
        if self._archive is None:  # legacy format: remember the storage, fill it once its bytes are read
            return self._legacy.setdefault(str(key), [None, storage.dtype])
        return self._archive.read(f"{self._prefix}/data/{key}"), storage.dtype


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


def _load_legacy(path: Path):
    """torch < 1.6 files: magic, protocol, system info, the pickle, its storage keys, then each storage's bytes."""
    with open(path, "rb") as f:
        head = _Unpickler(f, None, "", path)
        try:
            magic = head.load()
        except Exception:  # noqa: BLE001 - any failure here means "not a .pth"
            magic = None
        if magic != _LEGACY_MAGIC:
            raise PthError(f"{path}: neither a zip-format nor a legacy PyTorch file")
        _Unpickler(f, None, "", path).load()  # protocol version
        _Unpickler(f, None, "", path).load()  # system info
        main = _Unpickler(f, None, "", path)
        main._legacy = {}
        obj = main.load()
        keys = _Unpickler(f, None, "", path).load()
        for key in keys:
            holder = main._legacy[str(key)]
            count = int(np.frombuffer(f.read(8), "<i8")[0])
            nbytes = count * np.dtype(holder[1]).itemsize
            data = f.read(nbytes)
            if len(data) != nbytes:
                raise PthError(f"{path}: truncated (storage {key} has {len(data)} of {nbytes} bytes)")
            holder[0] = data
    return {k: v.materialize() if isinstance(v, _Deferred) else v for k, v in obj.items()}


def load_pth(path: str | Path) -> dict[str, np.ndarray]:
    """The tensors of a ``.pth`` state dict as numpy arrays (``num_batches_tracked`` counters included)."""
    path = Path(path)
    if not path.is_file():
        raise PthError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        obj = _load_legacy(path)
        if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
            raise PthError(f"{path}: not a state dict of tensors")
        return obj
    archive = zipfile.ZipFile(path)
    with archive:
        pkl = [n for n in archive.namelist() if n.endswith("/data.pkl")]
        if len(pkl) != 1:
            raise PthError(f"{path}: no data.pkl inside: not a PyTorch checkpoint")
        prefix = pkl[0][: -len("/data.pkl")]
        with archive.open(pkl[0]) as f:
            obj = _Unpickler(f, archive, prefix, path).load()
    if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
        raise PthError(f"{path}: not a state dict of tensors")
    return dict(obj)
