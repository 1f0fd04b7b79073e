"""The pipeline: a trained classifier's labels refined into continuous poses, a dataset split at a time.

The layer above :mod:`jaxpose.learn` (the classifier) and :mod:`jaxpose.refine` (label to pose): neither of them
imports the other, and this layer joins them. :func:`refine_split` (``jaxpose refine RUN DATA``) predicts the top-k
labels of each image's :class:`ClassifierView`, refines them with :class:`jaxpose.refine.Refiner` in worker
processes (each given one :class:`WorkerSettings`), writes one record per image as it is done (resumable) and a
summary of the errors and the ESA scores. :mod:`~jaxpose.pipeline.records` is the records' format (version 2)
and its migration.
"""

from jaxpose.pipeline.records import FIELDS, RECORD_FORMAT, RecordFormatError, migrate_records, read_records, upgrade
from jaxpose.pipeline.refined import (
    RECORDS,
    REPLACED,
    START_WITHIN_DEG,
    SUMMARY,
    ClassifierView,
    WorkerSettings,
    answers,
    range_constant,
    refine_split,
    refined_labels,
    same_starts,
    start_coverage,
    starts_fields,
    subset_ids,
    summarise,
    turned_attitudes,
)

__all__ = [
    "FIELDS",
    "RECORD_FORMAT",
    "RecordFormatError",
    "migrate_records",
    "upgrade",
    "RECORDS",
    "REPLACED",
    "START_WITHIN_DEG",
    "SUMMARY",
    "ClassifierView",
    "WorkerSettings",
    "answers",
    "range_constant",
    "read_records",
    "refine_split",
    "refined_labels",
    "same_starts",
    "start_coverage",
    "starts_fields",
    "subset_ids",
    "summarise",
    "turned_attitudes",
]
