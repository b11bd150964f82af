"""Fitting theta to 2D landmarks by batched Levenberg-Marquardt.

Data form: ``landmarks (B, L, 2)`` pixels (NaN allowed where the confidence is 0),
``confidence (B, L)`` >= 0 (0 = missing), result ``theta (B, 6 + D)``.

Objective per image (the paper's weights by default):
``E = landmark_weight * sum_l c_l |p_l(theta) - y_l|² + prior_weight * |alpha|²``,
over the landmarks that have c_l > 0 and that the model defines (``available``).
The landmark positions are linear in the grid points, so the model is first interpolated
at the landmark uv (L points instead of H x W) and the projection is applied to those.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch

from .geometry import axis_angle_to_matrix, landmarks_2d, matrix_to_axis_angle
from .losses import PAPER_WEIGHTS
from .tolerances import MIN_LANDMARKS

__all__ = ["FitResult", "fit_landmarks", "procrustes_pose", "project_landmarks"]


class FitResult(NamedTuple):
    theta: torch.Tensor  # (B, 6 + D)
    mean_error: torch.Tensor  # (B,) mean Euclidean error over usable landmarks, px
    rmse: torch.Tensor  # (B,) root mean squared Euclidean error, px
    per_point: torch.Tensor  # (B, L) Euclidean error, NaN where not usable
    usable: torch.Tensor  # (B, L) bool
    cost: torch.Tensor  # (B,) the objective E at theta


def project_landmarks(theta: torch.Tensor, X0: torch.Tensor, Xb: torch.Tensor) -> torch.Tensor:
    """Project model landmarks: ``s * [[1,0,0],[0,-1,0]] @ R(r) @ (X0 + Xb . alpha) + t``.

    Args:
        theta: ``(B, 6 + D)``.
        X0: ``(L, 3)`` mean landmark positions, mm.
        Xb: ``(D, L, 3)`` basis at the landmarks.

    Returns:
        ``(B, L, 2)`` pixels.
    """
    r, t, log_s, alpha = theta[:, :3], theta[:, 3:5], theta[:, 5], theta[:, 6:]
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


def _check_inputs(model, landmarks, confidence, landmark_set):
    uv, available = model.landmarks(landmark_set)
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
    return uv, confidence, usable


def fit_landmarks(model, landmarks: torch.Tensor, confidence: Optional[torch.Tensor] = None,
                  landmark_set: str = "ibug68", landmark_weight: float = PAPER_WEIGHTS["landmark"],
                  prior_weight: float = PAPER_WEIGHTS["prior"], n_iter: int = 60,
                  fit_shape: bool = True, yaw_starts_deg: Sequence[float] = (30.0, -30.0),
                  tol: float = 1e-10) -> FitResult:
    """Fit theta to 2D landmarks, batched.

    Starts: the orthographic Procrustes pose of the mean landmarks, its depth-mirrored twin
    (the orthographic Necker ambiguity: yaw -> -yaw) and the Procrustes pose turned by each
    of ``yaw_starts_deg`` about the camera's y axis; alpha = 0. Each start is refined by
    Levenberg-Marquardt (Jacobian by ``torch.func.jacfwd`` + ``vmap``) and the lowest cost
    kept. Computed in float64; theta is returned in the landmarks' dtype.

    Args:
        model: a GeometryImageModel.
        landmarks: ``(B, L, 2)`` pixels.
        confidence: ``(B, L)`` >= 0, 0 = missing; None = all ones.
        landmark_set: the model's set the landmarks follow.
        landmark_weight, prior_weight: objective weights (paper: 0.8998 and 0.1).
        n_iter: LM iterations.
        fit_shape: also fit alpha (else alpha = 0).
        yaw_starts_deg: extra starts.
        tol: stop when every relative cost decrease is below this.

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: NaN in a usable landmark, fewer than 4 usable landmarks, bad shapes.
    """
    uv, confidence, usable = _check_inputs(model, landmarks, confidence, landmark_set)
    out_dtype, dev = landmarks.dtype, landmarks.device
    dt = torch.float64
    B, L, _ = landmarks.shape
    D = model.n_basis
    P = 6 + D
    mean = model.mean.detach().to(dev, dt)
    basis = model.basis.detach().to(dev, dt)
    X0 = landmarks_2d(mean[None], uv.to(dev, dt))[0]  # (L, 3)
    Xb = landmarks_2d(basis, uv.to(dev, dt)) if D else mean.new_zeros(0, L, 3)  # (D, L, 3)
    y = torch.where(usable[..., None], landmarks.to(dt), torch.zeros((), dtype=dt, device=dev))
    w = torch.where(usable, confidence.to(dt), torch.zeros((), dtype=dt, device=dev))

    # ---- starts
    R, t, log_s = procrustes_pose(X0, y, w)
    flip = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=dt, device=dev))
    Rs = [R, flip @ R @ flip]
    for deg in yaw_starts_deg:
        a = math.radians(deg)
        Ry = axis_angle_to_matrix(torch.tensor([[0.0, a, 0.0]], dtype=dt, device=dev))
        Rs.append(Ry @ R)
    S = len(Rs)
    r0 = matrix_to_axis_angle(torch.stack(Rs, 1).reshape(B * S, 3, 3))  # (B*S, 3)
    theta = torch.cat([r0, t.repeat_interleave(S, 0), log_s.repeat_interleave(S, 0)[:, None],
                       torch.zeros(B * S, D, dtype=dt, device=dev)], -1)  # (B*S, P)
    yS = y.repeat_interleave(S, 0)
    wS = w.repeat_interleave(S, 0)
    free = torch.ones(P, dtype=dt, device=dev)
    if not fit_shape:
        free[6:] = 0
    sqrt_ld, sqrt_pr = math.sqrt(landmark_weight), math.sqrt(prior_weight)

    def residual(th, yy, ww):  # (P,), (L, 2), (L,) -> (2L + D,)
        p = project_landmarks(th[None], X0, Xb)[0]
        res = (sqrt_ld * ww.sqrt()[:, None] * (p - yy)).reshape(-1)
        return torch.cat([res, sqrt_pr * th[6:]])

    res_b = torch.func.vmap(residual)
    jac_b = torch.func.vmap(torch.func.jacfwd(residual))

    def cost_of(th):
        return (res_b(th, yS, wS) ** 2).sum(-1)

    cost = cost_of(theta)
    lam = torch.full((B * S,), 1e-3, dtype=dt, device=dev)
    eye = torch.eye(P, dtype=dt, device=dev)
    done = torch.zeros(B * S, dtype=torch.bool, device=dev)
    for _ in range(n_iter):
        res = res_b(theta, yS, wS)  # (N, M)
        J = jac_b(theta, yS, wS) * free  # (N, M, P)
        A = J.transpose(1, 2) @ J  # (N, P, P)
        g = (J.transpose(1, 2) @ res[..., None])[..., 0]  # (N, P)
        diag = torch.diagonal(A, dim1=1, dim2=2)
        damp = lam[:, None, None] * torch.diag_embed(diag + 1e-9 * diag.amax(-1, keepdim=True))
        reg = (1 - free) * 1.0  # frozen parameters: identity rows
        step = -torch.linalg.solve(A + damp + torch.diag(reg), g)
        step = torch.nan_to_num(step) * free
        new = theta + step
        new_cost = cost_of(new)
        better = torch.isfinite(new_cost) & (new_cost < cost)
        rel = (cost - new_cost) / cost.clamp_min(1e-300)
        done = done | (better & (rel < tol)) | (lam > 1e12)
        theta = torch.where(better[:, None], new, theta)
        cost = torch.where(better, new_cost, cost)
        lam = torch.where(better, lam * 0.3, lam * 10).clamp(1e-12, 1e16)
        if bool(done.all()):
            break

    cost = cost.reshape(B, S)
    best = cost.argmin(1)
    theta = theta.reshape(B, S, P)[torch.arange(B, device=dev), best]  # (B, P)
    cost = cost[torch.arange(B, device=dev), best]
    pred = project_landmarks(theta, X0, Xb)
    err = torch.linalg.vector_norm(pred - y, dim=-1)  # (B, L)
    n = usable.sum(1).to(dt)
    err_u = torch.where(usable, err, torch.zeros_like(err))
    mean_err = err_u.sum(1) / n
    rmse = ((err_u ** 2).sum(1) / n).sqrt()
    per_point = torch.where(usable, err, torch.full_like(err, float("nan")))
    return FitResult(theta.to(out_dtype), mean_err.to(out_dtype), rmse.to(out_dtype),
                     per_point.to(out_dtype), usable, cost.to(out_dtype))
