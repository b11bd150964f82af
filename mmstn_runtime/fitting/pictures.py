"""The pictures `mmstn fit` and `mmstn normalize` both write: a face's overlay (the model's grid
and landmarks on the photo, with a legend) and a contact sheet of named faces.

Pixels are 0-based with pixel centres at integers (docs/conventions.md): a point (x, y) is
drawn at the centre of pixel (x, y) in both matplotlib's ``imshow`` (extent -0.5 .. W - 0.5)
and PIL's drawing (a cell resized by k maps x to (x + 0.5) k - 0.5).
"""
from __future__ import annotations

import math
import os
from typing import List, Optional, Sequence

import numpy as np
from PIL import Image, ImageDraw

from mmstn_format.atomic import atomic_path, save_pil

__all__ = ["grid_lines", "write_overlay", "face_cell", "named_contact_sheet", "detection_overlay"]

#: the overlay's grid: about one line per this many photo pixels of the face, within the bounds
GRID_PX_PER_LINE = 12.0
GRID_LINES = (4, 24)


def grid_lines(face_px: float) -> int:
    """How many grid rows (and columns) an overlay draws for a face ``face_px`` pixels across:
    one per ``GRID_PX_PER_LINE`` px, clamped to ``GRID_LINES`` (a small face keeps a sparse
    grid that does not hide it)."""
    return int(np.clip(round(face_px / GRID_PX_PER_LINE), *GRID_LINES))


def _face_square(points: np.ndarray, W: int, H: int, margin: float = 2.0):
    """(left, top, side) of a square of ``margin`` x the points' extent about their centre,
    clipped to the photo."""
    p = points[np.isfinite(points).all(1)]
    lo, hi = p.min(0), p.max(0)
    side = float(max(hi - lo)) * margin
    cx, cy = (lo + hi) / 2
    left, top = max(-0.5, cx - side / 2), max(-0.5, cy - side / 2)
    right, bottom = min(W - 0.5, cx + side / 2), min(H - 0.5, cy + side / 2)
    return left, top, right, bottom


def write_overlay(path, photo, points, valid, predicted, available, given=None,
                  title: Optional[str] = None, given_label: str = "given landmarks") -> None:
    """The face's region of ``photo`` with the model's grid at theta, its landmarks (x) and,
    when given, the landmarks it was fitted or compared to (o); a legend says which is which.

    Args:
        photo: ``(C, H, W)`` float in [0, 1] (tensor or array).
        points: ``(H', W', 2)`` px, the STN's sampling grid (``STNOutput.points``).
        valid: ``(H', W')`` 1 inside the face region of the geometry image.
        predicted: ``(L, 2)`` px, the model's landmarks at theta.
        available: ``(L,)`` bool, the points the model defines.
        given: ``(L, 2)`` px or None; ``given_label`` its legend entry.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = np.asarray(photo.detach().cpu() if hasattr(photo, "detach") else photo)
    img = img.transpose(1, 2, 0)
    H, W = img.shape[:2]
    P = np.asarray(points.detach().cpu() if hasattr(points, "detach") else points, np.float64)
    V = np.asarray(valid.cpu() if hasattr(valid, "cpu") else valid) > 0
    pred = np.asarray(predicted, np.float64)
    avail = np.asarray(available, bool)
    left, top, right, bottom = _face_square(pred[avail], W, H)
    n = grid_lines(max(np.ptp(pred[avail], 0)))
    step = max(1, int(math.ceil(max(P.shape[:2]) / n)))
    px = max(right - left, bottom - top)
    size_in = max(3.0, min(8.0, px / 100.0))
    fig = plt.figure(figsize=(size_in * (right - left) / px, size_in * (bottom - top) / px), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(img.squeeze() if img.shape[2] == 1 else img, cmap="gray",
              extent=(-0.5, W - 0.5, H - 0.5, -0.5), interpolation="bilinear")
    lw = 0.6
    for r in list(range(0, P.shape[0], step)) + [P.shape[0] - 1]:
        row = np.where(V[r][:, None], P[r], np.nan)
        ax.plot(row[:, 0], row[:, 1], "-", color="cyan", lw=lw, alpha=0.6)
    for c in list(range(0, P.shape[1], step)) + [P.shape[1] - 1]:
        col = np.where(V[:, c][:, None], P[:, c], np.nan)
        ax.plot(col[:, 0], col[:, 1], "-", color="cyan", lw=lw, alpha=0.6,
                label="model grid at theta" if c == 0 else None)
    ms = 4
    if given is not None:
        g = np.asarray(given, np.float64)
        ax.plot(g[avail, 0], g[avail, 1], "o", ms=ms, mfc="none", color="lime", label=given_label)
    ax.plot(pred[avail, 0], pred[avail, 1], "x", ms=ms, color="red", label="model landmarks at theta")
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)
    ax.axis("off")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.7, title=title, title_fontsize=7)
    with atomic_path(path) as temporary:
        fig.savefig(temporary, dpi=100, format="png")
    plt.close(fig)


def face_cell(photo: Image.Image, landmarks, available, texture, name: str,
              margin: float = 1.4) -> dict:
    """A contact-sheet cell of one face: the photo cut square about its landmarks (``margin``
    x their extent), the landmarks in that cut, its texture ``(C, h, w)`` and its name."""
    pts = np.asarray(landmarks, np.float64)
    avail = np.asarray(available, bool) & np.isfinite(pts).all(1)
    lo, hi = pts[avail].min(0), pts[avail].max(0)
    side = float(max(hi - lo)) * margin
    cx, cy = (lo + hi) / 2
    left, top = cx - side / 2, cy - side / 2
    # PIL crops on pixel edges: the cut [left - 0.5 ... ] keeps pixel centres at integers
    crop = photo.convert("RGB").crop((int(round(left)), int(round(top)),
                                      int(round(left)) + max(2, int(round(side))),
                                      int(round(top)) + max(2, int(round(side)))))
    return {"crop": crop, "crop_landmarks": pts - np.array([round(left), round(top)]),
            "available": avail, "texture": texture, "name": name}


def _texture_pil(x) -> Image.Image:
    a = np.asarray(x.detach().cpu().clamp(0, 1) if hasattr(x, "detach") else np.clip(x, 0, 1))
    a = (a.transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)
    return Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a).convert("RGB")


def named_contact_sheet(cells: Sequence[dict], cell: int = 160, columns: int = 4) -> Image.Image:
    """Per face: its crop with the landmarks, its texture, and its name below both."""
    n = len(cells)
    cols = max(1, min(columns, n))
    rows = int(math.ceil(n / cols))
    label = 14
    sheet = Image.new("RGB", (cols * 2 * cell, rows * (cell + label)), (255, 255, 255))
    draw_sheet = ImageDraw.Draw(sheet)
    for i, c in enumerate(cells):
        crop = c["crop"].convert("RGB")
        k = cell / crop.size[0]
        crop = crop.resize((cell, cell), Image.BILINEAR)
        draw = ImageDraw.Draw(crop)
        for (x, y), a in zip(c["crop_landmarks"], c["available"]):
            if a and np.isfinite(x) and np.isfinite(y):
                x, y = (x + 0.5) * k - 0.5, (y + 0.5) * k - 0.5
                draw.ellipse([x - 1.5, y - 1.5, x + 1.5, y + 1.5], fill=(0, 255, 0))
        tex = _texture_pil(c["texture"]).resize((cell, cell), Image.BILINEAR)
        x0, y0 = (i % cols) * 2 * cell, (i // cols) * (cell + label)
        sheet.paste(crop, (x0, y0))
        sheet.paste(tex, (x0 + cell, y0))
        draw_sheet.text((x0 + 3, y0 + cell + 1), str(c["name"])[:40], fill=(0, 0, 0))
    return sheet


def write_contact_sheet(cells: List[dict], path) -> None:
    save_pil(named_contact_sheet(cells), os.fspath(path))


__all__ += ["write_contact_sheet"]


def detection_overlay(photo: Image.Image, faces, max_side: int = 1024) -> Image.Image:
    """The photo (reduced to ``max_side`` px at most) with each detected face's box, its index
    k (``STEM_k``), HOG score and CNN check (``verify_score``), and its 68 points.

    ``faces``: :class:`~mmstn_runtime.fitting.detect.Face` in ``photo``'s pixels."""
    im = photo.convert("RGB")
    k = min(1.0, max_side / max(im.size))
    if k < 1.0:
        im = im.resize((max(1, round(im.size[0] * k)), max(1, round(im.size[1] * k))), Image.BILINEAR)
    draw = ImageDraw.Draw(im)
    to = lambda v: (np.asarray(v, np.float64) + 0.5) * k - 0.5  # noqa: E731  (pixel centres)
    for i, f in enumerate(faces):
        x0, y0, x1, y1 = to(f.box)
        draw.rectangle([x0, y0, x1, y1], outline=(255, 200, 0), width=2)
        label = f"{i}: {f.score:+.2f}" + ("" if f.verify_score is None else f" cnn {f.verify_score:.2f}")
        draw.rectangle([x0, max(0, y0 - 12), x0 + 7 * len(label), max(0, y0 - 12) + 12], fill=(255, 200, 0))
        draw.text((x0 + 2, max(0, y0 - 12)), label, fill=(0, 0, 0))
        for x, y in to(f.landmarks):
            draw.ellipse([x - 1.5, y - 1.5, x + 1.5, y + 1.5], fill=(0, 255, 0))
    return im
