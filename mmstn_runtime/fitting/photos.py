"""Which faces of which photos to fit: given ``.pts`` pairs, ``.pts`` beside, or detection.

``gather_faces(images, landmark_files, ...) -> (faces, problems)``: ``images`` are files or
folders (searched recursively). With ``landmark_files`` every image is a file paired with the
``.pts`` at the same position (errors raise). Otherwise an image uses ``STEM.pts`` beside it
when there is one (unless ``detect="always"``), else the faces a
:class:`~mmstn_runtime.fitting.detect.FaceDetector` finds: the largest, or every one with
``all_faces`` (named ``STEM_0``, ``STEM_1``, ... by decreasing box area). A photo that cannot
be read or has no face is a *problem* ``(path, message)``: skipped and counted, unless
``strict`` (then it raises ``ValueError``).

Landmarks are ``(L, 2)`` float64 pixels of the full-resolution upright photo (EXIF
orientation applied), as ``.pts`` files are read.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from mmstn_runtime.io import ImageReadError, read_pts

__all__ = ["PhotoFace", "gather_faces", "expand_inputs", "unique_stems"]


@dataclass
class PhotoFace:
    """A face to fit: ``landmarks (L, 2)`` px; ``source`` = the .pts path or ``"detected"``."""
    image: str
    stem: str
    landmarks: np.ndarray
    source: str
    score: Optional[float] = None
    box: Optional[np.ndarray] = None
    verify_score: Optional[float] = None  # the CNN check's confidence (fitting.detect.Face)


def expand_inputs(inputs: Sequence[str]) -> List[str]:
    """Files as given; folders replaced by their images (recursive, sorted)."""
    from mmstn_runtime.learning.data.readers import list_images

    out = []
    for p in inputs:
        out += list_images(p) if os.path.isdir(p) else [os.fspath(p)]
    return out


def unique_stems(stems: Sequence[str]) -> List[str]:
    """File stems made unique by ``-1``, ``-2``, ... on repeats (two folders, one name)."""
    seen, out = {}, []
    for s in stems:
        if s in seen:
            seen[s] += 1
            s = f"{s}-{seen[s]}"
        else:
            seen[s] = 0
        out.append(s)
    return out


def _check_points(p, path, n_landmarks, landmark_set):
    if p.shape[0] != n_landmarks:
        raise ValueError(f"{path}: has {p.shape[0]} points, landmark set {landmark_set!r} has {n_landmarks}")
    if not np.isfinite(p).all():
        raise ValueError(f"{path}: contains NaN or inf coordinates")
    return p


def gather_faces(images: Sequence[str], landmark_files: Sequence[str] = (), *,
                 n_landmarks: int = 68, landmark_set: str = "ibug68", detect: str = "auto",
                 all_faces: bool = False, strict: bool = False,
                 make_detector: Optional[Callable] = None,
                 progress: bool = False) -> Tuple[List[PhotoFace], List[Tuple[str, str]]]:
    """The faces to fit and the photos skipped (see the module docstring).

    Args:
        detect: "auto" (``.pts`` beside, else detection) or "always".
        make_detector: ``() -> FaceDetector``, called once, when the first photo needs it
            (so dlib is imported only then); it may raise ``DetectionUnavailable``.

    Raises:
        ValueError: a bad pair / .pts file; with ``strict`` also a photo skipped otherwise.
        DetectionUnavailable: detection needed but the extra is not installed.
    """
    if landmark_files:
        if all_faces or detect == "always":
            raise ValueError("--landmarks and detection (--detect, --all-faces) exclude each other")
        if len(images) != len(landmark_files):
            raise ValueError(f"got {len(images)} --image but {len(landmark_files)} "
                             f"--landmarks; give one .pts file per image")
        for p in images:
            if os.path.isdir(p):
                raise ValueError(f"{p}: a folder; --landmarks pairs need image files "
                                 "(without --landmarks a folder's images use STEM.pts beside them)")
        stems = unique_stems([os.path.splitext(os.path.basename(p))[0] for p in images])
        faces = [PhotoFace(img, stem, _check_points(read_pts(pts), pts, n_landmarks, landmark_set),
                           os.path.abspath(pts)) for img, pts, stem in zip(images, landmark_files, stems)]
        return faces, []
    if landmark_set != "ibug68" and detect == "always":
        raise ValueError(f"detection gives iBUG-68 points; --landmark-set {landmark_set} needs .pts files")
    paths = expand_inputs(images)
    stems = unique_stems([os.path.splitext(os.path.basename(p))[0] for p in paths])
    faces, problems, detector = [], [], None
    it = paths
    if progress:
        from tqdm import tqdm
        it = tqdm(paths, desc="landmarks", unit="image", disable=None)
    for path, stem in zip(it, stems):
        pts = os.path.splitext(path)[0] + ".pts"
        if detect != "always" and os.path.isfile(pts):
            try:  # a bad .pts beside one photo of a folder skips that photo, as an unreadable image
                points = _check_points(read_pts(pts), pts, n_landmarks, landmark_set)
            except ValueError as e:
                if strict:
                    raise
                problems.append((path, str(e)))
                continue
            faces.append(PhotoFace(path, stem, points, os.path.abspath(pts)))
            continue
        if landmark_set != "ibug68":
            problem = f"{path}: no {stem}.pts beside it (detection gives iBUG-68 points only)"
        else:
            if detector is None:
                detector = make_detector()
            try:
                found = detector.detect_file(path)
                problem = None if found else f"{path}: no face found"
            except ImageReadError as e:
                found, problem = [], str(e)
        if problem is not None:
            if strict:
                raise ValueError(problem)
            problems.append((path, problem))
            continue
        chosen = found if all_faces else found[:1]
        for k, f in enumerate(chosen):
            faces.append(PhotoFace(path, f"{stem}_{k}", f.landmarks,  # as mmstn normalize names them
                                   "detected", f.score, f.box, f.verify_score))
    return faces, problems
