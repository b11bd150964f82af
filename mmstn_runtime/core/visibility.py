"""Visibility of the grid vertices: back-face test (the paper) and a batched z-buffer.

Data form: ``rotated (B, H, W, 3)`` mm (model points after R, before the projection; an
orthographic view looks down -z, so larger z is nearer the camera), ``faces (F, 3)`` long.
Outputs are ``(B, H, W)`` bool and carry no gradient (as in the paper: the mask is a constant
for the backward pass).
"""
from __future__ import annotations

import functools
import math
import warnings
from typing import Optional

import torch

from mmstn_runtime.core.geometry import (axis_angle_to_matrix, grid_layout, matrix_to_axis_angle, morphable,
                                         rotate, vertex_normal_z, vertex_normals)
from mmstn_runtime._threads import intra_op_threads
from mmstn_runtime.core.eager import plain_eager
from mmstn_runtime.core.tolerances import ZBUFFER_BARY_SLACK, ZBUFFER_CELL_EDGES, ZBUFFER_SLOPE_CAP, ZBUFFER_TOLERANCE_CELLS

__all__ = ["normals_visibility", "normals_mask", "sampling_mask", "zbuffer_visibility", "visibility_mask",
           "yaw_pitch_to_axis_angle", "visibility_disagreement", "VISIBILITY_MODES"]

VISIBILITY_MODES = ("normals", "zbuffer", "none")


def _check_rotated(rotated: torch.Tensor, faces: torch.Tensor) -> None:
    if rotated.ndim != 4 or rotated.shape[-1] != 3:
        raise ValueError(f"rotated must be (B, H, W, 3), got {tuple(rotated.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")


@torch.no_grad()
def normals_visibility(rotated: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """The paper's test: a vertex is visible where its rotated normal has z > 0.

    The sign of the area-weighted normal's z needs x and y only (:func:`vertex_normal_z`).

    Args:
        rotated: ``(B, H, W, 3)``.
        faces: ``(F, 3)``, oriented so the unrotated mean's normals point +z.

    Returns:
        ``(B, H, W)`` bool.
    """
    _check_rotated(rotated, faces)
    return vertex_normal_z(rotated, faces) > 0


def _cpu_chunk(points: torch.Tensor) -> int:
    # on the CPU, batch chunks of about 1 MB per coordinate plane (float32) stay in cache: the
    # STN's sampling_mask at 224 x 224, B = 32, one thread, best of 11 (2026-12-22): 18.1 ms in
    # chunks of 2 items, 14.1-14.9 in chunks of 4-8, 18.5 in chunks of 16; all 32 at once 12.6-20.7
    # (earlier measure, normals_mask). Chunks of 5 at 224 x 224, 20 at 112 x 112.
    if points.device.type != "cpu":
        return points.shape[0]
    return max(1, (1 << 18) // (points.shape[1] * points.shape[2]))


@torch.no_grad()
def normals_mask(points: torch.Tensor, faces: torch.Tensor, valid: Optional[torch.Tensor] = None,
                 image_frame: bool = False) -> torch.Tensor:
    """The back-face mask as the STN uses it: ``(B, 1, H, W)`` float in {0, 1}.

    Args:
        points: ``(B, H, W, 2)`` or ``(B, H, W, 3)``: the rotated points (mm), or, with
            ``image_frame=True``, their projection ``s (x, -y) + t`` in pixels or any
            positively scaled coordinates of it (grid_sample's): the y flip reverses the
            orientation, so there a vertex is visible where the normal's z is < 0.
        faces: ``(F, 3)``.
        valid: ``(H, W)`` or None; the mask is 0 where ``valid == 0``.

    Returns:
        ``(B, 1, H, W)``, dtype of ``points``; equal to
        ``visibility_mask(rotated, faces, valid, "normals")``.
    """
    if points.ndim != 4 or points.shape[-1] not in (2, 3):
        raise ValueError(f"points must be (B, H, W, 2) or (B, H, W, 3), got {tuple(points.shape)}")
    B, H, W, _ = points.shape
    out = points.new_empty(B, 1, H, W)
    keep = None if valid is None else (valid > 0).to(points.dtype)
    step = _cpu_chunk(points)
    with intra_op_threads(1, points.device):  # small ops: see _threads
        for b0 in range(0, B, step):
            nz = vertex_normal_z(points[b0:b0 + step], faces, out=out[b0:b0 + step, 0])  # (b, H, W)
            nz = nz.lt_(0) if image_frame else nz.gt_(0)  # 1.0 where visible
            if keep is not None:
                nz.mul_(keep)
    return out


@torch.no_grad()
def sampling_mask(planes: torch.Tensor, faces: Optional[torch.Tensor] = None,
                  valid: Optional[torch.Tensor] = None, seen: Optional[torch.Tensor] = None,
                  hide: Optional[float] = None) -> torch.Tensor:
    """The STN's mask from grid_sample's coordinate planes: ``(B, 1, H, W)`` float in {0, 1}.

    1 where the vertex is visible (with ``faces``: the back-face test in the image frame, as
    ``normals_mask(..., image_frame=True)``; with ``seen (B, 1, H, W)``: where ``seen`` is
    nonzero), valid (``valid > 0``) and inside the image (``|x_n| <= 1`` and ``|y_n| <= 1``).
    With ``hide``, ``planes`` are set to ``hide`` in place where the mask is 0 (the STN moves
    hidden vertices' samples outside the image). All of it in one pass over cache-sized batch
    chunks on one thread (as :func:`normals_mask`), instead of a whole-batch pass per step.

    Args:
        planes: ``(B, 2, H, W)``, x_n then y_n (any strides within a plane).
        faces: ``(F, 3)`` or None (no back-face test).
        valid: ``(H, W)`` or None.
        seen: ``(B, 1, H, W)`` or None.
        hide: fill value for the planes where the mask is 0, or None (planes unchanged).
    """
    if planes.ndim != 4 or planes.shape[1] != 2:
        raise ValueError(f"planes must be (B, 2, H, W), got {tuple(planes.shape)}")
    B, _, H, W = planes.shape
    out = planes.new_empty(B, 1, H, W)
    layout = None if faces is None else grid_layout(faces, H, W)
    if _compiled_mask_applies(planes, faces, layout, seen, valid):
        as_u8 = (lambda t: None if t is None else t.contiguous().view(torch.uint8).numpy())
        _compiled_mask()(planes.detach().numpy(), None if layout is None else as_u8(layout.main),
                         None if valid is None else as_u8(valid > 0),
                         None if seen is None else as_u8(seen[:, 0] != 0), hide, out.numpy()[:, 0])
        if hide is not None:  # written through NumPy: tell autograd, as an in-place op would
            torch.autograd.graph.increment_version(planes)
        return out
    step = _cpu_chunk(planes.permute(0, 2, 3, 1))
    with intra_op_threads(1, planes.device):  # small ops: see _threads
        keep = None if valid is None else valid > 0
        for b0 in range(0, B, step):
            p, o = planes[b0:b0 + step], out[b0:b0 + step, 0]  # (b, 2, H, W), (b, H, W)
            ok = p.abs().amax(1) <= 1.0  # inside (NaN: outside)
            if faces is not None:  # image frame: visible where the normal's z is < 0
                ok &= vertex_normal_z(p.permute(0, 2, 3, 1), faces, out=o) < 0
            if seen is not None:
                ok &= seen[b0:b0 + step, 0] != 0
            if keep is not None:
                ok &= keep
            o.copy_(ok)
            if hide is not None:  # p m + hide (1 - m): exactly p or hide (p is finite);
                keep_p = o[:, None]  # 5-10x faster than masked_fill_ with a scattered mask
                p.mul_(keep_p).add_(1.0 - keep_p, alpha=hide)
    return out


@functools.lru_cache(maxsize=1)
def _compiled_mask():
    """``mask_compiled.sampling_mask_compiled``, or None where numba does not import (a broken
    installation: the torch form then, with a warning once). Imported on first use: numba's
    import costs about 0.25-0.5 s."""
    try:
        from mmstn_runtime.core.mask_compiled import sampling_mask_compiled
    except ImportError as e:
        warnings.warn(f"numba does not import ({e}): the STN's mask takes its slower torch form")
        return None
    return sampling_mask_compiled


def _compiled_mask_applies(planes, faces, layout, seen, valid=None) -> bool:
    """Whether :func:`sampling_mask` runs the compiled pass (core/mask_compiled.py): contiguous
    float32 / float64 CPU planes, the regular grid layout where there is a back-face test,
    ``seen (B, 1, H, W)`` and ``valid (H, W)`` on the CPU where given (the torch form
    broadcasts or refuses other shapes), eager torch (not a trace, script, compile, torch.func
    transform or forward-mode AD, which need torch ops). Else the torch form below (any
    device)."""
    if planes.device.type != "cpu" or planes.dtype not in (torch.float32, torch.float64):
        return False
    if not planes.is_contiguous() or (faces is not None and layout is None):
        return False
    if seen is not None and (seen.device.type != "cpu" or seen.shape != (planes.shape[0], 1) + planes.shape[2:]):
        return False
    if valid is not None and (valid.device.type != "cpu" or valid.shape != planes.shape[2:]):
        return False
    return plain_eager(planes) and _compiled_mask() is not None


def _grid_edge_length(v: torch.Tensor, faces: torch.Tensor) -> float:
    e = torch.linalg.vector_norm(v[:, faces[:, 1]] - v[:, faces[:, 0]], dim=-1)
    e = e[e > 0]
    return float(e.median()) if e.numel() else 1.0


@torch.no_grad()
def zbuffer_visibility(rotated: torch.Tensor, faces: torch.Tensor,
                       tolerance: Optional[float] = None, cell: Optional[float] = None,
                       front_facing: bool = True, cull_back_faces: bool = True,
                       max_window: int = 8, chunk: int = 4) -> torch.Tensor:
    """Exact self-occlusion by a depth test, batched in torch.

    The grid triangles are rasterised orthographically into a depth buffer in the rotated
    model frame (x, y in mm; scale and translation do not change visibility): every buffer
    cell centre inside a triangle receives the triangle's barycentric depth, combined with
    ``scatter_reduce(..., "amax")``. A vertex is visible where its z is at least the buffer's
    depth at its nearest cell centre minus a slack of ``tolerance`` cells plus 0.75 cells times
    the local slope |n_xy| / n_z (capped at ``ZBUFFER_SLOPE_CAP``): the vertex's own triangles
    may be that much nearer the camera at the cell centre.
    With ``front_facing=True`` (default) it must also pass :func:`normals_visibility`: a
    back-facing point of an open face mesh sees the inside of the surface, which a real head
    hides.

    Args:
        rotated: ``(B, H, W, 3)`` mm.
        faces: ``(F, 3)``.
        tolerance: depth slack in cells (of size ``cell`` mm); default ``ZBUFFER_TOLERANCE_CELLS``.
        cell: buffer cell size in mm; default ``ZBUFFER_CELL_EDGES`` x the median grid edge.
        front_facing: also require the back-face test.
        cull_back_faces: rasterise only triangles facing the camera (a ray reaching the back of
            the open face sheet first is not a real-head situation).
        max_window: largest triangle footprint rasterised, in cells (larger ones are clipped).
        chunk: batch items rasterised at once (memory).

    Returns:
        ``(B, H, W)`` bool.
    """
    _check_rotated(rotated, faces)
    B, H, W, _ = rotated.shape
    v = rotated.reshape(B, H * W, 3)
    f = faces.long()
    if cell is None:
        cell = ZBUFFER_CELL_EDGES * _grid_edge_length(v[:1], f)
    if tolerance is None:
        tolerance = ZBUFFER_TOLERANCE_CELLS
    lo = v[..., :2].amin(1, keepdim=True)  # (B, 1, 2)
    fxy = (v[..., :2] - lo) / cell  # (B, N, 2) buffer coordinates, cell centres at integers
    nx = int(math.ceil(float(fxy[..., 0].max()))) + 2
    ny = int(math.ceil(float(fxy[..., 1].max()))) + 2
    normals = vertex_normals(rotated, faces).reshape(B, H * W, 3)
    out = torch.empty(B, H * W, dtype=torch.bool, device=rotated.device)
    for b0 in range(0, B, chunk):
        sl = slice(b0, min(B, b0 + chunk))
        out[sl] = _zbuffer_chunk(v[sl], fxy[sl], f, normals[sl], nx, ny, cell, tolerance,
                                 max_window, cull_back_faces)
    visible = out.reshape(B, H, W)
    if front_facing:
        visible &= normals.reshape(B, H, W, 3)[..., 2] > 0
    return visible


def _zbuffer_chunk(v, fxy, f, normals, nx, ny, cell, tolerance, max_window, cull_back_faces):
    b, N, _ = v.shape
    dev, dt = v.device, v.dtype
    tri = fxy[:, f]  # (b, F, 3, 2)
    z = v[..., 2][:, f]  # (b, F, 3)
    if cull_back_faces:  # keep triangles facing the camera (counter-clockwise in x right, y up)
        e1, e2 = tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0]
        keep = (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]) > 0  # (b, F)
        n_keep = int(keep.sum(1).max())
        order = torch.argsort((~keep).to(torch.uint8), dim=1, stable=True)[:, :n_keep]
        tri = torch.gather(tri, 1, order[..., None, None].expand(-1, -1, 3, 2))
        z = torch.gather(z, 1, order[..., None].expand(-1, -1, 3))
        keep = torch.gather(keep, 1, order)
        tri = torch.where(keep[..., None, None], tri, torch.zeros_like(tri))  # degenerate
    tmin = tri.amin(2).floor()  # (b, F, 2)
    extent = (tri.amax(2).ceil() - tmin).amax()
    k = int(min(max(int(extent) + 1, 1), max_window))
    oy, ox = torch.meshgrid(torch.arange(k, device=dev, dtype=dt),
                            torch.arange(k, device=dev, dtype=dt), indexing="ij")
    off = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # (K, 2)
    p = tmin[:, :, None, :] + off  # (b, F, K, 2) cell centres
    a, bb, c = tri[:, :, None, 0], tri[:, :, None, 1], tri[:, :, None, 2]  # (b, F, 1, 2)

    def cross(u, w):
        return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]

    d = cross(bb - a, c - a)  # (b, F, 1)
    ok = d.abs() > 0
    dsafe = torch.where(ok, d, torch.ones_like(d))
    wb = cross(p - a, c - a) / dsafe
    wc = cross(bb - a, p - a) / dsafe
    wa = 1.0 - wb - wc
    s = -ZBUFFER_BARY_SLACK
    inside = ok & (wa >= s) & (wb >= s) & (wc >= s)
    inside &= (p[..., 0] >= 0) & (p[..., 0] < nx) & (p[..., 1] >= 0) & (p[..., 1] < ny)
    depth = wa * z[:, :, None, 0] + wb * z[:, :, None, 1] + wc * z[:, :, None, 2]  # (b, F, K)
    bidx = torch.arange(b, device=dev)[:, None, None].expand_as(depth)
    flat = (bidx * ny + p[..., 1].long().clamp(0, ny - 1)) * nx + p[..., 0].long().clamp(0, nx - 1)
    buf = torch.full((b * ny * nx,), -math.inf, dtype=dt, device=dev)
    buf.scatter_reduce_(0, flat[inside], depth[inside], reduce="amax", include_self=True)
    buf = buf.reshape(b, ny, nx)
    # the buffer at each vertex's nearest cell centre (at most 0.71 cells away); the vertex's
    # own triangles can be higher there by up to |depth gradient| * distance, so the slack
    # grows with the slope |n_xy| / n_z of the vertex normal (capped)
    q = fxy.round().long()
    bi = torch.arange(b, device=dev)[:, None].expand(b, N)
    front = buf[bi, q[..., 1].clamp(0, ny - 1), q[..., 0].clamp(0, nx - 1)]  # (b, N)
    slope = torch.linalg.vector_norm(normals[..., :2], dim=-1) / normals[..., 2].clamp_min(0)
    slope = torch.nan_to_num(slope, nan=ZBUFFER_SLOPE_CAP, posinf=ZBUFFER_SLOPE_CAP)
    slack = tolerance + 0.75 * slope.clamp_max(ZBUFFER_SLOPE_CAP)  # in cells
    return ~torch.isfinite(front) | (v[..., 2] >= front - slack * cell)


def visibility_mask(rotated: torch.Tensor, faces: torch.Tensor, valid: Optional[torch.Tensor] = None,
                    mode: str = "normals", **kwargs) -> torch.Tensor:
    """The STN mask: visible (by ``mode``) and on the model surface (``valid > 0``).

    Args:
        rotated: ``(B, H, W, 3)``.
        faces: ``(F, 3)``.
        valid: ``(H, W)`` or None.
        mode: "normals", "zbuffer" or "none".

    Returns:
        ``(B, 1, H, W)`` float in {0, 1}, dtype of ``rotated``.
    """
    if mode == "normals":
        return normals_mask(rotated, faces, valid)
    elif mode == "zbuffer":
        vis = zbuffer_visibility(rotated, faces, **kwargs)
    elif mode == "none":
        vis = torch.ones(rotated.shape[:3], dtype=torch.bool, device=rotated.device)
    else:
        raise ValueError(f"visibility must be one of {', '.join(VISIBILITY_MODES)}, got {mode!r}")
    if valid is not None:
        vis = vis & (valid > 0)
    return vis[:, None].to(rotated.dtype)


def yaw_pitch_to_axis_angle(yaw: torch.Tensor, pitch: torch.Tensor) -> torch.Tensor:
    """Axis-angle of R = R_x(pitch) @ R_y(yaw) (radians; yaw about +y, then pitch about +x).

    Args:
        yaw, pitch: ``(B,)``.

    Returns:
        ``(B, 3)``.
    """
    zeros = torch.zeros_like(yaw)
    Ry = axis_angle_to_matrix(torch.stack([zeros, yaw, zeros], -1))
    Rx = axis_angle_to_matrix(torch.stack([pitch, zeros, zeros], -1))
    return matrix_to_axis_angle(Rx @ Ry)


@torch.no_grad()
def visibility_disagreement(model, n_poses: int = 64, max_yaw_deg: float = 75.0,
                            max_pitch_deg: float = 30.0, alpha_std: float = 1.0,
                            seed: int = 0, chunk: int = 4) -> dict:
    """How often the back-face test disagrees with the z-buffer, over random poses.

    Poses: yaw uniform in ±max_yaw_deg, pitch uniform in ±max_pitch_deg, alpha ~ N(0, alpha_std²).
    Counts over valid grid vertices.

    Returns:
        dict with ``mislabelled`` (normals say visible, z-buffer says occluded, as a fraction of
        the normals-visible vertices: the paper's "~5 %"), ``disagreement`` (fraction of all
        valid vertices where the two differ), ``n_poses``, and per-pose ``mislabelled_per_pose``.
    """
    g = torch.Generator().manual_seed(seed)
    dt, dev = model.mean.dtype, model.mean.device
    yaw = (torch.rand(n_poses, generator=g, dtype=torch.float64) * 2 - 1) * math.radians(max_yaw_deg)
    pitch = (torch.rand(n_poses, generator=g, dtype=torch.float64) * 2 - 1) * math.radians(max_pitch_deg)
    alpha = torch.randn(n_poses, model.n_basis, generator=g, dtype=torch.float64) * alpha_std
    r = yaw_pitch_to_axis_angle(yaw, pitch).to(dev, dt)
    valid = (model.valid > 0)
    mis, dis, nvis, nvalid, per_pose = 0, 0, 0, 0, []
    for b0 in range(0, n_poses, chunk):
        sl = slice(b0, min(n_poses, b0 + chunk))
        pts = rotate(morphable(model.mean, model.basis, alpha[sl].to(dev, dt)),
                     axis_angle_to_matrix(r[sl]))
        nv = normals_visibility(pts, model.faces) & valid
        zv = zbuffer_visibility(pts, model.faces) & valid
        m = (nv & ~zv).flatten(1).sum(1)
        per_pose += (m.double() / nv.flatten(1).sum(1).clamp_min(1)).tolist()
        mis += int(m.sum())
        nvis += int(nv.sum())
        dis += int((nv ^ zv).sum())
        nvalid += int(valid.sum()) * pts.shape[0]
    return {"mislabelled": mis / max(nvis, 1), "disagreement": dis / max(nvalid, 1),
            "n_poses": n_poses, "mislabelled_per_pose": per_pose,
            "yaw_deg": max_yaw_deg, "pitch_deg": max_pitch_deg}
