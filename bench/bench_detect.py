"""Face + landmark detection (dlib, mmstn[detect]) on the 300-W common test set, and the
photo -> texture path (`mmstn fit` from detected landmarks) on the four shared photos.

300-W test set (../shared/data/300w/testset: 554 crops, one annotated face each):
- detection rate: a detected box with IoU > 0.3 against the bounding box of the manual
  landmarks (the best-overlapping box is the face's detection);
- NME of the 68 detected points against the manual ones, normalised by the outer-eye-corner
  distance (points 37 and 46), over the detected faces; the manual files are 1-based
  (``read_pts`` subtracts the 1: the runtime's pixels are 0-based); the mean offset
  (dx, dy) of the detected points is printed to show that convention holds;
- time per image (1 intra-op thread): decoding, detection (``detector.run``), landmarks (the
  shape predictor on every detected box), median and mean.

Four photos (../shared/data/faces): detected landmarks against the manual .pts (NME, px), the
fit's landmark error, and with ``--sheet PNG`` a contact sheet per photo: overlay (detected o,
fitted x, projected grid) | texture.

    .venv/bin/python bench/bench_detect.py [--model build/model.h5] [--sheet docs/runtime/detect_fit.png] [--limit N]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mmstn_runtime.fitting.detect import FaceDetector, box_iou, landmark_box  # noqa: E402
from mmstn_runtime.io import read_image, read_pts  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "data"))
PHOTOS = ["image_0010.png", "einstein.jpg", "breakingbad.jpg", "takeo.ppm"]


def nme(points, gt):
    """One face's NME (fraction): landmark_metrics' point errors / outer-eye-corner distance."""
    from mmstn_runtime.learning.landmark_metrics import normalisers, point_errors

    return float(point_errors(points[None], gt[None]).mean() / normalisers(gt[None])["outer_eye"][0])


def bench_300w(detector, root, limit=None):
    from mmstn_runtime.learning.data.readers import list_images

    paths = list_images(root)[:limit]
    found, errors, offsets, t_dec, t_det, t_lm = 0, [], [], [], [], []
    for p in paths:
        gt = read_pts(os.path.splitext(p)[0] + ".pts")
        t0 = time.perf_counter()
        img = np.asarray(read_image(p).image)
        t1 = time.perf_counter()
        boxes = detector.find_boxes(img)
        t2 = time.perf_counter()
        points = [detector.landmarks(img, b) for b, *_ in boxes]
        t3 = time.perf_counter()
        t_dec.append(t1 - t0)
        t_det.append(t2 - t1)
        t_lm.append(t3 - t2)
        if not boxes:
            continue
        ious = [box_iou(b, landmark_box(gt)) for b, *_ in boxes]
        k = int(np.argmax(ious))
        if ious[k] > 0.3:
            found += 1
            errors.append(nme(points[k], gt))
            offsets.append((points[k] - gt).mean(0))
    e = np.array(errors)
    ms = lambda t: f"median {1e3 * statistics.median(t):.1f} ms, mean {1e3 * statistics.mean(t):.1f} ms"  # noqa: E731
    print(f"300-W test set: {len(paths)} faces, detected {found} ({100 * found / len(paths):.1f} %)")
    print(f"  NME (outer eye corners) of the 68 points over the detected faces: mean {100 * e.mean():.2f} %, "
          f"median {100 * np.median(e):.2f} %, p90 {100 * np.percentile(e, 90):.2f} %, "
          f"max {100 * e.max():.2f} %; > 8 %: {(e > 0.08).sum()}")
    print(f"  mean offset detected - manual (0-based): dx {np.mean([o[0] for o in offsets]):+.2f} px, "
          f"dy {np.mean([o[1] for o in offsets]):+.2f} px")
    print(f"  time per image: decode {ms(t_dec)}; detection {ms(t_det)}; landmarks {ms(t_lm)}")


def bench_photos(detector, model_path, sheet):
    from mmstn_runtime.core.model import GeometryImageModel
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.fitting.fit import fit_landmarks
    from mmstn_runtime.io import image_to_tensor

    model = GeometryImageModel.from_file(model_path, dtype=torch.float64)
    stn = MorphableSTN(model, landmark_set="ibug68", visibility="normals")
    rows = []
    for name in PHOTOS:
        path = os.path.join(SHARED, "faces", name)
        gt = read_pts(os.path.splitext(path)[0] + ".pts")  # 0-based (read_pts)
        faces = detector.detect_file(path)
        ious = [box_iou(f.box, landmark_box(gt)) for f in faces]
        face = faces[int(np.argmax(ious))]  # the annotated one (breakingbad has three)
        res = fit_landmarks(model, torch.tensor(face.landmarks[None]), landmark_set="ibug68")
        photo = image_to_tensor(read_image(path).image).double()
        with torch.no_grad():
            out = stn(photo, res.theta)
        d = np.linalg.norm(face.landmarks - gt, axis=1)
        print(f"  {name}: {len(faces)} face(s), IoU {max(ious):.2f}; detected vs manual "
              f"{d.mean():.2f} px, NME {100 * nme(face.landmarks, gt):.2f} %; fit error "
              f"{float(res.mean_error[0]):.2f} px (largest face: {faces.index(face) == 0})")
        rows.append((photo[0], out, face.landmarks, gt, model))
    if sheet:
        write_sheet(sheet, rows)


def write_sheet(path, rows, cell=200):
    """Per photo: face region with detected (green o) and fitted (red x) landmarks | texture."""
    from PIL import Image, ImageDraw

    from mmstn_format.atomic import save_pil
    from mmstn_runtime.learning.data import crop_image

    sheet = Image.new("RGB", (2 * cell * 2, cell * 2), (255, 255, 255))
    for i, (photo, out, det, gt, model) in enumerate(rows):
        img = Image.fromarray((photo.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8))
        lo, hi = det.min(0), det.max(0)
        c, side = (lo + hi) / 2, 1.6 * (hi - lo).max()
        box = (c[0] + 0.5 - side / 2, c[1] + 0.5 - side / 2, side)  # corner coordinates
        crop = crop_image(img, box, cell)
        draw = ImageDraw.Draw(crop)
        k = cell / side
        fitted = out.landmarks[0].numpy()
        use = model.landmarks("ibug68")[1].numpy()
        for (x, y) in det:
            x, y = (x + 0.5 - box[0]) * k - 0.5, (y + 0.5 - box[1]) * k - 0.5
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], outline=(0, 255, 0))
        for (x, y) in fitted[use]:
            x, y = (x + 0.5 - box[0]) * k - 0.5, (y + 0.5 - box[1]) * k - 0.5
            draw.line([x - 2, y - 2, x + 2, y + 2], fill=(255, 0, 0))
            draw.line([x - 2, y + 2, x + 2, y - 2], fill=(255, 0, 0))
        tex = out.texture[0].clamp(0, 1).permute(1, 2, 0).numpy()
        tex = Image.fromarray((tex * 255 + 0.5).astype(np.uint8)).resize((cell, cell), Image.BILINEAR)
        x0, y0 = (i % 2) * 2 * cell, (i // 2) * cell
        sheet.paste(crop, (x0, y0))
        sheet.paste(tex, (x0 + cell, y0))
    save_pil(sheet.quantize(colors=256, method=Image.Quantize.MEDIANCUT), path)  # a small PNG
    print(f"  wrote {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=os.path.join(HERE, "..", "build", "model.h5"))
    ap.add_argument("--sheet", default=None, help="write the four photos' contact sheet here")
    ap.add_argument("--limit", type=int, default=None, help="first N test images only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    detector = FaceDetector()  # upsample 0, min score -0.3, CNN check
    bench_300w(detector, os.path.join(SHARED, "300w", "testset"), args.limit)
    print("Four photos (fit from detected landmarks):")
    bench_photos(detector, args.model, args.sheet)


if __name__ == "__main__":
    main()
