"""The .pth reader against hostile files: every offset, size and stride is checked before a view is made."""

import struct
import zipfile

import numpy as np
import pytest

from jaxpose.learn.pth import PthError, load_pth


def _int(v: int) -> bytes:
    if -(2**31) <= v < 2**31:
        return b"J" + struct.pack("<i", v)
    raw = v.to_bytes((v.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw  # LONG1


def _str(s: str) -> bytes:
    raw = s.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _tuple(items) -> bytes:
    return b"(" + b"".join(_int(i) for i in items) + b"t"


def _pth(path, tensors: dict, storage: bytes, storage_type="FloatStorage", numel=None, compression=zipfile.ZIP_STORED):
    """A zip-format .pth whose pickle is written opcode by opcode: ``tensors`` maps a name to its
    (offset, size, stride) into one storage of ``storage`` bytes."""
    numel = len(storage) // 4 if numel is None else numel
    body = b"\x80\x02" + _global("collections", "OrderedDict") + b")R"
    for name, (offset, size, stride) in tensors.items():
        persistent = b"(" + _str("storage") + _global("torch", storage_type) + _str("0") + _str("cpu") + _int(numel)
        persistent += b"tQ"
        args = b"(" + persistent + _int(offset) + _tuple(size) + _tuple(stride) + b"\x89"
        args += _global("collections", "OrderedDict") + b")R" + b"t"
        body += _str(name) + _global("torch._utils", "_rebuild_tensor_v2") + args + b"Rs"
    body += b"."
    with zipfile.ZipFile(path, "w", compression=compression) as z:
        z.writestr("archive/data.pkl", body)
        z.writestr("archive/data/0", storage)
    return path


def _reference(flat: np.ndarray, offset, size, stride):
    """The tensor by index arithmetic, or None where it does not lie inside the storage."""
    if offset < 0 or any(s < 0 for s in size) or any(s < 0 for s in stride) or len(size) != len(stride):
        return None
    if 0 in size:
        return np.zeros(size, flat.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
    if last >= len(flat):
        return None
    idx = np.indices(size).reshape(len(size), -1) if size else np.zeros((0, 1), int)
    pos = offset + (np.asarray(stride)[:, None] * idx).sum(0) if size else np.array([offset])
    return flat[pos].reshape(size)


def test_a_well_formed_file_reads_back(tmp_path):
    flat = np.arange(24, dtype=np.float32)
    path = _pth(tmp_path / "ok.pth", {"w": (2, (2, 3), (6, 2)), "s": (5, (), ())}, flat.tobytes())
    got = load_pth(path)
    np.testing.assert_array_equal(got["w"], _reference(flat, 2, (2, 3), (6, 2)))
    assert got["s"].shape == () and got["s"] == 5.0


@pytest.mark.parametrize(
    "offset,size,stride,what",
    [
        (0, (4, 4), (4, 1), "past the end"),  # 16 elements of 12
        (11, (2,), (1,), "past the end"),
        (-1, (2,), (1,), "offset"),
        (0, (2, 2), (-1, 1), "stride"),
        (0, (-2,), (1,), "size"),
        (0, (2,), (2**62,), "past the end"),
        (2**63, (1,), (1,), "offset"),
        (0, (2**40, 2**40), (0, 0), "too large"),  # stride-0 view: a memory bomb
        (0, (2, 2), (1,), "stride"),
        (12, (), (), "past the end"),
    ],
)
def test_out_of_bounds_views_are_refused_by_name(tmp_path, offset, size, stride, what):
    path = _pth(tmp_path / "bad.pth", {"layer.weight": (offset, size, stride)}, np.zeros(12, np.float32).tobytes())
    with pytest.raises(PthError, match=rf"{path}.*layer\.weight.*{what}"):
        load_pth(path)


def test_a_declared_count_beyond_the_bytes_is_refused(tmp_path):
    path = _pth(tmp_path / "short.pth", {"w": (0, (3,), (1,))}, np.zeros(2, np.float32).tobytes(), numel=3)
    with pytest.raises(PthError, match="declares 3 elements but holds 8 bytes"):
        load_pth(path)


def test_storage_bytes_that_are_not_whole_elements_are_refused(tmp_path):
    path = _pth(tmp_path / "odd.pth", {"w": (0, (1,), (1,))}, b"\x00" * 7)
    with pytest.raises(PthError, match="not a whole number"):
        load_pth(path)


def test_a_decompression_bomb_is_refused_before_it_is_inflated(tmp_path, monkeypatch):
    import jaxpose.learn.pth as pth

    monkeypatch.setattr(pth, "MAX_BYTES", 1 << 20)
    # 8 MiB of zeros deflate to a few kB
    path = _pth(tmp_path / "bomb.pth", {"w": (0, (1,), (1,))}, bytes(8 << 20), compression=zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 100_000
    with pytest.raises(PthError, match="larger than"):
        load_pth(path)


def test_fuzzed_offsets_sizes_and_strides_never_crash(tmp_path):
    """Random views into a 64-element storage: each either equals index arithmetic or is refused."""
    rng = np.random.default_rng(0)
    flat = rng.normal(size=64).astype(np.float32)
    accepted = 0
    for k in range(300):
        ndim = int(rng.integers(0, 4))
        size = tuple(int(x) for x in rng.integers(-2, 9, ndim))
        stride = tuple(int(x) for x in rng.choice([-3, 0, 1, 2, 7, 40, 2**40], ndim))
        if rng.random() < 0.1:
            stride = stride[:-1]
        offset = int(rng.choice([0, 3, 63, 64, -5, 2**50]))
        path = _pth(tmp_path / f"f{k}.pth", {"t": (offset, size, stride)}, flat.tobytes())
        want = _reference(flat, offset, size, stride)
        if want is None:
            with pytest.raises(PthError):
                load_pth(path)
        else:
            np.testing.assert_array_equal(load_pth(path)["t"], want)
            accepted += 1
    assert 30 < accepted < 270  # both kinds were exercised


def test_legacy_files_with_a_huge_or_truncated_count_are_refused(tmp_path):
    """The legacy format gives each storage's element count in the file: it is checked against the bytes left
    before anything is read or allocated."""
    torch = pytest.importorskip("torch")
    path = tmp_path / "legacy.pth"
    torch.save({"w": torch.arange(6, dtype=torch.float32)}, path, _use_new_zipfile_serialization=False)
    np.testing.assert_array_equal(load_pth(path)["w"], np.arange(6, dtype=np.float32))
    raw = path.read_bytes()
    where = raw.rindex(struct.pack("<q", 6))  # the count just before the storage's 24 bytes
    huge = raw[:where] + struct.pack("<q", 2**60) + raw[where + 8 :]
    (tmp_path / "huge.pth").write_bytes(huge)
    with pytest.raises(PthError, match="declares 1152921504606846976 elements, more than the file holds"):
        load_pth(tmp_path / "huge.pth")
    (tmp_path / "cut.pth").write_bytes(raw[: where + 8 + 10])
    with pytest.raises(PthError, match="more than the file holds|truncated"):
        load_pth(tmp_path / "cut.pth")


def test_a_file_whose_name_carries_its_checksum_is_checked(tmp_path):
    """torch.hub's convention (``alexnet-owt-7be5be79.pth``): the bytes must start the sha256 the name gives."""
    import hashlib

    flat = np.arange(8, dtype=np.float32)
    plain = _pth(tmp_path / "w.pth", {"w": (0, (8,), (1,))}, flat.tobytes())
    digest = hashlib.sha256(plain.read_bytes()).hexdigest()
    named = tmp_path / f"weights-{digest[:8]}.pth"
    named.write_bytes(plain.read_bytes())
    np.testing.assert_array_equal(load_pth(named)["w"], flat)
    data = bytearray(named.read_bytes())
    data[-40] ^= 0x01
    named.write_bytes(bytes(data))
    with pytest.raises(PthError, match=rf"does not start with {digest[:8]}"):
        load_pth(named)


def _forged(path, storage_pickle: bytes, size=(4,), stride=(1,)):
    """A zip-format .pth whose one tensor's storage is ``storage_pickle`` (pickle opcodes) instead of a storage the
    reader loaded: what a forger writes to pick the bytes and the dtype."""
    args = b"(" + storage_pickle + _int(0) + _tuple(size) + _tuple(stride) + b"\x89"
    args += _global("collections", "OrderedDict") + b")R" + b"t"
    body = b"\x80\x02" + _global("collections", "OrderedDict") + b")R"
    body += _str("w") + _global("torch._utils", "_rebuild_tensor_v2") + args + b"Rs."
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", body)
    return path


@pytest.mark.parametrize("dtype", ["U0", "V0", "S4", "M8[s]", "m8", "O", "float32", "nonsense"])
def test_a_storage_the_reader_did_not_load_is_refused_whatever_its_dtype(tmp_path, dtype):
    """Item-size-0, string, datetime, object and made-up dtypes, and even a numeric one, built by the pickle
    itself: each is a PthError naming the file and the tensor, never a ZeroDivisionError or a TypeError."""
    forged = b"(" + b"C" + bytes([16]) + b"\x00" * 16 + _str(dtype) + b"l"  # a list [16 bytes, dtype]
    path = _forged(tmp_path / f"forged-{dtype.replace('[', '').replace(']', '')}.pth", forged)
    with pytest.raises(PthError, match=r"tensor w: its storage is not one of the file's numeric tensor storages"):
        load_pth(path)


def test_stride_zero_cannot_expand_a_small_file_past_the_cap_of_the_whole_file(tmp_path):
    """Twelve tensors, each of a GiB through stride 0 over one 4-byte float: each under the per-tensor cap, together
    over it, refused before any is allocated."""
    from jaxpose.learn.pth import MAX_BYTES

    n = (1 << 30) // 4  # float32 elements in one GiB
    tensors = {f"t{i}": (0, (n,), (0,)) for i in range(12)}
    path = _pth(tmp_path / "bomb.pth", tensors, np.zeros(1, np.float32).tobytes())
    assert path.stat().st_size < 4096 and 12 * n * 4 > MAX_BYTES
    together = r"tensor t\d+: too large: the file's tensors up to it hold more than .* bytes together"
    with pytest.raises(PthError, match=together):
        load_pth(path)
    few = _pth(tmp_path / "few.pth", {"a": (0, (3,), (0,)), "b": (0, (2, 2), (0, 0))}, np.ones(1, np.float32).tobytes())
    out = load_pth(few)
    assert out["a"].tolist() == [1.0, 1.0, 1.0] and out["b"].tolist() == [[1.0, 1.0], [1.0, 1.0]]
