"""One photo to its normalised faces, in two calls (the top-level API)::

    from mmstn_runtime import normalize_photo
    faces = normalize_photo("photo.jpg")   # the shipped localiser, faces found by dlib

:func:`load_localiser` gives ``(stn, localiser)`` of a checkpoint (the shipped one by default,
loaded once and reused); :func:`normalize_photo` is :func:`~mmstn_runtime.learning.normalize.normalize_photos`
on one photo (a path, a PIL image or an 8-bit array) with its results as :class:`NormalisedFace`.
Pixels are 0-based with pixel centres at integers (docs/conventions.md), in the photo's
full-resolution upright frame.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch

__all__ = ["NormalisedFace", "load_localiser", "normalize_photo"]


@dataclass
class NormalisedFace:
    """One face of a photo, pose-normalised by the 3DMM-STN.

    Attributes:
        texture: ``(3, H, W)`` float in [0, 1], the face sampled on the model's geometry image.
        mask: ``(1, H, W)`` 1 where the texel is visible (self-occlusion), else 0.
        theta: ``(6 + D,)`` (r (3), t (2) px, log s, alpha (D)) in photo pixels.
        landmarks: ``(L, 2)`` px, the model's landmarks at theta (NaN where the model has none).
        box: ``(left, top, side)`` px, the square crop the localiser saw.
        score: dlib's detection score (None: cropped from given landmarks).
        detection_box: ``(left, top, right, bottom)`` px of the detection (None: given landmarks).
    """
    texture: torch.Tensor
    mask: torch.Tensor
    theta: np.ndarray
    landmarks: np.ndarray
    box: Tuple[float, float, float]
    score: Optional[float]
    detection_box: Optional[Tuple[float, float, float, float]]


_LOADED = {}


def load_localiser(path=None, model_path=None, device=None, jaw=None, flip_average=False):
    """``(stn, localiser)`` of a checkpoint or shipped file (default: the shipped localiser,
    trained on 300-W: research use only). Loaded once per arguments and reused; the training
    config rides along as ``localiser.config`` (the crop :func:`normalize_photo` needs).
    ``flip_average``: the localiser wrapped in
    :class:`~mmstn_runtime.learning.flip_average.FlipAveraged` (test-time flip averaging: each
    crop also seen mirrored, one averaged theta; twice the localiser's cost).

    Raises:
        FileNotFoundError: no ``path`` and no shipped localiser (neither the source tree's
            ``weights/`` nor the installed package's copy).
        mmstn_runtime.learning.checkpoint.CheckpointError: a missing or different model file.
    """
    from mmstn_runtime.learning.checkpoint import load_for_inference
    from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS, default_weights

    if path is None:
        path = default_weights()
        if path is None:
            raise FileNotFoundError(f"{DEFAULT_WEIGHTS}: no shipped localiser (a source tree has it "
                                    f"in weights/, a wheel built by `make wheel` as package data)")
    key = (os.path.abspath(os.fspath(path)), None if model_path is None else os.path.abspath(
        os.fspath(model_path)), None if device is None else str(device), jaw, bool(flip_average))
    if key not in _LOADED:
        stn, localiser, cfg = load_for_inference(path, model_path, device=device, jaw=jaw)
        if flip_average:
            from mmstn_runtime.learning.flip_average import FlipAveraged
            localiser = FlipAveraged(localiser, stn.model)
        localiser.config = cfg
        _LOADED[key] = (stn, localiser)
    return _LOADED[key]


def normalize_photo(photo, stn=None, localiser=None, landmarks=None, detector=None,
                    min_score: Optional[float] = None) -> List[NormalisedFace]:
    """Every face of one photo, largest detection first ([] when no face is found).

    Args:
        photo: a path, a PIL image or an 8-bit ``(H, W, 3)`` RGB array (upright).
        stn, localiser: from :func:`load_localiser` (default: the shipped localiser).
        landmarks: ``(68, 2)`` 0-based px of one face to crop from, instead of detection
            (a ``STEM.pts`` beside a path is not read: that is ``mmstn normalize``'s rule for
            folders).
        detector: a :class:`~mmstn_runtime.fitting.detect.FaceDetector` (default: one made on
            first use with ``min_score``, then reused).
        min_score: the lowest dlib detection score kept (default ``DEFAULT_MIN_SCORE``).

    Raises:
        ValueError: an unreadable file (the message names it), a bad array or landmarks.
        mmstn_runtime.fitting.detect.DetectionUnavailable: detection needed without ``mmstn[detect]``.
    """
    from mmstn_runtime.learning.normalize import InMemoryPhoto, normalize_photos

    if stn is None or localiser is None:
        stn, localiser = load_localiser()
    cfg = getattr(localiser, "config", None)
    if cfg is None:
        raise ValueError("the localiser has no .config (its training config): load it with "
                         "load_localiser()")
    if detector is None:
        detector = _default_detector(min_score)
    if isinstance(photo, (str, os.PathLike)):
        item = os.fspath(photo)
        if landmarks is not None:
            from mmstn_runtime.io import read_image
            item = InMemoryPhoto(read_image(item).image, item, landmarks)
    else:
        item = InMemoryPhoto(photo, "photo", landmarks)
    results, problems = normalize_photos(stn, localiser, cfg, [item], sheet=False,
                                         crop="detect" if landmarks is None else "landmarks",
                                         detector=detector)
    if problems and not problems[0][1].endswith("no face found"):
        raise ValueError(problems[0][1])  # unreadable, or too small to sample
    return [_face(r) for r in results]


def _face(r: dict) -> NormalisedFace:
    det = r["detection"]
    return NormalisedFace(texture=r["texture"], mask=r["mask"], theta=r["theta"],
                          landmarks=np.where(r["available"][:, None], r["landmarks"], np.nan),
                          box=tuple(float(v) for v in r["box"]),
                          score=None if det is None else float(det["score"]),
                          detection_box=None if det is None else tuple(det["box"]))


_DETECTORS = {}


def _default_detector(min_score):
    """A ``() -> FaceDetector`` made on first use (detection may not be needed), one per
    ``min_score``."""
    def make():
        from mmstn_runtime.fitting.detect import DEFAULT_MIN_SCORE, FaceDetector

        key = DEFAULT_MIN_SCORE if min_score is None else float(min_score)
        if key not in _DETECTORS:
            _DETECTORS[key] = FaceDetector(min_score=key)
        return _DETECTORS[key]
    return make
