"""The compiled Levenberg-Marquardt loop (fitting/lm_compiled.py) against the array form.

``fit._levenberg_marquardt`` sends fewer than 16 problems to the compiled loop and 16 or more
to the NumPy array form; both run the same iterations. Here the same 20 random problems go
through both (all 20 at once: the array form; one at a time: the compiled loop), with noise,
missing points, per-problem tolerances and a shape prior. The whole fit is checked against a
reference in test_fit_reference.py.
"""
from __future__ import annotations

import numpy as np

from mmstn_runtime.core.geometry import axis_angle_to_matrix_np
from mmstn_runtime.core.tolerances import SMALL_ANGLE_SQ
from mmstn_runtime.fitting import fit as F
from mmstn_runtime.fitting import lm_compiled as K


def _problems(N=20, D=5, Lu=23, seed=0):
    rng = np.random.default_rng(seed)
    Z = rng.normal(size=(N, D + 1, 3, Lu)) * np.r_[30.0, np.full(D, 3.0)][None, :, None, None]
    R_true = axis_angle_to_matrix_np(rng.normal(size=(N, 3)) * 0.4)
    alpha = rng.normal(size=(N, D))
    X = Z[:, 0] + np.einsum("nd,ndcl->ncl", alpha, Z[:, 1:])  # (N, 3, Lu)
    p = 2.0 * (R_true @ X)[:, :2] * np.array([1.0, -1.0])[None, :, None] + 100.0
    y = p.transpose(0, 2, 1) + rng.normal(size=(N, Lu, 2)) * 1.5  # (N, Lu, 2) px
    sw = np.sqrt(0.9 * rng.uniform(0.2, 1.0, size=(N, Lu)))
    sw[:, :3] = 0.0  # missing points
    R0 = axis_angle_to_matrix_np(rng.normal(size=(N, 3)) * 0.3) @ R_true
    x0 = np.zeros((N, D + 6))
    x0[:, 3] = np.log(1.5)
    x0[:, -2:] = 90.0
    tol = np.where(np.arange(N) % 2 == 0, 1e-6, 1e-3)
    return Z, y, sw, R0, x0, tol


def test_compiled_equals_array_form():
    Z, y, sw, R0, x0, tol = _problems()
    N, P = x0.shape
    R_a, x_a, c_a, it_a = F._levenberg_marquardt(Z, y, sw, R0, x0, 0.1, 100, tol)  # N >= 16
    assert N >= 16
    R_k, x_k, c_k, its = [], [], [], []
    for n in range(N):  # one problem a call: the compiled loop
        r, xx, c, it = F._levenberg_marquardt(Z[n:n + 1], y[n:n + 1], sw[n:n + 1], R0[n:n + 1],
                                              x0[n:n + 1], 0.1, 100, tol[n:n + 1])
        R_k.append(r[0]), x_k.append(xx[0]), c_k.append(c[0]), its.append(it)
    R_k, x_k, c_k = np.stack(R_k), np.stack(x_k), np.array(c_k)
    # achieved (2026-12-23): |dx| 1.4e-14, |dR| 3.3e-16, cost relative 8.3e-15
    assert np.abs(x_k - x_a).max() < 1e-10
    assert np.abs(R_k - R_a).max() < 1e-12
    assert np.abs(c_k / c_a - 1).max() < 1e-12
    assert max(its) == it_a
    assert (c_k < F._evaluate(F._problem(Z, y, sw, 0.1, P), R0, x0)[0]).all()  # it did descend


def test_compiled_leaves_inputs_and_takes_no_steps_at_zero_iterations():
    Z, y, sw, R0, x0, tol = _problems(N=3)
    R_in, x_in = R0.copy(), x0.copy()
    R, x, cost, it = F._levenberg_marquardt(Z, y, sw, R0, x0, 0.1, 0, tol)
    assert it == 0
    assert np.array_equal(R, R_in) and np.array_equal(x, x_in)
    expect = F._evaluate(F._problem(Z, y, sw, 0.1, x0.shape[1]), R0, x0)[0]
    np.testing.assert_allclose(cost, expect, rtol=1e-13)
    R, x, cost, it = F._levenberg_marquardt(Z, y, sw, R0, x0, 0.1, 100, tol)
    assert it > 0 and not np.array_equal(x, x_in)
    assert np.array_equal(R0, R_in) and np.array_equal(x0, x_in)  # the caller's arrays untouched


def test_without_numba_the_array_form_takes_few_problems(monkeypatch):
    """Where numba does not import, fewer than 16 problems take the array form: the same fit."""
    Z, y, sw, R0, x0, tol = _problems(N=4)
    compiled = F._levenberg_marquardt(Z, y, sw, R0, x0, 0.1, 100, tol)
    calls = []
    monkeypatch.setattr(F, "_compiled_kernels", lambda: calls.append(1))  # returns None
    array_form = F._levenberg_marquardt(Z, y, sw, R0, x0, 0.1, 100, tol)
    assert calls
    np.testing.assert_allclose(array_form[1], compiled[1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(array_form[2], compiled[2], rtol=1e-12)
    assert array_form[3] == compiled[3]


def test_solvers():
    rng = np.random.default_rng(3)
    P = 9
    B = rng.normal(size=(P, P))
    A = B @ B.T + 0.1 * np.eye(P)
    g = rng.normal(size=P)
    out = np.empty(P)
    assert K._cholesky_solve(A, g, out)
    np.testing.assert_allclose(out, np.linalg.solve(A, g), rtol=1e-10, atol=1e-12)
    assert not K._cholesky_solve(-A, g, out)  # not positive definite: reported, as dposv
    C = B + 0.0  # not symmetric: LU
    K._lu_solve(C, g, out)
    np.testing.assert_allclose(out, np.linalg.solve(C, g), rtol=1e-9, atol=1e-11)
    C[:, 4] = 0.0  # exactly singular: NaN (the array form's LinAlgError)
    K._lu_solve(C, g, out)
    assert np.isnan(out).all()


def test_step_rotation_matches_geometry():
    rng = np.random.default_rng(4)
    R = axis_angle_to_matrix_np(rng.normal(size=(1, 3)))[0]
    out = np.empty((3, 3))
    for d in (np.array([0.3, -0.7, 1.1]), np.array([1e-2, 2e-2, -1e-2])):  # closed form, series
        assert (d @ d < SMALL_ANGLE_SQ) == (abs(d[0]) < 0.1)
        K._step_rotation(d[0], d[1], d[2], R, out, SMALL_ANGLE_SQ)
        np.testing.assert_allclose(out, axis_angle_to_matrix_np(d[None])[0] @ R, rtol=0, atol=1e-15)


def test_uncached_where_numba_cannot_cache(monkeypatch):
    """No writable cache location: numba refuses cache=True; the kernels compile uncached."""
    from mmstn_runtime import _jit
    real, asked = _jit.njit, []

    def njit(**options):
        asked.append(options["cache"])
        if options["cache"]:
            raise RuntimeError("cannot cache function 'f': no locator available for file 'f.py'")
        return real(**options)

    monkeypatch.setattr(_jit, "njit", njit)

    @_jit.compiled()
    def f(a):
        return a + 1

    assert f(1) == 2 and asked == [True, False]
