"""Where jaxpose keeps derived files (sphere points, datasets, feature caches)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def cache_dir(*parts: str) -> Path:
    """``$JAXPOSE_CACHE`` (default ``~/.cache/jaxpose``) joined with ``parts``, created."""
    root = Path(os.environ.get("JAXPOSE_CACHE", Path.home() / ".cache" / "jaxpose"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_npy_atomic(path: Path, array: np.ndarray) -> None:
    """Write ``array`` to ``path`` through a temporary file and a rename, so a
    reader never sees a half-written file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, array)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
