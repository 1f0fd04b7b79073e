"""Read a PyTorch ``.pth`` state dict (zip or legacy format) into numpy arrays without PyTorch and without running
its code, and without trusting any number in it.

The pickle inside a ``.pth`` names a few torch callables to rebuild tensors; a restricted unpickler maps exactly
those to numpy and refuses any other global, so a malicious file cannot execute code (as
``torch.load(weights_only=True)`` guarantees, but without needing torch installed). Every tensor's offset, size and
stride are then checked against the bytes its storage really holds before a view is made (no negative, overflowing
or past-the-end index can reach memory outside the file's data), a storage or tensor larger than
:data:`MAX_BYTES` is refused before it is read or allocated, and any malformed content is a :class:`PthError`
naming the file (and the tensor).
"""

from __future__ import annotations

import collections
import math
import pickle
import re
import zipfile
from pathlib import Path

import numpy as np

from jaxpose._files import sha256_file

__all__ = ["MAX_BYTES", "PthError", "load_pth"]

#: The most bytes one storage, or all the tensors of a weights file together, may hold (AlexNet's are 244 MB).
MAX_BYTES = 4 << 30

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
_NUMERIC = frozenset(_DTYPES.values())


class PthError(ValueError):
    """A .pth file that is not a plain, well-formed state dict of tensors; the message names the file."""


class _Storage:
    def __init__(self, dtype):
        self.dtype = dtype


class _Holder:
    """A storage's bytes (None until the legacy format's tail fills them) and its dtype, one of :data:`_DTYPES`'
    numeric types. Only the reader's own ``persistent_load`` makes one: a pickle cannot build it, so a tensor whose
    storage is anything else (a tuple of made-up bytes and a string or datetime dtype) is refused."""

    __slots__ = ("data", "dtype")

    def __init__(self, dtype):
        self.data, self.dtype = None, dtype


class _Tensor:
    """A tensor as the pickle describes it: a storage (a :class:`_Holder`, once checked), an offset, a size and
    a stride, all in elements and none trusted yet."""

    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    return _Tensor(storage, offset, size, stride)


def _ints(value, what: str, where: str) -> tuple[int, ...]:
    if not isinstance(value, tuple | list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise PthError(f"{where}: {what} must be a tuple of integers, got {value!r}")
    return tuple(value)


def _materialize(t: _Tensor, where: str) -> np.ndarray:
    """The checked tensor as an owned, contiguous array."""
    if not isinstance(t.storage, _Holder) or t.storage.dtype not in _NUMERIC:
        raise PthError(f"{where}: its storage is not one of the file's numeric tensor storages")
    data, dtype = t.storage.data, np.dtype(t.storage.dtype)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise PthError(f"{where}: its storage has no data")
    if len(data) % dtype.itemsize:
        raise PthError(f"{where}: its storage of {len(data)} bytes is not a whole number of {dtype} elements")
    count = len(data) // dtype.itemsize
    offset = t.offset
    if not isinstance(offset, int) or isinstance(offset, bool):
        raise PthError(f"{where}: offset must be an integer, got {offset!r}")
    size, stride = _ints(t.size, "size", where), _ints(t.stride, "stride", where)
    if len(size) != len(stride):
        raise PthError(f"{where}: size {size} and stride {stride} differ in length")
    if offset < 0:
        raise PthError(f"{where}: negative offset {offset}")
    if any(n < 0 for n in size):
        raise PthError(f"{where}: negative size {size}")
    if any(s < 0 for s in stride):
        raise PthError(f"{where}: negative stride {stride}")
    elements = math.prod(size)
    if elements * dtype.itemsize > MAX_BYTES:
        raise PthError(f"{where}: {elements} elements of {dtype} is too large (more than {MAX_BYTES} bytes)")
    if elements == 0:
        return np.zeros(size, dtype)
    if offset >= count:
        raise PthError(f"{where}: offset {offset} is past the end of its storage ({count} elements)")
    last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
    if last >= count:
        raise PthError(
            f"{where}: size {size} and stride {stride} from offset {offset} read element {last}, past "
            f"the end of its storage ({count} elements)"
        )
    flat = np.frombuffer(data, dtype=dtype)[offset:]  # every index below is now inside it
    view = np.lib.stride_tricks.as_strided(flat, shape=size, strides=tuple(s * dtype.itemsize for s in stride))
    return np.array(view)


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, archive: zipfile.ZipFile | None, prefix: str, path):
        super().__init__(file)
        self._archive, self._prefix, self._path = archive, prefix, path
        self.storages: dict[str, list] = {}

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch" and name in _DTYPES:
            return _Storage(_DTYPES[name])
        raise PthError(f"{self._path}: refuses to load {module}.{name} (not a plain tensor state dict)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage" and isinstance(pid[1], _Storage)):
            raise PthError(f"{self._path}: unexpected persistent id {pid!r}")
        storage, key = pid[1], str(pid[2])
        if key in self.storages:
            return self.storages[key]
        holder = _Holder(storage.dtype)
        if self._archive is not None:
            name = f"{self._prefix}/data/{key}"
            try:
                info = self._archive.getinfo(name)
            except KeyError:
                raise PthError(f"{self._path}: storage {key} is missing ({name})") from None
            if info.file_size > MAX_BYTES:
                raise PthError(f"{self._path}: storage {key} holds {info.file_size} bytes, larger than {MAX_BYTES}")
            holder.data = data = self._archive.read(name)
            item = np.dtype(storage.dtype).itemsize
            if len(data) % item:
                raise PthError(f"{self._path}: storage {key} of {len(data)} bytes is not a whole number of elements")
            numel = pid[4] if len(pid) >= 5 else None
            if isinstance(numel, int) and numel * item != len(data):
                raise PthError(f"{self._path}: storage {key} declares {numel} elements but holds {len(data)} bytes")
        self.storages[key] = holder
        return holder


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


def _load_legacy(path: Path):
    """torch < 1.6 files: magic, protocol, system info, the pickle, its storage keys, then each storage's bytes."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        try:
            magic = _Unpickler(f, None, "", path).load()
        except Exception:  # noqa: BLE001 - any failure here means "not a .pth"
            magic = None
        if magic != _LEGACY_MAGIC:
            raise PthError(f"{path}: neither a zip-format nor a legacy PyTorch file")
        _Unpickler(f, None, "", path).load()  # protocol version
        _Unpickler(f, None, "", path).load()  # system info
        main = _Unpickler(f, None, "", path)
        obj = main.load()
        keys = _Unpickler(f, None, "", path).load()
        if not isinstance(keys, list | tuple):
            raise PthError(f"{path}: its storage keys are not a list")
        for key in keys:
            holder = main.storages.get(str(key))
            if holder is None:
                raise PthError(f"{path}: storage {key} is listed but no tensor uses it")
            head = f.read(8)
            if len(head) != 8:
                raise PthError(f"{path}: truncated (no byte count for storage {key})")
            count = int(np.frombuffer(head, "<i8")[0])
            nbytes = count * np.dtype(holder.dtype).itemsize
            if count < 0 or nbytes > min(MAX_BYTES, size - f.tell()):
                raise PthError(f"{path}: storage {key} declares {count} elements, more than the file holds")
            data = f.read(nbytes)
            if len(data) != nbytes:
                raise PthError(f"{path}: truncated (storage {key} has {len(data)} of {nbytes} bytes)")
            holder.data = data
    return obj


def _read(path: Path):
    if not zipfile.is_zipfile(path):
        return _load_legacy(path)
    with zipfile.ZipFile(path) as archive:
        pkl = [n for n in archive.namelist() if n.endswith("/data.pkl")]
        if len(pkl) != 1:
            raise PthError(f"{path}: no data.pkl inside: not a PyTorch checkpoint")
        prefix = pkl[0][: -len("/data.pkl")]
        with archive.open(pkl[0]) as f:
            return _Unpickler(f, archive, prefix, path).load()


#: torch.hub's naming convention: ``<name>-<first hex digits of the file's sha256>.<ext>``.
_HASH_IN_NAME = re.compile(r"-([0-9a-f]{8,64})\.[^.]+$")


def _check_name_hash(path: Path) -> None:
    """Where the file name carries its checksum (torchvision's ``alexnet-owt-7be5be79.pth``, the packaged
    EfficientNet), the bytes must have it: a damaged or altered download is refused."""
    match = _HASH_IN_NAME.search(path.name)
    if match is None:
        return
    digest = sha256_file(path)
    if not digest.startswith(match.group(1)):
        raise PthError(f"{path}: its sha256 {digest[:16]}... does not start with {match.group(1)} (its name's)")


def load_pth(path: str | Path) -> dict[str, np.ndarray]:
    """The tensors of a ``.pth`` state dict as numpy arrays (``num_batches_tracked`` counters included)."""
    path = Path(path)
    if not path.is_file():
        raise PthError(f"{path}: no such file")
    _check_name_hash(path)
    try:
        obj = _read(path)
    except PthError:
        raise
    except (
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        EOFError,
        TypeError,
        ValueError,
        IndexError,
        KeyError,
        AttributeError,
        OverflowError,
        MemoryError,
        RecursionError,
        ZeroDivisionError,
    ) as e:
        raise PthError(f"{path}: not a readable PyTorch file ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or not all(isinstance(v, _Tensor) for v in obj.values()):
        raise PthError(f"{path}: not a state dict of tensors")
    total = 0  # a stride of 0 lets a small storage describe a huge tensor: the file as a whole is capped too
    for k, v in obj.items():
        where = f"{path}: tensor {k}"
        size = _ints(v.size, "size", where)
        item = np.dtype(v.storage.dtype).itemsize if isinstance(v.storage, _Holder) else 0
        total += math.prod(max(n, 0) for n in size) * item
        if total > MAX_BYTES:
            raise PthError(f"{where}: too large: the file's tensors up to it hold more than {MAX_BYTES} bytes together")
    return {str(k): _materialize(v, f"{path}: tensor {k}") for k, v in obj.items()}
