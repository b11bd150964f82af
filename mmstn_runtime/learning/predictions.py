"""Landmark predictions as ``.pts`` files in the original image's pixels, and scoring them.

A prediction of a face goes to ``<out>/<the ground truth's .pts path relative to the data
set folder>`` (``predictions/lfpw/image_0001.pts`` for ``testset/lfpw/image_0001.pts`` when
the data set is ``testset/``; ``predictions/NAME_2.pts`` for face 2 of ``NAME.jpg``), in the
convention of the input (the same 1-based values as the ground truth: the crop map and its
inverse are applied to the values as read). Points the predictor cannot place are written
as ``nan nan`` (never silently dropped).
"""
from __future__ import annotations

import os
from typing import List, Sequence, Tuple

import numpy as np

from mmstn_runtime.io import read_pts, write_pts
from mmstn_runtime.learning.data.readers import DatasetError, Record, open_records

__all__ = ["crop_to_image", "prediction_path", "check_one_file_per_face", "write_predictions",
           "read_predictions", "ground_truth_records"]


def crop_to_image(points: np.ndarray, box, size: int) -> np.ndarray:
    """Crop pixels -> image pixels, the inverse of ``dataset.transform_points``:
    ``x = (x' + 0.5) side / size + L - 0.5``; ``points (..., 2)``, ``box = (Lx, Ly, side)``."""
    Lx, Ly, side = [float(v) for v in box]
    k = side / size
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 0] = (out[..., 0] + 0.5) * k + Lx - 0.5
    out[..., 1] = (out[..., 1] + 0.5) * k + Ly - 0.5
    return out


def prediction_path(record: Record, root) -> str:
    """The relative path of a face's prediction file (see the module docstring)."""
    root = os.fspath(root)
    src = record.extra.get("pts") or os.path.splitext(record.path)[0] + ".pts"
    base = root if os.path.isdir(root) else os.path.dirname(root)
    rel = os.path.relpath(src, base)
    if rel.startswith(".."):
        rel = os.path.basename(src)
    return rel


def check_one_file_per_face(records: Sequence[Record], root) -> List[str]:
    """The faces' :func:`prediction_path` names, checked distinct before any work.

    Raises:
        DatasetError: two faces map to one prediction file (``y.png`` and ``y.jpg`` beside one
        ``y.pts``: the one face would be scored twice); the message names both images.
    """
    names = [prediction_path(r, root) for r in records]
    first: dict = {}
    for r, name in zip(records, names):
        if name in first:
            other = first[name]
            raise DatasetError(f"{other.path} and {r.path}: both map to the prediction "
                               f"{name} (one face would be scored twice): keep one image")
        first[name] = r
    return names


def write_predictions(out_dir, records: Sequence[Record], points: np.ndarray, root) -> List[str]:
    """Write ``points (N, L, 2)`` image px as ``.pts`` files; returns the relative paths."""
    names = check_one_file_per_face(records, root)
    for name, p in zip(names, points):
        write_pts(os.path.join(out_dir, name), p)
    return names


def ground_truth_records(dataset) -> List[Record]:
    """The annotated faces (iBUG-68, at least one confident point) of an iBUG folder, each
    with its own prediction file name (:func:`check_one_file_per_face`)."""
    kind, recs = open_records(dataset, "ibug")
    recs = [r for r in recs if r.confidence is not None and r.confidence.sum() > 0]
    if not recs:
        raise DatasetError(f"{dataset}: no annotated faces (.pts files with 68 points)")
    check_one_file_per_face(recs, dataset)
    return recs


def read_predictions(pred_dir, records: Sequence[Record], root) -> Tuple[np.ndarray, List[str]]:
    """``(points (N, 68, 2), names)`` for ``records`` from ``pred_dir``: the file at the
    face's :func:`prediction_path`, else its base name at the top of ``pred_dir`` when no other
    face has that base name (``lfpw/x.pts`` and ``helen/x.pts`` never share ``x.pts``).

    Raises:
        DatasetError: a missing prediction (the message counts them and names the first) or a
        file that is not a 68-point .pts.
    """
    pred_dir = os.fspath(pred_dir)
    names, out, missing = [], [], []
    rels = [prediction_path(r, root) for r in records]
    n_base: dict = {}
    for rel in rels:
        n_base[os.path.basename(rel)] = n_base.get(os.path.basename(rel), 0) + 1
    for rel in rels:
        path = os.path.join(pred_dir, rel)
        if not os.path.isfile(path) and n_base[os.path.basename(rel)] == 1:
            path = os.path.join(pred_dir, os.path.basename(rel))
        if not os.path.isfile(path):
            missing.append(rel)
            continue
        try:
            p = read_pts(path)
        except ValueError as e:
            raise DatasetError(str(e)) from None
        if p.shape != (68, 2):
            raise DatasetError(f"{path}: has {p.shape[0]} points, iBUG needs 68")
        names.append(rel)
        out.append(p)
    if missing:
        raise DatasetError(f"{pred_dir}: no prediction for {len(missing)} of {len(records)} "
                           f"faces (first: {missing[0]})")
    return np.stack(out), names
