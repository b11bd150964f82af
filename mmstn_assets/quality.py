"""Quality figures of a geometry image: coverage, mirror error, cell areas, landmark error.

Inputs: ``mean (H, W, 3)`` mm, ``faces (F, 3)`` grid triangles, grid location distances.
Every figure is a plain float so it can go into JSON.
"""

from __future__ import annotations

import numpy as np

from . import tolerances
from .remesh import interpolate_grid


def mirror_error(mean: np.ndarray) -> np.ndarray:
    """``(H, W)`` mm: |reflect(X[r, W−1−c]) − X[r, c]| with reflect = diag(−1, 1, 1)."""
    mirrored = mean[:, ::-1] * np.array([-1.0, 1.0, 1.0])
    return np.linalg.norm(mirrored - mean, axis=-1)


def cell_area_ratio(mean: np.ndarray, faces: np.ndarray | None = None) -> np.ndarray:
    """``(H−1, W−1)``: 3D area of each grid cell over the mean cell area.

    A cell's area is the sum of its two triangles in ``faces`` (default ``remesh.grid_faces``,
    whose diagonal direction flips at the midline); triangle ``t`` and ``t + (H−1)(W−1)``
    cover cell ``t``.
    """
    from .remesh import grid_faces

    h, w = mean.shape[:2]
    faces = grid_faces(h, w) if faces is None else faces
    points = mean.reshape(-1, 3)
    a, b, c = (points[faces[:, k]] for k in range(3))
    triangle = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cells = (h - 1) * (w - 1)
    area = (triangle[:cells] + triangle[cells:]).reshape(h - 1, w - 1)
    return area / area.mean()


def _stats(values: np.ndarray, percentiles=(1, 5, 50, 95, 99)) -> dict:
    out = {f"p{p}": float(np.percentile(values, p)) for p in percentiles}
    out.update(min=float(values.min()), max=float(values.max()), mean=float(values.mean()))
    return out


def landmark_errors(mean: np.ndarray, landmark_uv: np.ndarray, source_points: np.ndarray) -> np.ndarray:
    """``(L,)`` mm: grid landmark (bilinear at its uv) to the source vertex position."""
    return np.linalg.norm(interpolate_grid(mean, landmark_uv) - source_points, axis=1)


def quality_report(mean, valid, uv_distance, flipped: int, landmarks: dict | None = None) -> dict:
    """All figures of the acceptance list, as one JSON-able dict.

    ``landmarks``: set name -> (names, uv (L, 2), source points (L, 3), defined (L,) bool).
    """
    mirror = mirror_error(mean)
    area = cell_area_ratio(mean)
    report = {
        "flipped_triangles": int(flipped),
        "grid_coverage": float(np.mean(uv_distance <= tolerances.UV_COVERAGE)),
        "max_uv_distance": float(uv_distance.max()),
        "valid_fraction": float(np.mean(valid >= 1)),
        "hole_fraction": float(np.mean(valid == 2)),
        "nan_values": int(np.isnan(mean).sum()),
        "mirror_error_mm": _stats(mirror.ravel(), (50, 95, 99)),
        "cell_area_ratio": _stats(area.ravel()),
        "landmark_error_mm": {},
    }
    for name, (names, uv, points, defined) in (landmarks or {}).items():
        if not defined.any():
            continue
        errors = landmark_errors(mean, uv[defined], points[defined])
        report["landmark_error_mm"][name] = {
            "mean": float(errors.mean()), "max": float(errors.max()),
            "per_point": {n: float(e) for n, e in zip(np.asarray(names)[defined], errors)},
        }
    return report


#: the figures ``mmstn-assets inspect`` recomputes from the file's own arrays (a few ms at
#: 224 × 224) instead of trusting the ``quality`` attribute, which no checksum covers; the
#: others (``flipped_triangles``, ``grid_coverage``, ``max_uv_distance``, ``landmark_error_mm``,
#: ``flatten``) need the build's embedding or source landmark vertices and are shown as stored
RECOMPUTED = ("valid_fraction", "hole_fraction", "nan_values", "mirror_error_mm", "cell_area_ratio")


def recompute(mean: np.ndarray, valid: np.ndarray) -> dict:
    """The :data:`RECOMPUTED` figures of a model's ``mean (H, W, 3)`` and ``valid (H, W)``,
    as :func:`quality_report` computes them."""
    mean = np.asarray(mean, dtype=np.float64)
    out = {"valid_fraction": float(np.mean(valid >= 1)), "hole_fraction": float(np.mean(valid == 2)),
           "nan_values": int(np.isnan(mean).sum()), "mirror_error_mm": _stats(mirror_error(mean).ravel(), (50, 95, 99))}
    if mean.shape[0] >= 2 and mean.shape[1] >= 2:
        out["cell_area_ratio"] = _stats(cell_area_ratio(mean).ravel())
    return out


def disagreements(stored: dict, recomputed: dict, rtol: float = 1e-3, atol: float = 1e-3) -> list[str]:
    """``"key.sub stored X, recomputed Y"`` for each recomputed figure the stored ``quality``
    holds with another value (beyond rounding: the file holds float32, the build computed in
    float64, which moves them by about 1e-6 relative)."""
    out = []

    def compare(label, a, b):
        if isinstance(b, dict):
            for key, value in b.items():
                if isinstance(a, dict) and key in a:
                    compare(f"{label}.{key}", a[key], value)
            if not isinstance(a, dict):
                out.append(f"{label} stored {a!r}, recomputed {b}")
            return
        try:
            ok = abs(float(a) - float(b)) <= atol + rtol * abs(float(b))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            out.append(f"{label} stored {a!r}, recomputed {b:.6g}")

    for key, value in recomputed.items():
        if key in stored:
            compare(key, stored[key], value)
    return out
