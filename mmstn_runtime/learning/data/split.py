"""Validation split by photo: every face of one photo goes to the same side.

The group key of a record (:func:`image_key`) is its photo: the image path for a face read
from the official multi-face layout (``NAME.jpg`` with ``NAME_1.pts``, ``NAME_2.pts``), else
the image path with a trailing face number ``_<k>`` (k = 1..999, no leading zero, as in the
300-W crops ``NAME_1.jpg``, ``NAME_2.jpg``) removed from the file stem. ``image_0010`` keeps its
name (leading zero: an LFPW image number, not a face number).
"""
from __future__ import annotations

import os
from typing import List, Sequence, Tuple

import numpy as np

from mmstn_runtime.learning.data.readers import FACE_SUFFIX, Record

__all__ = ["image_key", "split_by_image"]


def image_key(record: Record) -> str:
    """The photo a record's face comes from (a real path without extension). A face made from
    another (``mmstn profile``: ``extra["source"]``, the source face's image, and
    ``extra["source_face"]``) belongs to its source's photo."""
    if "source" in record.extra:
        face = record.extra.get("source_face")
        return image_key(Record(record.extra["source"], None,
                                extra={} if face is None else {"face": face}))
    folder, name = os.path.split(os.path.realpath(record.path))
    stem = os.path.splitext(name)[0]
    if "face" not in record.extra:
        m = FACE_SUFFIX.match(stem)
        if m is not None:
            stem = m.group("image")
    return os.path.join(folder, stem)


def split_by_image(records: Sequence[Record], fraction: float,
                   seed: int) -> Tuple[List[Record], List[Record]]:
    """``(train, val)``: ``round(fraction * n_photos)`` photos, drawn by a seeded permutation
    (``numpy.random.default_rng(seed)``) of the photos in order of first appearance, go to
    validation with all their faces; both lists keep the records' order.

    With one face per photo this is the former per-record split (same permutation).
    """
    keys = [image_key(r) for r in records]
    photos = list(dict.fromkeys(keys))  # first-appearance order
    perm = np.random.default_rng(seed).permutation(len(photos))
    n_val = int(round(fraction * len(photos)))
    val_photos = {photos[i] for i in perm[:n_val]}
    train = [r for r, k in zip(records, keys) if k not in val_photos]
    val = [r for r, k in zip(records, keys) if k in val_photos]
    return train, val
