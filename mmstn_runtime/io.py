"""Reading landmark files and images: the one image decoder of the runtime.

``read_pts(path) -> (L, 2) float64`` pixels (iBUG .pts: ``version: 1``, ``n_points: N``,
``{``, N lines ``x y``, ``}``), 0-based: the files are 1-based (the 300-W / iBUG annotators'
convention, top-left pixel centre = (1, 1)), so 1 is subtracted on reading and added back by
``write_pts``, and everything in between (crops, flips, fits, predictions) is 0-based; ``read_image(path) -> DecodedImage`` (an upright 8-bit PIL
image and the factor it was reduced by); ``load_image(path) -> (1, C, H, W)`` float32 in [0, 1].

Every command that reads a photo (fit, detect, normalize, train, eval) goes through
:func:`read_image`, so all of them see the same pixels:

- **Orientation**: the EXIF orientation tag is applied (the transposes of ``ImageOps.exif_transpose``, also to reduced decodes): the image
  is the one a viewer shows, and landmark files (``.pts``) refer to that frame, at full
  resolution.
- **Bit depth**: 16-bit grayscale (``I;16*``) and 32-bit integer / float images are scaled by
  their bit depth to 8 bits (Pillow's own ``convert("RGB")`` clips them, which turns most of a
  16-bit photo white); grayscale, palette, RGBA (alpha dropped), CMYK and 1-bit images become RGB.
- **Size**: an image of more than ``MAX_DECODE_PIXELS`` pixels is not decoded whole. With
  ``work_pixels`` (paths that need only face crops: fit, detect, normalize) a larger image is
  decoded reduced by an integer factor k (JPEG: ``Image.draft``, scaled in the DCT, never
  decoded whole; other formats: ``Image.reduce`` after decoding, allowed up to
  ``MAX_DECODE_PIXELS``), so that it has at most ``work_pixels`` pixels. An image over the limit
  that cannot be reduced, and a decompression bomb (``PIL.Image.DecompressionBombError``), are
  unreadable (:class:`ImageReadError`), which the batch commands skip and count.
  Pixel ``(x, y)`` of an image reduced by k is full-resolution ``((x + 0.5) k - 0.5, ...)``.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from mmstn_format.atomic import atomic_path, save_pil
from mmstn_format.files import not_a_regular_file

__all__ = ["read_pts", "write_pts", "read_image", "load_image", "save_image", "DecodedImage",
           "ImageReadError", "image_to_tensor", "tensor_to_image", "MAX_DECODE_PIXELS", "WORK_PIXELS",
           "to_full_resolution"]

#: the most pixels an image is decoded with at full resolution (64 Mpx: 192 MB as 8-bit RGB)
MAX_DECODE_PIXELS = 64_000_000
#: the pixel budget of the paths that need only face crops (fit, detect, normalize)
WORK_PIXELS = 16_000_000


class ImageReadError(ValueError):
    """An image that cannot be read (corrupt, not an image, too large); names the file."""


def read_pts(path) -> np.ndarray:
    """Read an iBUG ``.pts`` file as ``(n_points, 2)`` float64 **0-based** pixel coordinates.

    The file's values are 1-based (the iBUG / 300-W convention: the centre of the top-left
    pixel is (1, 1)); the result is the file's values minus 1, so that pixel centres are
    integers from 0 (the runtime's convention, docs/conventions.md). :func:`write_pts` adds the 1
    back: ``write_pts(p, read_pts(f))`` writes ``f``'s values.

    Raises:
        ValueError: a malformed file (or a FIFO, a device: never opened); the message names
            the file and the line.
    """
    path = os.fspath(path)
    problem = not_a_regular_file(path)
    if problem is not None and problem != "no such file":  # a FIFO would block the open forever
        raise ValueError(f"{path}: {problem}")
    try:
        with open(path, "r", encoding="utf-8-sig") as f:  # a UTF-8 byte-order mark is accepted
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
            pts[j] = [float(parts[0]) - 1.0, float(parts[1]) - 1.0]
        except ValueError:
            raise ValueError(f"{path}: point {j + 1} must be 'x y', got {ln!r}") from None
    return pts


def write_pts(path, points) -> None:
    """Write ``points (N, 2)`` (0-based px) as an iBUG ``.pts`` file (1-based: the values + 1,
    the inverse of :func:`read_pts`); NaN points are written as ``nan nan``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {points.shape}")
    lines = [f"{x:.6f} {y:.6f}" for x, y in points + 1.0]
    with atomic_path(path) as temporary:
        temporary.write_text(f"version: 1\nn_points: {len(points)}\n{{\n" + "\n".join(lines) + "\n}\n", encoding="utf-8")


@dataclass
class DecodedImage:
    """An upright 8-bit image (mode ``RGB`` or ``L``) and the factor it was reduced by.

    ``full_size`` = (W, H) of the upright image at full resolution; ``scale`` = k (1 = full).
    """
    image: Image.Image
    scale: int
    full_size: tuple


def to_full_resolution(points, scale: float) -> np.ndarray:
    """Pixel coordinates ``(..., 2)`` in an image reduced by ``scale`` -> full resolution."""
    return (np.asarray(points, dtype=np.float64) + 0.5) * scale - 0.5


#: EXIF orientation tag -> the transpose that shows the image upright (as ImageOps.exif_transpose)
_ORIENTATION = {2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180,
                4: Image.Transpose.FLIP_TOP_BOTTOM, 5: Image.Transpose.TRANSPOSE,
                6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
                8: Image.Transpose.ROTATE_90}


def _to_8bit(im: Image.Image, mode: str) -> Image.Image:
    """Any Pillow mode -> ``mode`` ("RGB" or "L"), high bit depths scaled, not clipped."""
    if im.mode.startswith("I;16") or im.mode in ("I", "F"):
        a = np.asarray(im)
        if im.mode.startswith("I;16"):
            top = 65535.0
        else:  # 32-bit integer or float: PNG/TIFF 16-bit grey often arrives as "I"
            hi = float(np.nanmax(a)) if a.size else 0.0
            top = 1.0 if (im.mode == "F" and hi <= 1.0) else 255.0 if hi <= 255 else 65535.0 if hi <= 65535 else hi
        a = np.clip(np.nan_to_num(a.astype(np.float64) / top), 0.0, 1.0)
        im = Image.fromarray((a * 255.0 + 0.5).astype(np.uint8), "L")
    elif im.mode in ("P", "PA") or (im.mode == "LA" and mode == "RGB"):
        im = im.convert("RGBA")
    return im if im.mode == mode else im.convert(mode)


def read_image(path, mode: str = "RGB", work_pixels=None) -> DecodedImage:
    """Decode an image upright (EXIF orientation applied) as 8-bit ``mode`` ("RGB" or "L").

    Args:
        work_pixels: reduce an image of more pixels than this by an integer factor (JPEG at
            decode time) so that it fits; None = full resolution only (then an image of more
            than ``MAX_DECODE_PIXELS`` is unreadable).

    Raises:
        ImageReadError: not an image Pillow can read, or too large; the message names the file.
    """
    path = os.fspath(path)
    problem = not_a_regular_file(path)
    if problem is not None and problem != "no such file":  # a FIFO would block the open forever
        raise ImageReadError(f"{path}: {problem}")
    try:
        with warnings.catch_warnings():
            # the size limit is ours (MAX_DECODE_PIXELS); Pillow's bomb *error* is still caught
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                W, H = im.size
                limit = MAX_DECODE_PIXELS if work_pixels is None else min(MAX_DECODE_PIXELS, work_pixels)
                k = 1
                while math.ceil(W / k) * math.ceil(H / k) > limit:
                    k *= 2
                if k > 1 and work_pixels is not None and im.format == "JPEG":
                    im.draft(im.mode if im.mode in ("RGB", "L") else None,
                             (math.ceil(W / k), math.ceil(H / k)))
                    k = int(round(W / im.size[0]))
                elif k > 1 and (work_pixels is None or W * H > MAX_DECODE_PIXELS):
                    raise ImageReadError(f"{path}: too large to decode ({W} x {H} px, more than "
                                         f"{MAX_DECODE_PIXELS / 1e6:g} Mpx)")
                orientation = im.getexif().get(0x0112, 1)
                im.load()
                if k > 1 and im.size == (W, H):
                    im = im.reduce(k)
                if orientation in _ORIENTATION:
                    im = im.transpose(_ORIENTATION[orientation])
                im = _to_8bit(im, mode)
    except ImageReadError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError, MemoryError) as e:
        kind = "too large, a decompression bomb" if isinstance(e, Image.DecompressionBombError) else type(e).__name__
        raise ImageReadError(f"{path}: not a readable image ({kind})") from None
    full = (W, H) if orientation in (1, 2, 3, 4) else (H, W)
    return DecodedImage(im, k, full)


def load_image(path, mode: str = "RGB", work_pixels=None) -> torch.Tensor:
    """Load an image as ``(1, C, H, W)`` float32 in [0, 1] (C = 3 for "RGB", 1 for "L"),
    through :func:`read_image` (upright, bit depth scaled; full resolution unless reduced by
    ``work_pixels``: use :func:`read_image` to learn the factor).

    Raises:
        ImageReadError (a ValueError): not an image Pillow can read; the message names the file.
    """
    return image_to_tensor(read_image(path, mode, work_pixels).image)


def image_to_tensor(im: Image.Image) -> torch.Tensor:
    """An 8-bit PIL image -> ``(1, C, H, W)`` float32 in [0, 1]."""
    a = np.asarray(im, dtype=np.float32) / 255.0
    if a.ndim == 2:
        a = a[..., None]
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]


def tensor_to_image(image: torch.Tensor) -> Image.Image:
    """``(C, H, W)`` or ``(1, C, H, W)`` in [0, 1] (C = 1 or 3) -> an 8-bit PIL image."""
    x = image.detach().cpu()
    if x.ndim == 4:
        x = x[0]
    if x.ndim != 3 or x.shape[0] not in (1, 3):
        raise ValueError(f"image must be (C, H, W) with C = 1 or 3, got {tuple(image.shape)}")
    a = (x.clamp(0, 1).numpy().transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8)
    return Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a)


def save_image(path, image: torch.Tensor) -> None:
    """Save ``(C, H, W)`` or ``(1, C, H, W)`` in [0, 1] (C = 1 or 3) as an 8-bit image."""
    save_pil(tensor_to_image(image), path)
