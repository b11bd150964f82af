"""Fitting theta to 2D landmarks by batched Levenberg-Marquardt.

Data form: ``landmarks (B, L, 2)`` pixels (NaN allowed where the confidence is 0),
``confidence (B, L)`` >= 0 (0 = missing), result ``theta (B, 6 + D)``.

Objective per image (the paper's weights by default):
``E = landmark_weight * sum_l c_l |p_l(theta) - y_l|² + prior_weight * |alpha|²``,
over the landmarks that have c_l > 0 and that the model defines (``available``).
The landmark positions are linear in the grid points, so the model is first interpolated
at the landmark uv (L points instead of H x W) and the projection is applied to those.
With jaw contour curves in the model (``contour=True``, core/contour.py) the jaw points are
re-selected on their curves between Levenberg-Marquardt rounds, as eos's contour fitting does.
"""
from __future__ import annotations

import functools
import math
import warnings
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch
from scipy.linalg.lapack import dgelsd as _dgelsd, dgelsd_lwork as _dgelsd_lwork, dposv as _dposv

from mmstn_runtime.core.contour import curve_columns, select_positions_np
from mmstn_runtime.core.geometry import (axis_angle_to_matrix, axis_angle_to_matrix_np, landmark_weights,
                                         matrix_to_axis_angle_np)
from mmstn_runtime._threads import intra_op_threads
from mmstn_runtime.core.losses import PAPER_WEIGHTS
from mmstn_runtime.core.grid import rows_from_rotation_np
from mmstn_runtime.core.model import check_jaw
from mmstn_runtime.core.tolerances import (CONTOUR_FIRST_TOL, CONTOUR_ROUND_TOL, CONTOUR_START_COST_RATIO,
                                           MIN_LANDMARKS, MIN_SPREAD_PX, SAME_START_DISTANCE)

__all__ = ["FitResult", "fit_landmarks", "procrustes_pose", "project_landmarks", "model_landmarks"]


class FitResult(NamedTuple):
    theta: torch.Tensor  # (B, 6 + D)
    mean_error: torch.Tensor  # (B,) mean Euclidean error over usable landmarks, px
    rmse: torch.Tensor  # (B,) root mean squared Euclidean error, px
    per_point: torch.Tensor  # (B, L) Euclidean error, NaN where not usable
    usable: torch.Tensor  # (B, L) bool
    cost: torch.Tensor  # (B,) the objective E at theta
    landmarks: torch.Tensor  # (B, L, 2) fitted landmark positions, px; NaN where the model has none


def project_landmarks(theta: torch.Tensor, X0: torch.Tensor, Xb: torch.Tensor) -> torch.Tensor:
    """Project model landmarks: ``s * [[1,0,0],[0,-1,0]] @ R(r) @ (X0 + Xb . alpha) + t``.

    Args:
        theta: ``(B, 6 + D)``.
        X0: ``(L, 3)`` mean landmark positions, mm, or ``(B, L, 3)`` per image.
        Xb: ``(D, L, 3)`` basis at the landmarks, or ``(B, D, L, 3)`` per image.

    Returns:
        ``(B, L, 2)`` pixels.
    """
    r, t, log_s, alpha = theta[:, :3], theta[:, 3:5], theta[:, 5], theta[:, 6:]
    if Xb.ndim == 4:
        X = X0 + torch.einsum("bd,bdlc->blc", alpha, Xb)  # (B, L, 3)
    else:
        X = X0 + torch.einsum("bd,dlc->blc", alpha, Xb)  # (B, L, 3)
    Y = X @ axis_angle_to_matrix(r).transpose(1, 2)  # (B, L, 3)
    p = torch.stack([Y[..., 0], -Y[..., 1]], -1)  # (B, L, 2)
    return p * torch.exp(log_s)[:, None, None] + t[:, None, :]


def procrustes_pose(X: torch.Tensor, y: torch.Tensor, w: torch.Tensor):
    """Weighted orthographic similarity fit ``y ≈ s P R X + t`` (affine fit, then the nearest
    scaled rotation); :func:`procrustes_pose_np` on tensors (no gradient: a start, not a loss).

    Args:
        X: ``(L, 3)`` model points, mm.
        y: ``(B, L, 2)`` pixels.
        w: ``(B, L)`` weights >= 0.

    Returns:
        ``(R (B, 3, 3), t (B, 2), log_s (B,))`` in y's dtype and device.
    """
    def arr(a):
        return a.detach().cpu().to(torch.float64).numpy()

    out = procrustes_pose_np(arr(X), arr(y), arr(w))
    return tuple(torch.from_numpy(a).to(y.device, y.dtype) for a in out)


def procrustes_pose_np(X: np.ndarray, y: np.ndarray, w: np.ndarray):
    """:func:`procrustes_pose` in NumPy float64: the affine fit by LAPACK's ``gelsd`` per
    image (the minimum-norm solution where it is rank deficient), then the nearest matrix with
    orthonormal rows; a degenerate fit (e.g. collinear points) falls back to a frontal pose.
    ``X (L, 3)``, ``y (B, L, 2)``, ``w (B, L)`` -> ``(R (B, 3, 3), t (B, 2), log_s (B,))``."""
    B, L, _ = y.shape
    M = np.concatenate([X, np.ones((L, 1))], 1)  # (L, 4)
    sw = np.sqrt(w)[..., None]
    sol = np.stack([_lstsq(sw[b] * M, sw[b] * y[b]) for b in range(B)])  # (B, 4, 2)
    A = sol[:, :3].transpose(0, 2, 1)  # (B, 2, 3)
    t = sol[:, 3]  # (B, 2)
    rows = np.stack([A[:, 0], -A[:, 1]], 1)  # (B, 2, 3) = s * R[:2]
    s = np.sqrt((rows * rows).sum(-1)).mean(-1)  # (B,)
    R2 = np.full((B, 2, 3), np.nan)
    finite = np.isfinite(rows).all((1, 2))  # a non-finite item falls back alone (below)
    if finite.any():
        U, _, Vh = np.linalg.svd(rows[finite], full_matrices=False)  # (b, 2, 2), (b, 2, 3)
        R2[finite] = U @ Vh
    (a1, a2, a3), (b1, b2, b3) = R2[:, 0].T, R2[:, 1].T
    third = np.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], -1)  # row 0 x row 1
    R = np.concatenate([R2, third[:, None]], 1)
    bad = ~np.isfinite(R).all((1, 2)) | ~(s > 0)
    if bad.any():  # (a non-finite weight gives NaN here, quietly)
        with np.errstate(invalid="ignore", divide="ignore"):
            R = np.where(bad[:, None, None], np.eye(3), R)
            ws = w.sum(1)
            centre = (w[..., None] * y).sum(1, keepdims=True) / ws[:, None, None]
            spread = (w[..., None] * (y - centre) ** 2).sum((1, 2)) / ws
            xspread = ((X - X.mean(0)) ** 2).sum(-1).mean()
            s = np.where(bad, np.sqrt(spread / xspread), s)
    with np.errstate(divide="ignore"):
        return R, t, np.log(s)


def _lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimum-norm least-squares solution of ``a x = b`` by LAPACK's ``dgelsd``, as
    ``np.linalg.lstsq(a, b, rcond=None)`` (its rcond, eps x max(m, n)) without its overhead;
    NaN where ``a`` or ``b`` is not finite (LAPACK would refuse it)."""
    m, n = a.shape
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return np.full((n, b.shape[1]), np.nan)
    k = max(m, n)
    work, iwork = _gelsd_work(m, n, b.shape[1])
    rhs = np.zeros((k, b.shape[1]))
    rhs[:m] = b
    x, _, _, info = _dgelsd(a, rhs, work, iwork, np.finfo(np.float64).eps * k)
    if info != 0:
        return np.linalg.lstsq(a, b, rcond=None)[0]
    return x[:n]


@functools.lru_cache(maxsize=64)
def _gelsd_work(m: int, n: int, nrhs: int):
    """dgelsd's workspace sizes for an ``(m, n)`` system with ``nrhs`` right-hand sides."""
    work, iwork, _ = _dgelsd_lwork(m, n, nrhs, -1)
    return int(work), int(iwork)


class _Targets(NamedTuple):
    """The caller's landmarks, checked, for the solver in float64 NumPy: ``y (B, L, 2)`` px and
    ``w (B, L)`` confidence (both 0 where not usable), ``usable (B, L)`` bool (c > 0 and
    available) and ``cols (L,)``: some image uses the point."""
    y: np.ndarray
    w: np.ndarray
    usable: np.ndarray
    cols: np.ndarray


def _check_inputs(model, landmarks, confidence, landmark_set, available) -> _Targets:
    uv, _ = model.landmarks(landmark_set)
    L = uv.shape[0]
    if not isinstance(landmarks, torch.Tensor) or landmarks.ndim != 3 or landmarks.shape[1:] != (L, 2):
        shape = tuple(landmarks.shape) if isinstance(landmarks, torch.Tensor) else type(landmarks).__name__
        raise ValueError(f"landmarks must be (B, {L}, 2) for landmark set {landmark_set!r}, "
                         f"got {shape}")
    if not landmarks.is_floating_point():
        raise ValueError(f"landmarks must be a float tensor, got {landmarks.dtype}")
    B = landmarks.shape[0]
    if confidence is None:
        c = np.ones((B, L))
    elif tuple(confidence.shape) != (B, L):
        raise ValueError(f"confidence must be ({B}, {L}), got {tuple(confidence.shape)}")
    else:
        c = confidence.detach().cpu().to(torch.float64).numpy()
    if np.isnan(c).any() or (c < 0).any():
        raise ValueError("confidence must be >= 0 and not NaN")
    y = landmarks.detach().cpu().to(torch.float64).numpy()
    usable = (c > 0) & available.cpu().numpy()[None]
    bad = usable & ~np.isfinite(y).all(-1)
    if bad.any():
        b, l = np.argwhere(bad)[0].tolist()
        raise ValueError(f"landmarks contain NaN or inf at batch item {b}, point {l} "
                         f"(give such points confidence 0)")
    n = usable.sum(1)
    if (n < MIN_LANDMARKS).any():
        b = int(np.argmax(n < MIN_LANDMARKS))
        raise ValueError(f"batch item {b} has {int(n[b])} usable landmarks (confidence > 0 and "
                         f"available in the model), need at least {MIN_LANDMARKS}")
    y = np.where(usable[..., None], y, 0.0)
    _check_spread(y, usable)
    return _Targets(y, np.where(usable, c, 0.0), usable, usable.any(0))


def _check_spread(y: np.ndarray, usable: np.ndarray) -> None:
    """ValueError when an item's usable landmarks ``y (B, L, 2)`` (0 where not usable) span
    less than MIN_SPREAD_PX along either principal axis (all at one point, or on one line): no
    pose or scale fits them (the fit would end at log s -> -inf with a 0 px error)."""
    m = usable[..., None].astype(np.float64)
    centre = (y * m).sum(1, keepdims=True) / m.sum(1, keepdims=True)
    d = (y - centre) * m
    cov = d.transpose(0, 2, 1) @ d / m.sum(1)[..., None]  # (B, 2, 2)
    half_trace = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    radius = np.sqrt((0.5 * (cov[:, 0, 0] - cov[:, 1, 1])) ** 2 + cov[:, 0, 1] ** 2)
    eig = np.stack([half_trace - radius, half_trace + radius], -1)  # (B, 2) ascending
    spread = np.sqrt(eig.clip(0))  # px
    bad = spread[:, 0] < MIN_SPREAD_PX
    if bad.any():
        b = int(np.argmax(bad))
        lo, hi = spread[b].tolist()
        what = "all at one point" if hi < MIN_SPREAD_PX else "on one line"
        raise ValueError(f"batch item {b}: the landmarks are degenerate ({what}: spread "
                         f"{hi:.3g} x {lo:.3g} px, need at least {MIN_SPREAD_PX} px across)")


def model_landmarks(model, landmark_set: str, dtype=torch.float64, device="cpu", jaw=None):
    """The model interpolated at a landmark set's uv (bilinear, as :func:`landmarks_2d`).

    Only the four grid corners of each landmark are converted to ``dtype`` (the weights are
    computed in ``dtype`` too), so this is the float64 interpolation of the stored values
    without converting the whole basis.

    ``jaw="3d"``: the jaw points at their fixed frontal nodes (``model.landmarks(set, jaw)``).

    Returns:
        ``(X0 (L, 3), Xb (D, L, 3))`` mm, in ``dtype`` on ``device``.
    """
    uv, _ = model.landmarks(landmark_set, jaw)
    index, weight = landmark_weights(uv.detach().to(device, dtype), model.height, model.width)  # (L, 4)
    L = index.shape[0]
    both = _model_at(model, index.reshape(-1)).to(device, dtype).reshape(-1, L, 4, 3)  # (D + 1, L, 4, 3)
    out = (both * weight[None, :, :, None]).sum(2)  # (D + 1, L, 3)
    return out[0], out[1:]


def _model_at(model, k: torch.Tensor) -> torch.Tensor:
    """``(D + 1, n, 3)``: the mean, then each basis component, at grid vertices ``k (n,)``
    (flat indices row W + col), detached, in the model's dtype and device."""
    H, W, D = model.height, model.width, model.n_basis
    k = k.to(model.mean.device)
    return torch.cat([model.mean.detach().reshape(1, H * W, 3)[:, k],
                      model.basis.detach().reshape(D, H * W, 3)[:, k]], 0)


# ---------------------------------------------------------------- what a model gives the fit
# Gathered once per model, landmark set and jaw convention (issue 17: one image per call
# should cost its arithmetic): the model at the landmarks and at every node of the jaw curves,
# in float64 on the CPU, and the curves' projected columns for the node choice. Rebuilt when
# the model's mean, basis, landmark or curve tensors change (their storage or version).

class _Tables(NamedTuple):
    X0: np.ndarray  # (L, 3) mean at the landmarks, mm
    Xb: np.ndarray  # (D, L, 3) basis at the landmarks
    point: Optional[np.ndarray]  # (K,) the jaw curves' landmarks; None without the contour
    outward: Optional[np.ndarray]  # (K, 3) the curves' outward directions (select_positions_np)
    n_nodes: Optional[tuple]  # (K, C) nodes per curve
    columns: Optional[np.ndarray]  # (3 (D + 1) + 1, 3 K C) curve_columns, the model's dtype (for select_positions_np)
    nodes: Optional[np.ndarray]  # (K C, D + 1, 3): the model at node curves.nodes[k, c] (row k C + c)


def _tensor_key(*tensors):
    return tuple((x.data_ptr(), x._version, x.dtype, x.device, x.shape) for x in tensors)


def _tables(model, landmark_set: str, jaw_convention: str, curves) -> _Tables:
    own = [model.mean, model.basis, *model.landmarks(landmark_set)]
    if curves is not None or jaw_convention == "3d":
        curves_model = model.contour(landmark_set)
        own += list(curves_model) if curves_model is not None else []
    key = _tensor_key(*own)
    name = (landmark_set, jaw_convention, curves is not None)
    cache = getattr(model, "_fit_tables", None)
    if cache is None:
        cache = {}
        model._fit_tables = cache
    hit = cache.get(name)
    if hit is not None and hit[0] == key:
        return hit[1]
    # never cache an inference tensor or one that records a graph (see stacked_basis)
    with torch.inference_mode(False), torch.no_grad():
        dt, dev = torch.float64, torch.device("cpu")
        X0, Xb = (a.numpy() for a in model_landmarks(model, landmark_set, dt, dev, jaw_convention))
        point = outward = n_nodes = columns = nodes = None
        if curves is not None:
            point, outward = curves.point.cpu().numpy(), curves.outward.cpu().numpy()
            n_nodes = tuple(curves.nodes.shape)
            columns = curve_columns(model.stacked_basis().detach(), curves).cpu().numpy()
            nodes = _model_at(model, curves.nodes.reshape(-1)).to(dev, dt).transpose(0, 1).contiguous().numpy()
        tables = _Tables(X0, Xb, point, outward, n_nodes, columns, nodes)
    cache[name] = (key, tables)
    return tables


# ---------------------------------------------------------------- the Levenberg-Marquardt core
# NumPy float64 on the CPU: at one image the work per iteration is a few hundred multiply-adds
# per op, where a torch op costs several microseconds of dispatch (issue 17).
# Parameters in the step's order: rotation increment d (3), log s, alpha (D), t (2): P = 6 + D.
# The state of N problems is R (N, 3, 3) and x (N, P) = (unused (3), log s, alpha, t).
# The model at the solved landmarks is Z ``(D + 1, 3, Lu)`` (mean, then basis; coordinates
# before landmarks), shared by all problems, or ``(N, D + 1, 3, Lu)``: one per problem (its
# own jaw nodes).

_FLIP_Y = np.array([1.0, -1.0, 1.0])[:, None]  # diag(1, -1, 1) on R's rows
# Ys = s diag(1, -1, 1) R X = (a, b, c) -> the rotation and log s rows of the two coordinates
# (rows: parameter, then coordinate): px: (0, c, b, a), py: (c, 0, -a, b) (left increment
# R <- exp([d]x) R: d(sRX)/dd = -s [RX]x)
_ROT_ROWS = np.zeros((8, 3))
_ROT_ROWS[2, 2] = _ROT_ROWS[4, 1] = _ROT_ROWS[6, 0] = 1.0
_ROT_ROWS[1, 2] = _ROT_ROWS[7, 1] = 1.0
_ROT_ROWS[5, 0] = -1.0
_ROT_ROWS = _ROT_ROWS.reshape(4, 2, 3)  # (parameter, coordinate, a b c)


class _Problem(NamedTuple):
    """N landmark problems for LM, with the landmark weights ``sw (N, Lu)`` (square roots of
    landmark weight x confidence) folded in, coordinates before landmarks: the model
    ``Zw0 (N, 3, Lu)`` (mean) and ``Zwb (N, D, 3, Lu)`` (basis) times sw, the weighted
    targets ``yw = sw y (N, 2, Lu)`` and the buffer ``Jt (N, P + 1, 2 Lu + D)`` of [J r]ᵀ:
    columns the landmark rows (all px, then all py), then the prior's D rows; each state writes
    its own entries into it (the translation rows, ``sw``, and the prior's ``sqrt(prior)`` on
    alpha are fixed)."""
    Zw0: np.ndarray
    Zwb: np.ndarray
    sw: np.ndarray
    yw: np.ndarray
    Jt: np.ndarray
    root_prior: float

    def subset(self, keep: np.ndarray) -> "_Problem":
        return _Problem(self.Zw0[keep], self.Zwb[keep], self.sw[keep], self.yw[keep],
                        self.Jt[keep], self.root_prior)


def _problem(Z, y, sw, prior: float, P: int) -> _Problem:
    """``Z (D + 1, 3, Lu)`` shared by all problems or ``(N, D + 1, 3, Lu)``, ``y (N, Lu, 2)``."""
    N, Lu = sw.shape
    D = P - 6
    Zw = Z * sw[:, None, None, :]  # (N, D + 1, 3, Lu)
    Jt = np.zeros((N, P + 1, 2 * Lu + D))
    Jt[:, 4 + D, :Lu] = Jt[:, 5 + D, Lu:2 * Lu] = sw  # d(px, py) / d(tx, ty), weighted
    Jt[:, 4 + np.arange(D), 2 * Lu + np.arange(D)] = math.sqrt(prior)
    return _Problem(np.ascontiguousarray(Zw[:, 0]), np.ascontiguousarray(Zw[:, 1:]), sw,
                    (sw[..., None] * y).transpose(0, 2, 1).copy(), Jt, math.sqrt(prior))


def _evaluate(pb: _Problem, R, x):
    """Cost ``(N,)`` and ``M = [J r]ᵀ [J r]`` ``(N, P + 1, P + 1)`` at the state ``(R, x)``:
    J ``(N, 2 Lu + D, P)`` the weighted Jacobian (rows px, py of each landmark, then the
    prior's rows), r the weighted residuals; ``M[:, :P, :P] = JᵀJ`` (the prior included),
    ``M[:, :P, P] = Jᵀr``, ``M[:, P, P] = |r|²`` = the cost."""
    Zw0, Zwb, Jt = pb.Zw0, pb.Zwb, pb.Jt
    N, D, _, Lu = Zwb.shape
    P = D + 6
    alpha = x[:, 4:4 + D]
    sR = R * (np.exp(x[:, 3])[:, None, None] * _FLIP_Y)  # (N, 3, 3) = s diag(1, -1, 1) R
    Xw = Zw0 + (alpha[:, None] @ Zwb.reshape(N, D, 3 * Lu)).reshape(N, 3, Lu)
    Ys = sR @ Xw  # (N, 3, Lu) = sw s (Yx, -Yy, Yz)
    rows = Jt[:, :, :2 * Lu].reshape(N, P + 1, 2, Lu)  # the landmark rows (a view)
    # each block written straight into Jt
    np.matmul(sR[:, None, :2], Zwb, out=rows[:, 4:4 + D])  # alpha
    np.matmul(_ROT_ROWS, Ys[:, None], out=rows[:, :4])  # rotation and log s
    e = rows[:, P]  # the weighted residual sw (p - y), px
    np.multiply(x[:, 4 + D:, None], pb.sw[:, None], out=e)
    e += Ys[:, :2]
    e -= pb.yw
    Jt[:, P, 2 * Lu:] = pb.root_prior * alpha
    M = Jt @ Jt.transpose(0, 2, 1)
    return M[:, P, P], M


def _solve_damped(A: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``A⁻¹ g`` for the damped normal equations ``A (N, P, P)``, symmetric positive definite
    by construction: LAPACK's Cholesky solver per problem for a few problems (the batched LU
    for many, or where Cholesky fails in floating point); NaN/inf mapped to finite."""
    if len(A) <= 16:
        sol = np.empty_like(g)
        for n in range(len(A)):
            _, sol[n], info = _dposv(A[n], g[n])
            if info != 0:
                sol[n] = _lu_solve(A[n:n + 1], g[n:n + 1])[0]
    else:
        sol = _lu_solve(A, g)
    return sol if np.isfinite(sol).all() else np.nan_to_num(sol)


def _lu_solve(A, g):
    try:
        return np.linalg.solve(A, g[..., None])[..., 0]
    except np.linalg.LinAlgError:  # exactly singular somewhere: one at a time
        out = np.full_like(g, np.nan)
        for n in range(len(A)):
            try:
                out[n] = np.linalg.solve(A[n], g[n])
            except np.linalg.LinAlgError:
                pass
        return out


class _Kernels(NamedTuple):
    """The fit's compiled kernels (numba): the LM loop for a few problems, the node choice."""
    lm: object  # lm_compiled.levenberg_marquardt_few
    select: object  # contour_compiled.select_positions_compiled


@functools.lru_cache(maxsize=1)
def _compiled_kernels() -> Optional[_Kernels]:
    """The compiled kernels, or None where numba does not import (a broken installation: the
    NumPy forms then, with a warning once). Imported on first use: numba's import costs about
    0.25-0.5 s, which only fits need."""
    try:
        from mmstn_runtime.core.contour_compiled import select_positions_compiled
        from mmstn_runtime.fitting.lm_compiled import levenberg_marquardt_few
    except ImportError as e:
        warnings.warn(f"numba does not import ({e}): fit_landmarks takes its slower NumPy form")
        return None
    return _Kernels(levenberg_marquardt_few, select_positions_compiled)


def _levenberg_marquardt(Z, y, sw, R, x, prior: float, n_iter: int, tol):
    """Batched LM (Marquardt's diagonal damping); a problem stops once an accepted step lowers
    its cost by a relative ``tol`` (a float, or one per problem ``(N,)``) or less (or its
    damping or cost runs out of range), and its state is frozen from then on. Returns
    ``(R, x, cost, iterations)`` (new arrays).

    Fewer than 16 problems (one image: 4 starts) go one at a time through the compiled loop of
    :mod:`~mmstn_runtime.fitting.lm_compiled` (the same iterations); a large batch (or any,
    where numba does not import) takes the array form below, which drops the finished
    problems once half are done."""
    N, P = x.shape
    pb = _problem(Z, y, sw, prior, P)
    tol = np.broadcast_to(np.asarray(tol, dtype=np.float64), (N,)).copy()
    kernels = _compiled_kernels() if N < 16 else None
    if kernels is not None:
        return kernels.lm(*pb, R, x, n_iter, tol)
    R, x = R.copy(), x.copy()
    cost, M = _evaluate(pb, R, x)
    floor = 1e-24 * np.maximum(cost, 1.0)
    lam = np.full(N, 1e-3)
    active = np.ones(N, dtype=bool)
    idx = np.arange(N)
    out_R, out_x, out_cost = R.copy(), x.copy(), cost.copy()
    it = 0
    for it in range(1, n_iter + 1):
        A = M[:, :P, :P].copy()
        g = M[:, :P, P]
        diag = A.reshape(len(A), P * P)[:, ::P + 1]  # a view
        scale = diag + 1e-12 * np.maximum.reduce(diag, axis=-1, keepdims=True) + 1e-300
        diag += lam[:, None] * scale
        sol = _solve_damped(A, g)  # the step is -sol
        R_new = axis_angle_to_matrix_np(-sol[:, :3]) @ R
        x_new = x - sol
        c_new, M_new = _evaluate(pb, R_new, x_new)
        better = (c_new < cost) & active
        small = cost - c_new < tol * np.maximum(cost, 1e-300)  # relative decrease below tol
        fin = ((better & small) | (lam > 1e10) | (cost <= floor)) & active
        np.copyto(R, R_new, where=better[:, None, None])
        np.copyto(x, x_new, where=better[:, None])
        np.copyto(cost, c_new, where=better)
        np.copyto(M, M_new, where=better[:, None, None])
        lam = np.minimum(np.maximum(lam * np.where(better, 0.2, 10.0), 1e-12), 1e12)
        if fin.any():
            active &= ~fin
            n_active = int(active.sum())
            if n_active == 0:
                break
            if 2 * n_active <= len(active):  # drop the finished problems from the batch
                keep, done = active, ~active
                out_R[idx[done]], out_x[idx[done]], out_cost[idx[done]] = R[done], x[done], cost[done]
                idx, R, x, cost, M, lam, floor, tol, active = (
                    a[keep] for a in (idx, R, x, cost, M, lam, floor, tol, active))
                pb = pb.subset(keep)
    out_R[idx], out_x[idx], out_cost[idx] = R, x, cost
    return out_R, out_x, out_cost, it


def _rows(R, x, D: int) -> np.ndarray:
    """``(N, 2, 3 (D + 1) + 1)``: :func:`~mmstn_runtime.core.grid.projection_rows` of the state."""
    return rows_from_rotation_np(R, x[:, 4 + D:], x[:, 3], x[:, 4:4 + D])


def fit_landmarks(model, landmarks: torch.Tensor, confidence: Optional[torch.Tensor] = None,
                  landmark_set: str = "ibug68", landmark_weight: float = PAPER_WEIGHTS["landmark"],
                  prior_weight: float = PAPER_WEIGHTS["prior"], n_iter: int = 100,
                  fit_shape: bool = True, yaw_starts_deg: Sequence[float] = (30.0, -30.0),
                  tol: float = 1e-6, contour: bool = True, contour_rounds: int = 5,
                  jaw: str = "contour") -> FitResult:
    """Fit theta to 2D landmarks, batched.

    Starts: the orthographic Procrustes pose of the mean landmarks, its depth-mirrored twin
    (the orthographic Necker ambiguity: yaw -> -yaw) and the Procrustes pose turned by each
    of ``yaw_starts_deg`` about the camera's y axis; alpha = 0. All starts of all images are
    refined together by Levenberg-Marquardt (analytic Jacobian; the rotation is updated
    multiplicatively, R <- exp([d]x) R; Marquardt's diagonal damping) and the lowest cost
    kept. A problem stops when an accepted step lowers its cost by a relative ``tol`` or less.
    Computed in float64 on the CPU (the normal equations are (6 + D) x (6 + D)); theta is
    returned in the landmarks' dtype and device.

    Jaw contour (``contour`` and curves in the model, core/contour.py): the first round fits
    the other points only, to a relative decrease of ``CONTOUR_FIRST_TOL`` (1e-2,
    core/tolerances.py); then the starts whose cost is within ``CONTOUR_START_COST_RATIO``
    (1.5) of their image's best go on, less those within ``SAME_START_DISTANCE`` of a better
    one: up to ``contour_rounds`` times, each one's jaw points are chosen on their curves for
    its current theta (outermost visible node) and LM continues with them fixed, until no
    choice changes. These rounds stop at a relative
    decrease of ``CONTOUR_ROUND_TOL`` (1e-3), the one after the last change at ``tol``. Cost,
    errors and ``landmarks`` use the last choice. Without curves (or ``contour=False``) the
    jaw points are unavailable.
    ``jaw="3d"``: the landmarks follow the 3D convention (AFLW2000-3D): the jaw points are
    fixed surface points (the frontal contour's nodes), fitted as any other point, hidden or not.

    Args:
        model: a GeometryImageModel.
        landmarks: ``(B, L, 2)`` pixels.
        confidence: ``(B, L)`` >= 0, 0 = missing; None = all ones.
        landmark_set: the model's set the landmarks follow.
        landmark_weight, prior_weight: objective weights (paper: 0.8998 and 0.1).
        n_iter: most LM iterations (per round).
        fit_shape: also fit alpha (else alpha = 0).
        yaw_starts_deg: extra starts.
        tol: relative cost decrease below which a problem has converged.
        contour: use the model's jaw contour curves when it has them.
        contour_rounds: most re-selections of the contour points.
        jaw: "contour" or "3d" (see above; ``contour=False`` drops the jaw in both).

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: NaN in a usable landmark, fewer than 4 usable landmarks, bad shapes, a
            ``tol`` that is not a finite number >= 0.
    """
    check_jaw(jaw)
    if not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    if jaw == "3d" and contour:
        curves, available = None, model.landmarks(landmark_set, "3d")[1]
    else:
        curves = model.contour(landmark_set) if contour else None
        available = model.available(landmark_set, contour)
        jaw = "contour"
    targets = _check_inputs(model, landmarks, confidence, landmark_set, available)
    with intra_op_threads(1):
        return _fit(model, targets, landmark_set, landmark_weight, prior_weight, n_iter,
                    fit_shape, yaw_starts_deg, tol, curves, contour_rounds, available, jaw,
                    landmarks.dtype, landmarks.device)


def _theta(R: np.ndarray, x: np.ndarray, D: int) -> np.ndarray:
    """theta (N, 6 + D) from the LM state R (N, 3, 3), x (N, 6 + D') (alpha = 0 beyond D')."""
    alpha = np.zeros((len(x), D))
    alpha[:, :x.shape[1] - 6] = x[:, 4:-2]
    return np.concatenate([matrix_to_axis_angle_np(R), x[:, -2:], x[:, 3:4], alpha], 1)


def _jaw_columns(point: Optional[np.ndarray], cols: np.ndarray):
    """``(curves used (K',), their columns among the used landmarks (K',))`` NumPy, or None
    when no image uses a contour point (or there are no curves: ``point`` None)."""
    if point is None:
        return None
    on = cols[point]
    if not on.any():
        return None
    position = np.cumsum(cols) - 1  # landmark -> column among the used
    return np.nonzero(on)[0], position[point[on]]


@functools.lru_cache(maxsize=64)
def _yaw_rotation(deg: float) -> np.ndarray:
    """``(3, 3)``: the rotation by ``deg`` about the camera's y axis."""
    r = torch.tensor([[0.0, math.radians(deg), 0.0]], dtype=torch.float64)
    return axis_angle_to_matrix(r)[0].numpy()


_DEPTH_FLIP = np.array([1.0, 1.0, -1.0])
_DEPTH_FLIP = _DEPTH_FLIP[:, None] * _DEPTH_FLIP[None]  # F R F, F = diag(1, 1, -1), elementwise


def _start_rotations(tb: _Tables, tg: _Targets, jaw, yaw_starts_deg):
    """The starts, from the fixed points only: ``(Rs (B, S, 3, 3), t (B, 2), log_s (B,))``:
    the Procrustes pose, its depth-mirrored twin and the pose turned by each yaw start."""
    w = tg.w
    if jaw is not None:
        w = w.copy()
        w[:, tb.point] = 0.0
    R, t, log_s = procrustes_pose_np(tb.X0, tg.y, w)
    Rs = [R, R * _DEPTH_FLIP] + [_yaw_rotation(float(deg)) @ R for deg in yaw_starts_deg]
    return np.stack(Rs, 1), t, log_s


class _Jaw(NamedTuple):
    """The contour points of a solve: the landmarks ``point (K',)`` of the curves used, the
    model at their nodes ``table (K' C, D + 1, 3)`` and the chosen ``positions (N, K')``."""
    point: np.ndarray
    table: np.ndarray
    positions: Optional[np.ndarray]

    def rows(self, positions: np.ndarray) -> np.ndarray:
        """``(N, K', D + 1, 3)``: the model at the chosen nodes."""
        C = self.table.shape[0] // len(self.point)
        return self.table[np.arange(len(self.point)) * C + positions]


def _distinct(R, x, by_image, eps):
    """``(B, S)`` bool: per image, the starts in the order of their cost, each kept unless its
    state is within ``eps`` of a start kept before it (max |dR| and |dx| over log s, alpha, t)."""
    B, S = by_image.shape
    Rs, xs = R.reshape(B, S, 9), x.reshape(B, S, -1)[:, :, 3:]
    out = np.zeros((B, S), dtype=bool)
    for b in range(B):
        kept = []
        for i in np.argsort(by_image[b], kind="stable"):
            # not within eps of any kept start (a NaN distance is not within: kept)
            if not any(np.abs(Rs[b, i] - Rs[b, j]).max() <= eps and np.abs(xs[b, i] - xs[b, j]).max() <= eps
                       for j in kept):
                kept.append(i)
        out[b, kept] = True
    return out


def _solve_contour(tb: _Tables, Z, yS, swS, R, x, jaw, prior, n_iter, tol, contour_rounds, S):
    """LM on the fixed points of all ``S`` starts of every image (to ``CONTOUR_FIRST_TOL``),
    then, for the starts within ``CONTOUR_START_COST_RATIO`` of their image's best cost
    (always the best) and not within ``SAME_START_DISTANCE`` of a better one, the contour
    rounds (:func:`_contour_rounds`): ``(R, x, cost, _Jaw)`` over all starts (cost inf for the
    starts left out, their positions 0)."""
    inner = swS.copy()
    inner[:, jaw[1]] = 0
    R, x, cost, _ = _levenberg_marquardt(Z, yS, inner, R, x, prior, n_iter, max(tol, CONTOUR_FIRST_TOL))
    by_image = np.where(np.isnan(cost), np.inf, cost).reshape(-1, S)  # NaN: the worst
    if math.isinf(CONTOUR_START_COST_RATIO):
        keep = np.ones(by_image.shape, dtype=bool)
    else:  # an image whose starts all failed (inf) keeps them all
        keep = by_image <= CONTOUR_START_COST_RATIO * by_image.min(1, keepdims=True)
    keep[np.arange(len(by_image)), by_image.argmin(1)] = True
    keep &= _distinct(R, x, by_image, SAME_START_DISTANCE)
    keep = np.nonzero(keep.reshape(-1))[0]
    Rk, xk, ck, solved = _contour_rounds(tb, Z, yS[keep], swS[keep], R[keep], x[keep], jaw, prior,
                                         n_iter, tol, contour_rounds)
    cost = np.full(len(x), np.inf)  # R and x are the LM's own arrays: updated in place
    R[keep], x[keep], cost[keep] = Rk, xk, ck
    positions = np.zeros((len(x),) + solved.positions.shape[1:], dtype=solved.positions.dtype)
    positions[keep] = solved.positions
    return R, x, cost, solved._replace(positions=positions)


def _contour_rounds(tb: _Tables, Z, yS, swS, R, x, jaw, prior, n_iter, tol, contour_rounds):
    """Per problem: its jaw points chosen on their curves for its state, then LM on all the
    points, to ``CONTOUR_ROUND_TOL`` while the choice changes (at most ``contour_rounds``
    changes); once its choice holds (or its changes run out), LM on to ``tol``, and again
    while that changes its choice. Each problem's rounds are its own (the other problems of
    the batch do not change them): ``(R, x, cost, _Jaw)``."""
    used, jcols = jaw
    D = x.shape[1] - 6
    point, outward, columns, table = tb.point, tb.outward, tb.columns, tb.nodes
    K, C = tb.n_nodes
    Q = columns.shape[0]
    if len(used) < K:  # the curves the images use
        point, outward = point[used], outward[used]
        columns = columns.reshape(Q, 3, K, C)[:, :, used].reshape(Q, 3 * len(used) * C)
        table = table.reshape(K, C, -1, 3)[used].reshape(len(used) * C, -1, 3)
    if 3 * (D + 1) + 1 < Q:  # fit_shape=False: alpha = 0
        columns = np.concatenate([columns[:3 * (D + 1)], columns[-1:]], 0)
    solved = _Jaw(point, table[:, :D + 1], None)
    kernels = _compiled_kernels()  # the node choice compiled (the same rule), else NumPy's
    select = select_positions_np if kernels is None else kernels.select
    N = len(x)
    Zn = np.broadcast_to(Z, (N,) + Z.shape).copy()
    positions = np.full((N, len(used)), -1)  # none chosen yet: the first choice is a change
    changes = np.zeros(N, dtype=np.int64)
    tight = np.zeros(N, dtype=bool)  # each problem's last LM round went to tol
    cost = np.full(N, np.nan)
    loose = max(tol, CONTOUR_ROUND_TOL)
    go = np.arange(N)  # the problems not finished
    while len(go):
        chosen = select(_rows(R[go], x[go], D), outward, columns, len(used), C)  # (n, K')
        hold = (chosen == positions[go]).all(1) | (changes[go] >= max(1, contour_rounds))
        change = go[~hold]
        if len(change):
            changes[change] += 1
            positions[change] = chosen[~hold]
            Zc = Zn[change]
            Zc[..., jcols] = solved.rows(positions[change]).transpose(0, 2, 3, 1)
            Zn[change] = Zc
        more = ~hold | ~tight[go]  # finished: the choice holds after a round to tol
        go, hold = go[more], hold[more]
        if len(go):
            R[go], x[go], cost[go], _ = _levenberg_marquardt(Zn[go], yS[go], swS[go], R[go], x[go],
                                                             prior, n_iter, np.where(hold, tol, loose))
            tight[go] = hold
    return R, x, cost, _Jaw(point, table, positions)


def _solve(tb: _Tables, tg: _Targets, Rs, t, log_s, landmark_weight, prior_weight, n_iter,
           fit_shape, tol, jaw, contour_rounds):
    """Every start of every image refined together, on the landmarks some image uses:
    ``(R (B S, 3, 3), x (B S, 6 + D'), cost (B S,), _Jaw or None)``; D' = 0 when not
    ``fit_shape`` (alpha stays 0)."""
    B, S = Rs.shape[:2]
    D = tb.Xb.shape[0] if fit_shape else 0
    cols = tg.cols
    Z = np.concatenate([tb.X0[None], tb.Xb[:D]], 0)[:, cols].transpose(0, 2, 1).copy()  # (D + 1, 3, Lu)
    x0 = np.concatenate([np.zeros((B, 3)), log_s[:, None], np.zeros((B, D)), t], 1)
    yS = np.repeat(tg.y[:, cols], S, 0)
    swS = np.repeat(np.sqrt(landmark_weight * tg.w[:, cols]), S, 0)
    R = Rs.reshape(B * S, 3, 3)
    x = np.repeat(x0, S, 0)
    if jaw is None:
        R, x, cost, _ = _levenberg_marquardt(Z, yS, swS, R, x, float(prior_weight), n_iter, tol)
        return R, x, cost, None
    return _solve_contour(tb, Z, yS, swS, R, x, jaw, float(prior_weight), n_iter, tol, contour_rounds, S)


def _result(tb: _Tables, tg: _Targets, R, x, jaw: Optional[_Jaw], landmark_weight,
            prior_weight, defined: np.ndarray, out_dtype, out_dev) -> FitResult:
    """theta, the fitted landmarks, their errors and the cost at the best starts' states
    ``R (B, 3, 3)``, ``x (B, 6 + D')``; ``defined (L,)``: the points the model gives (NaN
    elsewhere in ``landmarks``)."""
    B, L = tg.w.shape
    D = tb.Xb.shape[0]
    theta = _theta(R, x, D)
    alpha = theta[:, 6:]
    y, w, use = tg.y, tg.w, tg.usable
    X = (tb.X0.reshape(L * 3) + alpha @ tb.Xb.reshape(D, L * 3)).reshape(B, L, 3)
    if jaw is not None:
        at = jaw.rows(jaw.positions)  # (B, K', D + 1, 3)
        X[:, jaw.point] = at[:, :, 0] + (alpha[:, None, None] @ at[:, :, 1:])[:, :, 0]
    sRT = (R * (np.exp(x[:, 3])[:, None, None] * _FLIP_Y)).transpose(0, 2, 1)
    pred = (X @ sRT)[..., :2] + x[:, None, -2:]
    sq = ((pred - y) ** 2).sum(-1)  # (B, L)
    cost = (landmark_weight * w * sq).sum(1) + prior_weight * (alpha * alpha).sum(1)
    err = np.sqrt(sq)
    n = use.sum(1)
    err_u = np.where(use, err, 0.0)
    mean_err = err_u.sum(1) / n
    rmse = np.sqrt((err_u ** 2).sum(1) / n)
    per_point = np.where(use, err, np.nan)
    pred = np.where(defined[None, :, None], pred, np.nan)

    def out(a):
        return torch.from_numpy(a).to(out_dev, out_dtype)

    return FitResult(out(theta), out(mean_err), out(rmse), out(per_point),
                     torch.from_numpy(use).to(out_dev), out(cost), out(pred))


def _fit(model, tg: _Targets, landmark_set, landmark_weight, prior_weight, n_iter,
         fit_shape, yaw_starts_deg, tol, curves, contour_rounds, available, jaw_convention,
         out_dtype, out_dev) -> FitResult:
    B = tg.y.shape[0]
    tb = _tables(model, landmark_set, jaw_convention, curves)
    jaw = _jaw_columns(tb.point, tg.cols)
    Rs, t, log_s = _start_rotations(tb, tg, jaw, yaw_starts_deg)
    S = Rs.shape[1]
    R, x, cost, solved = _solve(tb, tg, Rs, t, log_s, landmark_weight, prior_weight, n_iter,
                                fit_shape, tol, jaw, contour_rounds)
    pick = np.arange(B) * S + cost.reshape(B, S).argmin(1)
    if solved is not None:
        solved = solved._replace(positions=solved.positions[pick])
    defined = (available if curves is not None or jaw_convention == "3d"
               else model.available(landmark_set, False))
    return _result(tb, tg, R[pick], x[pick], solved, landmark_weight, prior_weight,
                   defined.cpu().numpy(), out_dtype, out_dev)
