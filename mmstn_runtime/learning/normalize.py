"""Inference with a trained localiser: pose-normalised textures of photos, and their average.

``normalize_photos`` crops every face of every photo as in training (from ``STEM.pts`` beside
it when there is one, else from detected landmarks, or the whole image with ``crop="none"``),
predicts theta on the crops in batches, maps theta back to the
photo's pixels (``t = (t_crop + 0.5) side / S + L - 0.5``, ``log s = log s_crop + log(side / S)``)
and samples the texture from the photo (decoded reduced above ``io.WORK_PIXELS``, theta and
landmarks returned in full-resolution pixels). ``average_textures`` is the paper's
Figure 4: the mask-weighted mean ``sum_i m_i x_i / sum_i m_i`` of the normalised textures of
many photos of one person.
"""
from __future__ import annotations

import json
import math
import os
from typing import List, Optional, Sequence

import numpy as np
import torch
from PIL import Image

from mmstn_format.atomic import save_pil, write_text
from mmstn_runtime.learning.data import Record, crop_box, crop_image, list_images
from mmstn_runtime.learning.data.readers import IMAGE_EXTENSIONS
from mmstn_runtime.io import read_pts

__all__ = ["InMemoryPhoto", "collect_images", "normalize_images", "normalize_photos", "NORMALIZE_CROPS", "average_textures", "contact_sheet",
           "theta_to_image", "tensor_to_pil"]


def collect_images(inputs: Sequence[str]) -> List[str]:
    """Image paths from files and folders (folders searched recursively), in order."""
    out = []
    for p in inputs:
        p = os.fspath(p)
        if os.path.isdir(p):
            out += list_images(p)
        else:
            out.append(p)
    return out


def theta_to_image(theta: torch.Tensor, box, size: int) -> torch.Tensor:
    """theta of a crop ``box = (Lx, Ly, side)`` resized to ``size`` -> theta of the photo."""
    th = theta.clone()
    k = box[2] / size
    th[..., 3] = (theta[..., 3] + 0.5) * k + box[0] - 0.5
    th[..., 4] = (theta[..., 4] + 0.5) * k + box[1] - 0.5
    th[..., 5] = theta[..., 5] + math.log(k)
    return th


class BadLandmarks(ValueError):
    """A ``STEM.pts`` beside a photo that cannot be read (the message names it)."""


def _pts_beside(path: str, n_landmarks: int):
    """``STEM.pts`` beside the photo when it has ``n_landmarks`` points, else None.

    Raises:
        BadLandmarks: a malformed ``STEM.pts``."""
    pts = os.path.splitext(path)[0] + ".pts"
    if os.path.isfile(pts):
        try:
            p = read_pts(pts)
        except ValueError as e:
            raise BadLandmarks(str(e)) from None
        if p.shape[0] == n_landmarks:
            return p
    return None


def tensor_to_pil(x: torch.Tensor) -> Image.Image:
    """``(C, H, W)`` in [0, 1] (C = 3, or 1 for a mask) -> an 8-bit PIL image."""
    a = (x.detach().cpu().clamp(0, 1).numpy().transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)
    return Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a)


NORMALIZE_CROPS = ("auto", "detect", "landmarks", "none")


class InMemoryPhoto:
    """A photo already in memory, for :func:`normalize_photos` in place of a path.

    Args:
        image: a PIL image, or an 8-bit ``(H, W, 3)`` / ``(H, W)`` array (RGB / grey), upright.
        name: what results call it (``path``, ``stem``).
        landmarks: ``(L, 2)`` 0-based photo pixels to crop from (as a ``STEM.pts`` beside a
            file would); None = detect.
    """

    def __init__(self, image, name: str = "photo", landmarks=None):
        from mmstn_runtime.io import DecodedImage

        if not isinstance(image, Image.Image):
            a = np.asarray(image)
            if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
                raise ValueError(f"{name}: an image array must be 8-bit (H, W, 3) or (H, W), got "
                                 f"{a.dtype} {a.shape}")
            image = Image.fromarray(np.ascontiguousarray(a))
        image = image.convert("RGB")
        self.name = name
        self.decoded = DecodedImage(image, 1, image.size)
        self.landmarks = None if landmarks is None else np.asarray(landmarks, np.float64)


def _faces_of(path, decoded, crop, L, scheme, get_detector):
    """``[(suffix, landmarks (L, 2) px of the decoded image or None, detection or None)]``."""
    k = decoded.scale
    if crop in ("auto", "landmarks"):
        p = path.landmarks if isinstance(path, InMemoryPhoto) else _pts_beside(path, L)
        if p is not None and p.shape != (L, 2):
            raise ValueError(f"{path.name}: landmarks must be ({L}, 2), got {p.shape}")
        if p is not None:
            return [("", (p + 0.5) / k - 0.5, None)]
        if crop == "landmarks":
            if isinstance(path, InMemoryPhoto):
                raise ValueError(f"{path.name}: crop 'landmarks' needs its landmarks")
            raise ValueError(f"{path}: crop 'landmarks' needs {os.path.splitext(path)[0]}.pts "
                             f"with {L} points")
    if crop == "none":
        return [("", None, None)]
    if scheme != "ibug68":
        raise ValueError(f"{path}: detection gives iBUG-68 points; this localiser uses {scheme}")
    faces = get_detector().detect(np.asarray(decoded.image))
    return [(f"_{i}", f.landmarks, {"score": f.score, "verify_score": f.verify_score,
                                    "box": ((f.box + 0.5) * k - 0.5).tolist(),
                                    "points": ((f.landmarks + 0.5) * k - 0.5).tolist()})
            for i, f in enumerate(faces)]


#: the decoded photos kept for the faces waiting in a batch: a batch is sampled early when they
#: reach this many pixels (about 190 MB as 8-bit RGB), so each photo is decoded once
HELD_PIXELS = 64_000_000


class _SkippedPhoto(ValueError):
    """A photo that is skipped (too small to sample, no face); the message names it."""


def _detector_getter(detector):
    """``() -> detector``, made when first called: ``detector`` itself, what it returns when
    it is a factory, or a :class:`~mmstn_runtime.fitting.detect.FaceDetector` (None)."""
    made = []

    def get():
        if not made:
            from mmstn_runtime.fitting.detect import FaceDetector
            is_factory = callable(detector) and not hasattr(detector, "detect")
            made.append(FaceDetector() if detector is None else detector() if is_factory else detector)
        return made[0]
    return get


def _decode(item):
    """The decoded photo of a path or an :class:`InMemoryPhoto`.

    Raises:
        ImageReadError: unreadable; _SkippedPhoto: smaller than 2 x 2 px (the sampler needs 2 x 2)."""
    from mmstn_runtime.io import WORK_PIXELS, read_image

    path = item.name if isinstance(item, InMemoryPhoto) else item
    decoded = item.decoded if isinstance(item, InMemoryPhoto) else read_image(path, "RGB", WORK_PIXELS)
    w, h = decoded.image.size
    if min(w, h) < 2:
        raise _SkippedPhoto(f"{path}: the image is {w}x{h} px, too small to sample (at least 2x2)")
    return decoded


def _unique_stem(path: str, stems: dict) -> str:
    """The file stem of ``path``; a second photo with the same stem gets ``STEM-1``, ..."""
    base = os.path.splitext(os.path.basename(path))[0]
    if base in stems:  # two photos with one stem: keep both
        stems[base] += 1
        return f"{base}-{stems[base]}"
    stems[base] = 0
    return base


def _crop_face(path, decoded, landmarks, landmark_set: str, L: int, margin: float, S: int):
    """``(box (left, top, side) decoded px, image (3, S, S) in [0, 1])``: the square crop of the
    ``landmarks`` (``(L, 2)`` decoded px) box x ``margin``, or of the whole photo (None)."""
    if landmarks is None:
        rec = Record(path, landmark_set, np.full((L, 2), np.nan), np.zeros(L, np.float32))
        box = crop_box(rec, decoded.image.size, "none", margin)
    else:
        rec = Record(path, landmark_set, landmarks, np.isfinite(landmarks).all(1).astype(np.float32))
        box = crop_box(rec, decoded.image.size, "landmarks", margin)
    pix = np.asarray(crop_image(decoded.image, box, S), dtype=np.uint8)
    return box, torch.from_numpy(np.ascontiguousarray(pix.transpose(2, 0, 1))).float() / 255.0


class _FaceBatches:
    """The faces waiting for the localiser and the decoded photos they come from (each photo
    decoded once); :meth:`flush` predicts theta on the crops in one batch, samples each face
    from its photo and appends its result (written to ``out_dir`` when given)."""

    def __init__(self, stn, localiser, S: int, batch_size: int, out_dir, texture_stn, overlays: bool):
        self.stn, self.localiser, self.S, self.batch_size = stn, localiser, S, batch_size
        self.out_dir, self.texture_stn, self.overlays = out_dir, texture_stn, overlays
        self.device = next(localiser.parameters()).device
        self.dtype = stn.model.mean.dtype
        self.available = stn.landmark_available.cpu().numpy()
        self.pending, self.held, self.results = [], {}, []

    def add(self, face: dict, decoded) -> None:
        """One face (``key``: its photo's input position, ``image``, ``box``, ...); a full batch,
        or photos held up to HELD_PIXELS (as 8-bit RGB: 3 bytes a pixel), is flushed."""
        self.held[face["key"]] = decoded  # by position: two in-memory photos may share a name
        self.pending.append(face)
        if len(self.pending) >= self.batch_size or sum(
                d.image.size[0] * d.image.size[1] for d in self.held.values()) >= HELD_PIXELS:
            self.flush()

    def flush(self) -> None:
        from mmstn_runtime.io import image_to_tensor

        if not self.pending:
            return
        theta_crop = self.localiser(torch.stack([f["image"] for f in self.pending]).to(self.device))
        key = None
        for b, f in enumerate(self.pending):
            if f["key"] != key:  # the faces of one photo are consecutive
                key, decoded = f["key"], self.held[f["key"]]
                img = image_to_tensor(decoded.image).to(self.device, self.dtype)
            self.results.append(self._sample(f, theta_crop[b:b + 1], img, decoded.scale))
        self.pending.clear()
        self.held.clear()

    def _sample(self, f: dict, theta_crop, img, k: float) -> dict:
        """The result of one face: theta of the crop -> the decoded photo (reduced by ``k``)
        -> full-resolution pixels; texture, mask and landmarks sampled from ``img``."""
        stn, S, box = self.stn, self.S, f["box"]
        th = theta_to_image(theta_crop.double(), box, S)  # decoded pixels
        out = stn(img, th.to(self.dtype))
        tex = out if self.texture_stn is None else self.texture_stn(
            img, th.to(self.texture_stn.model.mean.dtype))
        full = th.clone()  # decoded (reduced by k) -> full-resolution pixels
        full[:, 3:5] = (th[:, 3:5] + 0.5) * k - 0.5
        full[:, 5] = th[:, 5] + math.log(k)
        lms = out.landmarks[0].cpu().numpy().astype(np.float64)
        res = {"path": f["path"], "stem": f["stem"], "theta": full[0].cpu().numpy(),
               "box": [(box[0]) * k, (box[1]) * k, box[2] * k],
               "landmarks": (lms + 0.5) * k - 0.5, "available": self.available,
               "texture": tex.texture[0].cpu(), "mask": tex.mask[0].cpu(),
               "crop": tensor_to_pil(f["image"]),
               "crop_landmarks": (lms + 0.5 - np.array(box[:2])) * S / box[2] - 0.5,
               "detection": f["detection"]}
        if self.out_dir is not None:
            _write_result(self.out_dir, res, stn.landmark_set, stn.model.n_basis)
            if self.overlays:
                from mmstn_runtime.fitting.pictures import write_overlay
                write_overlay(os.path.join(self.out_dir, f"{f['stem']}_overlay.png"), img[0],
                              out.points[0], stn.model.valid, lms, self.available, f["given"],
                              title=f["stem"], given_label="detected landmarks (the crop)"
                              if f["detection"] is not None else "STEM.pts (the crop)")
        return res


@torch.no_grad()  # not inference_mode: the model caches tensors (stacked_basis) reused by training
def normalize_photos(stn, localiser, cfg, paths: Sequence[str], out_dir=None,
                     batch_size: int = 16, crop: str = "auto", margin: Optional[float] = None,
                     strict: bool = False, sheet: bool = True, detector=None,
                     progress: bool = False, texture_stn=None, overlays: bool = True):
    """Textures, masks, landmarks and theta of every face of every photo; written to
    ``out_dir`` when given (``STEM_texture.png``, ``STEM_mask.png``, ``STEM.json``,
    ``STEM_overlay.png`` (with ``overlays``), a named ``contact_sheet.png``; ``STEM_k`` for
    the k-th detected face, largest first, as ``mmstn fit``). ``texture_stn``: the STN that
    samples the textures (e.g. the model at another grid size: ``--texture-size``); default
    ``stn``, whose landmarks are returned either way.

    ``crop``: ``auto`` = the landmarks of ``STEM.pts`` beside the photo, else detection;
    ``detect``: detection always; ``landmarks``: ``STEM.pts`` required; ``none``: the whole
    photo. A face is cropped as the localiser was trained: the landmarks' box x ``margin``
    (default: the checkpoint's ``data.margin``), resized to ``data.input_size``. Photos are
    decoded through :func:`mmstn_runtime.io.read_image` (upright; over ``WORK_PIXELS`` reduced,
    theta and landmarks are returned in full-resolution pixels). An :class:`InMemoryPhoto` may
    stand in for a path.

    Args:
        detector: a :class:`~mmstn_runtime.fitting.detect.FaceDetector` or a ``() -> detector``
            called when first needed (default: ``FaceDetector()``; raises
            ``DetectionUnavailable`` without the extra).

    Photos smaller than 2 x 2 px are skipped like unreadable ones (``strict``: ValueError).

    Returns:
        ``(results, problems)``: one dict per face: ``path``, ``stem``, ``theta`` (photo
        pixels), ``landmarks (L, 2)`` photo pixels, ``texture (C, H', W')``, ``mask (1, H', W')``,
        ``crop`` (PIL image), ``crop_landmarks``, ``box`` (crop box, photo pixels); problems:
        ``[(path, message)]`` of photos unreadable or with no face (skipped, unless ``strict``:
        then ``ValueError``).
    """
    from mmstn_runtime.io import ImageReadError

    if crop not in NORMALIZE_CROPS:
        raise ValueError(f"crop must be one of {', '.join(NORMALIZE_CROPS)}, got {crop!r}")
    S = cfg["data"]["input_size"]
    margin = cfg["data"]["margin"] if margin is None else margin
    L = len(stn.model.landmarks(stn.landmark_set)[0])
    get_detector = _detector_getter(detector)
    localiser.eval()
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
    batches = _FaceBatches(stn, localiser, S, batch_size, out_dir, texture_stn, overlays)
    problems, stems = [], {}
    if progress:
        from tqdm import tqdm
        paths = tqdm(paths, desc="normalize", unit="image", disable=None)
    for n_item, item in enumerate(paths):
        path = item.name if isinstance(item, InMemoryPhoto) else item
        try:  # a bad STEM.pts skips its photo, as an unreadable image
            decoded = _decode(item)
            faces = _faces_of(item, decoded, crop, L, stn.landmark_set, get_detector)
            if not faces:
                raise _SkippedPhoto(f"{path}: no face found")
        except (ImageReadError, BadLandmarks, _SkippedPhoto) as e:
            if strict:
                raise
            problems.append((path, str(e)))
            continue
        base = _unique_stem(path, stems)
        for suffix, lms, detection in faces:
            box, image = _crop_face(path, decoded, lms, stn.landmark_set, L, margin, S)
            batches.add({"key": n_item, "path": path, "stem": base + suffix, "image": image,
                         "box": box, "detection": detection, "given": lms}, decoded)
    batches.flush()
    if out_dir is not None and sheet and batches.results:
        save_pil(contact_sheet(batches.results), os.path.join(out_dir, "contact_sheet.png"))
    return batches.results, problems


def _write_result(out_dir, res, landmark_set, D):
    stem = res["stem"]
    save_pil(tensor_to_pil(res["texture"]), os.path.join(out_dir, f"{stem}_texture.png"))
    save_pil(tensor_to_pil(res["mask"]), os.path.join(out_dir, f"{stem}_mask.png"))
    t = res["theta"].tolist()
    box = res["box"]
    doc = {"image": os.path.abspath(res["path"]), "landmark_set": landmark_set,
           "theta": {"r": t[0:3], "t": t[3:5], "log_s": t[5], "alpha": t[6:6 + D]},
           "crop_box": {"left": box[0], "top": box[1], "side": box[2]},
           "landmarks": [None if not a else [float(x), float(y)]
                         for (x, y), a in zip(res["landmarks"], res["available"])]}
    if res["detection"] is not None:
        doc["detection"] = res["detection"]
    write_text(os.path.join(out_dir, f"{stem}.json"), json.dumps(doc, indent=2))


def normalize_images(stn, localiser, cfg, paths: Sequence[str], out_dir=None,
                     batch_size: int = 16, crop: str = "auto", margin: Optional[float] = None,
                     strict: bool = False, sheet: bool = True, detector=None) -> List[dict]:
    """The results of :func:`normalize_photos` (problems dropped)."""
    return normalize_photos(stn, localiser, cfg, paths, out_dir, batch_size, crop, margin,
                            strict, sheet, detector)[0]


def contact_sheet(results: List[dict], cell: int = 160, columns: int = 4) -> Image.Image:
    """Per face: the localiser's crop with its landmarks, the normalised texture, its name."""
    from mmstn_runtime.fitting.pictures import named_contact_sheet

    return named_contact_sheet([dict(r, name=r["stem"]) for r in results], cell, columns)


def average_textures(textures: Sequence[torch.Tensor], masks: Sequence[torch.Tensor]):
    """Mask-weighted mean ``sum m x / sum m`` of textures ``(C, H, W)`` with masks ``(1, H, W)``.

    Returns:
        ``(mean (C, H, W), coverage (1, H, W))``: coverage = how many textures saw each point.
    """
    if not textures:
        raise ValueError("average_textures needs at least one texture")
    num = torch.zeros_like(textures[0], dtype=torch.float64)
    den = torch.zeros_like(masks[0], dtype=torch.float64)
    for x, m in zip(textures, masks):
        if x.shape != textures[0].shape or m.shape != masks[0].shape:
            raise ValueError(f"all textures must be {tuple(textures[0].shape)}, got {tuple(x.shape)}")
        num += (x * m).double()
        den += m.double()
    mean = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return mean.float(), den.float()


def read_normalized(folder) -> tuple:
    """``(textures, masks)`` from a ``mmstn normalize`` output folder."""
    from mmstn_runtime.io import load_image

    textures, masks = [], []
    for name in sorted(os.listdir(folder)):
        if name.endswith("_texture.png"):
            stem = name[: -len("_texture.png")]
            mpath = os.path.join(folder, f"{stem}_mask.png")
            if os.path.isfile(mpath):
                textures.append(load_image(os.path.join(folder, name))[0])
                masks.append((load_image(mpath, "L")[0] > 0.5).float())
    return textures, masks


__all__ += ["read_normalized", "IMAGE_EXTENSIONS"]
