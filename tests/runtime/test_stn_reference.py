"""The STN's fast path (projection rows built once, theta-independent columns gathered once,
issue 17) against a straightforward reference kept here: the model's shape, rotated and
projected vertex by vertex (theta_to_points), landmarks interpolated corner by corner, the
jaw contour chosen curve by curve and node by node in Python, the texture sampled and
masked afterwards."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mmstn_runtime.core.grid import theta_to_points
from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN, numpy_path
from mmstn_runtime.core.visibility import visibility_mask, yaw_pitch_to_axis_angle

D64 = torch.float64


@pytest.fixture(scope="module")
def sfm64(sfm_model_path):
    return GeometryImageModel.from_file(sfm_model_path, dtype=D64)


def random_thetas(model, B, g: torch.Generator, max_yaw: float = 1.2) -> torch.Tensor:
    """(B, 6 + D) float64 random poses (|yaw| <= max_yaw rad; 1.2: about 69 deg, pitch +-0.3,
    roll +-0.2), translations 100-130 px, scale 0.9-1.1 and N(0, 1) shapes, drawn from ``g``."""
    yaw = torch.empty(B, dtype=D64).uniform_(-max_yaw, max_yaw, generator=g)
    pitch = torch.empty(B, dtype=D64).uniform_(-0.3, 0.3, generator=g)
    theta = torch.zeros(B, model.n_params, dtype=D64)
    theta[:, :3] = yaw_pitch_to_axis_angle(yaw, pitch)
    theta[:, 2] += torch.empty(B, dtype=D64).uniform_(-0.2, 0.2, generator=g)
    theta[:, 3:5] = 100 + 30 * torch.rand(B, 2, generator=g, dtype=D64)
    theta[:, 5] = math.log(0.9) + 0.2 * torch.rand(B, generator=g, dtype=D64)
    theta[:, 6:] = torch.randn(B, model.n_basis, generator=g, dtype=D64)
    return theta


def _bilinear(points2d, u, v):
    """The projected grid ``(H, W, 2)`` at uv, four corners weighted by hand."""
    H, W = points2d.shape[:2]
    col, row = min(max(u, 0.0), 1.0) * (W - 1), min(max(v, 0.0), 1.0) * (H - 1)
    c0, r0 = min(int(math.floor(col)), W - 2), min(int(math.floor(row)), H - 2)
    fc, fr = col - c0, row - r0
    return ((1 - fr) * (1 - fc) * points2d[r0, c0] + (1 - fr) * fc * points2d[r0, c0 + 1]
            + fr * (1 - fc) * points2d[r0 + 1, c0] + fr * fc * points2d[r0 + 1, c0 + 1])


def _reference_contour(points2d, rotation, curves, W):
    """Per curve: the outermost visible node (largest projection on P R o_k), else the
    outermost node; visible = the cross product of the central differences is > 0."""
    flat = points2d.reshape(-1, 2)
    out = {}
    P = np.array([[1.0, 0, 0], [0, -1.0, 0]]) @ rotation
    for k in range(curves.nodes.shape[0]):
        direction = P @ curves.outward[k].numpy()
        best, best_score, any_visible = None, -math.inf, False
        scores = []
        for c in range(curves.nodes.shape[1]):
            node = int(curves.nodes[k, c])
            left, right, up, down = (int(n) for n in curves.neighbours[k, c])
            du, dv = flat[right] - flat[left], flat[down] - flat[up]
            visible = du[0] * dv[1] - du[1] * dv[0] > 0
            score = float(flat[node] @ direction)
            scores.append((visible, score, node))
            any_visible |= visible
        for visible, score, node in scores:
            if (visible or not any_visible) and score > best_score:
                best, best_score = node, score
        out[int(curves.point[k])] = flat[best]
    return out


def reference_forward(model, images, theta, landmark_set, jaw):
    from mmstn_runtime.core.geometry import axis_angle_to_matrix

    points2d, rotated = theta_to_points(theta, model.mean, model.basis)  # (B, H, W, 2), (B, H, W, 3)
    B = theta.shape[0]
    H, W = images.shape[-2:]
    norm = torch.stack([points2d[..., 0] * 2 / (W - 1) - 1, points2d[..., 1] * 2 / (H - 1) - 1], -1)
    seen = visibility_mask(rotated, model.faces, model.valid, "normals")
    inside = (norm.abs() <= 1).all(-1)[:, None].to(seen.dtype)
    mask = seen * inside
    texture = F.grid_sample(images, norm, mode="bilinear", padding_mode="zeros",
                            align_corners=True) * mask
    uv, _ = model.landmarks(landmark_set, jaw)
    curves = model.contour(landmark_set) if jaw == "contour" else None
    R = axis_angle_to_matrix(theta[:, :3])
    lms = np.zeros((B, uv.shape[0], 2))
    for b in range(B):
        p = points2d[b].numpy()
        for i, (u, v) in enumerate(uv.numpy()):
            lms[b, i] = _bilinear(p, float(u), float(v))
        if curves is not None:
            for i, q in _reference_contour(p, R[b].numpy(), curves, model.width).items():
                lms[b, i] = q
    return texture, mask, points2d, lms


@pytest.mark.parametrize("B", [1, 7])
@pytest.mark.parametrize("jaw", ["contour", "3d"])
@pytest.mark.parametrize("path", ["numpy", "torch"])
def test_fast_path_equals_the_reference(sfm64, B, jaw, path):
    """Both paths: "numpy" (no gradient recorded: the rows, corners and contour in NumPy,
    gathered from the grid planes) and "torch" (theta requires grad: the differentiable path).
    Achieved: points and landmarks agree to about 1e-12 px (float64), texture to 1e-12;
    bounds 1e-5 px and 1e-9. The masks are equal."""
    theta = random_thetas(sfm64, B, torch.Generator().manual_seed(B))
    if path == "torch":
        theta.requires_grad_(True)
    g = torch.Generator().manual_seed(1)
    images = torch.rand(B, 3, 240, 230, generator=g, dtype=D64)
    stn = MorphableSTN(sfm64, landmark_set="ibug68", visibility="normals", jaw=jaw)
    assert numpy_path(theta, sfm64.stacked_basis()) == (path == "numpy")
    with torch.no_grad():
        texture, mask, points2d, lms = reference_forward(sfm64, images, theta.detach(), "ibug68", jaw)
    for _ in range(2):  # the second call takes the cached columns
        out = stn(images, theta)
        avail = stn.landmark_available.numpy()
        got = out.landmarks.detach().numpy()
        assert np.abs(got[:, avail] - lms[:, avail]).max() < 1e-5
        assert torch.equal(out.mask, mask)
        assert (out.points - points2d).abs().max() < 1e-5
        assert (out.texture - texture).abs().max() < 1e-9
        assert (out.sampled * out.mask - texture).abs().max() < 1e-9


def test_the_numpy_path_is_taken_only_without_a_recorded_gradient(sfm64):
    theta = torch.zeros(1, sfm64.n_params, dtype=D64)
    stacked = sfm64.stacked_basis()
    assert numpy_path(theta, stacked)
    assert numpy_path(theta.requires_grad_(True), stacked) is False
    with torch.no_grad():
        assert numpy_path(theta, stacked)
    with torch.inference_mode():
        assert numpy_path(torch.zeros(1, sfm64.n_params, dtype=D64), stacked)


def test_the_numpy_path_landmarks_match_the_torch_path_in_float32(sfm_model_path):
    """The shipped form (a float32 model): the NumPy landmarks (float64 arithmetic on the float32
    planes) against the torch path's at 64 poses. The fixed points agree to float32 rounding
    (measured here: 3.8e-5 px at ~120 px; bound 2e-4). A jaw point can take the neighbouring
    node where a node is within rounding of edge-on (the NumPy path differences float32 plane
    values, the torch path projects difference columns): measured here 1 of 1,024 jaw points,
    by 0.80 px (with build/model.h5: 3 of 8,704 at 512 poses, at most 0.22 px); bounds: at most
    1 % of the jaw points, none by more than 1 px (a node step)."""
    model = GeometryImageModel.from_file(sfm_model_path)
    theta = random_thetas(model, 64, torch.Generator().manual_seed(11)).float()
    images = torch.rand(1, 3, 240, 230).expand(64, 3, 240, 230)
    stn = MorphableSTN(model, jaw="contour")
    with torch.no_grad():
        fast = stn(images, theta)
    slow = stn(images, theta.clone().requires_grad_(True))
    d = (fast.landmarks - slow.landmarks.detach()).norm(dim=-1)  # (64, 68) px
    jaw = torch.zeros(68, dtype=torch.bool)
    jaw[model.contour("ibug68").point] = True
    assert d[:, ~jaw].max() < 2e-4
    assert int((d[:, jaw] > 1e-3).sum()) <= 0.01 * 64 * int(jaw.sum())
    assert d[:, jaw].max() < 1.0
    assert torch.equal(fast.mask, slow.mask)
    assert (fast.texture - slow.texture.detach()).abs().max() < 1e-4


def test_the_jaw_moves_along_its_curves_in_this_test(sfm64):
    """The reference comparison above is only worth something if the contour choice varies
    with the poses drawn: the contour and 3D jaws differ at most of them."""
    theta = random_thetas(sfm64, 7, torch.Generator().manual_seed(7))
    images = torch.rand(7, 3, 240, 230, dtype=D64)
    a = MorphableSTN(sfm64, jaw="contour")(images, theta).landmarks[:, :17]
    b = MorphableSTN(sfm64, jaw="3d")(images, theta).landmarks[:, :17]
    moved = (a - b).norm(dim=-1) > 1.0
    assert moved.sum() > 7 * 17 // 3, int(moved.sum())


def test_a_changed_basis_refreshes_the_cached_columns(sfm_model_path):
    """The gathered columns follow the model: an in-place change of the basis (a new stacked
    basis) changes the landmarks as the reference says."""
    model = GeometryImageModel.from_file(sfm_model_path, dtype=D64)
    stn = MorphableSTN(model, jaw="contour")
    theta = random_thetas(model, 2, torch.Generator().manual_seed(3))
    images = torch.rand(2, 3, 240, 230, dtype=D64)
    before = stn(images, theta).landmarks.clone()
    with torch.no_grad():
        model.basis.mul_(1.5)
    after = stn(images, theta).landmarks
    _, _, _, lms = reference_forward(model, images, theta, "ibug68", "contour")
    avail = stn.landmark_available.numpy()
    assert (after - before).abs().max() > 1.0
    assert np.abs(after.detach().numpy()[:, avail] - lms[:, avail]).max() < 1e-5


@pytest.mark.parametrize("jaw", ["contour", "3d"])
def test_the_numpy_path_builds_its_index_arrays_once(sfm64, jaw, monkeypatch):
    """The no-grad path's index arrays are built on the first call and reused (keyed on the
    model's own uv and curve buffers: landmarks(set, "3d") makes a new uv tensor per call, and
    a key on it rebuilt them on 4 calls of 5), and rebuilt when a landmark buffer changes."""
    import mmstn_runtime.core.stn as stn_module

    builds = []
    weights = stn_module.landmark_weights
    monkeypatch.setattr(stn_module, "landmark_weights", lambda *a: builds.append(1) or weights(*a))
    stn = MorphableSTN(sfm64, jaw=jaw)
    theta = random_thetas(sfm64, 1, torch.Generator().manual_seed(2))
    images = torch.rand(1, 3, 240, 230, dtype=D64)
    with torch.no_grad():
        for _ in range(5):
            stn(images, theta)
        assert len(builds) == 1
        uv, _ = sfm64.landmarks("ibug68")
        uv.add_(0.0)  # a new version of the buffer
        stn(images, theta)
    assert len(builds) == 2
