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

import math
from typing import NamedTuple, Optional, Sequence

import torch

from mmstn_runtime.core.contour import select_nodes
from mmstn_runtime.core.geometry import axis_angle_to_matrix, landmark_weights, matrix_to_axis_angle
from mmstn_runtime._threads import intra_op_threads
from mmstn_runtime.core.losses import PAPER_WEIGHTS
from mmstn_runtime.core.model import check_jaw
from mmstn_runtime.core.tolerances import MIN_LANDMARKS, MIN_SPREAD_PX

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
    scaled rotation).

    Args:
        X: ``(L, 3)`` model points, mm.
        y: ``(B, L, 2)`` pixels.
        w: ``(B, L)`` weights >= 0.

    Returns:
        ``(R (B, 3, 3), t (B, 2), log_s (B,))``.
    """
    B, L, _ = y.shape
    M = torch.cat([X, torch.ones_like(X[:, :1])], -1).expand(B, L, 4)  # (B, L, 4)
    sw = w.sqrt()[..., None]
    sol = torch.linalg.lstsq((sw * M).cpu(), (sw * y).cpu(), driver="gelsd").solution.to(y.device)
    A = sol[:, :3].transpose(1, 2)  # (B, 2, 3)
    t = sol[:, 3]  # (B, 2)
    rows = torch.stack([A[:, 0], -A[:, 1]], 1)  # (B, 2, 3) = s * R[:2]
    s = torch.linalg.vector_norm(rows, dim=-1).mean(-1)  # (B,)
    U, _, Vh = torch.linalg.svd(rows, full_matrices=False)  # (B, 2, 2), (B, 2, 3)
    R2 = U @ Vh  # nearest matrix with orthonormal rows
    R = torch.cat([R2, torch.linalg.cross(R2[:, 0], R2[:, 1])[:, None]], 1)
    # a degenerate fit (e.g. collinear points) falls back to a frontal pose
    bad = ~torch.isfinite(R).all(-1).all(-1) | ~(s > 0)
    eye = torch.eye(3, dtype=y.dtype, device=y.device).expand(B, 3, 3)
    R = torch.where(bad[:, None, None], eye, R)
    spread = (w[..., None] * (y - (w[..., None] * y).sum(1, keepdim=True)
                              / w.sum(1)[:, None, None]) ** 2).sum((1, 2)) / w.sum(1)
    xspread = ((X - X.mean(0)) ** 2).sum(-1).mean()
    s = torch.where(bad, (spread / xspread).sqrt(), s)
    return R, t, torch.log(s)


def _check_inputs(model, landmarks, confidence, landmark_set, available):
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
        confidence = torch.ones(B, L, dtype=landmarks.dtype, device=landmarks.device)
    if confidence.shape != (B, L):
        raise ValueError(f"confidence must be ({B}, {L}), got {tuple(confidence.shape)}")
    if bool(torch.isnan(confidence).any()) or bool((confidence < 0).any()):
        raise ValueError("confidence must be >= 0 and not NaN")
    usable = (confidence > 0) & available.to(landmarks.device)[None]
    bad = usable & ~torch.isfinite(landmarks).all(-1)
    if bool(bad.any()):
        b, l = torch.nonzero(bad)[0].tolist()
        raise ValueError(f"landmarks contain NaN or inf at batch item {b}, point {l} "
                         f"(give such points confidence 0)")
    n = usable.sum(1)
    if bool((n < MIN_LANDMARKS).any()):
        b = int(torch.nonzero(n < MIN_LANDMARKS)[0])
        raise ValueError(f"batch item {b} has {int(n[b])} usable landmarks (confidence > 0 and "
                         f"available in the model), need at least {MIN_LANDMARKS}")
    _check_spread(landmarks, usable)
    return uv, confidence, usable


def _check_spread(landmarks, usable) -> None:
    """ValueError when an item's usable landmarks span less than MIN_SPREAD_PX along either
    principal axis (all at one point, or on one line): no pose or scale fits them (the fit
    would end at log s -> -inf with a 0 px error)."""
    m = usable.to(torch.float64)[..., None]
    y = torch.where(usable[..., None], landmarks.detach().to(torch.float64), torch.zeros(()))
    centre = (y * m).sum(1, keepdim=True) / m.sum(1, keepdim=True)
    d = (y - centre) * m
    cov = d.transpose(1, 2) @ d / m.sum(1)[..., None]  # (B, 2, 2)
    spread = torch.linalg.eigvalsh(cov).clamp_min(0).sqrt()  # (B, 2) ascending, px
    bad = spread[:, 0] < MIN_SPREAD_PX
    if bool(bad.any()):
        b = int(torch.nonzero(bad)[0])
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
    H, W = model.height, model.width
    index, weight = landmark_weights(uv.detach().to(device, dtype), H, W)  # (L, 4)
    k = index.reshape(-1).to(model.mean.device)
    L = index.shape[0]
    D = model.n_basis
    both = torch.cat([model.mean.detach().reshape(1, H * W, 3),
                      model.basis.detach().reshape(D, H * W, 3)], 0)[:, k]  # (D + 1, 4 L, 3)
    both = both.to(device, dtype).reshape(D + 1, L, 4, 3)
    out = (both * weight[None, :, :, None]).sum(2)  # (D + 1, L, 3)
    return out[0], out[1:]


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
    the other points only; then, up to ``contour_rounds`` times, every start's jaw points are
    chosen on their curves for its current theta (outermost visible node) and LM continues
    with them fixed, until no choice changes. Cost, errors and ``landmarks`` use the last
    choice. Without curves (or ``contour=False``) the jaw points are unavailable.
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
        ValueError: NaN in a usable landmark, fewer than 4 usable landmarks, bad shapes.
    """
    check_jaw(jaw)
    if jaw == "3d" and contour:
        curves, available = None, model.landmarks(landmark_set, "3d")[1]
    else:
        curves = model.contour(landmark_set) if contour else None
        available = model.available(landmark_set, contour)
        jaw = "contour"
    uv, confidence, usable = _check_inputs(model, landmarks, confidence, landmark_set, available)
    with intra_op_threads(1):
        return _fit(model, landmarks, confidence, usable, landmark_set, landmark_weight,
                    prior_weight, n_iter, fit_shape, yaw_starts_deg, tol, curves,
                    contour_rounds, available, jaw_convention=jaw)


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
                   contour_rounds, prior_weight):
    """LM on the fixed points, then up to ``contour_rounds`` re-selections of the jaw points
    on their curves, each followed by LM: ``(R, v, cost, nodes (N, K'), sel)``."""
    dt, dev = R.dtype, R.device
    N, Lu = yS.shape[:2]
    D = Xbu.shape[0]
    inner = swS.clone()
    inner[:, jaw[1]] = 0
    R, v, cost, _ = _levenberg_marquardt(pb, yS, inner, R, v, free, n_iter, tol)
    stacked = model.stacked_basis()
    sel = type(curves)(*(field[jaw[0]] for field in curves))  # the curves the images use
    X0n = X0u.expand(N, Lu, 3).clone()
    Xbn = Xbu.expand(N, D, Lu, 3).clone()
    nodes = None
    for _ in range(max(1, contour_rounds)):
        theta_n = _theta(R, v, D).to(stacked.device, stacked.dtype)
        chosen = select_nodes(theta_n, stacked, sel).to(dev)  # (N, K')
        if nodes is not None and bool((chosen == nodes).all()):
            break
        nodes = chosen
        X0n[:, jaw[1]], Xbn[:, :, jaw[1]] = _node_arrays(model, nodes, dt, dev)
        pbn = _Problem(X0n.reshape(N, Lu * 3), Xbn.reshape(N, D, Lu * 3),
                       Xbn.reshape(N, D * Lu, 3), float(prior_weight))
        R, v, cost, _ = _levenberg_marquardt(pbn, yS, swS, R, v, free, n_iter, tol)
    return R, v, cost, nodes, sel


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
                          contour_rounds, prior_weight)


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


def _fit(model, landmarks, confidence, usable, landmark_set, landmark_weight, prior_weight,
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
