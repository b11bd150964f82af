"""The iBUG jaw contour on the grid: one fixed curve of candidate grid points per jaw point.

A fixed surface point cannot be a silhouette point at every pose, so each of the 16 jaw points
iBUG 1-8 and 10-17 (1-based; the chin, 9, stays the fixed vertex of the landmark map, as in eos)
gets a curve of grid nodes along which the runtime (``mmstn_runtime.core.contour``) picks, per
pose, the outermost visible node ("landmark marching", Zhu et al. 3DDFA / HPEN; eos fits the
same contour candidates by nearest image point instead).

Construction, from the source model's eos contour lists (``*_model_contours.json``: the
vertices of the right and the left face outline, from eyebrow height to beside the chin):

1. The frontal outline of one side is the polyline of its contour vertices (mean shape, mm)
   extended to the midline (the mean of the last right and last left vertex). It starts at the
   height of the outer eye corners (iBUG 37, 46) and ends at the midline; the 8 jaw points of
   the side lie at equal arc length (of the frontal projection x, y) along it, ``j / 8`` for
   j = 0..7 (300-W's manual jaw points are evenly spaced in the same way). Their (u, v) is
   interpolated along the same polyline in the embedding: ``boundary (16, 2)``.
2. Each curve is the straight segment in (u, v) from that boundary point towards the nose tip
   (iBUG 31), ``REACH`` of the way, snapped to grid nodes (every node the segment passes,
   in order, outermost first). Horizontal on the cheeks, vertical at the chin.
3. Its outward direction ``outward (16, 3)`` is the unit (x, y, 0) of the mean at the boundary
   point minus the mean at the nose tip: the runtime's "outermost" is the largest projection
   on the image of this direction.
4. ``frontal (16, 2)``: the node the runtime's rule chooses for the mean shape at the frontal
   pose (r = 0), computed here with the same rule in numpy: the documented frontal contour.

All (u, v) follow the grid convention (u = col / (W - 1), v = row / (H - 1)).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from .errors import AssetError
from .linear_model import require_file

#: 0-based iBUG indices of the marching jaw points: right side (iBUG 1..8) then left (17..10),
#: so that entry i of the right half mirrors entry i of the left half.
JAW_POINTS = np.array(list(range(0, 8)) + list(range(16, 8, -1)), dtype=np.int64)
EYE_CORNERS = (36, 45)  # iBUG 37, 46
NOSE_TIP = 30  # iBUG 31
CHIN = 8  # iBUG 9
#: fraction of the way from the boundary point to the nose tip that a curve covers
REACH = 0.8


@dataclasses.dataclass
class ContourCurves:
    """The jaw curves of one landmark set (K = 16 curves, C = the longest curve's length).

    ``point (K,)`` 0-based landmark index; ``uv (K, C, 2)`` candidate nodes, outermost first,
    padded by repeating the last; ``count (K,)`` candidates per curve; ``outward (K, 3)`` unit
    model-frame direction; ``frontal (K, 2)`` the node chosen at the frontal pose.
    """

    point: np.ndarray
    uv: np.ndarray
    count: np.ndarray
    outward: np.ndarray
    frontal: np.ndarray


def read_eos_contours(path, n_vertices: int) -> dict[str, np.ndarray]:
    """eos ``model_contours.json`` → ``{"right": (n,) int64, "left": (n,) int64}`` vertex indices."""
    path = require_file(path)
    try:
        table = json.loads(path.read_text())["model_contour"]
        sides = {side: np.asarray(table[f"{side}_contour"], dtype=np.int64) for side in ("right", "left")}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, UnicodeDecodeError) as err:
        raise AssetError(f"not an eos model contour file ({type(err).__name__}: {err})", path) from None
    for side, index in sides.items():
        if index.ndim != 1 or len(index) < 2:
            raise AssetError(f"{side}_contour needs at least 2 vertices", path)
        if index.min() < 0 or index.max() >= n_vertices:
            raise AssetError(f"{side}_contour has vertices outside 0..{n_vertices - 1}", path)
    return sides


def _along(points: np.ndarray, uv: np.ndarray, start_y: float, count: int) -> np.ndarray:
    """``(count, 2)`` uv at equal frontal arc length from height ``start_y`` to the polyline's end."""
    xy = points[:, :2]
    crossing = np.flatnonzero((xy[:-1, 1] >= start_y) & (xy[1:, 1] < start_y))
    if len(crossing) == 0:
        raise AssetError("the contour does not reach the height of the outer eye corners")
    i = int(crossing[0])
    f = (xy[i, 1] - start_y) / (xy[i, 1] - xy[i + 1, 1])
    xy = np.vstack([xy[i] + f * (xy[i + 1] - xy[i]), xy[i + 1:]])
    uv = np.vstack([uv[i] + f * (uv[i + 1] - uv[i]), uv[i + 1:]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    targets = arc[-1] * np.arange(count) / count
    return np.column_stack([np.interp(targets, arc, uv[:, 0]), np.interp(targets, arc, uv[:, 1])])


def _segment_nodes(start: np.ndarray, end: np.ndarray, height: int, width: int) -> np.ndarray:
    """Grid nodes ``(n, 2)`` (row, col) the uv segment passes, in order, without repeats."""
    scale = np.array([width - 1, height - 1], dtype=np.float64)
    a, b = start * scale, end * scale
    steps = max(2, int(np.ceil(2 * np.abs(b - a).max())) + 1)
    cols_rows = np.rint(a + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)).astype(np.int64)
    keep = np.ones(len(cols_rows), dtype=bool)
    keep[1:] = (np.diff(cols_rows, axis=0) != 0).any(axis=1)
    return cols_rows[keep][:, ::-1]


def _frontal_choice(mean: np.ndarray, nodes: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Index into ``nodes (n, 2)`` of the runtime's choice at r = 0 (see mmstn_runtime.core.contour)."""
    h, w, _ = mean.shape
    r, c = nodes[:, 0], nodes[:, 1]
    # image frame at r = 0, s = 1: (x, -y); normal z from central (border: one-sided) differences
    image = np.stack([mean[..., 0], -mean[..., 1]], axis=-1)
    du = image[r, np.minimum(c + 1, w - 1)] - image[r, np.maximum(c - 1, 0)]
    dv = image[np.minimum(r + 1, h - 1), c] - image[np.maximum(r - 1, 0), c]
    visible = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0] > 0
    direction = np.array([outward[0], -outward[1]])
    score = image[r, c] @ direction
    score = np.where(visible, score, -np.inf) if visible.any() else score
    return int(np.argmax(score))


def jaw_curves(mean: np.ndarray, vertices: np.ndarray, source_uv: np.ndarray, contours: dict[str, np.ndarray],
               landmark_uv: np.ndarray, landmark_vertex: np.ndarray) -> ContourCurves:
    """The 16 jaw curves on the grid of ``mean (H, W, 3)``.

    Args:
        mean: the geometry image's mean, mm.
        vertices: ``(N, 3)`` the prepared (centred) source mean, mm.
        source_uv: ``(N, 2)`` its embedding.
        contours: ``read_eos_contours`` of the source.
        landmark_uv: ``(68, 2)`` iBUG uv; landmark_vertex: ``(68,)`` their vertices (-1 undefined).
    """
    h, w, _ = mean.shape
    needed = (*EYE_CORNERS, NOSE_TIP)
    if (landmark_vertex[list(needed)] < 0).any():
        raise AssetError("the jaw contour needs the iBUG outer eye corners (37, 46) and nose tip (31)")
    eye_y = float(vertices[landmark_vertex[list(EYE_CORNERS)], 1].mean())
    right, left = contours["right"], contours["left"]
    end_point = 0.5 * (vertices[right[-1]] + vertices[left[-1]])
    end_uv = 0.5 * (source_uv[right[-1]] + source_uv[left[-1]])
    boundary = []
    for index in (right, left):
        points = np.vstack([vertices[index], end_point])
        uv = np.vstack([source_uv[index], end_uv])
        boundary.append(_along(points, uv, eye_y, 8))
    boundary = np.vstack([boundary[0], boundary[1]])  # (16, 2): right 1..8, left 17..10
    centre_uv = landmark_uv[NOSE_TIP]
    centre = vertices[landmark_vertex[NOSE_TIP]]
    curves, outward, frontal = [], [], []
    for b in boundary:
        nodes = _segment_nodes(b, b + REACH * (centre_uv - b), h, w)
        at = mean[nodes[0, 0], nodes[0, 1]]
        direction = np.array([at[0] - centre[0], at[1] - centre[1], 0.0])
        direction /= np.linalg.norm(direction)
        curves.append(nodes)
        outward.append(direction)
        frontal.append(nodes[_frontal_choice(mean, nodes, direction)])
    size = max(len(n) for n in curves)
    scale = np.array([w - 1, h - 1], dtype=np.float64)
    uv = np.stack([np.vstack([n, np.repeat(n[-1:], size - len(n), axis=0)])[:, ::-1] / scale for n in curves])
    return ContourCurves(point=JAW_POINTS.copy(), uv=uv, count=np.array([len(n) for n in curves], dtype=np.int64),
                         outward=np.asarray(outward), frontal=np.asarray(frontal)[:, ::-1] / scale)
