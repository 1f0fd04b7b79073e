"""The format of a refined folder's ``records.jsonl``: one JSON object per image, every field always present.

Format 2 (:data:`RECORD_FORMAT`) is the only one the library reads. A record holds :data:`FIELDS`, ``"format": 2``
and ``"unrecorded"``: the fields its writer did not record, whose values are then ``null`` (only records migrated
from format 1 have any; a record written now has none). Format 1 is what jaxpose wrote before records had a
version: its keys grew one release at a time (the refined pose first; then the score's parts and the fallbacks;
the classifier's view; the target's centroid; the starts), and a reader had to guess from a missing key what the
writer had done. :func:`migrate_records` (``jaxpose migrate-records FOLDER``) rewrites such a file once: what
can be derived is filled in (a record without a view predates the centred view, so the classifier saw the image
as it is), the rest is ``null`` and named in ``unrecorded``.

=================  =========================================================================================
field              holds
=================  =========================================================================================
``id``             the image's id in the dataset
``q``, ``t``       the refined pose (wxyz; m), NaN where there is no answer
``score`` ...      ``score``, ``converged``, ``reason``, ``best`` and the score's parts ``iou``, ``ncc``,
                   ``chamfer``, ``inliers`` (:meth:`jaxpose.refine.Refinement.as_record`)
``tried``          the fallbacks that ran, in order; ``source`` where the answer came from
``view`` ...       how the classifier's view was made: ``view`` (``"as-is"`` or one of
                   :data:`jaxpose.refine.VIEWS`), ``view_shift``, ``view_turn``, ``view_zoom``
``centroid``       the target's image centroid (u, v) the starts were turned onto (null: no target seen)
``start_*``        the starts it was refined from: ``start_attitudes`` (top-k attitude ids), ``start_ranges``
``seconds``        the refinement's time
=================  =========================================================================================
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxpose._files import atomic_write_bytes

__all__ = [
    "FIELDS",
    "RECORD_FORMAT",
    "RecordFormatError",
    "fault",
    "migrate_records",
    "read_records",
    "upgrade",
]

RECORD_FORMAT = 2
RESULT_FIELDS = ("q", "t", "score", "converged", "reason", "best", "iou", "ncc", "chamfer", "inliers", "tried")
FIELDS = ("id", *RESULT_FIELDS, "source", "view", "view_shift", "view_turn", "view_zoom", "centroid", "seconds")
FIELDS += ("start_attitudes", "start_ranges")
#: Format 1's fields that a writer may not have recorded (each came in a later release than the pose).
_LATER = ("iou", "ncc", "chamfer", "inliers", "tried", "source", "centroid", "start_attitudes", "start_ranges")


class RecordFormatError(ValueError):
    """A records file holds a record of another format, or one that lacks a field of its own."""


def read_records(path: Path) -> dict[int, dict]:
    """Records already written, by id (a torn line, from an interruption, is dropped and redone). A record of
    another format is refused, naming the file, the line and the command that migrates it."""
    path = Path(path)
    done = {}
    if not path.exists():
        return done
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
            image = int(rec["id"])
        except (ValueError, KeyError, TypeError, RecursionError):
            continue
        if rec.get("format") != RECORD_FORMAT:
            raise RecordFormatError(
                f"{path}, line {number}: a record of format {rec.get('format', 1)}, not {RECORD_FORMAT}; "
                f"`jaxpose migrate-records {path.parent}` rewrites the file in the current format"
            )
        missing = [name for name in (*FIELDS, "unrecorded") if name not in rec]
        if missing:
            raise RecordFormatError(f"{path}, line {number}: a format-{RECORD_FORMAT} record without {missing}")
        done[image] = rec
    return done


def fault(rec: dict) -> str | None:
    """What makes a format-2 record unusable as a result, or None: a pose that is neither 4 + 3 finite numbers with
    a unit quaternion (within 1e-6) nor all NaN (no answer), a score outside 0..1, a flag that is not a boolean."""
    q, t = rec.get("q"), rec.get("t")
    try:
        qa, ta = np.asarray(q, np.float64), np.asarray(t, np.float64)
    except (TypeError, ValueError):
        return f"its pose is not numbers (q {q!r:.60}, t {t!r:.60})"
    if qa.shape != (4,) or ta.shape != (3,):
        return f"its pose has shapes {qa.shape} and {ta.shape}, not (4,) and (3,)"
    none = np.all(np.isnan(qa)) and np.all(np.isnan(ta))
    if not none:
        if not (np.all(np.isfinite(qa)) and np.all(np.isfinite(ta))):
            return "its pose is partly NaN or infinite"
        if abs(float(np.linalg.norm(qa)) - 1.0) > 1e-6:
            return f"its quaternion has norm {float(np.linalg.norm(qa)):.6g}, not 1"
    score = rec.get("score")
    if not (isinstance(score, int | float) and not isinstance(score, bool) and 0.0 <= score <= 1.0):
        return f"its score {score!r} is not in 0..1"
    if not isinstance(rec.get("converged"), bool):
        return f"its converged flag {rec.get('converged')!r} is not true or false"
    return None


def upgrade(rec: dict) -> dict:
    """A format-1 record in format 2 (a format-2 record as it is): the view derived where the record allows it
    (no ``view_shift``: it predates the centred view, the image as it is; a shift without ``view``: the shifted
    view, which had no turn or zoom), every field it lacks ``null`` and named in ``unrecorded``."""
    if rec.get("format") == RECORD_FORMAT:
        return rec
    out = dict(rec)
    out.setdefault("view", "shift" if isinstance(rec.get("view_shift"), list) else "as-is")
    out.setdefault("view_shift", None)
    out.setdefault("view_turn", None)
    out.setdefault("view_zoom", 1.0)
    missing = [name for name in _LATER if name not in rec]
    for name in missing:
        out[name] = None
    lost = [name for name in FIELDS if name not in out]
    if lost:
        raise RecordFormatError(f"a format-1 record (id {rec.get('id')!r}) without {lost}: not a refinement record")
    out["format"], out["unrecorded"] = RECORD_FORMAT, missing
    return {name: out[name] for name in (*FIELDS, "format", "unrecorded")}


def migrate_records(folder: Path) -> dict:
    """Rewrite ``folder/records.jsonl`` (and ``records.replaced.jsonl``) in format 2, in place and atomically;
    lines that are not records (a torn last line) are kept as they are. Returns the counts of records upgraded
    and already current. Running it again changes nothing."""
    from jaxpose.pipeline.refined import RECORDS, REPLACED

    counts = {"upgraded": 0, "current": 0}
    for name in (RECORDS, REPLACED):
        path = Path(folder) / name
        if not path.exists():
            continue
        lines = []
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except (ValueError, RecursionError):
                lines.append(line)
                continue
            if not isinstance(rec, dict):
                lines.append(line)
                continue
            counts["current" if rec.get("format") == RECORD_FORMAT else "upgraded"] += 1
            extra = {k: rec[k] for k in ("replaced_at",) if k in rec}
            lines.append(json.dumps({**upgrade({k: v for k, v in rec.items() if k not in extra}), **extra}))
        atomic_write_bytes(path, "".join(x + "\n" for x in lines).encode())
    return counts
