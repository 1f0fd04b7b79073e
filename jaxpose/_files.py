"""Files jaxpose writes: where derived files live, atomic writes, and dataclasses as JSON.

Every file jaxpose writes goes through :func:`atomic_write_bytes` or :func:`atomic_save_npy`: a temporary name
in the same folder (private to this process), ``fsync``, then a rename, so a reader never sees a half-written
file and ``kill -9`` at any moment leaves either the old file or the new one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import stat
from pathlib import Path

import numpy as np

__all__ = [
    "as_json",
    "atomic_save_npy",
    "atomic_write_bytes",
    "cache_dir",
    "cache_root",
    "check_disk",
    "check_memory",
    "checksum_holds",
    "inside",
    "hash_file",
    "json_bytes",
    "load_image",
    "require_regular",
    "read_json",
    "record_checksum",
    "remove_dead_temporaries",
    "sha256_file",
    "sha256_matches",
]


def cache_root() -> Path:
    """``$JAXPOSE_CACHE``, by default ``~/.cache/jaxpose`` (not created)."""
    return Path(os.environ.get("JAXPOSE_CACHE", Path.home() / ".cache" / "jaxpose"))


def cache_dir(*parts: str) -> Path:
    """:func:`cache_root` joined with ``parts``, created."""
    path = cache_root().joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def inside(folder: str | Path, name, *, what: str, error: type[Exception] = ValueError) -> Path:
    """``folder / name`` for a relative ``name`` read from a file (a manifest, a label file), refused with
    ``error`` naming ``what`` where it is not a plain string or would leave ``folder`` (absolute, ``..``, or a
    symbolic link that points out)."""
    folder = Path(folder)
    if not isinstance(name, str) or not name or "\x00" in name:
        raise error(f"{what}: {name!r} is not a file name")
    candidate = folder / name
    if Path(name).is_absolute() or not candidate.resolve().is_relative_to(folder.resolve()):
        raise error(f"{what}: {name!r} leaves {folder} (only names inside it are read)")
    require_regular(candidate, error=error, what=what)
    return candidate


#: Most pixels an image file jaxpose reads may decode to (a 12k x 12k texture); a small file that claims more is a
#: decompression bomb.
MAX_IMAGE_PIXELS = 12000 * 12000


def load_image(path: str | Path, *, error: type[Exception] = ValueError):
    """The image in ``path`` as a decoded PIL image, or ``error`` naming the file: missing, not a regular file,
    truncated, not an image, or claiming more than :data:`MAX_IMAGE_PIXELS` pixels (checked from its header,
    before anything is decoded)."""
    from PIL import Image

    path = Path(path)
    require_regular(path, error=error)
    try:
        with Image.open(path) as im:
            width, height = im.size
            if width * height > MAX_IMAGE_PIXELS:
                raise error(f"{path}: claims {width} x {height} pixels, more than the {MAX_IMAGE_PIXELS} read")
            im.load()
            return im.copy()
    except Image.DecompressionBombError as e:  # PIL's own limit, checked when the header is read
        raise error(f"{path}: claims more pixels than an image file is read with (a decompression bomb: {e})") from None
    except (OSError, ValueError, SyntaxError) as e:
        # PIL's UnidentifiedImageError and "image file is truncated" are OSErrors
        raise error(f"{path}: not a readable image ({e})") from None


def require_regular(path: str | Path, *, error: type[Exception] = ValueError, what: str = "") -> None:
    """Refuse ``path`` with ``error`` (naming ``what`` first, where given) where it exists and is not a regular file:
    reading a named pipe or a device blocks or never ends, so nothing jaxpose reads may be one. A missing (or
    unreadable) path passes: the reader's own error says so."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if stat.S_ISREG(mode):
        return
    kind = "not a plain file"
    for test, name in (
        (stat.S_ISFIFO, "a named pipe"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            kind = name
            break
    raise error(f"{what}: {path} is {kind}, not a regular file" if what else f"{path} is {kind}, not a regular file")


def read_json(path: str | Path, *, error: type[Exception] = ValueError):
    """The JSON document in ``path``; an unreadable file or invalid JSON is ``error`` naming the file (and the
    line and column of the fault)."""
    path = Path(path)
    require_regular(path, error=error)
    try:
        text = path.read_text()
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not valid JSON (not UTF-8 text)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON (line {e.lineno} column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise error(
            f"{path}: JSON nested too deeply to read (no file jaxpose reads nests more than a few levels)"
        ) from None
    except ValueError as e:  # an integer of more digits than Python converts (4300)
        raise error(f"{path}: not valid JSON ({e})") from None


def available_memory() -> int:
    """Bytes of memory available now (physical pages free or reclaimable), or a large number where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 1 << 62


def check_memory(nbytes: float, what: str) -> None:
    """Refuse a request whose estimated memory ``nbytes`` exceeds what is available, before any work."""
    have = available_memory()
    if nbytes > have:
        raise ValueError(f"{what} needs about {nbytes / 2**30:.1f} GiB of memory, {have / 2**30:.1f} GiB are available")


def check_disk(nbytes: float, folder: str | Path | None, what: str) -> None:
    """Refuse to write ``nbytes`` into ``folder`` (default: the cache) where its disk has less free space."""
    import shutil

    where = (Path(folder) if folder is not None else cache_root()).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if nbytes > free:
        raise ValueError(
            f"{what} need about {nbytes / 2**30:.1f} GiB on disk, {free / 2**30:.1f} GiB are free at {where}"
        )


def _host() -> str:
    """This machine's name as it appears in temporary file names (no "-", which separates the pid)."""
    return socket.gethostname().replace("-", "_") or "host"


def _temporary_name(path: Path) -> Path:
    """``.<name>.tmp-<host>-<pid>``: private to this process, and telling which process it belongs to."""
    return path.with_name(f".{path.name}.tmp-{_host()}-{os.getpid()}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_dead_temporaries(folder: Path) -> list[Path]:
    """Remove the temporary files of writers that are provably gone (this host, process no longer running);
    files of live writers and of other hosts (a shared disk) are left alone. Returns what was removed."""
    host, removed = _host(), []
    for tmp in Path(folder).glob(".*.tmp-*"):
        owner = tmp.name.rsplit(".tmp-", 1)[1]
        tmp_host, _, pid = owner.rpartition("-")
        if tmp_host == host and pid.isdigit() and not _alive(int(pid)):  # this process counts as alive
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def hash_file(h, path: Path):
    """Feed the bytes of ``path`` into the hash object ``h`` (in 1 MiB blocks); returns ``h``."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h


def sha256_file(path: Path) -> str:
    return hash_file(hashlib.sha256(), path).hexdigest()


_VERIFIED: set[tuple] = set()


def sha256_matches(path: Path, want: str) -> bool:
    """Whether ``path`` has the sha256 ``want``; a match is remembered for the process while the file keeps its
    size and modification time, so checking the same file again costs a ``stat``."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, want)
    if key in _VERIFIED:
        return True
    if sha256_file(path) != want:
        return False
    _VERIFIED.add(key)
    return True


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def record_checksum(path: Path) -> None:
    """Write ``<path>.sha256`` next to a finished cache file."""
    atomic_write_bytes(_sidecar(Path(path)), (sha256_file(Path(path)) + "\n").encode())


def checksum_holds(path: Path) -> bool:
    """Whether a cache file still has the bytes recorded in ``<path>.sha256`` (checked once per process for the
    same size and time). A file without its sidecar (deleted, or written before checksums were recorded) is not
    whole: nothing vouches for its bytes, so the caller computes the entry again."""
    sidecar = _sidecar(Path(path))
    try:
        want = sidecar.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return False
    return sha256_matches(path, want)


def _atomic(path: Path, write) -> None:
    path = Path(path)
    tmp = _temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename)."""
    _atomic(path, lambda f: f.write(data))


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    """``np.save`` (no pickles) to ``path`` atomically."""
    _atomic(path, lambda f: np.save(f, array, allow_pickle=False))


def json_bytes(obj) -> bytes:
    """``obj`` as indented, key-sorted JSON with a final newline: the same object gives the same bytes."""
    return (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()


def as_json(obj) -> dict:
    """A dataclass as the plain dict its JSON file reads back as (tuples become lists, at any depth)."""
    return json.loads(json.dumps(dataclasses.asdict(obj)))
