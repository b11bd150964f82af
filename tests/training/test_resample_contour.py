"""The training grid (resample_model) keeps the jaw contour: same points available, jaw
landmarks within a grid cell of the full model's."""
from __future__ import annotations

import math

import torch

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.data.resample import resample_model


def test_resampled_model_keeps_the_contour(sfm_build):
    full = GeometryImageModel.from_file(sfm_build[0], dtype=torch.float64)
    assert full.contour("ibug68") is not None
    small = resample_model(full, 56)
    assert small.contour("ibug68") is not None
    assert torch.equal(small.available("ibug68"), full.available("ibug68"))
    assert int(small.available("ibug68")[:17].sum()) == 17
    img = torch.zeros(1, 3, 200, 200, dtype=torch.float64)
    cell_px = None
    for yaw in (0.0, 0.5, -0.7):
        th = torch.zeros(1, full.n_params, dtype=torch.float64)
        th[0, 1] = yaw
        th[0, 3:5] = 99.5
        th[0, 5] = math.log(1.0)
        a = MorphableSTN(full)(img, th).landmarks[0]
        b = MorphableSTN(small)(img, th).landmarks[0]
        if cell_px is None:  # the coarse grid's cell, in px at this scale
            cell_px = float(full.width_mm()) / (small.width - 1)
        jaw = (a[:17] - b[:17]).norm(dim=-1)
        assert float(jaw.max()) < 1.5 * cell_px, (yaw, jaw.max(), cell_px)
        assert float((a[17:] - b[17:]).norm(dim=-1).max()) < 0.5 * cell_px
