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

import torch
import torch.nn.functional as F

from .tolerances import SMALL_ANGLE_SQ

__all__ = [
    "skew",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "morphable",
    "rotate",
    "project_orthographic",
    "scale",
    "translate",
    "vertex_normals",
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
    return mean + torch.einsum("bd,dhwc->bhwc", alpha, basis)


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


def vertex_normals(points: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals of the grid mesh.

    A vertex touched only by degenerate faces gets the zero vector (no exception).

    Args:
        points: ``(B, H, W, 3)``.
        faces: ``(F, 3)`` long, grid vertex indices k = row * W + col, oriented so that the
            model's normals point +z.

    Returns:
        ``(B, H, W, 3)``.
    """
    if points.ndim != 4 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, H, W, 3), got {tuple(points.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    B, H, W, _ = points.shape
    v = points.reshape(B, H * W, 3)
    f = faces.long()
    p0, p1, p2 = v[:, f[:, 0]], v[:, f[:, 1]], v[:, f[:, 2]]  # (B, F, 3)
    fn = torch.linalg.cross(p1 - p0, p2 - p0)  # (B, F, 3), length = 2 * area
    n = torch.zeros_like(v)
    for j in range(3):
        n.index_add_(1, f[:, j], fn)
    n = F.normalize(n, dim=-1)  # zero stays zero
    return n.reshape(B, H, W, 3)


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
