"""The 300-W landmark figures of predicted against ground-truth iBUG-68 points.

Data form: ``pred, gt (N, 68, 2)`` pixels of the same image (any one pixel convention for
both: every figure is a ratio of distances); ``usable (N, 68)`` bool, the points that count
(defined by the predictor and finite in both). Figures, per face then over faces:

- NME = mean Euclidean error over the usable points of a subset / a normaliser of the ground
  truth, for the subsets ``68`` (every point) and ``51`` (the inner points 18-68, 1-based)
  and the normalisers ``outer_eye`` (distance of the outer eye corners 37 and 46, the 300-W
  standard), ``pupil`` (distance of the centres of the eye points 37-42 and 43-48) and
  ``box`` (sqrt(w h) of the bounding box of the 68 ground-truth points);
- failure rate: the share of faces with NME > 0.08 and > 0.10;
- AUC of the CED up to 0.08: integral of the cumulative error distribution from 0 to 0.08
  divided by 0.08 (1 = every face exact, 0 = every face at or above 0.08); computed exactly as
  ``mean(max(0, 0.08 - NME)) / 0.08``;
- per landmark: mean error in px and / outer-eye distance;
- the mean signed offset (x, y) of the predictions, per face the mean of ``pred - gt`` over its
  usable points / its outer-eye distance, then over faces (``mean_offset_outer_eye``): a
  systematic shift (a pixel-convention error shows here; 0 for an unbiased predictor).

A point the predictor cannot place (``usable`` False for every face, e.g. the jaw of a model
without contour landmarks) is left out of every figure of its subset and listed in
``missing_points`` (1-based); ``n_points`` says how many points the figure is over.

A face whose prediction of such a placed point is missing (not finite) where its ground truth
is finite is **incomplete**: its NME is +inf, a failure at every threshold and 0 in the AUC, and
the mean over faces is then +inf too (never a smaller denominator: dropping the face would let
a worse predictor score better); ``incomplete_faces`` counts them per subset.
"""
from __future__ import annotations

import json
import math
import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from mmstn_format.atomic import write_text
from mmstn_runtime.learning.data.schemes import OUTER_EYE_CORNERS

__all__ = ["SUBSETS", "NORMALISERS", "FAILURE_THRESHOLDS", "AUC_LIMIT", "normalisers",
           "point_errors", "score_landmarks", "auc_ced", "summary_rows", "scores_json",
           "write_landmark_report", "YAW_BINS", "read_yaw_file", "yaw_bin_scores",
           "yaw_bin_rows", "write_yaw_ced_png"]

#: the AFLW2000-3D protocol's |yaw| bins, degrees ([lo, hi); the last one closed, with any
#: face above 90 degrees in it)
YAW_BINS = ((0.0, 30.0), (30.0, 60.0), (60.0, math.inf))

#: subset name -> 0-based indices of its iBUG-68 points
SUBSETS: Dict[str, np.ndarray] = {"68": np.arange(68), "51": np.arange(17, 68)}
NORMALISERS = ("outer_eye", "pupil", "box")
FAILURE_THRESHOLDS = (0.08, 0.10)
AUC_LIMIT = 0.08

_OUTER_EYE = OUTER_EYE_CORNERS["ibug68"]  # 1-based 37 and 46
_EYE_RIGHT = np.arange(36, 42)  # 1-based 37-42 (the subject's right eye, image left)
_EYE_LEFT = np.arange(42, 48)  # 1-based 43-48


def normalisers(gt: np.ndarray) -> Dict[str, np.ndarray]:
    """``{name: (N,)}`` px: outer-eye-corner distance, inter-pupil distance, sqrt(w h) of the
    ground-truth box; ``gt (N, 68, 2)``."""
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (68, 2):
        raise ValueError(f"ground truth must be (N, 68, 2), got {gt.shape}")
    outer = np.linalg.norm(gt[:, _OUTER_EYE[0]] - gt[:, _OUTER_EYE[1]], axis=-1)
    pupil = np.linalg.norm(gt[:, _EYE_RIGHT].mean(1) - gt[:, _EYE_LEFT].mean(1), axis=-1)
    size = np.nanmax(gt, axis=1) - np.nanmin(gt, axis=1)
    box = np.sqrt(size[:, 0] * size[:, 1])
    return {"outer_eye": outer, "pupil": pupil, "box": box}


def point_errors(pred: np.ndarray, gt: np.ndarray, usable: Optional[np.ndarray] = None) -> np.ndarray:
    """``(N, 68)`` Euclidean error in px, NaN where not usable (or not finite)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"predictions {pred.shape} and ground truth {gt.shape} differ in shape")
    err = np.linalg.norm(pred - gt, axis=-1)
    ok = np.isfinite(err)
    if usable is not None:
        ok &= np.asarray(usable, dtype=bool)
    return np.where(ok, err, np.nan)


def auc_ced(nme: np.ndarray, limit: float = AUC_LIMIT) -> float:
    """Area under the CED of ``nme (N,)`` from 0 to ``limit``, divided by ``limit``."""
    nme = np.asarray(nme, dtype=np.float64)
    nme = nme[~np.isnan(nme)]  # +inf (an incomplete face) counts, as 0
    if not len(nme):
        return math.nan
    return float(np.maximum(0.0, limit - nme).mean() / limit)


def score_landmarks(pred: np.ndarray, gt: np.ndarray, usable: Optional[np.ndarray] = None) -> dict:
    """Every figure of the module docstring.

    Returns:
        ``{"n_faces", "subsets": {"68"|"51": {"n_points", "missing_points", "<norm>": {"mean",
        "median", "failure_0.08", "failure_0.10", "auc_0.08"}}}, "per_face": {"<subset>_<norm>":
        (N,) NME}, "per_landmark_px": (68,), "per_landmark_nme": (68,)}``; NaN where a figure
        has no usable point.
    """
    err = point_errors(pred, gt, usable)
    norms = normalisers(gt)
    n = err.shape[0]
    defined = np.isfinite(err).any(0)  # (68,) points placed on at least one face
    gt_ok = np.isfinite(np.asarray(gt, np.float64)).all(-1)
    placed = np.isfinite(np.asarray(pred, np.float64)).all(-1)
    missing = defined[None] & gt_ok & ~placed  # (N, 68): a placed point not predicted here
    out = {"n_faces": int(n), "subsets": {}, "per_face": {}}
    for sname, idx in SUBSETS.items():
        e = err[:, idx]
        have = np.isfinite(e).any(1)
        mean_err = np.full(n, np.nan)
        mean_err[have] = np.nanmean(e[have], axis=1)
        incomplete = missing[:, idx].any(1)
        sub = {"n_points": int(defined[idx].sum()),
               "missing_points": [int(i) + 1 for i in idx if not defined[i]],
               "incomplete_faces": int(incomplete.sum())}
        for norm in NORMALISERS:
            d = norms[norm]
            with np.errstate(divide="ignore", invalid="ignore"):
                nme = np.where(d > 0, mean_err / d, np.nan)
            nme = np.where(incomplete & (d > 0), np.inf, nme)
            out["per_face"][f"{sname}_{norm}"] = nme
            fin = nme[~np.isnan(nme)]  # incomplete faces (inf) stay in
            fig = {"mean": float(fin.mean()) if len(fin) else math.nan,
                   "median": float(np.median(fin)) if len(fin) else math.nan,
                   "n_faces": int(len(fin))}
            for t in FAILURE_THRESHOLDS:
                fig[f"failure_{t:.2f}"] = float((fin > t).mean()) if len(fin) else math.nan
            fig[f"auc_{AUC_LIMIT:.2f}"] = auc_ced(fin)
            sub[norm] = fig
        out["subsets"][sname] = sub
    d = np.where(np.isfinite(err)[..., None], np.asarray(pred, np.float64) - np.asarray(gt, np.float64), np.nan)
    cnt_face = np.isfinite(d).all(-1).sum(1)[:, None]  # (N, 1) usable points per face
    with np.errstate(invalid="ignore", divide="ignore"):
        per_face_offset = np.where(cnt_face > 0, np.nansum(d, axis=1) / np.maximum(cnt_face, 1),
                                   np.nan) / norms["outer_eye"][:, None]  # (N, 2)
    ok = np.isfinite(per_face_offset).all(1)
    out["mean_offset_outer_eye"] = per_face_offset[ok].mean(0) if ok.any() else np.full(2, np.nan)
    cnt = np.isfinite(err).sum(0)
    with np.errstate(invalid="ignore"):
        out["per_landmark_px"] = np.where(cnt > 0, np.nansum(err, 0) / np.maximum(cnt, 1), np.nan)
        rel = err / norms["outer_eye"][:, None]
        out["per_landmark_nme"] = np.where(cnt > 0, np.nansum(rel, 0) / np.maximum(cnt, 1), np.nan)
    return out


def summary_rows(scores: dict):
    """``[(label, text)]`` of the headline figures (percent), for tables."""
    rows = []
    for sname, sub in scores["subsets"].items():
        pts = f"{sub['n_points']} of {len(SUBSETS[sname])} points"
        if sub.get("incomplete_faces"):
            pts += (f"; {sub['incomplete_faces']} face(s) missing a prediction count as "
                    f"failures, NME inf")
        for norm in NORMALISERS:
            f = sub[norm]
            rows.append((f"NME {sname} / {norm} ({pts})",
                         f"mean {100 * f['mean']:.2f} %, median {100 * f['median']:.2f} %, "
                         f"failure@8 % {100 * f['failure_0.08']:.1f} %, "
                         f"failure@10 % {100 * f['failure_0.10']:.1f} %, "
                         f"AUC@8 % {f['auc_0.08']:.3f}"))
    dx, dy = scores["mean_offset_outer_eye"]
    rows.append(("mean offset / outer_eye", f"x {100 * dx:+.2f} %, y {100 * dy:+.2f} %"))
    return rows


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _clean(x):
    """Nested data with every non-finite float replaced by None (strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return _finite_or_none(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def scores_json(scores: dict, stems: Optional[Sequence[str]] = None) -> dict:
    """``scores`` as JSON-ready data (NaN -> null); ``stems`` name the faces of ``per_face``."""
    per_face = []
    for i in range(scores["n_faces"]):
        row = {"stem": stems[i]} if stems is not None else {}
        row.update({k: _finite_or_none(v[i]) for k, v in scores["per_face"].items()})
        per_face.append(row)
    return {"n_faces": scores["n_faces"], "subsets": _clean(scores["subsets"]),
            "auc_convention": f"integral of the CED from 0 to {AUC_LIMIT} divided by {AUC_LIMIT}",
            "normalisers": {"outer_eye": "distance of points 37 and 46 (1-based)",
                            "pupil": "distance of the centres of points 37-42 and 43-48",
                            "box": "sqrt(w h) of the ground-truth landmarks' bounding box"},
            "mean_offset_outer_eye": [_finite_or_none(v) for v in scores["mean_offset_outer_eye"]],
            "per_landmark_px": [_finite_or_none(v) for v in scores["per_landmark_px"]],
            "per_landmark_nme": [_finite_or_none(v) for v in scores["per_landmark_nme"]],
            "per_face": per_face}


def write_landmark_report(out_dir, scores: dict, stems: Sequence[str], label: str,
                          names: Optional[List[str]] = None, extra: Optional[dict] = None) -> None:
    """``metrics.json`` (``{"landmarks_300w": scores_json, **extra}``), ``per_landmark.csv``
    and ``ced.png`` (CED of the 68-point outer-eye NME) in ``out_dir``, each atomically."""
    from mmstn_runtime.learning.evaluate import write_ced_png

    os.makedirs(out_dir, exist_ok=True)
    data = dict(extra or {})
    data["landmarks_300w"] = scores_json(scores, stems)
    write_text(os.path.join(out_dir, "metrics.json"),
               json.dumps(_clean(data), indent=2, allow_nan=False) + "\n")
    names = names or [f"p{i + 1}" for i in range(68)]
    rows = ["point,name,mean_error_px,mean_nme_outer_eye"]
    for i, (px, rel) in enumerate(zip(scores["per_landmark_px"], scores["per_landmark_nme"])):
        rows.append(f"{i + 1},{names[i]},{'' if not np.isfinite(px) else f'{px:.4f}'},"
                    f"{'' if not np.isfinite(rel) else f'{rel:.6f}'}")
    write_text(os.path.join(out_dir, "per_landmark.csv"), "\n".join(rows) + "\n")
    n_pts = scores["subsets"]["68"]["n_points"]
    write_ced_png(os.path.join(out_dir, "ced.png"),
                  {f"{label}, {n_pts} pts": scores["per_face"]["68_outer_eye"]},
                  max_nme=0.10, xlabel="NME (% of the outer-eye-corner distance)",
                  mark=AUC_LIMIT)


def read_yaw_file(dataset) -> Optional[Dict[str, float]]:
    """``{stem: |yaw| degrees}`` of ``DATASET/yaw.json`` (the AFLW2000-3D folder's), or None."""
    path = os.path.join(os.fspath(dataset), "yaw.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        return {str(k): abs(float(v)) for k, v in data.items()}
    except (ValueError, TypeError, AttributeError):
        raise ValueError(f"{path}: not a JSON object of stem -> yaw in degrees") from None


def yaw_bin_scores(nme: np.ndarray, yaw_deg: np.ndarray) -> dict:
    """The AFLW2000-3D figures: mean NME per |yaw| bin of :data:`YAW_BINS` and their mean
    ("balanced"); ``nme, yaw_deg (N,)`` (NaN yaw or NME: left out; +inf, a face missing a
    prediction, stays in and makes its bin inf)."""
    nme, yaw = np.asarray(nme, np.float64), np.abs(np.asarray(yaw_deg, np.float64))
    bins = []
    for lo, hi in YAW_BINS:
        sel = (yaw >= lo) & (yaw < hi) & ~np.isnan(nme)
        bins.append({"lo": lo, "hi": hi if math.isfinite(hi) else None, "n_faces": int(sel.sum()),
                     "mean": float(nme[sel].mean()) if sel.any() else math.nan})
    means = [b["mean"] for b in bins]
    return {"bins": bins, "balanced": float(np.mean(means)) if not any(map(math.isnan, means)) else math.nan}


def yaw_bin_rows(figures: dict, label: str = "NME 68 / box"):
    """``[(label, text)]`` of :func:`yaw_bin_scores`, in percent."""
    parts = [f"[{b['lo']:.0f}, {b['hi']:.0f})" if b["hi"] is not None else f"[{b['lo']:.0f}, 90]"
             for b in figures["bins"]]
    text = ", ".join(f"{p} {100 * b['mean']:.2f} % ({b['n_faces']})" for p, b in zip(parts, figures["bins"]))
    return [(f"{label} by |yaw|", text), (f"{label}, balanced", f"{100 * figures['balanced']:.2f} %")]


def write_yaw_ced_png(path, nme: np.ndarray, yaw_deg: np.ndarray, label: str) -> None:
    """The CED of ``nme`` per |yaw| bin (one curve each, NME by sqrt(w h) of the box)."""
    from mmstn_runtime.learning.evaluate import write_ced_png

    yaw = np.abs(np.asarray(yaw_deg, np.float64))
    curves = {}
    for lo, hi in YAW_BINS:
        sel = (yaw >= lo) & (yaw < hi)
        name = f"{label} |yaw| [{lo:.0f}, {hi:.0f})" if math.isfinite(hi) else f"{label} |yaw| [{lo:.0f}, 90]"
        curves[name] = np.asarray(nme, np.float64)[sel]
    write_ced_png(path, curves, max_nme=0.20, xlabel="NME (% of sqrt(w h) of the ground-truth box)",
                  mark=AUC_LIMIT)
