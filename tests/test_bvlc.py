"""The bvlc_alexnet.npy reader against numpy's own pickles and hand-made hostile ones (no PyTorch needed)."""

import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxpose.learn import alexnet


class _Reduced:
    """Pickles as the call ``fn(*args)`` with ``state`` given to BUILD (how numpy pickles its arrays and dtypes)."""

    def __init__(self, fn, args, state):
        self.fn, self.args, self.state = fn, args, state

    def __reduce__(self):
        return (self.fn, self.args, self.state)


def _hostile_npy(path, layers):
    """An object ``.npy`` whose pickle holds ``layers`` as given (hand-built stand-ins for numpy's own pickles)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(layers, f, protocol=3)


def _dtype(spec, flags=0, fields=None):
    return _Reduced(np.dtype, (spec, False, True), (3, "<", None, fields, None, -1, -1, flags))


def _array(shape, dtype, data):
    from numpy._core.multiarray import _reconstruct

    return _Reduced(_reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dtype, False, data))


def test_bvlc_reader_builds_the_same_arrays_as_numpy_from_a_genuine_dump(tmp_path):
    """numpy's own pickle of a layer dict (np.save) reads back equal, in C and Fortran order and either byte
    order, through the structural reader."""
    rng = np.random.default_rng(0)
    layers = {
        "a": [rng.normal(size=(3, 2, 4)).astype(np.float32), rng.normal(size=4).astype(">f8")],
        "b": [np.asfortranarray(rng.normal(size=(5, 3)).astype(np.float32)), np.arange(3, dtype=np.int16)],
    }
    arr = np.empty((), dtype=object)
    arr[()] = layers
    np.save(tmp_path / "w.npy", arr, allow_pickle=True)
    got = alexnet.load_bvlc_npy(tmp_path / "w.npy")
    for name, pair in layers.items():
        for want, have in zip(pair, got[name], strict=True):
            assert have.dtype == want.dtype.newbyteorder("=") and np.array_equal(have, want)


@pytest.mark.parametrize(
    "case",
    [
        "object-flags",  # the segfault: a float dtype flagged as holding objects, over bytes the file chose
        "object-items",  # an object array of raw items inside a layer
        "record-fields",
        "string-dtype",
        "short-data",
        "negative-shape",
        "scalar",
    ],
)
def test_bvlc_reader_refuses_hostile_arrays_without_building_them(tmp_path, case):
    """Each hand-made hostile pickle is a WeightsError naming the file (the first one crashed the process with
    exit 139 through the old restricted unpickler, so it is never loaded the old way here)."""
    from numpy._core.multiarray import scalar

    good = _array((2,), _dtype("f4"), b"\0" * 8)
    hostile = {
        "object-flags": _array((2,), _dtype("f8", flags=63), b"\x41" * 16),
        "object-items": _array((2,), _dtype("O"), [b"\x41" * 8, 3]),
        "record-fields": _array((2,), _dtype("V8", fields={"x": ("f4", 0)}), b"\0" * 16),
        "string-dtype": _array((2,), _dtype("U2"), b"\0" * 16),
        "short-data": _array((4,), _dtype("f4"), b"\0" * 8),
        "negative-shape": _array((-2,), _dtype("f4"), b""),
        "scalar": _Reduced(scalar, (_dtype("f4"), b"\0" * 4), None),
    }[case]
    path = tmp_path / "hostile.npy"
    _hostile_npy(path, {"conv1": [hostile, good]})
    with pytest.raises(alexnet.WeightsError, match=r"hostile\.npy: unreadable or unsafe"):
        alexnet.load_bvlc_npy(path)


def test_bvlc_reader_fuzzed_files_give_weights_errors_only(tmp_path):
    """Bytes of a genuine dump flipped, cut or repeated at random: every outcome is a dict of numeric arrays or a
    WeightsError, never a crash or another exception (run in a process of its own, so a crash shows as one)."""
    script = tmp_path / "fuzz.py"
    script.write_text(
        textwrap.dedent(
            """
            import sys
            import numpy as np
            from jaxpose.learn import alexnet

            rng = np.random.default_rng(int(sys.argv[1]))
            arr = np.empty((), dtype=object)
            arr[()] = {"conv1": [np.ones((2, 3), np.float32), np.zeros(3, np.float64)], "fc8": [np.arange(4.0)]}
            path = sys.argv[2] + "/w.npy"
            np.save(path, arr, allow_pickle=True)
            genuine = open(path, "rb").read()
            outcomes = {"ok": 0, "refused": 0}
            for i in range(400):
                data = bytearray(genuine)
                for _ in range(rng.integers(1, 4)):
                    j = int(rng.integers(128, len(data)))
                    choice = rng.integers(3)
                    if choice == 0:
                        data[j] = int(rng.integers(256))
                    elif choice == 1:
                        data = data[:j]
                    else:
                        data[j:j] = data[j - 8 : j]
                open(path, "wb").write(bytes(data))
                try:
                    got = alexnet.load_bvlc_npy(path)
                except alexnet.WeightsError:
                    outcomes["refused"] += 1
                    continue
                stack = [got]
                while stack:
                    x = stack.pop()
                    if isinstance(x, dict):
                        stack.extend(x.values())
                    elif isinstance(x, list):
                        stack.extend(x)
                    else:
                        assert not isinstance(x, np.ndarray) or x.dtype.kind in "fiu", x.dtype
                outcomes["ok"] += 1
            print(outcomes)
            """
        )
    )
    out = subprocess.run([sys.executable, str(script), "7", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "refused" in out.stdout
