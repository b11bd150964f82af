"""The two jaw conventions (issue 15, item 2) on the real SFM build: ``contour`` (the visible
silhouette, 300-W) and ``3d`` (fixed surface points, the frontal contour's nodes, AFLW2000-3D)."""
import math

import numpy as np
import pytest
import torch

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.core.visibility import yaw_pitch_to_axis_angle
from mmstn_runtime.fitting.fit import fit_landmarks

D64 = torch.float64
FAR_LEFT = list(range(9, 17))  # iBUG 10..17: the subject's left jaw (image right), 0-based
NEAR_RIGHT = list(range(0, 8))  # iBUG 1..8


@pytest.fixture(scope="module")
def sfm64(sfm_model_path):
    return GeometryImageModel.from_file(sfm_model_path, dtype=D64)


def _theta(model, yaw_deg, seed=0):
    theta = torch.zeros(1, model.n_params, dtype=D64)
    theta[:, :3] = yaw_pitch_to_axis_angle(torch.tensor([math.radians(yaw_deg)], dtype=D64),
                                           torch.zeros(1, dtype=D64))
    theta[:, 3:5] = 250.0
    theta[:, 5] = math.log(2.0)
    theta[:, 6:] = 0.5 * torch.randn(1, model.n_basis, generator=torch.Generator().manual_seed(seed), dtype=D64)
    return theta


def _jaw(model, theta, jaw):
    images = torch.zeros(1, 1, 500, 500, dtype=D64)
    return MorphableSTN(model, jaw=jaw)(images, theta).landmarks[0, :17]


def test_3d_jaw_points_are_the_frontal_contour_nodes(sfm64):
    uv3, avail3 = sfm64.landmarks("ibug68", "3d")
    uv, avail = sfm64.landmarks("ibug68")
    curves = sfm64.contour("ibug68")
    assert bool(avail3[curves.point].all()) and not bool(avail[curves.point].any())
    node = curves.frontal
    col = torch.round(uv3[curves.point, 0] * (sfm64.width - 1)).long()
    row = torch.round(uv3[curves.point, 1] * (sfm64.height - 1)).long()
    assert torch.equal(row * sfm64.width + col, node)
    keep = torch.ones(68, dtype=torch.bool)
    keep[curves.point] = False
    assert torch.equal(uv3[keep], uv[keep])  # the other points are untouched


def test_same_points_at_the_frontal_pose(sfm64):
    theta = _theta(sfm64, 0.0)
    theta[:, 6:] = 0  # the mean: its frontal contour is the stored frontal nodes
    a, b = _jaw(sfm64, theta, "contour"), _jaw(sfm64, theta, "3d")
    assert float((a - b).norm(dim=-1).max()) < 1e-9  # achieved: 0


@pytest.mark.parametrize("yaw", [60.0, -60.0])
def test_far_side_differs_at_60_deg_as_the_geometry_says(sfm64, yaw):
    """At +60 deg yaw the subject's left cheek turns away: its fixed 3D jaw points go behind the
    face and project inside the visible silhouette, so the contour points lie further out
    (to the image right, +x) than the 3D points; at -60 deg the mirror holds (image left).
    The near side moves little (a few px at s = 2 px / mm against 40-50 px on the far side)."""
    theta = _theta(sfm64, yaw)
    a, b = _jaw(sfm64, theta, "contour"), _jaw(sfm64, theta, "3d")
    far, near = (FAR_LEFT, NEAR_RIGHT) if yaw > 0 else (NEAR_RIGHT, FAR_LEFT)
    dx = (a - b)[:, 0]
    outward = dx[far] * (1 if yaw > 0 else -1)
    assert float(outward.min()) > 5.0 and float(outward.mean()) > 20.0, dx
    assert float(dx[near].abs().mean()) < 0.25 * float(outward.mean()), dx


@pytest.mark.parametrize("yaw", [0.0, 60.0])
def test_fit_in_the_3d_convention_returns_the_pose(sfm64, yaw):
    """Points of the 3D convention, fitted with jaw="3d", give back the yaw; fitted as a
    contour they do not at 60 deg (the convention matters)."""
    theta = _theta(sfm64, yaw, seed=1)
    images = torch.zeros(1, 1, 500, 500, dtype=D64)
    lms = MorphableSTN(sfm64, jaw="3d")(images, theta).landmarks
    avail = sfm64.landmarks("ibug68", "3d")[1]
    lms = torch.where(avail[None, :, None], lms, torch.zeros_like(lms))
    res = fit_landmarks(sfm64, lms, confidence=avail[None].to(D64), jaw="3d")
    # achieved: 0.0014 px (the prior's pull on alpha) and the yaw to < 1e-3 deg
    assert float(res.mean_error) < 0.005, float(res.mean_error)
    got_yaw = math.degrees(float(res.theta[0, 1]))  # pure yaw: r = (0, yaw, 0)
    assert abs(got_yaw - yaw) < 0.01, got_yaw
    wrong = fit_landmarks(sfm64, lms, confidence=avail[None].to(D64), jaw="contour")
    if yaw == 0:  # a random shape: its frontal contour may pick a neighbouring node (0.17 px)
        assert float(wrong.mean_error) < 0.5, float(wrong.mean_error)
    else:  # achieved: 3.2 px
        assert float(wrong.mean_error) > 1.0, float(wrong.mean_error)
    assert np.isfinite(res.landmarks.numpy()[0, :17]).all()


def test_unknown_jaw_is_one_error(sfm64):
    with pytest.raises(ValueError, match="jaw must be one of contour, 3d, got 'both'"):
        MorphableSTN(sfm64, jaw="both")
