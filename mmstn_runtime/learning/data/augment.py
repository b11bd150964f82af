"""Training augmentation of face crops: random similarity (scale, rotation, translation) of the
crop box, colour jitter, grey-scale and random occluding patches.

The geometric part is one similarity ``M`` (2 x 3) from image pixels to crop pixels (pixel
centres at integers, as everywhere in the runtime): the crop box ``(Lx, Ly, side)`` (corner
coordinates) scaled by ``z``, rotated by ``a`` about its centre and shifted by ``d`` (a fraction
of ``side``). The image is warped with it (Pillow's affine transform, bilinear, black outside),
the landmarks and a synthetic record's theta go through the same map, so labels stay exact.
Flips are not drawn here: every batch holds each image and its mirror (the Siamese loss).

Draws come from a numpy Generator seeded from torch's global RNG per sample, so a run restored
from a checkpoint (which stores the RNG state) draws the same augmentations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

__all__ = ["AugmentSettings", "AugmentDraw", "draw", "crop_similarity", "warp_image",
           "warp_points", "warp_theta", "colour_and_occlusion"]


@dataclass(frozen=True)
class AugmentSettings:
    """Ranges of the random augmentation (the config's ``[augment]`` table).

    scale: box side multiplied by exp(U(-scale, scale)); rotate_deg: in-plane rotation
    U(-rotate_deg, rotate_deg); translate: shift U(-translate, translate) x side in x and y;
    brightness, contrast, saturation: factors 1 + U(-v, v); grayscale: probability;
    occlusion: probability of one patch; occlusion_size: its largest side / crop side.
    """
    enabled: bool = False
    scale: float = 0.1
    rotate_deg: float = 15.0
    translate: float = 0.05
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    grayscale: float = 0.05
    occlusion: float = 0.3
    occlusion_size: float = 0.4

    @classmethod
    def from_config(cls, table: dict) -> "AugmentSettings":
        return cls(**{f.name: table[f.name] for f in fields(cls) if f.name in table})


@dataclass(frozen=True)
class AugmentDraw:
    """One sample's random draw (see :class:`AugmentSettings`)."""
    log_zoom: float
    angle: float  # radians, image plane (x right, y down), counter-clockwise on screen
    shift: tuple  # (dx, dy) fractions of the box side
    brightness: float
    contrast: float
    saturation: float
    gray: bool
    patch: Optional[tuple]  # (x0, y0, w, h) fractions of the crop side, or None
    patch_colour: tuple


def draw(settings: AugmentSettings, rng: np.random.Generator) -> AugmentDraw:
    """Draw one sample's augmentation from ``rng``."""
    u = rng.uniform
    s = settings
    patch = None
    if rng.random() < s.occlusion:
        w, h = u(0.1, 1.0, 2) * s.occlusion_size
        x0, y0 = u(0.0, 1.0 - w), u(0.0, 1.0 - h)
        patch = (float(x0), float(y0), float(w), float(h))
    return AugmentDraw(log_zoom=float(u(-s.scale, s.scale)),
                       angle=math.radians(float(u(-s.rotate_deg, s.rotate_deg))),
                       shift=tuple(float(v) for v in u(-s.translate, s.translate, 2)),
                       brightness=1.0 + float(u(-s.brightness, s.brightness)),
                       contrast=1.0 + float(u(-s.contrast, s.contrast)),
                       saturation=1.0 + float(u(-s.saturation, s.saturation)),
                       gray=bool(rng.random() < s.grayscale), patch=patch,
                       patch_colour=tuple(float(v) for v in rng.random(3)))


def rng_from_torch() -> np.random.Generator:
    """A numpy Generator seeded from torch's global RNG (restored on resume)."""
    return np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,)).item()))


def crop_similarity(box, size: int, d: Optional[AugmentDraw] = None) -> np.ndarray:
    """``M (2, 3)``: image pixels -> crop pixels of the box ``(Lx, Ly, side)`` resized to
    ``size``, with the draw's zoom, rotation and shift (None = the plain crop)."""
    Lx, Ly, side = (float(v) for v in box)
    cx, cy = Lx + side / 2.0, Ly + side / 2.0  # corner coordinates
    a = z = 0.0
    dx = dy = 0.0
    if d is not None:
        a, z = d.angle, d.log_zoom
        dx, dy = d.shift[0] * side, d.shift[1] * side
    k = size / (side * math.exp(z))
    c, s = math.cos(a), math.sin(a)
    R = np.array([[c, s], [-s, c]])  # counter-clockwise on screen (y down)
    A = k * R
    centre = np.array([cx + dx, cy + dy])
    # q + 0.5 = A (p + 0.5 - centre) + size / 2
    b = A @ (0.5 - centre) + size / 2.0 - 0.5
    return np.concatenate([A, b[:, None]], 1)


def warp_image(im: Image.Image, M: np.ndarray, size: int) -> Image.Image:
    """The ``size x size`` crop of ``im`` under ``M`` (bilinear, black outside); large
    reductions are pre-reduced by an integer factor so that they do not alias."""
    A = M[:, :2]
    scale = math.sqrt(abs(np.linalg.det(A)))  # crop px per image px
    f = int(1.0 / scale) if scale < 0.5 else 1
    if f > 1:
        im = im.reduce(f)
        M = M.copy()
        M[:, :2] = M[:, :2] * f  # p = f p' + (f - 1) / 2 in pixel-centre coordinates
        M[:, 2] = M[:, 2] + A @ np.full(2, (f - 1) / 2.0)
        A = M[:, :2]
    Ai = np.linalg.inv(A)
    bi = -Ai @ M[:, 2]
    # Pillow maps output corner coordinates to input corner coordinates:
    # P = Ai (Q - 0.5) + bi + 0.5
    off = bi + 0.5 - Ai @ np.full(2, 0.5)
    data = (Ai[0, 0], Ai[0, 1], off[0], Ai[1, 0], Ai[1, 1], off[1])
    return im.transform((size, size), Image.AFFINE, data, resample=Image.BILINEAR)


def warp_points(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``points (..., 2)`` image pixels -> crop pixels (NaN stays NaN)."""
    p = np.asarray(points, np.float64)
    return p @ M[:, :2].T + M[:, 2]


def warp_theta(theta: np.ndarray, M: np.ndarray) -> np.ndarray:
    """theta of the image -> theta of the warped crop: the in-plane rotation composed with r
    (a counter-clockwise turn by a on the screen, y down, is a turn by +a about the camera's z
    axis in the model frame, y up), t mapped as a point, log s + log(zoom)."""
    theta = np.array(theta, dtype=np.float64, copy=True)
    A = M[:, :2]
    k = math.sqrt(abs(np.linalg.det(A)))
    a = math.atan2(A[0, 1], A[0, 0])
    R = Rotation.from_rotvec([0.0, 0.0, a]) * Rotation.from_rotvec(theta[0:3])
    theta[0:3] = R.as_rotvec()
    theta[3:5] = warp_points(theta[3:5], M)
    theta[5] += math.log(k)
    return theta


def colour_and_occlusion(image: torch.Tensor, d: AugmentDraw) -> torch.Tensor:
    """Colour jitter, grey-scale and the occluding patch on ``image (3, S, S)`` in [0, 1]."""
    x = image * d.brightness
    x = (x - x.mean()) * d.contrast + x.mean()
    g = (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2])[None]
    x = g + (x - g) * (0.0 if d.gray else d.saturation)
    if d.patch is not None:
        S = image.shape[-1]
        x0, y0, w, h = (int(round(v * S)) for v in d.patch)
        x = x.clone()
        x[:, y0:y0 + max(h, 1), x0:x0 + max(w, 1)] = torch.tensor(d.patch_colour)[:, None, None]
    return x.clamp(0.0, 1.0)
