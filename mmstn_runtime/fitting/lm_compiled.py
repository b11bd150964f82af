"""The fit's Levenberg-Marquardt loop for a few problems, compiled by numba (issue 17).

One image per ``fit_landmarks`` call is 4 starts x a few dozen iterations on (6 + D)-parameter
problems: a few thousand multiply-adds per step, where each NumPy call of the array form
(``fit._levenberg_marquardt``) costs a microsecond or more of Python. This module runs the same
iterations, one problem at a time, as compiled loops: the same state, Jacobian, damping, step,
accept / stop rules and results as the array form, up to rounding (summation order).

Data form (float64, C-contiguous; ``fit._Problem`` and the LM state): ``Zw0 (N, 3, Lu)``,
``Zwb (N, D, 3, Lu)``, ``sw (N, Lu)``, ``yw (N, 2, Lu)``, ``Jt (N, P + 1, 2 Lu + D)`` with the
fixed translation and prior entries set, ``R (N, 3, 3)``, ``x (N, P)``, ``tol (N,)``, P = 6 + D.
Compiled on first use and cached on disk (numba's ``cache=True``: next to this file, else in
the user's cache directory).
"""
from __future__ import annotations

import math

import numpy as np
from mmstn_runtime._jit import compiled

from mmstn_runtime.core.tolerances import SMALL_ANGLE_SQ  # passed in: numba freezes globals into its cache

__all__ = ["levenberg_marquardt_few"]


@compiled()
def _evaluate(Zw0, Zwb, sw, yw, Jt, root_prior, R, x, M, Xw, Ys):
    """Cost and ``M = [J r]ᵀ [J r]`` ``(P + 1, P + 1)`` (written into ``M``) of one problem at
    ``(R, x)``, as ``fit._evaluate``; ``Jt`` is that problem's buffer (its state's entries
    overwritten), ``Xw``, ``Ys`` ``(3, Lu)`` scratch."""
    D, _, Lu = Zwb.shape
    P = D + 6
    s = math.exp(x[3])
    sR = np.empty((3, 3))
    for i in range(3):
        f = -s if i == 1 else s  # s diag(1, -1, 1) R
        for j in range(3):
            sR[i, j] = f * R[i, j]
    for c in range(3):  # the weighted model points at alpha
        for l in range(Lu):
            v = Zw0[c, l]
            for d in range(D):
                v += x[4 + d] * Zwb[d, c, l]
            Xw[c, l] = v
    for i in range(3):
        for l in range(Lu):
            Ys[i, l] = sR[i, 0] * Xw[0, l] + sR[i, 1] * Xw[1, l] + sR[i, 2] * Xw[2, l]
    for d in range(D):  # d / d alpha_d
        for k in range(2):
            for l in range(Lu):
                Jt[4 + d, k * Lu + l] = (sR[k, 0] * Zwb[d, 0, l] + sR[k, 1] * Zwb[d, 1, l]
                                         + sR[k, 2] * Zwb[d, 2, l])
    for l in range(Lu):  # rotation and log s: fit._ROT_ROWS, px (0, c, b, a), py (c, 0, -a, b)
        a, b, c = Ys[0, l], Ys[1, l], Ys[2, l]
        Jt[0, l], Jt[1, l], Jt[2, l], Jt[3, l] = 0.0, c, b, a
        Jt[0, Lu + l], Jt[1, Lu + l], Jt[2, Lu + l], Jt[3, Lu + l] = c, 0.0, -a, b
        Jt[P, l] = x[4 + D] * sw[l] + Ys[0, l] - yw[0, l]  # the weighted residual, px
        Jt[P, Lu + l] = x[5 + D] * sw[l] + Ys[1, l] - yw[1, l]
    for d in range(D):
        Jt[P, 2 * Lu + d] = root_prior * x[4 + d]
    _gram(Jt, M)
    return M[P, P]


@compiled(fastmath={"reassoc", "contract"})
def _gram(Jt, M):
    """``M = Jt Jtᵀ`` (symmetric); the sums reassociated so that they vectorise (numba's
    ``np.dot`` calls BLAS through pointers that numba cannot cache)."""
    n = Jt.shape[1]
    for i in range(Jt.shape[0]):
        for j in range(i + 1):
            v = 0.0
            for k in range(n):
                v += Jt[i, k] * Jt[j, k]
            M[i, j] = v
            M[j, i] = v


@compiled()
def _cholesky_solve(A, g, out):
    """``A⁻¹ g`` by Cholesky into ``out``; False (``out`` undefined) where a pivot is not > 0
    (not positive definite in floating point, or NaN), as LAPACK's dposv reports it."""
    P = A.shape[0]
    L = np.zeros((P, P))
    for j in range(P):
        v = A[j, j]
        for k in range(j):
            v -= L[j, k] * L[j, k]
        if not v > 0.0:
            return False
        ljj = math.sqrt(v)
        L[j, j] = ljj
        for i in range(j + 1, P):
            w = A[i, j]
            for k in range(j):
                w -= L[i, k] * L[j, k]
            L[i, j] = w / ljj
    for i in range(P):  # L z = g
        v = g[i]
        for k in range(i):
            v -= L[i, k] * out[k]
        out[i] = v / L[i, i]
    for i in range(P - 1, -1, -1):  # Lᵀ sol = z
        v = out[i]
        for k in range(i + 1, P):
            v -= L[k, i] * out[k]
        out[i] = v / L[i, i]
    return True


@compiled()
def _lu_solve(A, g, out):
    """``A⁻¹ g`` by LU with partial pivoting into ``out``; NaN where a pivot is exactly 0 (the
    array form maps numpy's LinAlgError to NaN)."""
    P = A.shape[0]
    U = A.copy()
    b = g.copy()
    for j in range(P):
        p = j
        for i in range(j + 1, P):
            if abs(U[i, j]) > abs(U[p, j]):
                p = i
        if U[p, j] == 0.0:
            for i in range(P):
                out[i] = math.nan
            return
        if p != j:
            for k in range(P):
                U[j, k], U[p, k] = U[p, k], U[j, k]
            b[j], b[p] = b[p], b[j]
        for i in range(j + 1, P):
            f = U[i, j] / U[j, j]
            for k in range(j, P):
                U[i, k] -= f * U[j, k]
            b[i] -= f * b[j]
    for i in range(P - 1, -1, -1):
        v = b[i]
        for k in range(i + 1, P):
            v -= U[i, k] * out[k]
        out[i] = v / U[i, i]


@compiled()
def _step_rotation(d0, d1, d2, R, out, small_angle_sq):
    """``out = exp([d]x) R`` (``core.geometry.axis_angle_to_matrix_np``'s formula and series)."""
    t2 = d0 * d0 + d1 * d1 + d2 * d2
    if t2 < small_angle_sq:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0 - t2 * t2 * t2 / 40320.0
    elif math.isfinite(t2):
        th = math.sqrt(t2)
        h = 0.5 * th
        a = math.sin(th) / th
        b = 0.5 * (math.sin(h) / h) ** 2
    else:
        a = b = math.nan
    xx, yy, zz, xy, xz, yz = d0 * d0, d1 * d1, d2 * d2, d0 * d1, d0 * d2, d1 * d2
    E = np.empty((3, 3))
    E[0, 0], E[0, 1], E[0, 2] = 1.0 - b * (yy + zz), b * xy - a * d2, b * xz + a * d1
    E[1, 0], E[1, 1], E[1, 2] = b * xy + a * d2, 1.0 - b * (xx + zz), b * yz - a * d0
    E[2, 0], E[2, 1], E[2, 2] = b * xz - a * d1, b * yz + a * d0, 1.0 - b * (xx + yy)
    for i in range(3):
        for j in range(3):
            out[i, j] = E[i, 0] * R[0, j] + E[i, 1] * R[1, j] + E[i, 2] * R[2, j]


@compiled()
def _one_problem(Zw0, Zwb, sw, yw, Jt, root_prior, R, x, n_iter, tol, small_angle_sq):
    """LM on one problem, in place on ``R (3, 3)`` and ``x (P,)``: ``(cost, iterations)``."""
    D, _, Lu = Zwb.shape
    P = D + 6
    Xw, Ys = np.empty((3, Lu)), np.empty((3, Lu))
    M, M_new = np.empty((P + 1, P + 1)), np.empty((P + 1, P + 1))
    A, g, sol = np.empty((P, P)), np.empty(P), np.empty(P)
    R_new, x_new = np.empty((3, 3)), np.empty(P)
    cost = _evaluate(Zw0, Zwb, sw, yw, Jt, root_prior, R, x, M, Xw, Ys)
    floor = 1e-24 * max(cost, 1.0)
    lam = 1e-3
    it = 0
    for it in range(1, n_iter + 1):
        dmax = M[0, 0]  # the largest diagonal entry, NaN if any is (as np.maximum.reduce)
        for i in range(1, P):
            if M[i, i] > dmax or math.isnan(M[i, i]):
                dmax = M[i, i]
        for i in range(P):
            for j in range(P):
                A[i, j] = M[i, j]
            A[i, i] += lam * (M[i, i] + 1e-12 * dmax + 1e-300)
            g[i] = M[i, P]
        if not _cholesky_solve(A, g, sol):
            _lu_solve(A, g, sol)
        for i in range(P):  # np.nan_to_num
            v = sol[i]
            if math.isnan(v):
                sol[i] = 0.0
            elif math.isinf(v):
                sol[i] = 1.7976931348623157e308 if v > 0 else -1.7976931348623157e308
        _step_rotation(-sol[0], -sol[1], -sol[2], R, R_new, small_angle_sq)
        for i in range(P):
            x_new[i] = x[i] - sol[i]
        c_new = _evaluate(Zw0, Zwb, sw, yw, Jt, root_prior, R_new, x_new, M_new, Xw, Ys)
        better = c_new < cost
        done = ((better and cost - c_new < tol * max(cost, 1e-300)) or lam > 1e10 or cost <= floor)
        if better:
            for i in range(3):
                for j in range(3):
                    R[i, j] = R_new[i, j]
            for i in range(P):
                x[i] = x_new[i]
            cost = c_new
            M, M_new = M_new, M
        lam = min(max(lam * (0.2 if better else 10.0), 1e-12), 1e12)
        if done:
            break
    return cost, it


@compiled()
def _problems(Zw0, Zwb, sw, yw, Jt, root_prior, R, x, n_iter, tol, cost, iters, small_angle_sq):
    for n in range(x.shape[0]):
        cost[n], iters[n] = _one_problem(Zw0[n], Zwb[n], sw[n], yw[n], Jt[n], root_prior,
                                         R[n], x[n], n_iter, tol[n], small_angle_sq)


def levenberg_marquardt_few(Zw0, Zwb, sw, yw, Jt, root_prior: float, R, x, n_iter: int, tol):
    """``fit._levenberg_marquardt`` of N problems, each on its own: ``(R, x, cost, iterations)``
    (new arrays; ``Jt`` is overwritten). ``tol`` ``(N,)``."""
    R, x = np.array(R, dtype=np.float64, order="C"), np.array(x, dtype=np.float64, order="C")
    cost, iters = np.empty(len(x)), np.zeros(len(x), dtype=np.int64)
    _problems(Zw0, Zwb, sw, yw, Jt, float(root_prior), R, x, int(n_iter),
              np.ascontiguousarray(tol, dtype=np.float64), cost, iters, float(SMALL_ANGLE_SQ))
    return R, x, cost, int(iters.max()) if len(iters) else 0


def warm_up() -> None:
    """Compile (or load from numba's cache) the loop now: the first fit otherwise waits for it
    (about 8 s on 2 cores, once per installation; ``make venv`` calls this)."""
    D, Lu = 1, 4
    rng = np.random.default_rng(0)
    Zw0, Zwb = rng.normal(size=(1, 3, Lu)), rng.normal(size=(1, D, 3, Lu))
    Jt = np.zeros((1, D + 7, 2 * Lu + D))
    levenberg_marquardt_few(Zw0, Zwb, np.ones((1, Lu)), rng.normal(size=(1, 2, Lu)), Jt, 0.3,
                            np.eye(3)[None], np.zeros((1, D + 6)), 1, np.ones(1))
