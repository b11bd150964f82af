"""Reading landmark files and images.

``read_pts(path) -> (L, 2) float64`` pixels (iBUG .pts: ``version: 1``, ``n_points: N``,
``{``, N lines ``x y``, ``}``); ``load_image(path) -> (1, C, H, W)`` float32 in [0, 1].
"""
from __future__ import annotations

import os

import numpy as np
import torch
from PIL import Image

from mmstn_runtime.atomic import atomic_path, save_pil

__all__ = ["read_pts", "write_pts", "load_image", "save_image"]


def read_pts(path) -> np.ndarray:
    """Read an iBUG ``.pts`` file as ``(n_points, 2)`` float64 pixel coordinates.

    Raises:
        ValueError: a malformed file; the message names the file and the line.
    """
    path = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            lines = [ln.strip() for ln in f]
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text .pts file") from None
    lines = [ln for ln in lines if ln]
    n = None
    i = 0
    while i < len(lines) and lines[i] != "{":
        key, _, val = lines[i].partition(":")
        if key.strip() == "n_points":
            try:
                n = int(val)
            except ValueError:
                raise ValueError(f"{path}: n_points must be an integer, got {val.strip()!r}") from None
        elif key.strip() != "version":
            raise ValueError(f"{path}: expected 'version:', 'n_points:' or '{{', got {lines[i]!r}")
        i += 1
    if n is None:
        raise ValueError(f"{path}: no 'n_points:' header")
    if i == len(lines):
        raise ValueError(f"{path}: no '{{' before the points")
    try:
        end = lines.index("}", i + 1)
    except ValueError:
        raise ValueError(f"{path}: no closing '}}'") from None
    body = lines[i + 1:end]
    if len(body) != n:
        raise ValueError(f"{path}: n_points is {n} but {len(body)} points follow")
    pts = np.empty((n, 2))
    for j, ln in enumerate(body):
        parts = ln.split()
        try:
            if len(parts) != 2:
                raise ValueError
            pts[j] = [float(parts[0]), float(parts[1])]
        except ValueError:
            raise ValueError(f"{path}: point {j + 1} must be 'x y', got {ln!r}") from None
    return pts


def write_pts(path, points) -> None:
    """Write ``points (N, 2)`` as an iBUG ``.pts`` file."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {points.shape}")
    lines = [f"{x:.6f} {y:.6f}" for x, y in points]
    with atomic_path(path) as temporary:
        temporary.write_text(f"version: 1\nn_points: {len(points)}\n{{\n" + "\n".join(lines) + "\n}\n", encoding="utf-8")


def load_image(path, mode: str = "RGB") -> torch.Tensor:
    """Load an image as ``(1, C, H, W)`` float32 in [0, 1] (C = 3 for "RGB", 1 for "L").

    Raises:
        ValueError: not an image Pillow can read; the message names the file.
    """
    path = os.fspath(path)
    try:
        with Image.open(path) as im:
            im = im.convert(mode)
            a = np.asarray(im, dtype=np.float32) / 255.0
    except (OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"{path}: not a readable image ({type(e).__name__})") from None
    if a.ndim == 2:
        a = a[..., None]
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]


def save_image(path, image: torch.Tensor) -> None:
    """Save ``(C, H, W)`` or ``(1, C, H, W)`` in [0, 1] (C = 1 or 3) as an 8-bit image."""
    x = image.detach().cpu()
    if x.ndim == 4:
        x = x[0]
    if x.ndim != 3 or x.shape[0] not in (1, 3):
        raise ValueError(f"image must be (C, H, W) with C = 1 or 3, got {tuple(image.shape)}")
    a = (x.clamp(0, 1).numpy().transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8)
    save_pil(Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a), path)
