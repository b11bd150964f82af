"""Face profiling (mmstn profile, learning/profile.py) on the real SFM build.

The source faces are synthetic renders of the model itself (``synth.render_one`` at a known
theta, near frontal), so the fit is close to exact and the geometry of every label is known.
"""
from __future__ import annotations

import filecmp
import math
import os

import numpy as np
import pytest
import torch

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.fitting.fit import fit_landmarks
from mmstn_runtime.io import write_pts
from mmstn_runtime.learning.data import open_records
from mmstn_runtime.learning.data.split import image_key
from mmstn_runtime.learning.profile import (ProfileSettings, SourceFace, _ModelArrays, fitted_yaw,
                                            profile_face, radial_warp, outline_radius,
                                            write_profiles)
from mmstn_runtime.learning.synth import SynthSettings, render_one
from mmstn_runtime.learning.synth import _ModelArrays as SynthArrays

GRID = 64  # render grid of these tests (the recipe uses 112)
SIZE = 200  # source image side


@pytest.fixture(scope="module")
def sfm(sfm_build):
    return GeometryImageModel.from_file(str(sfm_build[0]), dtype=torch.float64)


@pytest.fixture(scope="module")
def arrays(sfm):
    A = _ModelArrays(sfm, GRID, GRID, contour=True)
    A.outline_bins = ProfileSettings().outline_bins
    return A


def _source(sfm, seed=0, yaw=12.0):
    """A render of the model (photo texture-free, procedural skin) and its 68 labels."""
    A = SynthArrays(sfm, GRID, GRID, contour=True)
    r = render_one(A, np.random.default_rng(seed), SynthSettings(size=SIZE, max_yaw=0.1),
                   fixed={"yaw": yaw, "pitch": 4.0, "roll": 3.0, "s": 0.6 * SIZE / A.width_mm,
                          "t": np.array([SIZE / 2 - 3.0, SIZE / 2 + 2.0]),
                          "alpha": 0.5 * np.random.default_rng(seed + 7).standard_normal(A.D)})
    points, _ = r.landmarks["ibug68"]
    return r, points


def _fit(sfm, points):
    conf = np.isfinite(points).all(1).astype(np.float64)
    res = fit_landmarks(sfm, torch.from_numpy(np.nan_to_num(points))[None], torch.from_numpy(conf)[None])
    return res.theta[0].numpy()


def test_zero_rotation_gives_back_the_input(sfm, arrays):
    r, points = _source(sfm)
    photo = r.image.astype(np.float64) / 255
    theta = _fit(sfm, points)
    stn = MorphableSTN(arrays.grid_model, landmark_set=None, visibility="normals")
    (view,) = profile_face(arrays, stn, photo, SourceFace("x", 0, points, theta),
                           [(fitted_yaw(theta), 0.0)])
    # pitch and roll are the fitted ones: the view is the source pose
    diff = np.abs(view.image.astype(np.float64) - r.image.astype(np.float64)).mean(-1)
    face = view.visibility.any()  # the render covered something
    assert face
    # the face region: the pixels whose centres (integers, 0-based) lie in the box of the 68
    # labels, where the rendered face replaces the photo (the background outside is only warped)
    ok = np.isfinite(points).all(1)
    lo, hi = np.ceil(points[ok].min(0)).astype(int), np.floor(points[ok].max(0)).astype(int)
    region = diff[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    assert region.size > 100 * 100, region.shape  # the box is 108 x 116 px of the 200 x 200
    # within resampling: the texture is sampled on a 64 x 64 grid and rendered back. Achieved
    # (grey levels, mean over RGB): mean 3.00, 95th percentile 7 on the face region. The rendered
    # face alone shifted by 1 px in x (rasterise at P + (1, 0, 0)) gives 4.70 and 12.7 here, but
    # 1.89 and 7 over the whole image, which the whole-image bounds below would pass
    assert region.mean() < 3.5, region.mean()  # achieved 3.00
    assert np.percentile(region, 95) < 9, np.percentile(region, 95)  # achieved 7
    # the whole image (face and warped background): achieved mean 1.22, 95th percentile 5
    assert diff.mean() < 2.5, diff.mean()
    assert np.percentile(diff, 95) < 10, np.percentile(diff, 95)
    # the inner points carried by the surface come back to the annotations
    inner = np.arange(17, 68)
    ok = np.isfinite(points[inner]).all(1)
    err = np.linalg.norm(view.points[inner][ok] - points[inner][ok], axis=1)
    assert err.max() < 1e-6, err.max()  # achieved 1e-14 px: the same rays back and forth


@pytest.mark.parametrize("yaw", [55.0, -70.0])
def test_labels_fitted_back_return_the_applied_yaw(sfm, arrays, yaw):
    r, points = _source(sfm, seed=1, yaw=8.0 if yaw > 0 else -8.0)
    theta = _fit(sfm, points)
    stn = MorphableSTN(arrays.grid_model, landmark_set=None, visibility="normals")
    (view,) = profile_face(arrays, stn, r.image / 255.0, SourceFace("x", 0, points, theta), [(yaw, 0.0)])
    assert abs(view.pose_deg[0] - yaw) < 1e-9
    avail = sfm.landmarks("ibug68", "3d")[1].numpy()
    for jaw, pts in (("contour", view.points), ("3d", view.points_3d)):
        conf = (avail & np.isfinite(pts).all(1)).astype(np.float64)
        res = fit_landmarks(sfm, torch.from_numpy(np.nan_to_num(pts))[None],
                            torch.from_numpy(conf)[None], jaw=jaw)
        got = fitted_yaw(res.theta[0].numpy())
        # achieved: within 0.18 deg (the labels are the model's own at the new pose, the inner
        # points carried from the synthetic annotations); the bound is the 1 deg
        assert abs(got - yaw) < 1.0, (jaw, got, yaw)


def test_jaw_labels_are_the_model_at_the_new_theta(sfm, arrays):
    """3D convention: the jaw point is the projected frontal-node vertex; contour convention:
    the marching contour's node, on the silhouette of the projected face."""
    from mmstn_runtime.learning.synth import euler_matrix, project_mesh
    from tests.runtime.test_contour import _outline_depth

    r, points = _source(sfm, seed=2)
    theta = _fit(sfm, points)
    stn = MorphableSTN(arrays.grid_model, landmark_set=None, visibility="normals")
    views = profile_face(arrays, stn, r.image / 255.0, SourceFace("x", 0, points, theta),
                         [(60.0, 5.0), (35.0, 0.0)])
    img = torch.zeros(1, 1, SIZE, SIZE, dtype=torch.float64)
    jaw = sfm.contour("ibug68").point.numpy()
    for view in views:
        th = torch.from_numpy(view.theta)[None]
        for conv, pts in (("3d", view.points_3d), ("contour", view.points)):
            lms = MorphableSTN(arrays.grid_model, jaw=conv)(img, th).landmarks[0].numpy()
            np.testing.assert_allclose(pts[jaw], lms[jaw], atol=1e-6)
    assert np.abs(views[0].points_3d[jaw] - views[0].points[jaw]).max() > 10  # 60 deg: they differ
    # at 35 deg (the range where nothing in front hides the jaw, docs/runtime.md "Jaw
    # contour") every contour point lies on the outline of the projected grid, within a cell
    view = views[1]
    s = math.exp(view.theta[5])
    X = (arrays.mean + np.tensordot(view.theta[6:], arrays.basis, axes=1)).reshape(-1, 3)
    _, P = project_mesh(X, euler_matrix(*np.radians(view.pose_deg)), s, view.theta[3:5])
    cell = s * arrays.width_mm / (GRID - 1)
    depth = _outline_depth(P[:, :2], arrays.faces, view.points[jaw], canvas=SIZE)
    # achieved: max 0.56 px against a 1.87 px cell; the 3D points lie up to 16 px inside
    assert depth.max() <= cell + 0.5, (depth, cell)
    depth3 = _outline_depth(P[:, :2], arrays.faces, view.points_3d[jaw], canvas=SIZE)
    assert depth3.max() > 3 * cell, depth3


def test_radial_warp_is_the_identity_for_equal_outlines_and_moves_the_outline():
    rng = np.random.default_rng(0)
    photo = rng.uniform(0, 1, (60, 80, 3))
    r = np.full(36, 15.0)
    same = radial_warp(photo, (40.0, 30.0), r, r)
    np.testing.assert_allclose(same, photo, atol=1e-9)
    pts = np.array([[40.0 + 15 * math.cos(a), 30.0 + 15 * math.sin(a)] for a in np.linspace(0, 6.2, 50)])
    assert np.allclose(outline_radius(pts, (40.0, 30.0), 36), 15.0, atol=0.5)
    # the outline 15 -> 10 px: the source pixel at radius 15 is found at radius 10
    dot = np.zeros((60, 80, 1))
    dot[30, 55] = 1.0  # radius 15 to the right of the centre
    moved = radial_warp(dot, (40.0, 30.0), r, np.full(36, 10.0))
    row, col = np.unravel_index(np.argmax(moved[..., 0]), moved.shape[:2])
    assert (row, col) == (30, 50)


def _ibug_folder(tmp_path, sfm, n=2):
    from PIL import Image

    root = tmp_path / "src"
    root.mkdir()
    for i in range(n):
        r, points = _source(sfm, seed=10 + i, yaw=(-1) ** i * 10.0)
        Image.fromarray(r.image).save(root / f"face{i}.png")
        write_pts(root / f"face{i}.pts", np.nan_to_num(points, nan=float(SIZE) / 2))
    return root


def _files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_folder_round_trips_and_is_deterministic(tmp_path, sfm):
    src = _ibug_folder(tmp_path, sfm)
    _, recs = open_records(src)
    st = ProfileSettings(views=2, render_size=GRID)
    for name, seed, workers in (("a", 3, 1), ("b", 3, 2), ("c", 4, 1)):
        info = write_profiles(sfm, recs, tmp_path / name, seed=seed, settings=st, progress=False,
                              workers=workers)
        assert info["views"] == 4
    files = _files(tmp_path / "a")
    assert files == _files(tmp_path / "b") and "labels.h5" in files and "contact_sheet.png" in files
    assert len([f for f in files if f.startswith("images")]) == 4
    for f in files:  # the same seed: the same bytes, one process or two
        assert filecmp.cmp(tmp_path / "a" / f, tmp_path / "b" / f, shallow=False), f
    assert not filecmp.cmp(tmp_path / "a/images/000000.jpg", tmp_path / "c/images/000000.jpg", shallow=False)
    # the reader: both conventions, theta, the source photo as the split key, the crop rect
    kind, prof = open_records(tmp_path / "a")
    _, prof3 = open_records(tmp_path / "a", jaw="3d")
    assert kind == "synthetic" and len(prof) == 4
    import h5py
    with h5py.File(tmp_path / "a/labels.h5", "r") as f:
        np.testing.assert_allclose(np.stack([r.landmarks for r in prof]), f["landmarks/ibug68/points"][()])
        np.testing.assert_allclose(np.stack([r.landmarks for r in prof3]), f["landmarks/ibug68/points_3d"][()])
        np.testing.assert_allclose(np.stack([r.extra["theta"] for r in prof]), f["theta"][()])
    from mmstn_runtime.io import read_pts
    np.testing.assert_allclose(read_pts(tmp_path / "a/pts/3d/000001.pts"), prof3[1].landmarks, atol=1e-5)
    assert [image_key(r) for r in prof] == [image_key(recs[0])] * 2 + [image_key(recs[1])] * 2
    # the stored rect crops exactly as the landmark box of one of the view's two conventions
    from mmstn_runtime.learning.data.dataset import crop_box
    for r, r3 in zip(prof, prof3):
        by_rect = np.array(crop_box(r, (SIZE, SIZE), "rect", 1.4))
        by_points = [np.array(crop_box(q, (SIZE, SIZE), "landmarks", 1.4)) for q in (r, r3)]
        assert min(np.abs(by_rect - b).max() for b in by_points) < 1e-9, (by_rect, by_points)


def test_profiled_faces_never_reach_validation(tmp_path, sfm):
    from mmstn_runtime.learning.builders import make_datasets
    from mmstn_runtime.learning.config import merge_config

    src = _ibug_folder(tmp_path, sfm, n=4)
    _, recs = open_records(src)
    write_profiles(sfm, recs, tmp_path / "lp", settings=ProfileSettings(views=2, render_size=GRID),
                   progress=False)
    cfg = merge_config({"model": {"path": "unused"}, "data": {"val_fraction": 0.5, "input_size": 32}})
    train, val = make_datasets(cfg, [str(src), str(tmp_path / "lp")])
    val_keys = {image_key(r) for r in val.records}
    assert len(val.records) == 2 and all("source" not in r.extra for r in val.records)
    assert len(train.records) == 2 + 4  # two photos and the 2 x 2 views of those two only
    assert all(image_key(r) not in val_keys for r in train.records)


def test_fill_texture_takes_the_mirror_texel_then_the_nearest():
    from mmstn_runtime.learning.profile import fill_texture

    rng = np.random.default_rng(1)
    tex = rng.uniform(0, 1, (5, 6, 3))
    known = np.zeros((5, 6), bool)
    known[:, :2] = True  # the subject's right two columns seen; col 5 mirrors col 0, 4 mirrors 1
    known[0, 0] = False  # its mirror (0, 5) is unknown too: the nearest seen texel fills both
    out = fill_texture(tex, known, np.ones((5, 6), bool))
    np.testing.assert_array_equal(out[known], tex[known])
    np.testing.assert_array_equal(out[1:, 5], tex[1:, 0])
    np.testing.assert_array_equal(out[:, 4], tex[:, 1])
    # nearest seen texel, one step away (a tie: below or to the right)
    assert any(np.array_equal(out[0, 0], tex[r, c]) for r, c in ((1, 0), (0, 1)))
    np.testing.assert_array_equal(out[1:, 2], tex[1:, 1])  # the middle: nearest seen, not mirrored


def test_real_repeat_lists_each_real_training_face_k_times(tmp_path, sfm):
    """data.real_repeat: the real faces k times, the profiled views once; validation untouched;
    the decoded photo is cached once per path (the k copies share it)."""
    from mmstn_runtime.learning.builders import make_datasets
    from mmstn_runtime.learning.config import merge_config

    src = _ibug_folder(tmp_path, sfm, n=4)
    _, recs = open_records(src)
    write_profiles(sfm, recs, tmp_path / "lp", settings=ProfileSettings(views=2, render_size=GRID),
                   progress=False)
    cfg = merge_config({"model": {"path": "unused"}, "augment": {"enabled": True},
                        "data": {"val_fraction": 0.5, "input_size": 32, "real_repeat": 3,
                                 "cache": True}})
    train, val = make_datasets(cfg, [str(src), str(tmp_path / "lp")])
    real = [r for r in train.records if "source" not in r.extra]
    assert len(val.records) == 2 and len(real) == 2 * 3  # 2 real photos x 3; val: once each
    assert len(train.records) - len(real) == 4  # the 2 x 2 views, once
    assert len({id(r) for r in real}) == 2
    for i in range(len(train)):
        train[i]
    assert len(train._cache) == 2 + 4  # one decoded photo per path
