"""Evaluation of a trained localiser: landmark error, NME, pose / shape / texture error.

Figures (per image, then averaged over the images that have them):
- ``landmark_px``: mean Euclidean error over the usable landmarks (confidence > 0 and defined
  by the model), in localiser-input pixels; ``landmark_image_px`` the same in the original
  image's pixels (crop side / input size times the former);
- ``nme``: landmark error / inter-ocular distance (outer eye corners of the ground truth);
- synthetic data only: ``yaw_deg``, ``pitch_deg``, ``roll_deg`` (mean absolute difference of
  the angles of ``R = R_z(roll) R_x(pitch) R_y(yaw)``), ``alpha`` (RMS over the D
  coefficients) and ``texture``: RMS difference (colour in [0, 1]) between the STN's sampled
  texture at the predicted theta and at the true theta, over the grid vertices that the
  renderer's ray test marks visible (stored by ``mmstn synth``). At the true theta the STN
  samples exactly the rendered surface colour of each visible vertex, so this is the error
  against the ground-truth texture under the true visibility.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional

import numpy as np
import torch

from mmstn_format.atomic import save_figure
from mmstn_runtime.learning.data.schemes import OUTER_EYE_CORNERS
from mmstn_runtime.learning.predictions import crop_to_image
from mmstn_runtime.core.geometry import axis_angle_to_matrix

__all__ = ["evaluate", "ced_curve", "write_ced_png", "pose_errors"]


def _records_of(dataset):
    if hasattr(dataset, "records"):
        return dataset.records
    if hasattr(dataset, "dataset"):  # Subset
        return _records_of(dataset.dataset)
    return None


def pose_errors(r_pred: torch.Tensor, pose_true_deg: torch.Tensor) -> torch.Tensor:
    """``|angle(pred) - true|`` in degrees, ``(B, 3)`` = yaw, pitch, roll, wrapped to [0, 180]."""
    from mmstn_runtime.learning.synth import matrix_to_euler

    pred = torch.rad2deg(matrix_to_euler(axis_angle_to_matrix(r_pred.double())))
    d = (pred - pose_true_deg.double() + 180.0) % 360.0 - 180.0
    return d.abs()


class _VisibilityReader:
    """The stored true visibility of synthetic renders (``labels.h5``), opened lazily."""

    def __init__(self):
        self.files = {}

    def get(self, path: str, index: int) -> np.ndarray:
        import h5py

        if path not in self.files:
            self.files[path] = h5py.File(path, "r")
        return self.files[path]["visibility"][index]

    def close(self):
        for f in self.files.values():
            f.close()


@torch.no_grad()  # not inference_mode: the model caches tensors (stacked_basis) reused by training
def evaluate(stn, localiser, loader, device=None, scheme: Optional[str] = None) -> dict:
    """Run the localiser on every batch of ``loader`` (no flips) and measure it.

    Returns:
        ``{"summary": {name: value}, "per_image": list of dicts, "per_landmark": (L,) mean
        error in input px (NaN where never usable), "pred_image": (N, L, 2) the predicted
        landmarks in the original image's pixels (mapped back through each crop; NaN where the
        model does not define the point), "records": the N records (or None), "skipped": the
        paths of the unreadable images (sorted, each once), "skipped_records": their records
        (or None)}``; ``summary["n_skipped"]`` counts the paths.
    """
    device = device or next(localiser.parameters()).device
    was_training = localiser.training
    localiser.eval()
    records = _records_of(loader.dataset)
    scheme = scheme or stn.landmark_set
    eyes = OUTER_EYE_CORNERS.get(scheme)
    avail = stn.landmark_available.cpu()
    vis_reader = _VisibilityReader()
    per_image: List[Dict] = []
    pred_image: List[np.ndarray] = []
    lm_sum, lm_cnt = None, None
    skipped = set()
    try:
        for batch in loader:
            skipped.update(batch.get("skipped", ()))
            if batch["n"] == 0:
                continue
            images = batch["images"].to(device)
            theta = localiser(images)
            out = stn(images, theta)
            pred = out.landmarks.float().cpu()
            target = batch["landmarks"]
            usable = (batch["confidence"] > 0) & avail[None] & torch.isfinite(target).all(-1)
            err = torch.linalg.vector_norm(pred - torch.nan_to_num(target), dim=-1)  # (B, L)
            err = torch.where(usable, err, torch.full_like(err, float("nan")))
            if lm_sum is None:
                lm_sum = torch.zeros(err.shape[1], dtype=torch.float64)
                lm_cnt = torch.zeros(err.shape[1], dtype=torch.float64)
            lm_sum += torch.nan_to_num(err).double().sum(0)
            lm_cnt += usable.double().sum(0)
            synth = _synthetic_truth(stn, images, out, batch["theta"], device)
            for b in range(batch["n"]):
                idx = int(batch["index"][b])
                rec = records[idx] if records is not None else None
                p_img = crop_to_image(pred[b].double().numpy(), batch["box"][b, :3].tolist(),
                                      images.shape[-1])
                p_img[~avail.numpy()] = np.nan
                pred_image.append(p_img)
                row = _landmark_row(idx, rec, err[b], usable[b], target[b], eyes,
                                    float(batch["box"][b, 2]), images.shape[-1])
                if synth is not None:
                    row.update(_synthetic_row(synth, b, rec, out, vis_reader, device))
                per_image.append(row)
    finally:
        vis_reader.close()
        localiser.train(was_training)
    summary = _summary(per_image, len(skipped))
    per_landmark = (lm_sum / lm_cnt.clamp_min(1)).numpy() if lm_sum is not None else np.zeros(0)
    if lm_cnt is not None:
        per_landmark[lm_cnt.numpy() == 0] = np.nan
    return {"summary": summary, "per_image": per_image, "per_landmark": per_landmark,
            "pred_image": np.stack(pred_image) if pred_image else np.zeros((0, len(avail), 2)),
            "records": [records[r["index"]] for r in per_image] if records is not None else None,
            "skipped": sorted(skipped),
            "skipped_records": ([r for r in records if r.path in skipped]
                                if records is not None else None)}


def _synthetic_truth(stn, images, out, theta_true, device):
    """For a batch of synthetic faces (their theta known): ``(pose errors (B, 3) deg, alpha
    RMS error (B,), the STN's output at the true theta)``; None for real faces."""
    if not bool(torch.isfinite(theta_true).all()):
        return None
    th_true = theta_true.to(device, out.theta.dtype)
    pose_true = torch.rad2deg(_euler_of(th_true[:, :3])).cpu()
    perr = pose_errors(out.theta[:, :3].cpu(), pose_true)
    aerr = ((out.theta[:, 6:] - th_true[:, 6:]) ** 2).mean(-1).sqrt().cpu()
    return perr, aerr, stn(images, th_true)


def _landmark_row(idx: int, rec, err, usable, target, eyes, side: float, size: int) -> dict:
    """One image's landmark figures: ``err (L,)`` input px (NaN where not usable), ``usable
    (L,)``, ``target (L, 2)``; ``side`` the crop's side in image px, ``size`` the input's."""
    row = {"index": idx, "path": rec.path if rec is not None else None}
    n_use = int(usable.sum())
    row["n_landmarks"] = n_use
    row["landmark_px"] = float(np.nanmean(err.numpy())) if n_use else math.nan
    row["landmark_image_px"] = row["landmark_px"] * side / size
    if eyes is not None and bool(usable[list(eyes)].all()):
        iod = float(torch.linalg.vector_norm(target[eyes[0]] - target[eyes[1]]))
        row["nme"] = row["landmark_px"] / iod if iod > 0 else math.nan
    else:
        row["nme"] = math.nan
    return row


def _synthetic_row(synth, b: int, rec, out, vis_reader, device) -> dict:
    """A synthetic face's pose (deg), alpha and texture errors (the texture over the texels its
    label file marks visible; NaN without one)."""
    perr, aerr, ref = synth
    row = {}
    row["yaw_deg"], row["pitch_deg"], row["roll_deg"] = perr[b].tolist()
    row["alpha"] = float(aerr[b])
    row["texture"] = math.nan
    if rec is not None and "labels" in rec.extra:
        vis = vis_reader.get(rec.extra["labels"], rec.extra["synthetic_index"])
        if vis.shape == tuple(out.sampled.shape[-2:]):
            v = torch.from_numpy(vis > 0).to(device)
            d = (out.sampled[b] - ref.sampled[b])[:, v]  # (C, n)
            if d.numel():
                row["texture"] = float((d.double() ** 2).mean().sqrt())
    return row


def _summary(per_image: List[Dict], n_skipped: int) -> dict:
    """Means over the images where a figure is finite (and medians of the landmark ones)."""
    keys = ["landmark_px", "landmark_image_px", "nme", "yaw_deg", "pitch_deg", "roll_deg",
            "alpha", "texture"]
    summary = {"n_images": len(per_image), "n_skipped": n_skipped}
    for k in keys:
        vals = np.array([r[k] for r in per_image if k in r], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        if len(vals):
            summary[k] = float(vals.mean())
            if k in ("landmark_px", "nme", "landmark_image_px"):
                summary[k + "_median"] = float(np.median(vals))
    return summary


def _euler_of(r: torch.Tensor) -> torch.Tensor:
    from mmstn_runtime.learning.synth import matrix_to_euler

    return matrix_to_euler(axis_angle_to_matrix(r))


def ced_curve(nme: np.ndarray, max_nme: float = 0.2, n: int = 201):
    """Cumulative error distribution: ``(thresholds (n,), fraction of images <= threshold)``."""
    nme = np.asarray(nme, dtype=np.float64)
    nme = nme[~np.isnan(nme)]  # +inf (a face missing a prediction) stays: never below a threshold
    x = np.linspace(0, max_nme, n)
    if not len(nme):
        return x, np.zeros_like(x)
    return x, (nme[None, :] <= x[:, None]).mean(1)


def write_ced_png(path, curves: Dict[str, np.ndarray], max_nme: float = 0.2,
                  xlabel: str = "NME (% of inter-ocular distance)",
                  mark: Optional[float] = None) -> None:
    """CED plot of one or more sets of per-image NME values (a dotted line at ``mark``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for name, nme in curves.items():
        x, y = ced_curve(nme, max_nme)
        ax.plot(100 * x, y, label=f"{name} (n = {int((~np.isnan(np.asarray(nme, float))).sum())})")
    if mark is not None:
        ax.axvline(100 * mark, color="0.5", ls=":", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of images")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    plt.close(fig)
