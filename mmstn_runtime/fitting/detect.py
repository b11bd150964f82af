"""Automatic face and 68-point landmark detection (dlib, the optional extra ``mmstn[detect]``).

``FaceDetector().detect(image) -> [Face, ...]`` on an 8-bit ``(H, W, 3)`` or ``(H, W)`` array;
``detect_file(path)`` decodes the photo with :func:`mmstn_runtime.io.read_image` (upright,
EXIF orientation applied, large photos decoded reduced) and returns faces in the pixels of the
full-resolution upright photo. Faces are sorted by box area, largest first.

Detector: dlib's HOG frontal face detector, ``detector.run(image, upsample, min_score)`` with
upsample 0 and ``min_score`` -0.3 (dlib's default 0 misses one of the four shared photos), each
candidate scoring below ``VERIFY_BELOW`` (0.5) then checked by dlib's CNN face detector (MMOD,
``mmod_human_face_detector.dat`` of the same package) on a crop around it: kept only when the
CNN finds a face overlapping it. Measured (``bench/bench_detect_scores.py``): the check drops
the car seat that HOG finds in ``breakingbad.jpg`` at -0.19, which no HOG threshold separates
from that photo's second face (-0.15), and keeps all 553 of the 554 300-W test faces that HOG
finds at -0.3.
Landmarks: dlib's ``shape_predictor_68_face_landmarks.dat`` from the PyPI package
``face-recognition-models`` (trained on the 300-W data; **its upstream terms (davisking/
dlib-models) say this model is not for commercial use**). Nothing is downloaded at run time.
dlib is imported only when a detector is made.

Coordinates: pixel centres at integers, (0, 0) the centre of the top-left pixel (the runtime's
convention, as dlib's). ``box = (left, top, right, bottom)`` in the same pixels, inclusive.
"""
from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

__all__ = ["Face", "FaceDetector", "DetectionUnavailable", "INSTALL_HINT", "predictor_path",
           "box_iou", "landmark_box", "DEFAULT_MIN_SCORE", "VERIFY_BELOW"]

#: the lowest HOG detection score kept (dlib's detector.run threshold)
DEFAULT_MIN_SCORE = -0.3
#: HOG candidates scoring below this are checked by the CNN detector; above it they are kept
#: (on the 300-W test set, 510 of the 554 annotated faces score above it)
VERIFY_BELOW = 0.5
#: the CNN check's crop: the candidate box at VERIFY_BOX px (MMOD's window is about 80 px) in
#: the middle of a crop of twice its side
VERIFY_BOX = 80

INSTALL_HINT = ("face detection needs the optional extra 'detect': pip install 'mmstn[detect]' "
                "(dlib-bin, face-recognition-models), or give --landmarks")

#: the licence note of the 68-point model, for --help texts and docs
MODEL_TERMS = ("The 68-point model (face-recognition-models, trained on 300-W) is not for "
               "commercial use (davisking/dlib-models terms).")


class DetectionUnavailable(ImportError):
    """The optional extra ``detect`` (dlib-bin, face-recognition-models) is not installed."""


@dataclass
class Face:
    """One detected face: ``box (4,)`` = left, top, right, bottom px; ``score`` (the HOG
    detector's); ``landmarks (68, 2)`` px, iBUG order; ``verify_score``: the CNN detector's
    confidence where the face was checked (None: scored at or above ``VERIFY_BELOW``, or not
    checked)."""
    box: np.ndarray
    score: float
    landmarks: np.ndarray
    extra: dict = field(default_factory=dict)
    verify_score: Optional[float] = None

    @property
    def area(self) -> float:
        return float(max(0.0, self.box[2] - self.box[0] + 1) * max(0.0, self.box[3] - self.box[1] + 1))

    def scaled(self, scale: float) -> "Face":
        """The face in an image ``scale`` times larger (pixel centres kept)."""
        if scale == 1:
            return self
        return Face((self.box + 0.5) * scale - 0.5, self.score,
                    (self.landmarks + 0.5) * scale - 0.5, dict(self.extra), self.verify_score)


def predictor_path(name: str = "shape_predictor_68_face_landmarks.dat") -> str:
    """Path of a model file (default the 68-point shape predictor) in ``face-recognition-models``.

    (``import face_recognition_models`` fails with recent setuptools: it imports
    ``pkg_resources``; the package's folder is found without importing it.)
    """
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise DetectionUnavailable(INSTALL_HINT)
    path = os.path.join(list(spec.submodule_search_locations)[0], "models", name)
    if not os.path.isfile(path):
        raise DetectionUnavailable(f"{path}: missing; reinstall face-recognition-models==0.3.0")
    return path


def _import_dlib():
    try:
        import dlib
    except ImportError:
        raise DetectionUnavailable(INSTALL_HINT) from None
    return dlib


def box_iou(a, b) -> float:
    """Intersection over union of two boxes ``(left, top, right, bottom)`` (inclusive px)."""
    iw = min(a[2], b[2]) - max(a[0], b[0]) + 1
    ih = min(a[3], b[3]) - max(a[1], b[1]) + 1
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return float(inter / (area(a) + area(b) - inter))


def landmark_box(points) -> np.ndarray:
    """The bounding box ``(left, top, right, bottom)`` of ``points (L, 2)`` (finite ones)."""
    p = np.asarray(points, dtype=np.float64)
    p = p[np.isfinite(p).all(1)]
    return np.concatenate([p.min(0), p.max(0)])


class FaceDetector:
    """dlib HOG face detector + 68-point shape predictor (loaded once, reused).

    Args:
        upsample: times the image is upsampled before detection (finds smaller faces, slower).
        min_score: the lowest HOG score kept (lower finds more faces, and more false ones).
        verify: check candidates scoring below ``VERIFY_BELOW`` with the CNN detector.

    Raises:
        DetectionUnavailable: dlib or the landmark model is not installed.
    """

    def __init__(self, upsample: int = 0, min_score: float = DEFAULT_MIN_SCORE,
                 verify: bool = True):
        dlib = _import_dlib()
        self.upsample = int(upsample)
        self.min_score = float(min_score)
        self.verify = bool(verify)
        self._detector = dlib.get_frontal_face_detector()
        self._predictor = dlib.shape_predictor(predictor_path())
        self._cnn = (dlib.cnn_face_detection_model_v1(predictor_path("mmod_human_face_detector.dat"))
                     if verify else None)
        self._rectangle = dlib.rectangle

    def find_boxes(self, image: np.ndarray):
        """``[(box (4,), score, verify_score), ...]`` of an 8-bit ``(H, W, 3)`` / ``(H, W)``
        image: the HOG candidates at ``min_score``, less those the CNN check rejects."""
        image = np.ascontiguousarray(image, dtype=np.uint8)
        rects, scores, _ = self._detector.run(image, self.upsample, self.min_score)
        out = []
        for r, s in zip(rects, scores):
            box = np.array([r.left(), r.top(), r.right(), r.bottom()], np.float64)
            checked = None
            if self.verify and s < VERIFY_BELOW:
                checked = self.verify_score(image, box)
                if checked is None:
                    continue
            out.append((box, float(s), checked))
        return out

    def verify_score(self, image: np.ndarray, box) -> Optional[float]:
        """The CNN detector's best confidence for a face overlapping ``box`` (IoU > 0.2), run on
        a crop of twice the box's side centred on it, resampled so the box is ``VERIFY_BOX`` px
        (bilinear; a half-pixel offset does not matter to an overlap test); None: no face."""
        from PIL import Image

        side = 2.0 * max(box[2] - box[0] + 1, box[3] - box[1] + 1)
        k = 2.0 * VERIFY_BOX / side  # crop px per photo px
        left = (box[0] + box[2]) / 2 - side / 2
        top = (box[1] + box[3]) / 2 - side / 2
        size = 2 * VERIFY_BOX
        pil = Image.fromarray(image if image.ndim == 3 else np.stack([image] * 3, -1))
        crop = pil.transform((size, size), Image.Transform.AFFINE, (1 / k, 0, left, 0, 1 / k, top),
                             Image.Resampling.BILINEAR)
        target = np.array([(box[0] - left) * k, (box[1] - top) * k, (box[2] - left) * k,
                           (box[3] - top) * k])
        best = None
        for d in self._cnn(np.asarray(crop), 0):
            r = d.rect
            if box_iou(np.array([r.left(), r.top(), r.right(), r.bottom()], float), target) > 0.2:
                best = float(d.confidence) if best is None else max(best, float(d.confidence))
        return best

    def landmarks(self, image: np.ndarray, box) -> np.ndarray:
        """The 68 iBUG points ``(68, 2)`` px of the face in ``box`` of ``image``."""
        image = np.ascontiguousarray(image, dtype=np.uint8)
        r = self._rectangle(*[int(round(v)) for v in box])
        shape = self._predictor(image, r)
        return np.array([[shape.part(i).x, shape.part(i).y] for i in range(shape.num_parts)],
                        np.float64)

    def detect(self, image: np.ndarray) -> List[Face]:
        """Every face of ``image`` (8-bit ``(H, W, 3)`` or ``(H, W)``), largest box first."""
        image = np.ascontiguousarray(image, dtype=np.uint8)
        faces = [Face(box, score, self.landmarks(image, box), verify_score=checked)
                 for box, score, checked in self.find_boxes(image)]
        return sorted(faces, key=lambda f: -f.area)

    def detect_file(self, path, work_pixels: Optional[int] = None) -> List[Face]:
        """Faces of the photo at ``path`` in its full-resolution upright pixels.

        Raises:
            mmstn_runtime.io.ImageReadError: an unreadable image.
        """
        from mmstn_runtime.io import WORK_PIXELS, read_image

        decoded = read_image(path, "RGB", WORK_PIXELS if work_pixels is None else work_pixels)
        return [f.scaled(decoded.scale) for f in self.detect(np.asarray(decoded.image))]
