"""Inference with a trained localiser: pose-normalised textures of photos, and their average.

``normalize_images`` crops every photo as in training (from ``STEM.pts`` beside it when there
is one, else the whole image), predicts theta on the crop in batches, maps theta back to the
photo's pixels (``t = (t_crop + 0.5) side / S + L - 0.5``, ``log s = log s_crop + log(side / S)``)
and samples the texture from the full-resolution photo. ``average_textures`` is the paper's
Figure 4: the mask-weighted mean ``sum_i m_i x_i / sum_i m_i`` of the normalised textures of
many photos of one person.
"""
from __future__ import annotations

import json
import math
import os
from typing import List, Optional, Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw

from mmstn_runtime.atomic import save_pil, write_text
from mmstn_runtime.learning.data import FaceDataset, Record, collate_with_flips, list_images
from mmstn_runtime.learning.data.readers import IMAGE_EXTENSIONS
from mmstn_runtime.io import read_pts

__all__ = ["collect_images", "normalize_images", "average_textures", "contact_sheet",
           "theta_to_image"]


def collect_images(inputs: Sequence[str]) -> List[str]:
    """Image paths from files and folders (folders searched recursively), in order."""
    out = []
    for p in inputs:
        p = os.fspath(p)
        if os.path.isdir(p):
            out += list_images(p)
        else:
            out.append(p)
    return out


def theta_to_image(theta: torch.Tensor, box, size: int) -> torch.Tensor:
    """theta of a crop ``box = (Lx, Ly, side)`` resized to ``size`` -> theta of the photo."""
    th = theta.clone()
    k = box[2] / size
    th[..., 3] = (theta[..., 3] + 0.5) * k + box[0] - 0.5
    th[..., 4] = (theta[..., 4] + 0.5) * k + box[1] - 0.5
    th[..., 5] = theta[..., 5] + math.log(k)
    return th


def _record(path: str, n_landmarks: int, scheme: str) -> Record:
    pts = os.path.splitext(path)[0] + ".pts"
    if os.path.isfile(pts):
        p = read_pts(pts)
        if p.shape[0] == n_landmarks:
            return Record(path, scheme, p, np.isfinite(p).all(1).astype(np.float32))
    return Record(path, scheme, np.full((n_landmarks, 2), np.nan),
                  np.zeros(n_landmarks, np.float32))


def _to_pil(x: torch.Tensor) -> Image.Image:
    a = (x.detach().cpu().clamp(0, 1).numpy().transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)
    return Image.fromarray(a[..., 0] if a.shape[-1] == 1 else a)


@torch.no_grad()  # not inference_mode: the model caches tensors (stacked_basis) reused by training
def normalize_images(stn, localiser, cfg, paths: Sequence[str], out_dir=None,
                     batch_size: int = 16, crop: str = "auto", margin: Optional[float] = None,
                     strict: bool = False, sheet: bool = True) -> List[dict]:
    """Textures, masks, landmarks and theta of every photo; written to ``out_dir`` when given
    (``STEM_texture.png``, ``STEM_mask.png``, ``STEM.json``, ``contact_sheet.png``).

    Photos smaller than 2 x 2 px are skipped like unreadable ones (``strict``: ValueError).

    Returns:
        one dict per readable photo: ``path``, ``theta`` (photo pixels), ``landmarks (L, 2)``
        photo pixels, ``texture (C, H', W')``, ``mask (1, H', W')``, ``crop`` (PIL image).
    """
    from mmstn_runtime.io import load_image

    S = cfg["data"]["input_size"]
    L = len(stn.model.landmarks(stn.landmark_set)[0])
    records = [_record(p, L, stn.landmark_set) for p in paths]
    ds = FaceDataset(records, S, crop, cfg["data"]["margin"] if margin is None else margin,
                     n_landmarks=L, n_params=stn.model.n_params, strict=strict)
    device = next(localiser.parameters()).device
    localiser.eval()
    results = []
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
    stems = {}
    for start in range(0, len(ds), batch_size):
        batch = collate_with_flips([ds[i] for i in range(start, min(len(ds), start + batch_size))],
                                   ds.scheme, flips=False)
        if batch["n"] == 0:
            continue
        theta_crop = localiser(batch["images"].to(device))
        for b in range(batch["n"]):
            idx = int(batch["index"][b])
            path = records[idx].path
            box = batch["box"][b].tolist()
            th = theta_to_image(theta_crop[b:b + 1].double(), box, S)
            photo = load_image(path).to(device)
            if min(photo.shape[-2:]) < 2:  # the sampler needs 2 x 2 pixels
                if strict:
                    raise ValueError(f"{path}: the image is {photo.shape[-1]}x{photo.shape[-2]} "
                                     "px, too small to sample (at least 2x2)")
                continue  # counted as skipped, as an unreadable image
            out = stn(photo.to(stn.model.mean.dtype), th.to(stn.model.mean.dtype))
            available = stn.landmark_available.cpu().numpy()
            res = {"path": path, "theta": th[0].cpu().numpy(), "box": box,
                   "landmarks": out.landmarks[0].cpu().numpy(), "available": available,
                   "texture": out.texture[0].cpu(), "mask": out.mask[0].cpu(),
                   "crop": _to_pil(batch["images"][b]),
                   "crop_landmarks": out.landmarks[0].cpu().numpy()}
            k = box[2] / S
            res["crop_landmarks"] = (res["landmarks"] + 0.5 - np.array(box[:2])) / k - 0.5
            results.append(res)
            if out_dir is not None:
                stem = os.path.splitext(os.path.basename(path))[0]
                if stem in stems:  # two photos with one stem: keep both
                    stems[stem] += 1
                    stem = f"{stem}-{stems[stem]}"
                else:
                    stems[stem] = 0
                res["stem"] = stem
                save_pil(_to_pil(res["texture"]), os.path.join(out_dir, f"{stem}_texture.png"))
                save_pil(_to_pil(res["mask"]), os.path.join(out_dir, f"{stem}_mask.png"))
                t = res["theta"].tolist()
                D = stn.model.n_basis
                doc = {"image": os.path.abspath(path), "landmark_set": stn.landmark_set,
                       "theta": {"r": t[0:3], "t": t[3:5], "log_s": t[5], "alpha": t[6:6 + D]},
                       "crop_box": {"left": box[0], "top": box[1], "side": box[2]},
                       "landmarks": [None if not a else [float(x), float(y)]
                                     for (x, y), a in zip(res["landmarks"], available)]}
                write_text(os.path.join(out_dir, f"{stem}.json"), json.dumps(doc, indent=2))
    if out_dir is not None and sheet and results:
        save_pil(contact_sheet(results), os.path.join(out_dir, "contact_sheet.png"))
    return results


def contact_sheet(results: List[dict], cell: int = 160, columns: int = 4) -> Image.Image:
    """Per photo: the localiser's crop with its landmarks, and the normalised texture."""
    n = len(results)
    cols = min(columns, n)
    rows = int(math.ceil(n / cols))
    sheet = Image.new("RGB", (cols * 2 * cell, rows * cell), (255, 255, 255))
    for i, r in enumerate(results):
        crop = r["crop"].convert("RGB")
        k = cell / crop.size[0]
        crop = crop.resize((cell, cell), Image.BILINEAR)
        draw = ImageDraw.Draw(crop)
        for (x, y), a in zip(r["crop_landmarks"], r["available"]):
            if a:
                x, y = (x + 0.5) * k - 0.5, (y + 0.5) * k - 0.5
                draw.ellipse([x - 1.5, y - 1.5, x + 1.5, y + 1.5], fill=(0, 255, 0))
        tex = _to_pil(r["texture"]).convert("RGB").resize((cell, cell), Image.BILINEAR)
        x0, y0 = (i % cols) * 2 * cell, (i // cols) * cell
        sheet.paste(crop, (x0, y0))
        sheet.paste(tex, (x0 + cell, y0))
    return sheet


def average_textures(textures: Sequence[torch.Tensor], masks: Sequence[torch.Tensor]):
    """Mask-weighted mean ``sum m x / sum m`` of textures ``(C, H, W)`` with masks ``(1, H, W)``.

    Returns:
        ``(mean (C, H, W), coverage (1, H, W))``: coverage = how many textures saw each point.
    """
    if not textures:
        raise ValueError("average_textures needs at least one texture")
    num = torch.zeros_like(textures[0], dtype=torch.float64)
    den = torch.zeros_like(masks[0], dtype=torch.float64)
    for x, m in zip(textures, masks):
        if x.shape != textures[0].shape or m.shape != masks[0].shape:
            raise ValueError(f"all textures must be {tuple(textures[0].shape)}, got {tuple(x.shape)}")
        num += (x * m).double()
        den += m.double()
    mean = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return mean.float(), den.float()


def read_normalized(folder) -> tuple:
    """``(textures, masks)`` from a ``mmstn normalize`` output folder."""
    from mmstn_runtime.io import load_image

    textures, masks = [], []
    for name in sorted(os.listdir(folder)):
        if name.endswith("_texture.png"):
            stem = name[: -len("_texture.png")]
            mpath = os.path.join(folder, f"{stem}_mask.png")
            if os.path.isfile(mpath):
                textures.append(load_image(os.path.join(folder, name))[0])
                masks.append((load_image(mpath, "L")[0] > 0.5).float())
    return textures, masks


__all__ += ["read_normalized", "IMAGE_EXTENSIONS"]
