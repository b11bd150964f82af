"""Functional geometry layers of the 3DMM-STN: rotation, morphable model, projection.

Data forms: ``points (B, H, W, 3)`` float in mm on the model grid, ``points2d (B, H, W, 2)``
float in pixels, ``faces (F, 3)`` long grid-vertex indices (vertex k = row * W + col),
``uv (L, 2)`` float in [0, 1] with u = col / (W - 1), v = row / (H - 1).

Convention (see docs/runtime.md and ../shared/DESIGN.md): column vectors, radians, the right-hand
rule (a positive angle about +y turns +z towards +x); the model frame has +x to the subject's
left, +y up, +z towards the camera; the image has x right, y down. The full projection is
``y_img = s * [[1, 0, 0], [0, -1, 0]] @ R(r) @ X + t``.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple, Optional, Tuple

import math

import numpy as np
import torch
import torch.nn.functional as F

from mmstn_runtime.core.tolerances import SMALL_ANGLE_SQ

__all__ = [
    "skew",
    "axis_angle_to_matrix",
    "axis_angle_to_matrix_np",
    "rodrigues_coefficients_np",
    "matrix_to_axis_angle",
    "matrix_to_axis_angle_np",
    "morphable",
    "rotate",
    "project_orthographic",
    "scale",
    "translate",
    "GridLayout",
    "grid_layout",
    "vertex_normals",
    "vertex_normals_scatter",
    "vertex_normal_z",
    "landmark_weights",
    "landmarks_2d",
]


def _check_last(x: torch.Tensor, name: str, size: int, shape_doc: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {shape_doc}, got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must be {shape_doc}, got {tuple(x.shape)}")


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` with ``[v]x @ w = v x w``.

    Args:
        v: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)``.
    """
    _check_last(v, "v", 3, "(..., 3)")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)],
        -2,
    )


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axis-angle vector to rotation matrix.

    ``R = I + a(θ) [r]x + b(θ) [r]x²`` with θ = |r|, a = sin θ / θ and
    b = (1 - cos θ) / θ² = ½ (sin(θ/2) / (θ/2))². Both are evaluated by a Taylor series in θ²
    where θ² < ``SMALL_ANGLE_SQ`` (a ``torch.where`` with a clamped branch), so the result is
    exact at r = 0 and the gradient is finite there; no eps is added to any denominator.

    Args:
        r: ``(..., 3)`` axis-angle in radians (direction = axis, norm = angle, right-hand rule).

    Returns:
        ``(..., 3, 3)`` rotation matrices, same dtype and device as ``r``.
    """
    _check_last(r, "r", 3, "(..., 3)")
    theta2 = (r * r).sum(-1)  # (...)
    small = theta2 < SMALL_ANGLE_SQ
    # the large branch sees a safe value where it is not used, so its gradient stays finite
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    half = 0.5 * theta
    a_large = torch.sin(theta) / theta
    b_large = 0.5 * (torch.sin(half) / half) ** 2
    x = theta2
    a_small = 1.0 - x / 6.0 + x * x / 120.0 - x * x * x / 5040.0
    b_small = 0.5 - x / 24.0 + x * x / 720.0 - x * x * x / 40320.0
    a = torch.where(small, a_small, a_large)[..., None, None]
    b = torch.where(small, b_small, b_large)[..., None, None]
    K = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


# d @ _SKEW = [d]x, row-major
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3] = -1.0, 1.0, 1.0
_SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1.0, -1.0, 1.0
_EYE3 = np.eye(3)


def rodrigues_coefficients_np(theta2: np.ndarray) -> np.ndarray:
    """``(N, 2, 1, 1)``: ``(sin θ / θ, (1 - cos θ) / θ²)`` at θ² ``(N,)`` as
    :func:`axis_angle_to_matrix` evaluates them (Taylor series below ``SMALL_ANGLE_SQ``), in
    NumPy float64 (no gradient); Python floats for a few rotations (cheaper than array ops)."""
    if len(theta2) > 16:
        x = theta2
        small = x < SMALL_ANGLE_SQ
        a = 1.0 - x / 6.0 + x * x / 120.0 - x * x * x / 5040.0
        b = 0.5 - x / 24.0 + x * x / 720.0 - x * x * x / 40320.0
        if not small.all():
            theta = np.sqrt(np.where(small | ~np.isfinite(x), 1.0, x))
            half = 0.5 * theta
            a = np.where(small, a, np.sin(theta) / theta)
            b = np.where(small, b, 0.5 * (np.sin(half) / half) ** 2)
        return np.stack([a, b], -1).reshape(-1, 2, 1, 1)
    return np.array([_rodrigues_coefficients_py(x) for x in theta2.tolist()]).reshape(-1, 2, 1, 1)


def _rodrigues_coefficients_py(x: float):
    """:func:`rodrigues_coefficients_np` of one θ² in Python floats: ``(a, b)``."""
    if x < SMALL_ANGLE_SQ:
        return (1.0 - x / 6.0 + x * x / 120.0 - x * x * x / 5040.0,
                0.5 - x / 24.0 + x * x / 720.0 - x * x * x / 40320.0)
    if math.isfinite(x):
        theta = math.sqrt(x)
        half = 0.5 * theta
        return math.sin(theta) / theta, 0.5 * (math.sin(half) / half) ** 2
    return math.nan, math.nan


def _rotation_py(x: float, y: float, z: float):
    """``I + a [r]x + b [r]x²`` of one axis-angle ``r = (x, y, z)``, Python floats, row-major."""
    a, b = _rodrigues_coefficients_py(x * x + y * y + z * z)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return (1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y,
            b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x,
            b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy))


def axis_angle_to_matrix_np(r: np.ndarray) -> np.ndarray:
    """:func:`axis_angle_to_matrix` in NumPy float64 (the same formula and series, no
    gradient): ``r (N, 3)`` rad -> ``(N, 3, 3)``; a few rotations in Python floats (the fit's
    Levenberg-Marquardt steps for one image: cheaper than a dozen array ops)."""
    if len(r) <= 4:
        return np.array([_rotation_py(x, y, z) for x, y, z in r.tolist()]).reshape(-1, 3, 3)
    K = (r @ _SKEW).reshape(-1, 3, 3)
    ab = rodrigues_coefficients_np((r * r).sum(-1))
    return _EYE3 + ab[:, 0] * K + ab[:, 1] * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix to axis-angle vector (inverse of :func:`axis_angle_to_matrix`).

    Goes through a unit quaternion (Shepperd's method: the largest of the four candidate
    denominators is used), then θ = 2 atan2(|v|, w), which is well conditioned everywhere.
    Angles are returned in [0, π]. Not meant to be differentiated at θ = π.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 3)``.
    """
    if not isinstance(R, torch.Tensor) or R.ndim < 2 or R.shape[-2:] != (3, 3):
        shape = tuple(R.shape) if isinstance(R, torch.Tensor) else type(R).__name__
        raise ValueError(f"R must be (..., 3, 3), got {shape}")
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack([tr, m00, m11, m22], -1)  # (..., 4)
    k = cand.argmax(-1)
    # four quaternion candidates (w, x, y, z), each scaled by 4 * its largest component
    q0 = torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1]], -1)
    q1 = torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1)
    q2 = torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1)
    q3 = torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1)
    qs = torch.stack([q0, q1, q2, q3], -2)  # (..., 4, 4)
    q = torch.gather(qs, -2, k[..., None, None].expand(*k.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0: angle in [0, pi]
    w, v = q[..., 0], q[..., 1:]
    vn = torch.linalg.vector_norm(v, dim=-1)
    angle = 2.0 * torch.atan2(vn, w)
    small = vn < 1e-12
    factor = torch.where(small, 2.0 / w.clamp_min(0.5), angle / torch.where(small, 1.0, vn))
    return v * factor[..., None]


def matrix_to_axis_angle_np(R: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_axis_angle` in NumPy (no gradient), the same formulas
    (Shepperd's quaternion, then θ = 2 atan2(|v|, w)): ``(N, 3, 3)`` -> ``(N, 3)``; a few
    rotations in Python floats."""
    if len(R) <= 4:
        return np.array([_axis_angle_py(*row) for row in R.reshape(-1, 9).tolist()]).reshape(-1, 3)
    m = R
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    k = np.stack([tr, m00, m11, m22], -1).argmax(-1)
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    qs = np.stack([np.stack([1 + tr, d21, d02, d10], -1),
                   np.stack([d21, 1 + m00 - m11 - m22, s01, s02], -1),
                   np.stack([d02, s01, 1 - m00 + m11 - m22, s12], -1),
                   np.stack([d10, s02, s12, 1 - m00 - m11 + m22], -1)], -2)  # (N, 4, 4)
    q = qs[np.arange(len(m)), k]
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    q = np.where(q[:, :1] < 0, -q, q)  # w >= 0: angle in [0, pi]
    w, v = q[:, 0], q[:, 1:]
    vn = np.sqrt((v * v).sum(-1))
    angle = 2.0 * np.arctan2(vn, w)
    small = vn < 1e-12
    factor = np.where(small, 2.0 / np.maximum(w, 0.5), angle / np.where(small, 1.0, vn))
    return v * factor[:, None]


def _axis_angle_py(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """:func:`matrix_to_axis_angle_np` of one rotation (row-major entries), Python floats."""
    tr = m00 + m11 + m22
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    s01, s02, s12 = m01 + m10, m02 + m20, m12 + m21
    diag = (tr, m00, m11, m22)
    k = diag.index(max(diag))  # the first of the largest, as argmax
    q = ((1 + tr, d21, d02, d10), (d21, 1 + m00 - m11 - m22, s01, s02),
         (d02, s01, 1 - m00 + m11 - m22, s12), (d10, s02, s12, 1 - m00 - m11 + m22))[k]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = (c / norm for c in q)
    if w < 0:  # w >= 0: angle in [0, pi]
        w, x, y, z = -w, -x, -y, -z
    vn = math.sqrt(x * x + y * y + z * z)
    factor = 2.0 / max(w, 0.5) if vn < 1e-12 else 2.0 * math.atan2(vn, w) / vn
    return x * factor, y * factor, z * factor


def morphable(mean: torch.Tensor, basis: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """The linear shape model on the grid: ``mean + sum_d alpha_d basis_d``.

    Args:
        mean: ``(H, W, 3)`` mm.
        basis: ``(D, H, W, 3)`` mm per unit of alpha.
        alpha: ``(B, D)`` coefficients, alpha ~ N(0, I).

    Returns:
        ``points (B, H, W, 3)`` in mm.
    """
    if mean.ndim != 3 or mean.shape[-1] != 3:
        raise ValueError(f"mean must be (H, W, 3), got {tuple(mean.shape)}")
    if basis.ndim != 4 or basis.shape[1:] != mean.shape:
        raise ValueError(f"basis must be (D, {mean.shape[0]}, {mean.shape[1]}, 3), "
                         f"got {tuple(basis.shape)}")
    if alpha.ndim != 2 or alpha.shape[1] != basis.shape[0]:
        raise ValueError(f"alpha must be (B, {basis.shape[0]}), got {tuple(alpha.shape)}")
    D = basis.shape[0]
    flat = torch.addmm(mean.reshape(1, -1), alpha.to(mean.dtype), basis.reshape(D, -1))  # (B, H*W*3)
    return flat.reshape(alpha.shape[0], *mean.shape)


def rotate(points: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Rotate points about the model origin: ``X' = R X`` (column vectors).

    Args:
        points: ``(B, ..., 3)``.
        R: ``(B, 3, 3)``.

    Returns:
        ``(B, ..., 3)``.
    """
    _check_last(points, "points", 3, "(B, ..., 3)")
    if R.ndim != 3 or R.shape[1:] != (3, 3) or R.shape[0] != points.shape[0]:
        raise ValueError(f"R must be ({points.shape[0]}, 3, 3), got {tuple(R.shape)}")
    B = points.shape[0]
    flat = points.reshape(B, -1, 3)  # (B, N, 3)
    out = flat @ R.transpose(1, 2)  # (B, N, 3)
    return out.reshape(points.shape)


def project_orthographic(points: torch.Tensor) -> torch.Tensor:
    """Orthographic projection ``[[1, 0, 0], [0, -1, 0]] @ X``: drop z and flip y (y up -> y down).

    Args:
        points: ``(..., 3)``.

    Returns:
        ``(..., 2)``.
    """
    _check_last(points, "points", 3, "(..., 3)")
    return torch.stack([points[..., 0], -points[..., 1]], -1)


def scale(points2d: torch.Tensor, log_s: torch.Tensor) -> torch.Tensor:
    """Isotropic scale by ``s = exp(log_s)`` (pixels per mm).

    Args:
        points2d: ``(B, ..., 2)``.
        log_s: ``(B,)`` or ``(B, 1)``.

    Returns:
        ``(B, ..., 2)``.
    """
    _check_last(points2d, "points2d", 2, "(B, ..., 2)")
    B = points2d.shape[0]
    if log_s.numel() != B or log_s.ndim > 2:
        raise ValueError(f"log_s must be ({B},) or ({B}, 1), got {tuple(log_s.shape)}")
    s = torch.exp(log_s.reshape(B, *([1] * (points2d.ndim - 1))))
    return points2d * s


def translate(points2d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Translate by ``t`` pixels (where the model origin lands in the image).

    Args:
        points2d: ``(B, ..., 2)``.
        t: ``(B, 2)``.

    Returns:
        ``(B, ..., 2)``.
    """
    _check_last(points2d, "points2d", 2, "(B, ..., 2)")
    B = points2d.shape[0]
    if t.shape != (B, 2):
        raise ValueError(f"t must be ({B}, 2), got {tuple(t.shape)}")
    return points2d + t.reshape(B, *([1] * (points2d.ndim - 2)), 2)


class GridLayout(NamedTuple):
    """How ``faces`` triangulate the regular grid: two triangles per cell.

    ``main (H - 1, W - 1)`` bool is True where a cell's diagonal joins (r, c) and
    (r + 1, c + 1), False where it joins (r, c + 1) and (r + 1, c). ``blocks`` lists column
    runs ``(c0, c1, is_main)`` of cells with one diagonal direction in every row (empty when
    the direction also varies along a column).
    """
    main: torch.Tensor
    blocks: Tuple[Tuple[int, int, bool], ...]


# triangle as local corner ids (00 -> 0, 01 -> 1, 10 -> 2, 11 -> 3), rotated to start at the
# smallest id, encoded a * 16 + b * 4 + c; the four triangles our fast normals know, each in
# the orientation cross(p1 - p0, p2 - p0) of the reference
_CELL_TRIANGLES = {0 * 16 + 2 * 4 + 3: 0,  # main split, (00, 10, 11)
                   0 * 16 + 3 * 4 + 1: 1,  # main split, (00, 11, 01)
                   0 * 16 + 2 * 4 + 1: 2,  # anti split, (00, 10, 01)
                   1 * 16 + 2 * 4 + 3: 3}  # anti split, (01, 10, 11)
_LAYOUT_CACHE: "OrderedDict[tuple, Tuple[torch.Tensor, Optional[GridLayout]]]" = OrderedDict()


def _detect_layout(faces: np.ndarray, height: int, width: int) -> Optional[GridLayout]:
    H, W = height, width
    C = (H - 1) * (W - 1)
    if faces.shape != (2 * C, 3) or C == 0:
        return None
    row, col = faces // W, faces % W  # (F, 3)
    r0, c0 = row.min(1), col.min(1)
    dr, dc = row - r0[:, None], col - c0[:, None]
    if dr.max() > 1 or dc.max() > 1 or c0.max() >= W - 1 or r0.max() >= H - 1:
        return None
    local = dr * 2 + dc  # (F, 3)
    shift = local.argmin(1)
    idx = (shift[:, None] + np.arange(3)[None]) % 3
    a, b, c = np.take_along_axis(local, idx, 1).T
    code = a * 16 + b * 4 + c
    kind = np.full(len(code), -1)
    for k, v in _CELL_TRIANGLES.items():
        kind[code == k] = v
    if (kind < 0).any():
        return None
    cell = r0 * (W - 1) + c0
    counts = np.bincount(cell * 4 + kind, minlength=4 * C).reshape(C, 4)
    main = (counts == [1, 1, 0, 0]).all(1)
    anti = (counts == [0, 0, 1, 1]).all(1)
    if not (main | anti).all():
        return None
    main = main.reshape(H - 1, W - 1)
    blocks = []
    if (main == main[:1]).all():
        m = main[0]
        start = 0
        for j in range(1, W):
            if j == W - 1 or m[j] != m[start]:
                blocks.append((start, j, bool(m[start])))
                start = j
    return GridLayout(torch.from_numpy(main), tuple(blocks))


def grid_layout(faces: torch.Tensor, height: int, width: int) -> Optional[GridLayout]:
    """The two-triangles-per-cell layout of ``faces`` on an H x W grid, or None.

    None where ``faces`` is not exactly two triangles per cell, each a cyclic rotation of
    (00, 10, 11) + (00, 11, 01) or of (00, 10, 01) + (01, 10, 11) (corners (dr, dc)): the
    asset pipeline's and the test fixture's layouts. Cached per faces tensor.
    """
    key = (faces.data_ptr(), faces._version, tuple(faces.shape), str(faces.device), height, width)
    hit = _LAYOUT_CACHE.get(key)
    if hit is not None and hit[0] is faces:
        return hit[1]
    layout = _detect_layout(faces.detach().cpu().long().numpy(), height, width)
    if layout is not None:
        layout = GridLayout(layout.main.to(faces.device), layout.blocks)
    _LAYOUT_CACHE[key] = (faces, layout)  # holds faces, so its data_ptr is not reused
    while len(_LAYOUT_CACHE) > 16:
        _LAYOUT_CACHE.popitem(last=False)
    return layout


def _cross_z(ax, ay, bx, by):
    return torch.addcmul(ax * by, ay, bx, value=-1)


def _cell_corner_sums(v, h, main: bool, cross):
    """Per-cell contributions of the two triangles to the cell's four corners.

    ``v`` are the vertical edges p[r + 1, c] - p[r, c] and ``h`` the horizontal edges
    p[r, c + 1] - p[r, c] of a column block (tuples of components). With vl, vr the left and
    right vertical edges and ht, hb the top and bottom horizontal edges of a cell, the
    triangles are (00, 10, 11) = vl x hb and (00, 11, 01) = vr x ht for the main diagonal,
    (00, 10, 01) = vl x ht and (01, 10, 11) = vr x hb for the other one.
    """
    vl = [c[:, :, :-1] for c in v]
    vr = [c[:, :, 1:] for c in v]
    ht = [c[:, :-1] for c in h]
    hb = [c[:, 1:] for c in h]
    if main:
        t1, t2 = cross(vl, hb), cross(vr, ht)
        q = [a + b for a, b in zip(t1, t2)]
        return q, t1, t2, q  # corners 00, 10, 01, 11
    t1, t2 = cross(vl, ht), cross(vr, hb)
    q = [a + b for a, b in zip(t1, t2)]
    return t1, q, q, t2


def _grid_normal_sums(comps, layout: GridLayout, cross, out=None):
    """Area-weighted (unnormalised) vertex normal components on the regular grid.

    ``comps``: tuple of ``(B, H, W)`` coordinate components; returns the list of the
    components that ``cross`` produces, each ``(B, H, W)`` (accumulated into ``out``, a list
    of such tensors, when given: it is zeroed first).
    """
    B, H, W = comps[0].shape
    h = [c[:, :, 1:] - c[:, :, :-1] for c in comps]  # (B, H, W - 1)
    v = [c[:, 1:] - c[:, :-1] for c in comps]  # (B, H - 1, W)
    if layout.blocks:
        runs = layout.blocks
    else:
        runs = ((0, W - 1, None),)
    if out is not None:
        for o in out:
            o.zero_()
    for c0, c1, main in runs:
        vb = [c[:, :, c0:c1 + 1] for c in v]
        hb = [c[:, :, c0:c1] for c in h]
        if out is None:
            out = [comps[0].new_zeros(B, H, W) for _ in range(cross.n_out)]
        if main is None:  # the diagonal varies along columns: both splits, then select
            m = layout.main[None]
            s1 = _cell_corner_sums(vb, hb, True, cross)
            s2 = _cell_corner_sums(vb, hb, False, cross)
            c00, c10, c01, c11 = [[torch.where(m, a, b) for a, b in zip(x1, x2)]
                                  for x1, x2 in zip(s1, s2)]
            for k in range(len(out)):
                out[k][:, :-1, c0:c1] += c00[k]
                out[k][:, 1:, c0:c1] += c10[k]
                out[k][:, :-1, c0 + 1:c1 + 1] += c01[k]
                out[k][:, 1:, c0 + 1:c1 + 1] += c11[k]
            continue
        # one diagonal direction: each triangle goes to its lone corner, their sum (the
        # cell's quad) to the two corners on the diagonal
        vl = [c[:, :, :-1] for c in vb]
        vr = [c[:, :, 1:] for c in vb]
        ht = [c[:, :-1] for c in hb]
        hbot = [c[:, 1:] for c in hb]
        if main:  # (00, 10, 11) = vl x hb at corner 10, (00, 11, 01) = vr x ht at corner 01
            t1, t2 = cross(vl, hbot), cross(vr, ht)
            lone = ((slice(1, None), slice(c0, c1)), (slice(None, -1), slice(c0 + 1, c1 + 1)))
            diag = ((slice(None, -1), slice(c0, c1)), (slice(1, None), slice(c0 + 1, c1 + 1)))
        else:  # (00, 10, 01) = vl x ht at corner 00, (01, 10, 11) = vr x hb at corner 11
            t1, t2 = cross(vl, ht), cross(vr, hbot)
            lone = ((slice(None, -1), slice(c0, c1)), (slice(1, None), slice(c0 + 1, c1 + 1)))
            diag = ((slice(1, None), slice(c0, c1)), (slice(None, -1), slice(c0 + 1, c1 + 1)))
        for k in range(len(out)):
            out[k][(slice(None),) + lone[0]] += t1[k]
            out[k][(slice(None),) + lone[1]] += t2[k]
            q = t1[k].add_(t2[k])
            out[k][(slice(None),) + diag[0]] += q
            out[k][(slice(None),) + diag[1]] += q
    return out


def _cross3(a, b):
    ax, ay, az = a
    bx, by, bz = b
    return [ay * bz - az * by, az * bx - ax * bz, _cross_z(ax, ay, bx, by)]


def _cross2(a, b):
    return [_cross_z(a[0], a[1], b[0], b[1])]


_cross3.n_out, _cross2.n_out = 3, 1


def vertex_normals_scatter(points: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """:func:`vertex_normals` for any triangle list: face normals summed by ``index_add_``."""
    B, H, W, _ = points.shape
    v = points.reshape(B, H * W, 3)
    f = faces.long()
    p0, p1, p2 = v[:, f[:, 0]], v[:, f[:, 1]], v[:, f[:, 2]]  # (B, F, 3)
    fn = torch.linalg.cross(p1 - p0, p2 - p0)  # (B, F, 3), length = 2 * area
    n = torch.zeros_like(v)
    for j in range(3):
        n.index_add_(1, f[:, j], fn)
    return n.reshape(B, H, W, 3)


def _check_grid_points(points: torch.Tensor, faces: torch.Tensor, channels: int) -> None:
    if points.ndim != 4 or points.shape[-1] != channels:
        raise ValueError(f"points must be (B, H, W, {channels}), got {tuple(points.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")


def vertex_normals(points: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals of the grid mesh.

    A vertex touched only by degenerate faces gets the zero vector (no exception). On the
    regular two-triangles-per-cell layout (:func:`grid_layout`) the face normals are summed
    with shifted slices of the grid; any other ``faces`` go through ``index_add_``
    (:func:`vertex_normals_scatter`). Both give the same normals up to rounding.

    Args:
        points: ``(B, H, W, 3)``.
        faces: ``(F, 3)`` long, grid vertex indices k = row * W + col, oriented so that the
            model's normals point +z.

    Returns:
        ``(B, H, W, 3)``.
    """
    _check_grid_points(points, faces, 3)
    B, H, W, _ = points.shape
    layout = grid_layout(faces, H, W)
    if layout is None:
        n = vertex_normals_scatter(points, faces)
    else:
        n = torch.stack(_grid_normal_sums(points.unbind(-1), layout, _cross3), -1)
    return F.normalize(n, dim=-1)  # zero stays zero


def vertex_normal_z(points: torch.Tensor, faces: torch.Tensor,
                    out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """z of the area-weighted (unnormalised) vertex normal, from x and y alone.

    Its sign is the sign of :func:`vertex_normals`' z (up to rounding where it is 0); used by
    the back-face test, which needs nothing else.

    Args:
        points: ``(B, H, W, 2)`` or ``(B, H, W, 3)`` (only x, y are read).
        faces: ``(F, 3)``.
        out: optional ``(B, H, W)`` tensor to write the result into.

    Returns:
        ``(B, H, W)``.
    """
    if points.ndim != 4 or points.shape[-1] not in (2, 3):
        raise ValueError(f"points must be (B, H, W, 2) or (B, H, W, 3), got {tuple(points.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    B, H, W, _ = points.shape
    layout = grid_layout(faces, H, W)
    if layout is None:
        xyz = points if points.shape[-1] == 3 else F.pad(points, (0, 1))
        nz = vertex_normals_scatter(xyz, faces)[..., 2]
        return nz if out is None else out.copy_(nz)
    return _grid_normal_sums((points[..., 0], points[..., 1]), layout, _cross2,
                             None if out is None else [out])[0]


def landmark_weights(uv: torch.Tensor, height: int, width: int):
    """Bilinear stencil of landmark positions on the grid.

    Args:
        uv: ``(L, 2)`` in [0, 1] (clamped); u = col / (W - 1), v = row / (H - 1).
        height, width: grid size H, W (each >= 2).

    Returns:
        ``(index (L, 4) long, weight (L, 4))``: flat grid indices k = row * W + col of the four
        corners and their bilinear weights (sum 1).
    """
    _check_last(uv, "uv", 2, "(L, 2)")
    if uv.ndim != 2:
        raise ValueError(f"uv must be (L, 2), got {tuple(uv.shape)}")
    col = uv[:, 0].clamp(0, 1) * (width - 1)
    row = uv[:, 1].clamp(0, 1) * (height - 1)
    c0 = col.floor().clamp(0, width - 2)
    r0 = row.floor().clamp(0, height - 2)
    fc, fr = col - c0, row - r0
    c0, r0 = c0.long(), r0.long()
    k00 = r0 * width + c0
    index = torch.stack([k00, k00 + 1, k00 + width, k00 + width + 1], -1)
    weight = torch.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], -1)
    return index, weight


def landmarks_2d(points2d: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Landmark positions by bilinear interpolation of grid points.

    Works for any channel count, so the same function interpolates 3D points.

    Args:
        points2d: ``(B, H, W, C)`` (C = 2: pixels).
        uv: ``(L, 2)`` with u = col / (W - 1), v = row / (H - 1).

    Returns:
        ``(B, L, C)``.
    """
    if points2d.ndim != 4:
        raise ValueError(f"points2d must be (B, H, W, 2), got {tuple(points2d.shape)}")
    B, H, W, C = points2d.shape
    index, weight = landmark_weights(uv.to(points2d.dtype), H, W)  # (L, 4)
    flat = points2d.reshape(B, H * W, C)
    corners = flat[:, index.reshape(-1)].reshape(B, *index.shape, C)  # (B, L, 4, C)
    return (corners * weight[None, ..., None]).sum(-2)
