"""``mmstn detect``'s output: an iBUG folder of detected faces (pseudo-labels) + detections.json.

Per detected face k of photo STEM (k = 0, 1, ... by decreasing box area): ``STEM_k.png``, the
face cut as the 300-W crops are (a square of twice the longer side of the landmarks' bounding
box, centred on it, clipped at the photo's border; not resized), and ``STEM_k.pts``, its 68
points in the crop, written by ``write_pts`` **1-based** like the 300-W files (``x_pts = x + 1``), so that ``mmstn train
--data`` and ``mmstn eval`` read the folder as they read 300-W. ``detections.json`` holds, per
photo, every face's box, detector score and 68 points in the (0-based, upright, full
resolution) pixels of the photo, and the photos with no face or unreadable.
"""
from __future__ import annotations

import json
import math
import os
from typing import Sequence

import numpy as np

from mmstn_format.atomic import save_pil, write_text
from mmstn_runtime.io import WORK_PIXELS, ImageReadError, read_image, to_full_resolution, write_pts

__all__ = ["face_crop_box", "write_pseudo_labels"]


def face_crop_box(points, size, factor: float = 2.0):
    """Integer crop ``(left, top, right, bottom)`` (exclusive right/bottom) of ``points (L, 2)``
    in an image of ``size = (W, H)``: side ``factor`` x the landmarks' longer extent, clipped."""
    lo, hi = np.nanmin(points, 0), np.nanmax(points, 0)
    c = (lo + hi) / 2.0
    half = factor * float(max((hi - lo).max(), 1.0)) / 2.0
    W, H = size
    left, top = max(0, int(math.floor(c[0] - half))), max(0, int(math.floor(c[1] - half)))
    right, bottom = min(W, int(math.ceil(c[0] + half)) + 1), min(H, int(math.ceil(c[1] + half)) + 1)
    return left, top, right, bottom


def write_pseudo_labels(detector, paths: Sequence[str], out_dir, strict: bool = False,
                        progress: bool = False, overlay_dir=None) -> dict:
    """Detect every face of ``paths`` and write the iBUG folder ``out_dir``; with
    ``overlay_dir`` (a folder outside ``out_dir``: an image there would be read as an
    unlabelled face) also ``STEM.png`` per photo with every face's box, k, scores and points.

    Returns:
        the ``detections.json`` document: ``images`` (per photo: ``image``, ``size`` (W, H),
        ``faces``: ``name``, ``box``, ``score``, ``landmarks``), ``no_face`` and ``unreadable``
        (paths), ``detector`` settings.

    Raises:
        ValueError: with ``strict``, the first photo that is unreadable or has no face.
    """
    from mmstn_runtime.fitting.photos import unique_stems

    os.makedirs(out_dir, exist_ok=True)
    stems = unique_stems([os.path.splitext(os.path.basename(p))[0] for p in paths])
    doc = {"detector": {"name": "dlib frontal_face_detector + shape_predictor_68_face_landmarks",
                        "upsample": detector.upsample, "min_score": detector.min_score,
                        "verify": detector.verify,
                        "coordinates": "photo pixels, 0-based, upright (EXIF applied), full resolution"},
           "images": [], "no_face": [], "unreadable": []}
    it = list(zip(paths, stems))
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="detect", unit="image", disable=None)
    for path, stem in it:
        try:
            decoded = read_image(path, "RGB", WORK_PIXELS)
        except ImageReadError as e:
            if strict:
                raise
            doc["unreadable"].append({"image": os.path.abspath(path), "problem": str(e)})
            continue
        faces = detector.detect(np.asarray(decoded.image))
        if not faces:
            if strict:
                raise ValueError(f"{path}: no face found")
            doc["no_face"].append(os.path.abspath(path))
            continue
        entry = {"image": os.path.abspath(path), "size": list(decoded.full_size), "faces": []}
        for k, f in enumerate(faces):
            name = f"{stem}_{k}"
            box = face_crop_box(f.landmarks, decoded.image.size)
            save_pil(decoded.image.crop(box), os.path.join(out_dir, f"{name}.png"))
            write_pts(os.path.join(out_dir, f"{name}.pts"), f.landmarks - np.array(box[:2]))
            full = f.scaled(decoded.scale)
            entry["faces"].append({"name": name, "score": f.score, "verify_score": f.verify_score,
                                   "box": [float(v) for v in full.box],
                                   "landmarks": full.landmarks.tolist(),
                                   "crop": {"left": box[0], "top": box[1], "right": box[2],
                                            "bottom": box[3], "scale": decoded.scale}})
        doc["images"].append(entry)
        if overlay_dir is not None:
            from mmstn_runtime.fitting.pictures import detection_overlay

            os.makedirs(overlay_dir, exist_ok=True)
            save_pil(detection_overlay(decoded.image, faces),
                     os.path.join(overlay_dir, f"{stem}.png"))
    write_text(os.path.join(out_dir, "detections.json"), json.dumps(doc, indent=1))
    return doc


def crop_to_photo(points, crop: dict) -> np.ndarray:
    """Points ``(L, 2)`` of a ``STEM_k.pts`` as ``read_pts`` gives them (0-based crop px) ->
    0-based full-resolution photo px."""
    p = np.asarray(points, np.float64) + np.array([crop["left"], crop["top"]])
    return to_full_resolution(p, crop["scale"])


__all__ += ["crop_to_photo"]
