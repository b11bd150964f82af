"""Remesh a flattened model onto a regular H × W grid (the geometry image).

Grid conventions (DESIGN.md): grid vertex k = row·W + col, u = col/(W−1), v = row/(H−1);
row 0 the forehead, column 0 the subject's right. Remeshing is one sparse matrix
``weights (H·W, N)`` with three barycentric weights a row, applied to the mean and to every
component alike, so remesh(model(alpha)) = model_remeshed(alpha) holds exactly.
"""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import scipy.sparse as sp

from . import tolerances
from .errors import AssetError


def grid_uv(height: int, width: int) -> np.ndarray:
    """``(H·W, 2)`` grid positions (u, v), row-major."""
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return np.column_stack([cols.ravel() / (width - 1), rows.ravel() / (height - 1)]).astype(np.float64)


def grid_faces(height: int, width: int) -> np.ndarray:
    """``(2 (H−1)(W−1), 3) int32`` grid triangles with +z normals on a frontal face.

    Cell diagonals are mirrored across u = 0.5 (cells left of the middle use the diagonal
    (r, c)–(r+1, c+1), cells right of it the other one), so the triangulation is itself
    mirror-symmetric except for the middle cell column when W is even.
    """
    rows, cols = np.meshgrid(np.arange(height - 1), np.arange(width - 1), indexing="ij")
    k = (rows * width + cols).ravel()
    c = cols.ravel()
    a, b, d, e = k, k + 1, k + width, k + width + 1  # a b / d e
    left = (2 * c + 1) < (width - 1)  # cell centre left of the midline
    first = np.where(left[:, None], np.column_stack([a, d, e]), np.column_stack([a, d, b]))
    second = np.where(left[:, None], np.column_stack([a, e, b]), np.column_stack([b, d, e]))
    return np.concatenate([first, second]).astype(np.int32)


@dataclasses.dataclass
class GridLocation:
    """Where each grid point lies on the source mesh."""

    weights: sp.csr_matrix  # (H·W, N) barycentric weights
    face: np.ndarray  # (H·W,) source triangle
    distance: np.ndarray  # (H·W,) uv distance to that triangle (0 inside)


def locate(points_uv: np.ndarray, uv: np.ndarray, faces: np.ndarray) -> GridLocation:
    """Source triangle and barycentric weights of each uv point (closest point when outside).

    Args:
        points_uv: ``(P, 2)``. uv: ``(N, 2)`` embedding. faces: ``(M, 3)``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    squared, face, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(points_uv), np.ascontiguousarray(uv), faces)
    corners = faces[face]
    bary = igl.barycentric_coordinates(
        np.ascontiguousarray(closest), np.ascontiguousarray(uv[corners[:, 0]]),
        np.ascontiguousarray(uv[corners[:, 1]]), np.ascontiguousarray(uv[corners[:, 2]]))
    bary = np.where(np.abs(bary) < tolerances.BARYCENTRIC_SNAP, 0.0, bary)
    bary = bary / bary.sum(axis=1, keepdims=True)
    if not np.isfinite(bary).all():
        raise AssetError("remesh: degenerate uv triangles (zero area) under the grid")
    rows = np.repeat(np.arange(len(points_uv)), 3)
    weights = sp.csr_matrix((bary.ravel(), (rows, corners.ravel())), shape=(len(points_uv), len(uv)))
    return GridLocation(weights=weights, face=face, distance=np.sqrt(np.maximum(squared, 0.0)))


def remesh_fields(location: GridLocation, fields: np.ndarray, height: int, width: int) -> np.ndarray:
    """Interpolate per-vertex ``fields (..., N, 3)`` to ``(..., H, W, 3)``."""
    fields = np.asarray(fields, dtype=np.float64)
    lead = fields.shape[:-2]
    n = fields.shape[-2]
    flat = np.moveaxis(fields.reshape(-1, n, 3), 1, 0).reshape(n, -1)  # (N, K*3)
    out = location.weights @ flat  # (H·W, K*3)
    out = out.reshape(height * width, -1, 3)
    return np.moveaxis(out, 1, 0).reshape(*lead, height, width, 3)


def interpolate_grid(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a grid field ``image (H, W, C)`` at ``uv (L, 2)`` → ``(L, C)``."""
    height, width = image.shape[:2]
    x = np.clip(uv[:, 0] * (width - 1), 0, width - 1)
    y = np.clip(uv[:, 1] * (height - 1), 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(int), width - 2)
    y0 = np.minimum(np.floor(y).astype(int), height - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x0 + 1]
            + (1 - fx) * fy * image[y0 + 1, x0] + fx * fy * image[y0 + 1, x0 + 1])
