"""Face crops for the localiser, horizontal flips for the Siamese loss, a resumable sampler.

Data form of a sample (``FaceDataset[i]``): ``image (3, S, S)`` float32 in [0, 1],
``landmarks (L, 2)`` float32 crop pixels (NaN where missing), ``confidence (L,)`` float32,
``theta (6 + D,)`` in crop pixels for synthetic records (else NaN), ``index``, ``ok``.
A batch (:func:`collate_with_flips`) holds the B readable samples followed by their B
horizontal flips: ``images (2B, 3, S, S)``, ``landmarks (2B, L, 2)``, ``confidence (2B, L)``.

Crop geometry (pixel centres at integers): a square box of side ``side`` and top-left corner
``(Lx, Ly)`` in corner coordinates (= centre coordinates + 0.5) is resized to S x S, so
``x_crop = (x + 0.5 - Lx) * S / side - 0.5``.
"""
from __future__ import annotations

import logging
import math
from typing import Iterator, List, Optional, Sequence

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler

from mmstn_runtime.learning.data.augment import (AugmentSettings, colour_and_occlusion, crop_similarity,
                                                 draw, rng_from_torch, warp_image, warp_points,
                                                 warp_theta)
from mmstn_runtime.io import ImageReadError, read_image
from mmstn_runtime.learning.data.readers import Record
from mmstn_runtime.learning.data.schemes import flip_permutation

__all__ = ["FaceDataset", "crop_box", "crop_image", "transform_points", "transform_theta",
           "collate_with_flips", "ResumableSampler", "CROP_MODES"]

log = logging.getLogger("mmstn.data")

CROP_MODES = ("auto", "rect", "landmarks", "none")


def crop_box(record: Record, image_size, mode: str = "auto", margin: float = 1.3):
    """Square crop box ``(Lx, Ly, side)`` in corner coordinates.

    ``rect``: the record's rectangle (x, y, w, h), side = margin * max(w, h), same centre;
    ``landmarks``: the bounding box of the confident landmarks, likewise; ``none``: the
    square of side max(W, H) centred on the image (letterbox); ``auto``: rect, else
    landmarks (>= 2 points), else none.
    """
    W, H = image_size
    if mode not in CROP_MODES:
        raise ValueError(f"crop must be one of {', '.join(CROP_MODES)}, got {mode!r}")
    use = None
    if record.confidence is not None and record.landmarks is not None:
        use = (record.confidence > 0) & np.isfinite(record.landmarks).all(1)
    if mode == "auto":
        if record.rect is not None:
            mode = "rect"
        elif use is not None and use.sum() >= 2:
            mode = "landmarks"
        else:
            mode = "none"
    if mode == "rect":
        if record.rect is None:
            raise ValueError(f"{record.path}: crop 'rect' but the record has no rectangle")
        x, y, w, h = [float(v) for v in record.rect]  # corner-style rectangle
        cx, cy, side = x + w / 2.0, y + h / 2.0, margin * max(w, h)
    elif mode == "landmarks":
        if use is None or use.sum() < 2:
            raise ValueError(f"{record.path}: crop 'landmarks' needs at least 2 landmarks")
        p = record.landmarks[use]
        lo, hi = p.min(0), p.max(0)
        cx, cy = (lo + hi) / 2.0 + 0.5
        side = margin * max(float((hi - lo).max()), 1.0)
    else:
        cx, cy, side = W / 2.0, H / 2.0, float(max(W, H))
    return cx - side / 2.0, cy - side / 2.0, side


def crop_image(im: Image.Image, box, size: int) -> Image.Image:
    """Resize the square ``box = (Lx, Ly, side)`` (corner coordinates) of ``im`` to
    ``size x size`` (antialiased bilinear; black outside the image)."""
    Lx, Ly, side = box
    W, H = im.size
    pad_l = max(0, int(math.ceil(-Lx)))
    pad_t = max(0, int(math.ceil(-Ly)))
    pad_r = max(0, int(math.ceil(Lx + side - W)))
    pad_b = max(0, int(math.ceil(Ly + side - H)))
    if pad_l or pad_t or pad_r or pad_b:
        canvas = Image.new(im.mode, (W + pad_l + pad_r, H + pad_t + pad_b))
        canvas.paste(im, (pad_l, pad_t))
        im, Lx, Ly = canvas, Lx + pad_l, Ly + pad_t
    return im.resize((size, size), Image.BILINEAR, box=(Lx, Ly, Lx + side, Ly + side))


def photo_mask(M: np.ndarray, image_size, size: int) -> torch.Tensor:
    """``(1, size, size)`` float32: 1 where the crop pixel's centre maps inside the photo's
    pixel centres (``0 <= p <= W - 1``, ``0 <= p <= H - 1``), 0 on the black padding of a crop
    that reaches past the photo. ``M (2, 3)``: image pixels -> crop pixels (``crop_similarity``),
    ``image_size = (W, H)``."""
    W, H = image_size
    A, b = M[:, :2], M[:, 2]
    q = np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1).reshape(-1, 2).astype(np.float64)
    p = (q - b) @ np.linalg.inv(A).T  # crop px -> image px (pixel centres)
    eps = 1e-9
    inside = ((p[:, 0] >= -eps) & (p[:, 0] <= W - 1 + eps)
              & (p[:, 1] >= -eps) & (p[:, 1] <= H - 1 + eps))
    return torch.from_numpy(inside.reshape(1, size, size).astype(np.float32))


def resized_photo_mask(image_size, box, size: int) -> Optional[np.ndarray]:
    """The photo-content mask of :func:`crop_image`'s crop, ``(size, size)`` bool, or None when
    the box lies inside the photo (all content). The crop's own resampler is run on a white
    image, so a crop pixel that the antialiased reduction blends with the padding is not
    content (the pixel-centre test of :func:`photo_mask` would keep it)."""
    Lx, Ly, side = box
    W, H = image_size
    if Lx >= 0 and Ly >= 0 and Lx + side <= W and Ly + side <= H:
        return None
    white = crop_image(Image.new("L", (int(W), int(H)), 255), box, size)
    return np.asarray(white) == 255


def _mask_tensor(content: Optional[np.ndarray], size: int) -> torch.Tensor:
    """``(1, size, size)`` float32 from a bool mask (None = all ones)."""
    if content is None:
        return torch.ones(1, size, size)
    return torch.from_numpy(content[None].astype(np.float32))


def transform_points(points: np.ndarray, box, size: int) -> np.ndarray:
    """Image pixels -> crop pixels: ``(p + 0.5 - L) * size / side - 0.5``; ``points (..., 2)``."""
    Lx, Ly, side = box
    k = size / side
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 0] = (out[..., 0] + 0.5 - Lx) * k - 0.5
    out[..., 1] = (out[..., 1] + 0.5 - Ly) * k - 0.5
    return out


def transform_theta(theta: np.ndarray, box, size: int) -> np.ndarray:
    """theta of the full image -> theta of the crop (t as points, log s + log(size / side))."""
    theta = np.array(theta, dtype=np.float64, copy=True)
    theta[3:5] = transform_points(theta[3:5], box, size)
    theta[5] += math.log(size / box[2])
    return theta


class FaceDataset(Dataset):
    """Cropped, resized faces from a list of :class:`Record`.

    Args:
        records: from :mod:`mmstn_runtime.learning.data.readers`.
        size: crop side S in pixels (the localiser input).
        crop: one of ``CROP_MODES``.
        margin: box side / face extent.
        n_landmarks: L for records without landmarks.
        n_params: 6 + D for the NaN theta of non-synthetic records.
        cache: keep the cropped 8-bit images in memory after the first read (with
            ``augment``: the decoded images, cropped afresh each time).
        strict: raise on an unreadable image instead of marking it.
        augment: random similarity, colour jitter and occlusion of each read
            (:mod:`mmstn_runtime.learning.data.augment`); None or disabled = plain crops.
    """

    def __init__(self, records: Sequence[Record], size: int = 224, crop: str = "auto",
                 margin: float = 1.3, n_landmarks: Optional[int] = None, n_params: int = 16,
                 cache: bool = False, strict: bool = False,
                 augment: Optional[AugmentSettings] = None):
        if crop not in CROP_MODES:
            raise ValueError(f"crop must be one of {', '.join(CROP_MODES)}, got {crop!r}")
        self.records = list(records)
        self.size = int(size)
        self.crop = crop
        self.margin = float(margin)
        schemes = {r.scheme for r in self.records if r.scheme is not None}
        if len(schemes) > 1:
            raise ValueError(f"records mix landmark schemes {sorted(schemes)}")
        self.scheme = schemes.pop() if schemes else None
        if n_landmarks is None:
            n_landmarks = next((len(r.confidence) for r in self.records if r.confidence is not None), 0)
        self.n_landmarks = int(n_landmarks)
        self.n_params = int(n_params)
        self.strict = strict
        self._cache = {} if cache else None
        self.augment = augment if augment is not None and augment.enabled else None

    def __len__(self) -> int:
        return len(self.records)

    def _load(self, rec: Record):
        try:
            return read_image(rec.path).image  # upright, 8-bit RGB; too large = unreadable
        except ImageReadError:
            if self.strict:
                raise
            return None

    def _sample(self, i: int, pix: np.ndarray, box, M: np.ndarray, mask) -> dict:
        """The sample dict: ``pix (S, S, 3)`` uint8, ``M (2, 3)`` image px -> crop px (labels
        and a synthetic record's theta follow it), ``mask (1, S, S)`` the crop's photo content."""
        rec = self.records[i]
        L = self.n_landmarks
        image = torch.from_numpy(np.ascontiguousarray(pix.transpose(2, 0, 1))).float() / 255.0
        if rec.landmarks is not None:
            lms = warp_points(rec.landmarks, M)
            conf = np.asarray(rec.confidence, np.float32)
        else:
            lms = np.full((L, 2), np.nan)
            conf = np.zeros(L, np.float32)
        theta = (warp_theta(rec.extra["theta"], M) if "theta" in rec.extra
                 else np.full(self.n_params, np.nan))
        return {"ok": True, "index": i, "image": image,
                "landmarks": torch.from_numpy(lms.astype(np.float32)),
                "confidence": torch.from_numpy(conf), "theta": torch.from_numpy(theta),
                "box": torch.tensor(box, dtype=torch.float64), "image_mask": mask}

    def _augmented(self, i: int) -> dict:
        rec = self.records[i]
        S = self.size
        # the decoded photo, keyed by its path: faces of one photo (and a face listed several
        # times, data.real_repeat) share it
        im = self._cache.get(rec.path) if self._cache is not None else None
        if im is None:
            im = self._load(rec)
            if im is None:
                return {"ok": False, "index": i, "path": rec.path}
            if self._cache is not None:
                self._cache[rec.path] = im
        box = crop_box(rec, im.size, self.crop, self.margin)
        d = draw(self.augment, rng_from_torch())
        M = crop_similarity(box, S, d)
        pix = np.asarray(warp_image(im, M, S), dtype=np.uint8)
        out = self._sample(i, pix, box, M, photo_mask(M, im.size, S))  # exact: the affine warp does not blend the border
        out["image"] = colour_and_occlusion(out["image"], d)
        return out

    def __getitem__(self, i: int) -> dict:
        if self.augment is not None:
            return self._augmented(i)
        rec = self.records[i]
        S = self.size
        cached = self._cache.get(i) if self._cache is not None else None
        if cached is None:
            im = self._load(rec)
            if im is None:
                return {"ok": False, "index": i, "path": rec.path}
            box = crop_box(rec, im.size, self.crop, self.margin)
            pix = np.asarray(crop_image(im, box, S), dtype=np.uint8)
            content = resized_photo_mask(im.size, box, S)
            if self._cache is not None:
                self._cache[i] = (pix, box, content)
        else:
            pix, box, content = cached
        return self._sample(i, pix, box, crop_similarity(box, S), _mask_tensor(content, S))

def collate_with_flips(samples: List[dict], scheme: Optional[str], flips: bool = True) -> dict:
    """Stack the readable samples and append their horizontal flips.

    Returns a dict with ``images (2B, 3, S, S)`` (or B without flips), ``image_mask
    (2B, 1, S, S)`` (1 where a pixel is photo content, 0 on a crop's padding), ``landmarks``,
    ``confidence``, ``theta (B, 6 + D)`` (originals only), ``index (B,)``, ``n`` = B,
    ``n_skipped`` (unreadable images) and ``skipped`` (their paths).
    """
    good = [s for s in samples if s["ok"]]
    skipped = [s["path"] for s in samples if not s["ok"]]
    if not good:
        return {"n": 0, "n_skipped": len(skipped), "skipped": skipped}
    images = torch.stack([s["image"] for s in good])
    lms = torch.stack([s["landmarks"] for s in good])
    conf = torch.stack([s["confidence"] for s in good])
    batch = {"n": len(good), "n_skipped": len(skipped), "skipped": skipped,
             "theta": torch.stack([s["theta"] for s in good]),
             "index": torch.tensor([s["index"] for s in good]),
             "box": torch.stack([s["box"] for s in good])}
    image_mask = torch.stack([s["image_mask"] for s in good])  # (B, 1, S, S)
    if flips:
        S = images.shape[-1]
        if scheme is not None and lms.shape[1]:
            perm = torch.from_numpy(flip_permutation(scheme))
            flms = lms[:, perm].clone()
            flms[..., 0] = (S - 1) - flms[..., 0]
            fconf = conf[:, perm]
        else:
            flms, fconf = lms.clone(), conf.clone()
        images = torch.cat([images, images.flip(-1)])
        image_mask = torch.cat([image_mask, image_mask.flip(-1)])
        lms = torch.cat([lms, flms])
        conf = torch.cat([conf, fconf])
    batch.update(images=images, landmarks=lms, confidence=conf, image_mask=image_mask)
    return batch


class ResumableSampler(Sampler):
    """A :class:`DistributedSampler` (``set_epoch`` reshuffles) that can start mid-epoch.

    Rank r of W takes positions r, r + W, ... of the epoch's permutation, so the union of the
    ranks' first k batches of size B / W equals the first k batches of size B of one process.
    ``skip`` local samples are dropped at the start of the next iteration (the resume point).
    """

    def __init__(self, dataset, num_replicas: int = 1, rank: int = 0, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = True):
        self.base = DistributedSampler(dataset, num_replicas=num_replicas, rank=rank,
                                       shuffle=shuffle, seed=seed, drop_last=drop_last)
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = int(skip)

    def __iter__(self) -> Iterator[int]:
        it = iter(self.base)
        for _ in range(self.skip):
            next(it, None)
        return it

    def __len__(self) -> int:
        return max(0, len(self.base) - self.skip)
