"""Training augmentation: the image, its landmarks and a synthetic theta move together."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from mmstn_runtime.learning.data.augment import (AugmentDraw, AugmentSettings, colour_and_occlusion,
                                                 crop_similarity, draw, warp_image, warp_points,
                                                 warp_theta)
from mmstn_runtime.learning.data.dataset import FaceDataset, transform_points
from mmstn_runtime.learning.data.readers import Record


def _draw(angle_deg=20.0, log_zoom=0.15, shift=(0.04, -0.03), **kw):
    base = dict(brightness=1.0, contrast=1.0, saturation=1.0, gray=False, patch=None,
                patch_colour=(0.0, 0.0, 0.0))
    base.update(kw)
    return AugmentDraw(log_zoom=log_zoom, angle=math.radians(angle_deg), shift=shift, **base)


def _ramp(W=256, H=200, axis=0):
    """A float image holding the x (axis 0) or y (axis 1) of each pixel (pixel centres at
    integers): bilinear sampling of it is exact."""
    x = np.arange(W)[None, :].repeat(H, 0)
    y = np.arange(H)[:, None].repeat(W, 1)
    return Image.fromarray((x if axis == 0 else y).astype(np.float32), mode="F")


def test_plain_similarity_is_the_crop():
    box, S = (10.3, -4.0, 120.0), 64
    p = np.array([[0.0, 0.0], [55.5, 70.25], [130.0, 2.0]])
    np.testing.assert_allclose(warp_points(p, crop_similarity(box, S)), transform_points(p, box, S),
                               atol=1e-12)


@pytest.mark.parametrize("side, angle", [(150.0, 20.0), (150.0, -35.0), (190.0, 10.0), (60.0, 5.0)])
def test_image_and_points_move_together(side, angle):
    """The warped ramp at crop pixel q holds the image pixel M^-1 q (to 8-bit rounding), with
    the pre-reduction path (190 px -> 48 px) included."""
    S = 48
    box = (40.0, 20.0, side)
    M = crop_similarity(box, S, _draw(angle, log_zoom=-0.1))
    out = np.stack([np.asarray(warp_image(_ramp(axis=k), M, S)) for k in (0, 1)], -1)
    q = np.stack(np.meshgrid(np.arange(S), np.arange(S)), -1).reshape(-1, 2).astype(float)
    A, b = M[:, :2], M[:, 2]
    p = (q - b) @ np.linalg.inv(A).T  # image pixels of each crop pixel
    inside = (p[:, 0] > 4) & (p[:, 0] < 251) & (p[:, 1] > 4) & (p[:, 1] < 195)  # off the border
    assert inside.mean() > 0.5
    got = out.reshape(-1, 2)[inside]
    tol = 1e-3
    assert np.abs(got - p[inside]).max() < tol, np.abs(got - p[inside]).max()


def test_theta_follows_the_warp(tmp_path):
    """Landmarks projected with the warped theta = the warped projected landmarks."""
    from mmstn_runtime.core.model import GeometryImageModel
    from mmstn_runtime.core.stn import MorphableSTN
    from tests.runtime.fixture_model import write_fixture_model

    model64 = GeometryImageModel.from_file(write_fixture_model(tmp_path / "m.h5"), dtype=torch.float64)

    stn = MorphableSTN(model64)
    th = torch.zeros(1, model64.n_params, dtype=torch.float64)
    th[0, :3] = torch.tensor([0.2, -0.4, 0.1])
    th[0, 3:5] = torch.tensor([90.0, 80.0])
    th[0, 5] = math.log(0.8)
    th[0, 6:] = torch.tensor([0.5, -0.3, 0.2, 0.1])
    img = torch.zeros(1, 3, 200, 200, dtype=torch.float64)
    before = stn(img, th).landmarks[0].numpy()
    M = crop_similarity((30.0, 15.0, 150.0), 64, _draw(25.0, 0.2, (0.05, 0.02)))
    th2 = torch.from_numpy(warp_theta(th[0].numpy(), M))[None]
    after = stn(img[..., :64, :64], th2).landmarks[0].numpy()
    np.testing.assert_allclose(after, warp_points(before, M), atol=1e-9)


def test_colour_and_patch():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 20, 20, generator=g)
    assert torch.allclose(colour_and_occlusion(x, _draw()), x)
    y = colour_and_occlusion(x, _draw(gray=True))
    assert torch.allclose(y[0], y[1]) and torch.allclose(y[1], y[2])
    z = colour_and_occlusion(x, _draw(patch=(0.5, 0.25, 0.25, 0.5), patch_colour=(1.0, 0.0, 0.5)))
    assert torch.equal(z[:, 5:15, 10:15], torch.tensor([1.0, 0.0, 0.5])[:, None, None].expand(3, 10, 5))
    assert torch.allclose(z[:, :5], x[:, :5], atol=1e-6)


def test_dataset_is_deterministic_under_the_torch_seed(tmp_path):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (80, 90, 3), dtype=np.uint8)).save(tmp_path / "a.png")
    lms = np.array([[20.0, 30.0], [60.0, 35.0], [40.0, 60.0]])
    rec = Record(path=str(tmp_path / "a.png"), landmarks=lms, confidence=np.ones(3, np.float32),
                 scheme=None)
    ds = FaceDataset([rec], size=32, crop="landmarks", margin=1.5,
                     augment=AugmentSettings(enabled=True))
    torch.manual_seed(5)
    a = ds[0]
    b = ds[0]
    torch.manual_seed(5)
    c = ds[0]
    assert torch.equal(a["image"], c["image"]) and torch.equal(a["landmarks"], c["landmarks"])
    assert not torch.equal(a["landmarks"], b["landmarks"])
    plain = FaceDataset([rec], size=32, crop="landmarks", margin=1.5)[0]
    assert not torch.equal(a["landmarks"], plain["landmarks"])


def test_draw_ranges():
    s = AugmentSettings(enabled=True, scale=0.1, rotate_deg=10.0, translate=0.05, occlusion=1.0)
    rng = np.random.default_rng(0)
    ds = [draw(s, rng) for _ in range(200)]
    assert max(abs(d.log_zoom) for d in ds) <= 0.1 and max(abs(d.angle) for d in ds) <= math.radians(10)
    assert min(abs(d.angle) for d in ds) < math.radians(1) and all(d.patch for d in ds)
