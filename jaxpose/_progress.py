"""One progress bar for every long job: tqdm, switched off by ``enabled=False`` (it then costs nothing)."""

from __future__ import annotations


def progress_bar(enabled: bool = True, **kwargs):
    """A ``tqdm`` bar (``total``, ``desc``, ``unit``, ...) that does nothing when ``enabled`` is false."""
    from tqdm.auto import tqdm

    return tqdm(disable=not enabled, **kwargs)
