"""The jaw contour's node choice for a few poses, compiled by numba (the fit's rounds, issue 17).

:func:`~mmstn_runtime.core.contour.select_positions_np`'s rule: on every curve the outermost
visible node (the largest projection on the curve's outward direction among the nodes whose
image-frame cross product of central differences is positive), else the outermost node; ties
to the first. ``select_positions_np`` projects every node and both differences, one
``(2 N, Q) x (Q, 3 K C)`` product that reads all of ``columns`` (0.86 MB for the SFM at 224 x
224) at each choice. Here each curve's scores come from the node columns alone, and the
differences are projected only for the nodes tried, best score first, until one is visible
(usually the first few). Computed in float64 (``select_positions_np`` in the dtype of
``columns``): the two can differ only where two nodes' scores, or a node's cross product, are
equal to within float32 rounding.

Data form: ``rows (N, 2, Q)`` float64 (``grid.projection_rows``), ``outward (K, 3)`` float64,
``columns (Q, 3 K C)`` (``contour.curve_columns``: node columns, then the differences along the
grid's columns, then along its rows; float32 or float64) -> ``(N, K)`` int64 positions along
the curves.
"""
from __future__ import annotations

import numpy as np

from mmstn_runtime._jit import compiled

__all__ = ["select_positions_compiled"]


@compiled()
def _cross_sign(rows, columns, du_col, dv_col):
    """The image-frame cross product of a node's projected differences (> 0: visible)."""
    Q = rows.shape[1]
    ux = uy = vx = vy = 0.0
    for q in range(Q):
        a, b = columns[q, du_col], columns[q, dv_col]
        ux += rows[0, q] * a
        uy += rows[1, q] * a
        vx += rows[0, q] * b
        vy += rows[1, q] * b
    return ux * vy - uy * vx


@compiled()
def _select(rows, outward, columns, K, C, out):
    N, _, Q = rows.shape
    KC = K * C
    w = np.empty(Q)
    score = np.empty(C)
    tried = np.empty(C, dtype=np.bool_)
    for n in range(N):
        r = rows[n]
        for k in range(K):
            dx = r[0, 0] * outward[k, 0] + r[0, 1] * outward[k, 1] + r[0, 2] * outward[k, 2]
            dy = r[1, 0] * outward[k, 0] + r[1, 1] * outward[k, 1] + r[1, 2] * outward[k, 2]
            for q in range(Q):  # the score is linear in the node's columns
                w[q] = dx * r[0, q] + dy * r[1, q]
            for j in range(C):
                score[j] = 0.0
                tried[j] = False
            for q in range(Q):
                wq = w[q]
                base = k * C
                for j in range(C):
                    score[j] += wq * columns[q, base + j]
            best = 0  # the outermost node if none is visible
            for j in range(1, C):
                if score[j] > score[best]:
                    best = j
            chosen = best
            for _ in range(C):  # the untried node of the highest score (the first of equals)
                j = -1
                for i in range(C):
                    if not tried[i] and (j < 0 or score[i] > score[j]):
                        j = i
                if _cross_sign(r, columns, KC + k * C + j, 2 * KC + k * C + j) > 0.0:
                    chosen = j
                    break
                tried[j] = True
            out[n, k] = chosen


def select_positions_compiled(rows: np.ndarray, outward: np.ndarray, columns: np.ndarray,
                              K: int, C: int) -> np.ndarray:
    """``(N, K)`` int64: the chosen position along every curve (module docstring)."""
    out = np.empty((rows.shape[0], K), dtype=np.int64)
    _select(np.ascontiguousarray(rows, dtype=np.float64), np.ascontiguousarray(outward, dtype=np.float64),
            np.ascontiguousarray(columns), K, C, out)
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the choice for float32 and float64 columns now."""
    for dt in (np.float32, np.float64):
        select_positions_compiled(np.zeros((1, 2, 4)), np.zeros((1, 3)), np.zeros((4, 6), dt), 1, 2)
