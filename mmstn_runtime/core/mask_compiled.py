"""The STN's sampling mask in one compiled pass per batch item (numba; issue 17).

``visibility.sampling_mask`` on the CPU: the back-face test in the image frame (the
area-weighted vertex normal's z < 0, from the projected grid's x and y on the regular
two-triangles-per-cell layout, ``geometry.grid_layout``), the inside test, ``valid`` and
``seen``, and the hiding of masked-out samples, where the torch form makes some 25 passes over
each batch chunk. Each vertex sums its cells' triangle cross products in the planes' dtype,
in another order than the torch form (the same values up to rounding: the two masks can differ
only where a vertex's normal is edge-on to within rounding).

Data form: ``planes (B, 2, H, W)`` float (x_n, y_n: grid_sample's normalised coordinates; any
strides), ``main (H - 1, W - 1)`` uint8 (1: the cell's diagonal joins (r, c) and
(r + 1, c + 1)), ``valid (H, W)`` uint8, ``seen (B, H, W)`` uint8, ``out (B, H, W)`` of the
planes' dtype. Compiled on first use, cached on disk (numba's ``cache=True``).
"""
from __future__ import annotations

import numpy as np
from mmstn_runtime._jit import compiled

__all__ = ["sampling_mask_compiled"]


@compiled()
def _normal_z(x, y, main, nz, a00, a01, a10, a11):
    """``nz (H, W)``: the area-weighted normal's z of every vertex of one item (image frame
    sign as the planes give it). Row of cells by row of cells: each cell's two triangle cross
    products go to its four corners (``a00 ... a11 (W - 1,)`` scratch), then to the two rows of
    vertices, each step a loop the compiler vectorises."""
    H, W = x.shape
    for c in range(W):
        nz[0, c] = 0.0
    for r in range(H - 1):
        for c in range(W):
            nz[r + 1, c] = 0.0
        for c in range(W - 1):
            vlx, vly = x[r + 1, c] - x[r, c], y[r + 1, c] - y[r, c]  # left vertical edge
            vrx, vry = x[r + 1, c + 1] - x[r, c + 1], y[r + 1, c + 1] - y[r, c + 1]
            htx, hty = x[r, c + 1] - x[r, c], y[r, c + 1] - y[r, c]  # top horizontal edge
            hbx, hby = x[r + 1, c + 1] - x[r + 1, c], y[r + 1, c + 1] - y[r + 1, c]
            m = main[r, c] != 0
            # main diagonal: (00, 10, 11) = vl x hb at corner 10, (00, 11, 01) = vr x ht at 01;
            # the other: (00, 10, 01) = vl x ht at corner 00, (01, 10, 11) = vr x hb at 11
            t1 = vlx * hby - vly * hbx if m else vlx * hty - vly * htx
            t2 = vrx * hty - vry * htx if m else vrx * hby - vry * hbx
            q = t1 + t2
            a00[c] = q if m else t1
            a10[c] = t1 if m else q
            a01[c] = t2 if m else q
            a11[c] = q if m else t2
        for c in range(W - 1):
            nz[r, c] += a00[c]
        for c in range(W - 1):
            nz[r, c + 1] += a01[c]
        for c in range(W - 1):
            nz[r + 1, c] += a10[c]
        for c in range(W - 1):
            nz[r + 1, c + 1] += a11[c]


@compiled()
def _mask(planes, main, use_faces, valid, use_valid, seen, use_seen, hide, use_hide, out):
    B, _, H, W = planes.shape
    nz = np.empty((H, W), dtype=planes.dtype)
    a00, a01 = np.empty(W, dtype=planes.dtype), np.empty(W, dtype=planes.dtype)
    a10, a11 = np.empty(W, dtype=planes.dtype), np.empty(W, dtype=planes.dtype)
    for b in range(B):
        x, y = planes[b, 0], planes[b, 1]
        if use_faces:
            _normal_z(x, y, main, nz, a00, a01, a10, a11)
        for r in range(H):
            for c in range(W):
                ok = (abs(x[r, c]) <= 1.0) & (abs(y[r, c]) <= 1.0)  # inside (NaN: outside)
                if use_faces:
                    ok &= nz[r, c] < 0.0
                if use_valid:
                    ok &= valid[r, c] != 0
                if use_seen:
                    ok &= seen[b, r, c] != 0
                out[b, r, c] = ok
                if use_hide:  # as the torch form's p m + hide (1 - m), but non-finite p hidden too
                    x[r, c] = x[r, c] if ok else hide
                    y[r, c] = y[r, c] if ok else hide


def sampling_mask_compiled(planes: np.ndarray, main, valid, seen, hide, out: np.ndarray) -> None:
    """``visibility.sampling_mask`` into ``out (B, H, W)`` (NumPy views of the tensors; the
    planes are changed in place where hidden). ``main``, ``valid``, ``seen``: uint8 arrays or
    None (no back-face test, no valid map, nothing seen given); ``hide``: float or None."""
    B, _, H, W = planes.shape
    empty2, empty3 = np.zeros((1, 1), np.uint8), np.zeros((1, 1, 1), np.uint8)
    _mask(planes, empty2 if main is None else main, main is not None,
          empty2 if valid is None else valid, valid is not None,
          empty3 if seen is None else seen, seen is not None,
          0.0 if hide is None else float(hide), hide is not None, out)


def warm_up() -> None:
    """Compile (or load from numba's cache) the pass for float32 and float64 planes now."""
    for dt in (np.float32, np.float64):
        planes = np.zeros((1, 2, 2, 2), dt)
        u8 = np.ones((1, 1), np.uint8)
        sampling_mask_compiled(planes, u8, np.ones((2, 2), np.uint8), np.ones((1, 2, 2), np.uint8),
                               -4.0, np.empty((1, 2, 2), dt))
