"""fit_landmarks' fast path (issue 17: per-model tables gathered once, the Levenberg-Marquardt
core in NumPy with [J r]ᵀ[J r] from one product, Cholesky solves, the jaw nodes from a table)
against the previous implementation, kept here verbatim as the reference: torch ops per
iteration, the Jacobian stacked piece by piece, the normal equations rebuilt after every
accepted step, the model gathered from the full basis on every call and every contour round.
Same starts, same Levenberg-Marquardt iterates: they agree to rounding (about 1e-11 measured)."""
from __future__ import annotations

import math
from typing import NamedTuple

import pytest
import torch

from mmstn_runtime.core.contour import select_nodes, with_contour
from mmstn_runtime.core.geometry import axis_angle_to_matrix, landmarks_2d, matrix_to_axis_angle
from mmstn_runtime.core.losses import PAPER_WEIGHTS
from mmstn_runtime.core.grid import theta_to_points
from mmstn_runtime.core.model import GeometryImageModel, check_jaw
from mmstn_runtime.core.tolerances import (CONTOUR_FIRST_TOL, CONTOUR_ROUND_TOL, CONTOUR_START_COST_RATIO,
                                           SAME_START_DISTANCE)
from mmstn_runtime.fitting.fit import (FitResult, _check_inputs, fit_landmarks, model_landmarks,
                                       procrustes_pose, project_landmarks)
from tests.runtime.test_stn_reference import random_thetas

D64 = torch.float64


# ---------------------------------------------------------------- the reference (the previous fit.py)

class _Problem(NamedTuple):
    """Landmark problems solved together (N = images x starts); shared landmarks, or with a
    leading N (``per_problem``) when the contour gives each problem its own jaw points."""
    X0f: torch.Tensor  # (L * 3,) mean landmarks, flattened; or (N, L * 3)
    Xbf: torch.Tensor  # (D, L * 3) basis at the landmarks, flattened; or (N, D, L * 3)
    XbT: torch.Tensor  # (D * L, 3); or (N, D * L, 3)
    prior: float

    @property
    def per_problem(self) -> bool:
        return self.X0f.ndim == 2

    def subset(self, keep: torch.Tensor) -> "_Problem":
        if not self.per_problem:
            return self
        return _Problem(self.X0f[keep], self.Xbf[keep], self.XbT[keep], self.prior)


# Internal parameter order of the LM step: rotation increment (3), log s, alpha (D), t (2);
# the state is R (N, 3, 3) and v = (log s, alpha, t) (N, 3 + D).


def _residuals(pb: _Problem, y, sw, R, v):
    """Objective, rotated landmarks ``Y (N, L, 3)`` and weighted residuals ``(N, L, 2)``."""
    N, L = sw.shape
    D = pb.Xbf.shape[-2]
    if pb.per_problem:
        X = torch.baddbmm(pb.X0f[:, None], v[:, None, 1:1 + D], pb.Xbf).view(N, L, 3)
    else:
        X = torch.addmm(pb.X0f, v[:, 1:1 + D], pb.Xbf).view(N, L, 3)
    Y = X @ R.transpose(1, 2)  # (N, L, 3)
    s = torch.exp(v[:, 0])
    sv = torch.stack([s, -s], -1)[:, None]  # (N, 1, 2)
    p = torch.addcmul(v[:, None, 1 + D:], Y[..., :2], sv)  # (N, L, 2) pixels
    r = sw[..., None] * (p - y)
    alpha = v[:, 1:1 + D]
    cost = r.square().sum((1, 2)) + pb.prior * alpha.square().sum(1)
    return cost, Y, r


def _normal_equations(pb: _Problem, sw, R, v, Y, r, free, prior_diag):
    """Gauss-Newton system ``A (N, P, P)``, ``g (N, P)`` in the internal parameter order.

    The rotation enters as a left increment R <- exp([d]x) R, so its Jacobian columns are
    ``-[Y]x``: d(px)/dd = s (0, Y_z, -Y_y), d(py)/dd = s (Y_z, 0, -Y_x).
    """
    N, L = sw.shape
    D = pb.Xbf.shape[-2]
    Yx, Yy, Yz = Y.unbind(-1)
    zero = torch.zeros_like(Yx)
    RXb = (pb.XbT @ R.transpose(1, 2)).view(N, D, L, 3)  # (N, D, L, 3)
    jx = torch.cat([torch.stack([zero, Yz, -Yy, Yx], -1), RXb[..., 0].transpose(1, 2)], -1)
    jy = torch.cat([torch.stack([Yz, zero, -Yx, -Yy], -1), -RXb[..., 1].transpose(1, 2)], -1)
    ws = (sw * torch.exp(v[:, :1]))[..., None]  # (N, L, 1)
    Js = torch.stack([jx, jy], 2) * ws[..., None]  # (N, L, 2, 4 + D)
    Jt = sw[..., None, None] * torch.eye(2, dtype=Y.dtype, device=Y.device)  # (N, L, 2, 2)
    J = (torch.cat([Js, Jt], -1) * free).view(N, 2 * L, 6 + D)
    A = J.transpose(1, 2) @ J + prior_diag  # (N, P, P)
    g = (J.transpose(1, 2) @ r.view(N, 2 * L, 1))[..., 0]  # (N, P)
    g[:, 4:4 + D] += pb.prior * v[:, 1:1 + D] * free[4:4 + D]
    return A, g


def _levenberg_marquardt(pb: _Problem, y, sw, R, v, free, n_iter: int, tol: float):
    """Batched LM; a problem leaves the batch once it has converged.

    Returns ``(R, v, cost, iterations)``.
    """
    N = R.shape[0]
    D = pb.Xbf.shape[-2]
    P = 6 + D
    dt, dev = R.dtype, R.device
    eye = torch.eye(P, dtype=dt, device=dev)
    frozen = torch.diag(1.0 - free)
    prior_diag = torch.zeros(P, P, dtype=dt, device=dev)
    prior_diag[4:4 + D, 4:4 + D] = pb.prior * torch.diag(free[4:4 + D])
    prior_diag = prior_diag + frozen
    out_R, out_v = R.clone(), v.clone()
    out_cost = torch.empty(N, dtype=dt, device=dev)
    idx = torch.arange(N, device=dev)
    cost, Y, r = _residuals(pb, y, sw, R, v)
    floor = 1e-24 * cost.clamp_min(1.0)
    lam = torch.full((N,), 1e-3, dtype=dt, device=dev)
    it = 0
    for it in range(1, n_iter + 1):
        A, g = _normal_equations(pb, sw, R, v, Y, r, free, prior_diag)
        diag = torch.diagonal(A, dim1=1, dim2=2)
        scale = diag + 1e-12 * diag.amax(-1, keepdim=True) + 1e-300
        step = torch.linalg.solve(A + lam[:, None, None] * (scale[:, :, None] * eye),
                                  -g[..., None])[..., 0]  # (n, P)
        step = torch.nan_to_num(step) * free
        R_new = axis_angle_to_matrix(step[:, :3]) @ R
        v_new = v + step[:, 3:]
        c_new, Y_new, r_new = _residuals(pb, y, sw, R_new, v_new)
        better = torch.isfinite(c_new) & (c_new < cost)
        rel = (cost - c_new) / cost.clamp_min(1e-300)
        fin = (better & (rel < tol)) | (lam > 1e10) | (cost <= floor)
        b1 = better[:, None]
        R = torch.where(b1[..., None], R_new, R)
        v = torch.where(b1, v_new, v)
        cost = torch.where(better, c_new, cost)
        Y = torch.where(b1[..., None], Y_new, Y)
        r = torch.where(b1[..., None], r_new, r)
        lam = torch.where(better, lam * 0.2, lam * 10.0).clamp(1e-12, 1e12)
        if bool(fin.any()):
            out_R[idx[fin]], out_v[idx[fin]], out_cost[idx[fin]] = R[fin], v[fin], cost[fin]
            keep = ~fin
            if not bool(keep.any()):
                idx = idx[:0]
                break
            idx, R, v, cost, Y, r, lam, y, sw, floor = (
                x[keep] for x in (idx, R, v, cost, Y, r, lam, y, sw, floor))
            pb = pb.subset(keep)
    if idx.numel():
        out_R[idx], out_v[idx], out_cost[idx] = R, v, cost
    return out_R, out_v, out_cost, it




def _theta(R: torch.Tensor, v: torch.Tensor, D: int) -> torch.Tensor:
    """theta (N, 6 + D) from the LM state R (N, 3, 3), v = (log s, alpha, t)."""
    return torch.cat([matrix_to_axis_angle(R), v[:, 1 + D:], v[:, :1], v[:, 1:1 + D]], -1)


def _node_arrays(model, nodes: torch.Tensor, dt, dev):
    """The model at grid nodes ``(N, K)``: ``(X0 (N, K, 3), Xb (N, D, K, 3))`` in ``dt``."""
    H, W, D = model.height, model.width, model.n_basis
    k = nodes.reshape(-1).to(model.mean.device)
    X0 = model.mean.detach().reshape(H * W, 3)[k].to(dev, dt).view(*nodes.shape, 3)
    Xb = model.basis.detach().reshape(D, H * W, 3)[:, k].to(dev, dt).view(D, *nodes.shape, 3)
    return X0, Xb.transpose(0, 1)


class _Targets(NamedTuple):
    """The landmarks in the solver's dtype: ``y (B, L, 2)`` (0 where not usable), ``w (B, L)``
    confidence (0 where not usable), ``usable (B, L)`` and ``cols (L,)``: some image uses it."""
    y: torch.Tensor
    w: torch.Tensor
    usable: torch.Tensor
    cols: torch.Tensor


def _targets(landmarks, confidence, usable, dt, dev) -> _Targets:
    usable_c = usable.to(dev)
    zero = torch.zeros((), dtype=dt)
    y = torch.where(usable_c[..., None], landmarks.detach().to(dev, dt), zero)
    w = torch.where(usable_c, confidence.detach().to(dev, dt), zero)
    return _Targets(y, w, usable_c, usable_c.any(0))


def _jaw_columns(curves, cols, dev):
    """``(curves used (K',), their columns among the used landmarks (K',))``, or None when no
    image uses a contour point (or there are no curves)."""
    if curves is None:
        return None
    point = curves.point.to(dev)
    on = cols[point]
    if not bool(on.any()):
        return None
    position = torch.cumsum(cols.long(), 0) - 1  # landmark -> column among the used
    return torch.nonzero(on)[:, 0], position[point[on]]


def _start_rotations(X0, tg: _Targets, curves, jaw, yaw_starts_deg):
    """The starts, from the fixed points only: ``(Rs [S x (B, 3, 3)], t (B, 2), log_s (B,))``:
    the Procrustes pose, its depth-mirrored twin and the pose turned by each yaw start."""
    dt = tg.y.dtype
    zero = torch.zeros((), dtype=dt)
    fixed = tg.usable.clone()
    if jaw is not None:
        fixed[:, curves.point.to(fixed.device)] = False
    R, t, log_s = procrustes_pose(X0, tg.y, torch.where(fixed, tg.w, zero))
    flip = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=dt))
    Rs = [R, flip @ R @ flip]
    for deg in yaw_starts_deg:
        a = math.radians(deg)
        Ry = axis_angle_to_matrix(torch.tensor([[0.0, a, 0.0]], dtype=dt))
        Rs.append(Ry @ R)
    return Rs, t, log_s


def _solve_contour(model, pb, X0u, Xbu, yS, swS, R, v, free, n_iter, tol, curves, jaw,
                   contour_rounds, prior_weight, S):
    """LM on the fixed points (to CONTOUR_FIRST_TOL), then, one problem at a time, up to ``contour_rounds``
    re-selections of its jaw points on their curves, each followed by LM, to CONTOUR_ROUND_TOL
    until the choice holds, then to ``tol`` (and on while that changes it):
    ``(R, v, cost, nodes (N, K'), sel)``. Every start goes through the rounds (the fast path
    drops the far and the duplicate ones); the far ones' and the duplicates' costs are inf."""
    dt, dev = R.dtype, R.device
    N, Lu = yS.shape[:2]
    D = Xbu.shape[0]
    inner = swS.clone()
    inner[:, jaw[1]] = 0
    loose = max(tol, CONTOUR_ROUND_TOL)  # converged to tol only once the choice holds
    R, v, cost, _ = _levenberg_marquardt(pb, yS, inner, R, v, free, n_iter, max(tol, CONTOUR_FIRST_TOL))
    left_out = _far(cost, S) | _duplicates(R, v, cost, S)
    stacked = model.stacked_basis()
    sel = type(curves)(*(field[jaw[0]] for field in curves))  # the curves the images use
    nodes = torch.zeros(N, len(sel.point), dtype=torch.long, device=dev)
    for n in range(N):  # each problem's rounds on its own
        X0n, Xbn = X0u[None].clone(), Xbu[None].clone()
        Rn, vn, cn, chosen_n, changes, tight = R[n:n + 1], v[n:n + 1], cost[n:n + 1], None, 0, False
        while True:
            chosen = select_nodes(_theta(Rn, vn, D).to(stacked.device, stacked.dtype), stacked, sel).to(dev)
            if (chosen_n is not None and bool((chosen == chosen_n).all())) or changes >= max(1, contour_rounds):
                if tight:  # the choice held after a round to tol
                    break
                run, to_tol = tol, True
            else:
                changes += 1
                chosen_n = chosen
                X0n[:, jaw[1]], Xbn[:, :, jaw[1]] = _node_arrays(model, chosen_n, dt, dev)
                run, to_tol = loose, False
            pbn = _Problem(X0n.reshape(1, Lu * 3), Xbn.reshape(1, D, Lu * 3),
                           Xbn.reshape(1, D * Lu, 3), float(prior_weight))
            Rn, vn, cn, _ = _levenberg_marquardt(pbn, yS[n:n + 1], swS[n:n + 1], Rn, vn, free, n_iter, run)
            tight = to_tol
        R[n], v[n], cost[n], nodes[n] = Rn[0], vn[0], cn[0], chosen_n[0]
    return R, v, cost.masked_fill(left_out, float("inf")), nodes, sel


def _far(cost, S):
    """``(N,)`` bool: the starts whose cost after the first fit exceeds CONTOUR_START_COST_RATIO
    times their image's best (NaN: the worst; an image whose starts all failed keeps them)."""
    by_image = cost.nan_to_num(float("inf")).reshape(-1, S)
    best = by_image.min(1, keepdim=True).values
    return (by_image > CONTOUR_START_COST_RATIO * best).reshape(-1)


def _duplicates(R, v, cost, S):
    """``(N,)`` bool: per image, in the order of the cost, a start within SAME_START_DISTANCE
    (max |dR|, |dv|) of one with a lower cost that is not itself a duplicate."""
    out = torch.zeros(len(cost), dtype=torch.bool)
    for b in range(len(cost) // S):
        kept = []
        for i in torch.argsort(cost[b * S:(b + 1) * S].nan_to_num(float("inf")), stable=True).tolist():
            n = b * S + i
            if any(float((R[n] - R[m]).abs().max()) <= SAME_START_DISTANCE
                   and float((v[n] - v[m]).abs().max()) <= SAME_START_DISTANCE for m in kept):
                out[n] = True
            else:
                kept.append(n)
    return out


def _solve(model, X0, Xb, tg: _Targets, Rs, t, log_s, landmark_weight, prior_weight, n_iter,
           fit_shape, tol, curves, jaw, contour_rounds):
    """Every start of every image refined together, on the landmarks some image uses:
    ``(R (B S, 3, 3), v (B S, 3 + D), cost (B S,), nodes (B S, K') or None, sel)``."""
    dt = tg.y.dtype
    B = tg.y.shape[0]
    D = Xb.shape[0]
    P = 6 + D
    S = len(Rs)
    cols = tg.cols
    Lu = int(cols.sum())
    X0u, Xbu = X0[cols], Xb[:, cols]
    pb = _Problem(X0u.reshape(-1), Xbu.reshape(D, Lu * 3), Xbu.reshape(D * Lu, 3),
                  float(prior_weight))
    free = torch.ones(P, dtype=dt)
    if not fit_shape:
        free[4:4 + D] = 0
    v0 = torch.cat([log_s[:, None], torch.zeros(B, D, dtype=dt), t], 1)  # (B, 3 + D)
    yS = tg.y[:, cols].repeat_interleave(S, 0)
    swS = (landmark_weight * tg.w[:, cols]).sqrt().repeat_interleave(S, 0)
    R, v = torch.stack(Rs, 1).reshape(B * S, 3, 3), v0.repeat_interleave(S, 0)
    if jaw is None:
        R, v, cost, _ = _levenberg_marquardt(pb, yS, swS, R, v, free, n_iter, tol)
        return R, v, cost, None, None
    return _solve_contour(model, pb, X0u, Xbu, yS, swS, R, v, free, n_iter, tol, curves, jaw,
                          contour_rounds, prior_weight, S)


def _result(model, X0, Xb, tg: _Targets, theta, nodes, sel, landmark_weight, prior_weight,
            landmark_set, available, jaw_convention, usable, out_dtype, out_dev) -> FitResult:
    """The fitted landmarks, their errors and the cost at the best start's theta (``usable``
    is returned as given, on the caller's device)."""
    dt, dev = tg.y.dtype, tg.y.device
    B, L = tg.w.shape
    D = Xb.shape[0]
    y, usable_c = tg.y, tg.usable
    X0i, Xbi = X0, Xb
    if nodes is not None:
        X0i = X0.expand(B, L, 3).clone()
        Xbi = Xb.expand(B, D, L, 3).clone()
        cp = sel.point.to(dev)
        X0i[:, cp], Xbi[:, :, cp] = _node_arrays(model, nodes, dt, dev)
    pred = project_landmarks(theta, X0i, Xbi)
    sw = (landmark_weight * tg.w).sqrt()
    cost = (sw ** 2 * ((pred - y) ** 2).sum(-1)).sum(1) + prior_weight * (theta[:, 6:] ** 2).sum(1)
    err = torch.linalg.vector_norm(pred - y, dim=-1)  # (B, L)
    n = usable_c.sum(1).to(dt)
    err_u = torch.where(usable_c, err, torch.zeros_like(err))
    mean_err = err_u.sum(1) / n
    rmse = ((err_u ** 2).sum(1) / n).sqrt()
    per_point = torch.where(usable_c, err, torch.full_like(err, float("nan")))
    defined = (available if nodes is not None or jaw_convention == "3d" else model.available(landmark_set, False))
    defined = defined.to(dev)[None, :, None]
    pred = torch.where(defined, pred, torch.full_like(pred, float("nan")))

    def out(x):
        return x.to(out_dev, out_dtype)

    return FitResult(out(theta), out(mean_err), out(rmse), out(per_point), usable, out(cost),
                     out(pred))


def _reference_fit(model, landmarks, confidence, usable, landmark_set, landmark_weight, prior_weight,
         n_iter, fit_shape, yaw_starts_deg, tol, curves, contour_rounds, available,
         jaw_convention="contour") -> FitResult:
    dt, dev = torch.float64, torch.device("cpu")
    B = landmarks.shape[0]
    D = model.n_basis
    X0, Xb = model_landmarks(model, landmark_set, dt, dev, jaw_convention)
    tg = _targets(landmarks, confidence, usable, dt, dev)
    jaw = _jaw_columns(curves, tg.cols, dev)
    Rs, t, log_s = _start_rotations(X0, tg, curves, jaw, yaw_starts_deg)
    S = len(Rs)
    R, v, cost, nodes, sel = _solve(model, X0, Xb, tg, Rs, t, log_s, landmark_weight, prior_weight,
                                    n_iter, fit_shape, tol, curves, jaw, contour_rounds)
    best = cost.reshape(B, S).argmin(1)
    pick = torch.arange(B) * S + best
    theta = _theta(R[pick], v[pick], D)
    return _result(model, X0, Xb, tg, theta, None if nodes is None else nodes[pick], sel,
                   landmark_weight, prior_weight, landmark_set, available, jaw_convention,
                   usable, landmarks.dtype, landmarks.device)


def reference_fit_landmarks(model, landmarks, confidence=None, landmark_set="ibug68",
                            landmark_weight=PAPER_WEIGHTS["landmark"],
                            prior_weight=PAPER_WEIGHTS["prior"], n_iter=100, fit_shape=True,
                            yaw_starts_deg=(30.0, -30.0), tol=1e-6, contour=True,
                            contour_rounds=5, jaw="contour") -> FitResult:
    check_jaw(jaw)
    if jaw == "3d" and contour:
        curves, available = None, model.landmarks(landmark_set, "3d")[1]
    else:
        curves = model.contour(landmark_set) if contour else None
        available = model.available(landmark_set, contour)
        jaw = "contour"
    checked = _check_inputs(model, landmarks, confidence, landmark_set, available)
    confidence, usable = torch.from_numpy(checked.w), torch.from_numpy(checked.usable)
    return _reference_fit(model, landmarks, confidence, usable, landmark_set, landmark_weight,
                          prior_weight, n_iter, fit_shape, yaw_starts_deg, tol, curves,
                          contour_rounds, available, jaw_convention=jaw)


# ---------------------------------------------------------------- the tests

@pytest.fixture(scope="module")
def sfm64(sfm_model_path):
    return GeometryImageModel.from_file(sfm_model_path, dtype=D64)


def random_faces(model, B, seed, jaw="contour", noise=1.5, drop=0.1):
    """Landmarks of random poses (yaw up to about 60 deg) and shapes: the model's fixed points
    and its contour (or 3D) jaw at theta, plus Gaussian noise; about ``drop`` of the points
    get confidence 0 (NaN there), the rest a confidence in [0.5, 1]."""
    g = torch.Generator().manual_seed(seed)
    theta = random_thetas(model, B, g, max_yaw=1.05).to(model.mean.dtype)
    points, _ = theta_to_points(theta, model.mean, model.basis)
    uv, _ = model.landmarks("ibug68", jaw)
    lm = landmarks_2d(points, uv)
    if jaw == "contour":
        lm = with_contour(lm, theta, model.stacked_basis(), model.contour("ibug68"))
    lm = lm.to(D64) + noise * torch.randn(lm.shape, generator=g, dtype=D64)
    conf = 0.5 + 0.5 * torch.rand(B, lm.shape[1], generator=g, dtype=D64)
    off = torch.rand(B, lm.shape[1], generator=g, dtype=D64) < drop
    conf[off] = 0
    lm[off] = float("nan")
    return lm, conf


def assert_same(got: FitResult, ref: FitResult, tol_px=1e-5, tol_theta=1e-6):
    """Equal to rounding. Measured: 1e-11 to 1e-14 in theta and px; where a step's cost change
    is itself at rounding level one side accepts it and the other not (seen once, n_iter = 3:
    2.3e-7 in theta, 2.5e-7 px, the same cost to 2e-15), hence the bounds."""
    assert got.theta.dtype == ref.theta.dtype and got.theta.shape == ref.theta.shape
    assert torch.equal(got.usable, ref.usable)
    assert (got.theta - ref.theta).abs().max() < tol_theta
    for name in ("mean_error", "rmse", "per_point", "landmarks"):
        a, b = getattr(got, name), getattr(ref, name)
        assert torch.equal(torch.isnan(a), torch.isnan(b)), name
        assert (a - b).nan_to_num().abs().max() < tol_px, name
    assert ((got.cost - ref.cost).abs() <= 1e-9 * ref.cost.abs().clamp_min(1.0)).all()


@pytest.mark.parametrize("B", [1, 7])
@pytest.mark.parametrize("contour,jaw", [(True, "contour"), (False, "contour"), (True, "3d")])
def test_fast_path_equals_the_reference(sfm64, B, contour, jaw):
    """Random faces, noisy, some points missing: theta to 1e-6, landmarks and errors to 1e-5 px
    (measured: 1e-11 to 1e-14). B = 7 (28 problems with the four starts) also takes the path that
    drops finished problems from the batch. Called twice: the second call uses the cached tables."""
    lm, conf = random_faces(sfm64, B, seed=10 + B, jaw=jaw)
    ref = reference_fit_landmarks(sfm64, lm, conf, contour=contour, jaw=jaw)
    for _ in range(2):
        assert_same(fit_landmarks(sfm64, lm, conf, contour=contour, jaw=jaw), ref)


@pytest.mark.parametrize("kwargs", [dict(n_iter=3), dict(n_iter=1), dict(fit_shape=False),
                                    dict(prior_weight=0.0), dict(yaw_starts_deg=(), contour_rounds=1),
                                    dict(tol=1e-10), dict(tol=1.0), dict(contour_rounds=0)])
def test_options_equal_the_reference(sfm64, kwargs):
    """The options that change the iterations: n_iter = 3 and 1 stop every problem mid-way (the
    same iterates, not only the same optimum), fit_shape=False, no prior, one start pair and one
    contour round, a tighter tol and one so loose (1.0) that the first step ends each round;
    with n_iter = 1 and tol = 1.0 the cost ratio leaves starts out that would otherwise win."""
    lm, conf = random_faces(sfm64, 3, seed=5)
    ref = reference_fit_landmarks(sfm64, lm, conf, **kwargs)
    assert_same(fit_landmarks(sfm64, lm, conf, **kwargs), ref)


def test_float32_model_without_contour(sfm_model):
    """A float32 model (the solve is float64 either way): equal to the reference; float32 out."""
    lm, conf = random_faces(sfm_model, 4, seed=3)
    ref = reference_fit_landmarks(sfm_model, lm.float(), conf.float(), contour=False)
    got = fit_landmarks(sfm_model, lm.float(), conf.float(), contour=False)
    assert got.theta.dtype == torch.float32
    assert_same(got, ref, tol_px=1e-4, tol_theta=1e-5)


def test_the_jaw_moves_along_its_curves_in_this_test(sfm64):
    """The contour comparison is only worth something if the jaw choice varies with the poses
    drawn: the fitted contour and 3D-jaw landmarks differ at most of the faces' jaw points."""
    lm, conf = random_faces(sfm64, 7, seed=17)
    a = fit_landmarks(sfm64, lm, conf).landmarks[:, :17]
    b = fit_landmarks(sfm64, lm, conf, jaw="3d").landmarks[:, :17]
    moved = (a - b).norm(dim=-1) > 1.0
    assert moved.sum() > 7 * 17 // 3, int(moved.sum())


def test_a_changed_basis_refreshes_the_tables(sfm_model_path):
    """The cached tables follow the model: after an in-place change of the basis the fit equals
    the reference on the changed model."""
    model = GeometryImageModel.from_file(sfm_model_path, dtype=D64)
    lm, conf = random_faces(model, 2, seed=4)
    before = fit_landmarks(model, lm, conf)
    with torch.no_grad():
        model.basis.mul_(1.5)
    after = fit_landmarks(model, lm, conf)
    assert (after.theta[:, 6:] - before.theta[:, 6:]).abs().max() > 0.1
    assert_same(after, reference_fit_landmarks(model, lm, conf))


@pytest.mark.parametrize("B", [1, 4])
def test_noise_free_equals_the_reference(sfm64, B):
    """Exact landmarks, no prior: the cost falls to rounding level, where the steps are
    rejected until the damping limit (or the floor) stops the problems; the same optimum in the
    per-problem decisions of a small batch (B = 1) and the array form of a larger one (B = 4:
    16 problems)."""
    lm, conf = random_faces(sfm64, B, seed=20 + B, noise=0.0, drop=0.0)
    ref = reference_fit_landmarks(sfm64, lm, conf, prior_weight=0.0, contour=False)
    got = fit_landmarks(sfm64, lm, conf, prior_weight=0.0, contour=False)
    assert float(ref.mean_error.max()) < 1e-6
    assert_same(got, ref)


def test_the_contour_rounds_prune_the_starts_and_keep_the_result(sfm64, monkeypatch):
    """The reference (every start through the contour rounds, the duplicates' costs inf)
    agrees with the fast path above (test_fast_path_equals_the_reference); this test shows the
    pruning it agrees with is real: of 16 faces x 4 starts, 16 enter the contour rounds at seed
    5 (the far starts and the duplicates left out), 18 without the cost ratio (the same
    result), all 64 without the duplicates' distance too (the same result to the convergence)."""
    import mmstn_runtime.fitting.fit as fit_module

    lm, conf = random_faces(sfm64, 16, seed=5)
    entered = []
    rounds = fit_module._contour_rounds

    def counting(tb, Z, yS, *args):
        entered.append(len(yS))
        return rounds(tb, Z, yS, *args)

    monkeypatch.setattr(fit_module, "_contour_rounds", counting)
    pruned = fit_landmarks(sfm64, lm, conf)
    monkeypatch.setattr(fit_module, "CONTOUR_START_COST_RATIO", float("inf"))
    far_kept = fit_landmarks(sfm64, lm, conf)
    monkeypatch.setattr(fit_module, "SAME_START_DISTANCE", 0.0)
    full = fit_landmarks(sfm64, lm, conf)
    assert entered[0] < entered[1] < entered[2] == 16 * 4, entered
    assert_same(pruned, far_kept)
    # the duplicates end where the start kept in their place does, to the convergence of
    # tol = 1e-6 (measured: cost 1.1e-10 relative, theta 2.7e-4 and landmarks 1.5e-4 px on one
    # face of the 16, whose duplicates the first fit, to CONTOUR_FIRST_TOL, leaves further apart;
    # 3.3e-11, 2.3e-6 and 1.2e-6 px with that fit to CONTOUR_ROUND_TOL)
    assert ((full.cost / pruned.cost - 1).abs() < 1e-9).all()
    assert (full.theta - pruned.theta).abs().max() < 1e-3
    assert (full.landmarks - pruned.landmarks).abs().nan_to_num().max() < 1e-3
