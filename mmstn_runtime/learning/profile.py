"""Face profiling: large-pose training faces made from annotated near-frontal ones.

The recipe of 300W-LP (Zhu et al., "Face Alignment Across Large Poses: A 3D Solution", CVPR
2016, section 5), built from the runtime's own parts: ``fitting.fit_landmarks`` fits the model
(identity, expression, pose, jaw contour) to a face's 68 points; ``core.MorphableSTN`` samples
the photo's texture on the model grid at the fitted theta (front-facing texels whose ray
meets nothing in front of them); the head is
turned out of plane to a new yaw (and pitch) about the model origin and rendered with the ray
caster of :mod:`mmstn_runtime.learning.synth` (first hit per pixel centre, barycentric colours).

Per source face and view:
- **texture**: the STN's texture at the fitted theta; texels it could not see (hidden, or
  outside the photo) take the colour of their mirror texel (row, W - 1 - col) where that one is
  seen, else of the nearest seen texel (so the new view's revealed cheek is the other cheek);
- **pose**: ``R = euler_matrix(yaw', pitch + dp, roll)`` with the fitted pitch and roll (Euler
  angles of :func:`~mmstn_runtime.learning.synth.matrix_to_euler`), ``|yaw'|`` drawn from the
  view's bin of ``ProfileSettings.yaw_bins`` with a random sign, ``dp ~ U(±max_pitch_change)``;
  s, t and alpha stay the fitted ones, so ``theta' = (r', t, log s, alpha)`` is exact for the
  rendered face;
- **background**: the photo outside the face is warped radially about the model origin's
  image point t, so that the projected face's outline at the fitted pose (its radius per angle)
  moves to the outline at the new pose while the image border stays fixed (radius r ->
  ``r_new + (r - r_old) (B - r_new) / (B - r_old)`` outside, ``r r_new / r_old`` inside,
  B = the border's distance): no hole and no seam marks where the face was;
- **labels** (0-based image px): the points away from the jaw (iBUG 9, 18-68) are the
  annotations carried by the surface: the ray through each annotated point at the fitted pose
  gives its surface point (barycentric, model frame), projected at the new pose, hidden or not
  (an annotation off the surface, whose ray misses: the model's own point where it defines one,
  else NaN, which the reader gives confidence 0);
  the 16 jaw points are the model's, in both conventions (``points``: the marching contour on
  the grid, the visible silhouette, as 300-W annotates; ``points_3d``: the frontal contour's
  fixed nodes, as AFLW2000-3D annotates); theta' as above; the grid's vertex visibility.

Output folder (``write_profiles``): ``images/NNNNNN.jpg`` (the source's size), ``pts/contour/``
and ``pts/3d/NNNNNN.pts`` (1-based files, :func:`~mmstn_runtime.io.write_pts`), ``labels.h5``
(``images``, ``theta``, ``pose_deg``, ``visibility``, ``landmarks/ibug68/{points, points_3d,
visible, available}``, ``source`` (the source image, relative to the folder), ``source_face``
(its face number in a multi-face photo, 0 = none), ``rect (N, 4)`` (the crop rectangle: the box
of one convention's points, drawn per view), ``delta_yaw_deg``), ``contact_sheet.png``. Read by
``open_records`` as a synthetic folder; the same seed gives the same bytes.
"""
from __future__ import annotations

import json
import math
import os
from typing import List, NamedTuple, Sequence

import numpy as np
import torch

from mmstn_runtime.core.contour import select_nodes
from mmstn_runtime.core.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.synth import (VIS_DEPTH_MM, _bilinear, _ModelArrays, _vertex_normals, cast_rays,
                                          euler_matrix, matrix_to_euler, project_mesh, rasterise,
                                          ray_unoccluded)

__all__ = ["ProfileSettings", "ProfiledView", "SourceFace", "fill_texture", "outline_radius",
           "radial_warp", "profile_face", "draw_views", "write_profiles", "PROFILE_FORMAT", "fitted_yaw"]

PROFILE_FORMAT = "mmstn-profiled"
#: a fitted face within this yaw of frontal (degrees) is turned to either side
FRONTAL_DEG = 5.0
JAW_SET = "ibug68"


class ProfileSettings(NamedTuple):
    views: int = 4  # new views per source face
    # |yaw| of view j is drawn from bin j % len(yaw_bins), degrees
    yaw_bins: tuple = ((15.0, 40.0), (40.0, 65.0), (65.0, 90.0), (15.0, 90.0))
    max_pitch_change: float = 10.0  # degrees
    render_size: int = 112  # grid side of the rendered mesh (the training grid of configs/300w.toml)
    outline_bins: int = 120  # angle bins of the face outline
    quality: int = 95  # JPEG


class SourceFace(NamedTuple):
    path: str  # the image
    face: int  # face number in a multi-face photo (0 = the only one)
    landmarks: np.ndarray  # (68, 2) 0-based px
    theta: np.ndarray  # (6 + D,) the fit


class ProfiledView(NamedTuple):
    image: np.ndarray  # (H, W, 3) uint8
    theta: np.ndarray  # (6 + D,)
    pose_deg: np.ndarray  # (3,) yaw, pitch, roll
    points: np.ndarray  # (68, 2) px, jaw on the silhouette
    points_3d: np.ndarray  # (68, 2) px, jaw at the fixed frontal nodes
    visible: np.ndarray  # (68,) bool (points: ray test at the new pose)
    visibility: np.ndarray  # (Hg, Wg) bool, grid vertices seen at the new pose
    delta_yaw: float


def fill_texture(texture: np.ndarray, known: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Complete ``texture (H, W, C)`` where ``known (H, W)`` is False: from the mirror texel
    ``(row, W - 1 - col)`` where that one is known, else from the nearest known texel (on
    ``valid``); unchanged where known."""
    from scipy import ndimage

    out = texture.copy()
    mirror = ~known & known[:, ::-1]
    out[mirror] = texture[:, ::-1][mirror]
    have = known | mirror
    if have.any() and not have[valid].all():
        _, (ri, ci) = ndimage.distance_transform_edt(~have, return_indices=True)
        rest = ~have
        out[rest] = out[ri[rest], ci[rest]]
    return out


def outline_radius(points: np.ndarray, centre, bins: int) -> np.ndarray:
    """The outline of a point cloud ``(N, 2)`` seen from ``centre``: its largest radius in each
    of ``bins`` equal angle bins (bin k covers [2 pi k / bins, 2 pi (k + 1) / bins)), empty bins
    interpolated around the circle, then the max over each bin and its two neighbours."""
    d = points - np.asarray(centre, np.float64)
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    k = np.minimum((ang / (2 * np.pi) * bins).astype(int), bins - 1)
    r = np.full(bins, -1.0)
    np.maximum.at(r, k, np.hypot(d[:, 0], d[:, 1]))
    have = r >= 0
    if not have.any():
        return np.zeros(bins)
    idx = np.arange(bins)
    if not have.all():
        r = np.interp(idx, idx[have], r[have], period=bins)
    return np.maximum(r, np.maximum(np.roll(r, 1), np.roll(r, -1)))


def _at_angles(radius: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Piecewise-linear, periodic interpolation of per-bin radii (at the bin centres)."""
    bins = len(radius)
    x = ang / (2 * np.pi) * bins - 0.5
    return np.interp(x, np.arange(bins), radius, period=bins)


def radial_warp(photo: np.ndarray, centre, r_old: np.ndarray, r_new: np.ndarray) -> np.ndarray:
    """``photo (H, W, C)`` float warped so that the outline ``r_old`` (radius per angle bin
    about ``centre``, :func:`outline_radius`) lands on ``r_new`` and the border stays: for an
    output pixel at radius r and angle a, the source radius is ``r r_old / r_new`` inside the
    new outline and ``r_old + (r - r_new) (B - r_old) / (B - r_new)`` outside (B: the distance
    to the image border along a; the identity where the outline reaches the border)."""
    from scipy import ndimage

    H, W = photo.shape[:2]
    cx, cy = float(centre[0]), float(centre[1])
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = xx - cx, yy - cy
    r = np.hypot(dx, dy)
    ang = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    ro, rn = _at_angles(r_old, ang), _at_angles(r_new, ang)
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-9, (W - 1 + 0.5 - cx) / c, np.where(c < -1e-9, (-0.5 - cx) / c, np.inf))
        ty = np.where(s > 1e-9, (H - 1 + 0.5 - cy) / s, np.where(s < -1e-9, (-0.5 - cy) / s, np.inf))
    B = np.minimum(tx, ty)
    inside = r <= rn
    rs = np.where(inside, r * ro / np.maximum(rn, 1e-9), r)
    room = (B > rn + 1.0) & (B > ro + 1.0)
    outside = ~inside & room
    rs = np.where(outside, ro + (r - rn) * (B - ro) / np.where(room, B - rn, 1.0), rs)
    sx, sy = cx + rs * c, cy + rs * s
    return np.stack([ndimage.map_coordinates(photo[..., ch], [sy, sx], order=1, mode="nearest")
                     for ch in range(photo.shape[2])], -1)


def _carried_points(mesh_old, X: np.ndarray, faces: np.ndarray, points: np.ndarray, R, s, t):
    """Surface points under ``points (K, 2)`` on ``mesh_old`` (first hit), moved to the pose
    ``(R, s, t)``: ``((K, 3) image px + depth, hit (K,) bool)``; NaN where a ray misses."""
    import trimesh

    out = np.full((len(points), 3), np.nan)
    loc, ray, tri = cast_rays(mesh_old, np.asarray(points, np.float64))
    if len(ray):
        bary = trimesh.triangles.points_to_barycentric(mesh_old.triangles[tri], loc)
        Xk = (bary[..., None] * X.reshape(-1, 3)[faces[tri]]).sum(1)  # (M, 3) model frame
        _, Pk = project_mesh(Xk, R, s, t)
        out[ray] = Pk
    return out, np.isfinite(out).all(1)


def profile_face(A: _ModelArrays, stn: MorphableSTN, photo: np.ndarray, source: SourceFace,
                 targets: Sequence[tuple]) -> List[ProfiledView]:
    """The new views of one face.

    Args:
        A: the model arrays on the render grid (``_ModelArrays(model, Hg, Hg)``).
        stn: ``MorphableSTN(A.grid_model, visibility="normals")`` (samples the texture; the
            ray test adds self-occlusion).
        photo: ``(H, W, 3)`` float in [0, 1], the source image.
        source: the face (its 0-based landmarks and fitted theta on this model).
        targets: ``[(yaw_deg, pitch_change_deg), ...]``, one per view; yaw is absolute.
    """
    H, W = photo.shape[:2]
    th = torch.as_tensor(source.theta, dtype=torch.float64)[None]
    alpha = source.theta[6:]
    R_fit = axis_angle_to_matrix(th[:, :3])[0].numpy()
    s, t = math.exp(float(source.theta[5])), np.asarray(source.theta[3:5], np.float64)
    yaw0, pitch0, roll0 = (math.degrees(float(a)) for a in matrix_to_euler(torch.from_numpy(R_fit)))
    X = (A.mean + np.tensordot(alpha, A.basis, axes=1)).reshape(-1, 3)  # render grid, mm
    keep = A.valid.reshape(-1)
    _, P_fit = project_mesh(X, R_fit, s, t)
    # --- the texture the STN samples at the fit, completed by symmetry
    import trimesh
    mesh_fit = trimesh.Trimesh(P_fit, A.faces, process=False, validate=False)
    img_t = torch.from_numpy(np.ascontiguousarray(photo.transpose(2, 0, 1)))[None].to(A.dtype)
    with torch.no_grad():
        out = stn(img_t, th.to(A.dtype))  # normals visibility, inside the photo
    tex = out.texture[0].permute(1, 2, 0).double().numpy()  # (Hg, Wg, 3)
    # seen: front-facing (the STN's mask) and first along its ray (self-occlusion: the nose)
    slack = VIS_DEPTH_MM * s  # the ray test's depth slack at this scale
    unoccluded = ray_unoccluded(mesh_fit, P_fit, slack).reshape(A.H, A.W)
    known = (out.mask[0, 0].numpy() > 0) & unoccluded
    colour = np.clip(fill_texture(tex, known, A.valid), 0, 1).reshape(-1, 3)
    r_old = outline_radius(P_fit[keep, :2], t, A.outline_bins)
    curves, stacked = A.contours[JAW_SET]
    jaw = curves.point.numpy()
    carried = np.setdiff1d(np.arange(len(source.landmarks)), jaw)  # iBUG 9, 18-68
    carried = carried[np.isfinite(source.landmarks[carried]).all(1)]
    uv, defined = A.sets[JAW_SET]
    frontal = curves.frontal.numpy()
    views = []
    for yaw_t, dpitch in targets:
        pitch_t = float(np.clip(pitch0 + dpitch, -60.0, 60.0))
        R = euler_matrix(*np.radians([yaw_t, pitch_t, roll0]))
        Y, P = project_mesh(X, R, s, t)
        lo, hi = P[keep, :2].min(0), P[keep, :2].max(0)
        mesh, face_img, hit = rasterise(P, A.faces, colour, H, W, (lo[0], lo[1], hi[0], hi[1]))
        r_new = outline_radius(P[keep, :2], t, A.outline_bins)
        background = radial_warp(photo, t, r_old, r_new)
        image = np.where(hit[..., None], face_img, background)
        image = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
        theta = np.concatenate([matrix_to_axis_angle(torch.from_numpy(R)[None])[0].numpy(), t,
                                [math.log(s)], alpha])
        normals = _vertex_normals(Y, A.faces)
        # labels: the annotations carried by the surface, the jaw from the model
        Pc, ok = _carried_points(mesh_fit, X, A.faces, source.landmarks[carried], R, s, t)
        points = np.full((len(source.landmarks), 2), np.nan)
        visible = np.zeros(len(source.landmarks), bool)
        points[carried[ok]] = Pc[ok, :2]
        visible[carried[ok]] = ray_unoccluded(mesh, Pc[ok], slack)
        # an annotation off the model's surface (its ray missed): the model's own point
        miss = carried[~ok]
        miss = miss[defined[miss]]
        if len(miss):
            Pm = _bilinear(P.reshape(A.H, A.W, 3), uv[miss])
            points[miss] = Pm[:, :2]
            visible[miss] = ray_unoccluded(mesh, Pm, slack)
        theta_t = torch.from_numpy(theta)[None]
        nodes = select_nodes(theta_t, stacked, curves)[0].numpy()
        points_3d = points.copy()
        points[jaw] = P[nodes, :2]
        visible[jaw] = (normals[nodes, 2] > 0) & ray_unoccluded(mesh, P[nodes], slack)
        points_3d[jaw] = P[frontal, :2]
        vis = (normals[:, 2] > 0) & ray_unoccluded(mesh, P, slack) & keep
        views.append(ProfiledView(image, theta, np.array([yaw_t, pitch_t, roll0]), points,
                                  points_3d, visible, vis.reshape(A.H, A.W), float(yaw_t - yaw0)))
    return views


def _targets(rng, settings: ProfileSettings, yaw0: float) -> List[tuple]:
    """``[(yaw, pitch change), ...]`` degrees: |yaw| drawn from the view's bin, on the side the
    face already turns to (as 3DDFA: the seen half stays seen; a face within ``FRONTAL_DEG`` of
    frontal takes a random side); mirrored faces come from the training batches' flips. A face
    already turned beyond the bin's upper end keeps its |yaw| (that view only changes pitch)."""
    out = []
    for j in range(settings.views):
        lo, hi = settings.yaw_bins[j % len(settings.yaw_bins)]
        magnitude, side = rng.uniform(lo, hi), rng.uniform()
        sign = math.copysign(1.0, yaw0) if abs(yaw0) > FRONTAL_DEG else (1.0 if side < 0.5 else -1.0)
        out.append((sign * (abs(yaw0) if abs(yaw0) > hi else magnitude),
                    rng.uniform(-settings.max_pitch_change, settings.max_pitch_change)))
    return out


def fitted_yaw(theta: np.ndarray) -> float:
    """Yaw (degrees, :func:`~mmstn_runtime.learning.synth.matrix_to_euler`) of a theta."""
    R = axis_angle_to_matrix(torch.as_tensor(theta[:3], dtype=torch.float64)[None])[0]
    return math.degrees(float(matrix_to_euler(R)[0]))


def _box_rect(points: np.ndarray) -> np.ndarray:
    """The crop rectangle (x, y, w, h), corner coordinates, of the points' box: the crop of
    ``crop="rect"`` equals that of ``crop="landmarks"`` on these points."""
    p = points[np.isfinite(points).all(1)]
    lo, hi = p.min(0), p.max(0)
    return np.array([lo[0] + 0.5, lo[1] + 0.5, hi[0] - lo[0], hi[1] - lo[1]]) \
        if len(p) else np.full(4, np.nan)


def draw_views(rows: Sequence[Sequence[tuple]], cell: int = 160, margin: float = 1.8):
    """A contact sheet: one row per source face, its source then its views, each with the
    points drawn (green: contour convention, red: the 3D jaw where it differs) and its yaw.
    Every cell of a row shows the same square of the image: ``margin`` times the source
    points' box, about their centre (black outside the image)."""
    from PIL import Image, ImageDraw

    ncol = max(len(r) for r in rows)
    sheet = Image.new("RGB", (ncol * cell, len(rows) * cell), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for i, row in enumerate(rows):
        src = row[0][1][np.isfinite(row[0][1]).all(1)]
        lo, hi = src.min(0), src.max(0)
        side = margin * float((hi - lo).max())
        cx, cy = (lo + hi) / 2 + 0.5  # corner coordinates
        box = (cx - side / 2, cy - side / 2)
        k = cell / side
        for j, (image, points, points_3d, label) in enumerate(row):
            im = Image.fromarray(image).transform(
                (cell, cell), Image.AFFINE, (1 / k, 0, box[0], 0, 1 / k, box[1]), Image.BILINEAR)
            x0, y0 = j * cell, i * cell
            sheet.paste(im, (x0, y0))
            for pts, fill in ((points_3d, (255, 64, 64)), (points, (64, 255, 64))):
                if pts is None:
                    continue
                for x, y in pts[np.isfinite(pts).all(1)]:
                    u, v = x0 + (x + 0.5 - box[0]) * k - 0.5, y0 + (y + 0.5 - box[1]) * k - 0.5
                    draw.ellipse([u - 1.2, v - 1.2, u + 1.2, v + 1.2], fill=fill)
            draw.text((x0 + 3, y0 + 2), label, fill=(255, 255, 0))
    return sheet


_WORKER = {}


def _worker_init(model, out_dir, seed, settings, records, thetas, sheet_faces=0):
    """Per process: the model on the render grid and the STN (built once)."""
    torch.set_num_threads(1)
    A = _ModelArrays(model, settings.render_size, settings.render_size, contour=True)
    A.outline_bins = settings.outline_bins
    _WORKER.update(A=A, stn=MorphableSTN(A.grid_model, landmark_set=None, visibility="normals"),
                   out_dir=out_dir, seed=seed, settings=settings, records=records, thetas=thetas,
                   sheet_faces=sheet_faces)


def _profile_record(i: int) -> dict:
    """Face i's views, written as images and .pts; returns their labels (view k of face i is
    image ``i * views + k``, whatever process made it)."""
    from PIL import Image

    from mmstn_format.atomic import save_pil
    from mmstn_runtime.io import read_image, write_pts

    w = _WORKER
    settings, rec, out_dir = w["settings"], w["records"][i], w["out_dir"]
    rng = np.random.default_rng([w["seed"], i])
    photo = np.asarray(read_image(rec.path).image.convert("RGB"), np.float64) / 255.0
    source = SourceFace(rec.path, int(rec.extra.get("face", 0)), rec.landmarks, w["thetas"][i])
    views = profile_face(w["A"], w["stn"], photo, source, _targets(rng, settings, fitted_yaw(source.theta)))
    out = {"names": [], "rects": [], "views": [], "source": rec.path, "source_face": source.face}
    for k, v in enumerate(views):
        name = f"{i * settings.views + k:06d}"
        save_pil(Image.fromarray(v.image), os.path.join(out_dir, "images", name + ".jpg"),
                 quality=settings.quality)
        write_pts(os.path.join(out_dir, "pts/contour", name + ".pts"), v.points)
        write_pts(os.path.join(out_dir, "pts/3d", name + ".pts"), v.points_3d)
        out["names"].append(name + ".jpg")
        out["rects"].append(_box_rect(v.points_3d if rng.uniform() < 0.5 else v.points))
        out["views"].append(v._replace(image=v.image if i < w.get("sheet_faces", 0) else None))
    if i < w.get("sheet_faces", 0):
        out["photo"] = (photo * 255 + 0.5).astype(np.uint8)
    return out


def write_profiles(model, records, out_dir, seed: int = 0,
                   settings: ProfileSettings = ProfileSettings(), progress: bool = True,
                   sheet_faces: int = 6, workers: int = 1) -> dict:
    """Fit, profile and write every record (iBUG-68, 0-based landmarks) into ``out_dir``.

    Face i's views draw from ``numpy.random.default_rng([seed, i])`` and are images
    ``i * views + k``, so the output does not depend on ``workers`` (processes). Images and
    .pts go to ``images/`` and ``pts/`` as they are made; ``labels.h5`` and the contact sheet
    are written last, each through a temporary file and a rename.

    Returns:
        a summary dict (counts, seconds, fit error).
    """
    import time

    records = [r for r in records if r.scheme == JAW_SET and r.confidence is not None
               and r.confidence.sum() >= 4]
    if not records:
        raise ValueError("profile: no faces with iBUG-68 landmarks")
    if model.contour(JAW_SET) is None:
        raise ValueError("profile: the model has no jaw contour curves (build it with mmstn-assets)")
    out_dir = os.fspath(out_dir)
    for sub in ("images", "pts/contour", "pts/3d"):
        os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
    t0 = time.perf_counter()
    thetas, errors = _fit_records(model, records, progress)
    results = _profile_records((model, out_dir, seed, settings, records, thetas, sheet_faces),
                               len(records), workers, progress)
    seconds = time.perf_counter() - t0
    n = _write_labels(out_dir, results, errors, model, seed, settings)
    _write_contact_sheet(out_dir, results, records, sheet_faces)
    return {"faces": len(records), "views": n, "seconds": seconds,
            "per_view_ms": 1000 * seconds / max(n, 1),
            "fit_error_px_median": float(np.median(errors)), "seed": seed}


def _fit_records(model, records, progress: bool):
    """The fits, batched (0-based points, the jaw on its contour): ``(theta (N, P), mean
    error (N,) px)``."""
    from tqdm import tqdm

    from mmstn_runtime.fitting.fit import fit_landmarks

    lms = np.stack([np.where(r.confidence[:, None] > 0, r.landmarks, 0.0) for r in records])
    conf = np.stack([r.confidence for r in records]).astype(np.float64)
    thetas, errors = [], []
    for a in tqdm(range(0, len(records), 64), desc="fit", unit="batch", disable=not progress):
        res = fit_landmarks(model, torch.from_numpy(lms[a:a + 64]), torch.from_numpy(conf[a:a + 64]))
        thetas.append(res.theta.double().numpy())
        errors.append(res.mean_error.double().numpy())
    return np.concatenate(thetas), np.concatenate(errors)


def _profile_records(init, n: int, workers: int, progress: bool) -> list:
    """Every face's views (:func:`_profile_record`), in ``workers`` forked processes or here."""
    import multiprocessing

    from tqdm import tqdm

    bar = dict(total=n, desc="profile", unit="face", disable=not progress)
    if workers > 1:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(workers, _worker_init, init) as pool:
            results = list(tqdm(pool.imap(_profile_record, range(n), chunksize=2), **bar))
    else:
        threads = torch.get_num_threads()
        try:
            _worker_init(*init)
            results = list(tqdm(map(_profile_record, range(n)), **bar))
        finally:
            torch.set_num_threads(threads)
    _WORKER.clear()
    return results


def _write_labels(out_dir: str, results: list, errors, model, seed: int, settings) -> int:
    """labels.h5 (through a temporary file and a rename); returns the number of views."""
    import h5py

    views = [v for r in results for v in r["views"]]
    H, W = views[0].visibility.shape
    src = [os.path.relpath(os.path.abspath(r["source"]), os.path.abspath(out_dir))
           for r in results for _ in r["views"]]
    tmp = os.path.join(out_dir, "labels.h5.tmp")
    with h5py.File(tmp, "w", track_order=False) as f:
        kw = dict(track_times=False)
        f.create_dataset("images", data=np.array([nm for r in results for nm in r["names"]],
                                                  dtype=h5py.string_dtype()), **kw)
        f.create_dataset("theta", data=np.stack([v.theta for v in views]), **kw)
        f.create_dataset("pose_deg", data=np.stack([v.pose_deg for v in views]), **kw)
        f.create_dataset("visibility", data=np.stack([v.visibility for v in views]).astype(np.uint8),
                         compression="gzip", chunks=(1, H, W), **kw)
        g = f.create_group(f"landmarks/{JAW_SET}")
        g.create_dataset("points", data=np.stack([v.points for v in views]), **kw)
        g.create_dataset("points_3d", data=np.stack([v.points_3d for v in views]), **kw)
        g.create_dataset("visible", data=np.stack([v.visible for v in views]).astype(np.uint8), **kw)
        g.create_dataset("available", data=np.ones(views[0].points.shape[0], np.uint8), **kw)
        f.create_dataset("source", data=np.array(src, dtype=h5py.string_dtype()), **kw)
        f.create_dataset("source_face", data=np.array([r["source_face"] for r in results
                                                       for _ in r["views"]], np.int32), **kw)
        f.create_dataset("rect", data=np.stack([x for r in results for x in r["rects"]]), **kw)
        f.create_dataset("delta_yaw_deg", data=np.array([v.delta_yaw for v in views]), **kw)
        f.create_dataset("fit_error_px", data=errors, **kw)
        f.attrs["format"] = PROFILE_FORMAT
        f.attrs["seed"] = seed
        f.attrs["vis_size"] = H
        f.attrs["render_size"] = H
        f.attrs["model"] = os.path.basename(getattr(model, "path", "") or "")
        f.attrs["settings"] = json.dumps(settings._asdict())
        f.attrs["euler"] = "R = Rz(roll) Rx(pitch) Ry(yaw); pose_deg = yaw, pitch, roll"
        f.attrs["jaw"] = "points: contour (visible silhouette); points_3d: 3d (frontal nodes)"
    os.replace(tmp, os.path.join(out_dir, "labels.h5"))
    return len(views)


def _write_contact_sheet(out_dir: str, results: list, records, sheet_faces: int) -> None:
    """contact_sheet.png: the first ``sheet_faces`` photos with their views (when drawn)."""
    from mmstn_format.atomic import save_pil

    rows = []
    for r, rec in zip(results[:sheet_faces], records):
        if "photo" in r:
            rows.append([(r["photo"], rec.landmarks, None, "source")]
                        + [(v.image, v.points, v.points_3d, f"yaw {v.pose_deg[0]:+.0f}") for v in r["views"]])
    if rows:
        save_pil(draw_views(rows), os.path.join(out_dir, "contact_sheet.png"))
