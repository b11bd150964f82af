"""Synthetic renders: determinism, labels consistent with the STN, exact visibility."""
from __future__ import annotations

import filecmp
import os

import h5py
import numpy as np
import torch

from mmstn_runtime.learning.data import FaceDataset, collate_with_flips, open_records
from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.synth import (SynthSettings, _ModelArrays, euler_matrix, matrix_to_euler,
                                 render_one, synthesize)
from mmstn_runtime.core.visibility import normals_visibility


def _files(root):
    out = []
    for d, _, fs in os.walk(root):
        out += [os.path.relpath(os.path.join(d, f), root) for f in fs]
    return sorted(out)


def test_same_seed_identical_files(tmp_path, tiny_model_path):
    """Two runs with one seed write byte-identical files; another seed differs."""
    m = GeometryImageModel.from_file(tiny_model_path)
    st = SynthSettings(size=24)
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        synthesize(m, 3, tmp_path / name, seed=seed, settings=st, progress=False)
    files = _files(tmp_path / "a")
    assert files == _files(tmp_path / "b") and "labels.h5" in files and len(files) == 4
    for f in files:
        assert filecmp.cmp(tmp_path / "a" / f, tmp_path / "b" / f, shallow=False), f
    assert not filecmp.cmp(tmp_path / "a" / "images" / "000000.png",
                           tmp_path / "c" / "images" / "000000.png", shallow=False)


def test_labels_match_stn(tiny_synth, tiny_model_path):
    """The stored landmarks are the STN's landmarks at the stored theta."""
    m = GeometryImageModel.from_file(tiny_model_path, dtype=torch.float64)
    _, recs = open_records(os.path.join(tiny_synth, "train"))
    ds = FaceDataset(recs, size=32, crop="none", n_params=m.n_params)
    b = collate_with_flips([ds[i] for i in range(4)], ds.scheme, flips=False)
    stn = MorphableSTN(m, None, "ibug68")
    out = stn(b["images"].double(), b["theta"])
    av = stn.landmark_available
    err = (out.landmarks - b["landmarks"].double())[:, av].norm(dim=-1)
    assert float(err.max()) < 1e-3


def test_euler_round_trip():
    """matrix_to_euler inverts euler_matrix inside the sampled ranges."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.radians([rng.uniform(-75, 75), rng.uniform(-30, 30), rng.uniform(-20, 20)])
        R = torch.from_numpy(euler_matrix(*a))
        np.testing.assert_allclose(matrix_to_euler(R).numpy(), a, atol=1e-10)


def test_frontal_visibility_matches_normals(tiny_model_path):
    """For frontal poses the ray-cast visibility in uv agrees with the normals test."""
    m = GeometryImageModel.from_file(tiny_model_path, dtype=torch.float64)
    A = _ModelArrays(m, None)
    st = SynthSettings(size=48, max_yaw=0.0, max_pitch=0.0, max_roll=0.0)
    agree = []
    for i in range(3):
        r = render_one(A, np.random.default_rng(i), st)
        X = m.mean + torch.einsum("d,dhwc->hwc", torch.from_numpy(r.theta[6:]), m.basis)
        normals = normals_visibility(X[None], m.faces)[0].numpy() & (m.valid.numpy() > 0)
        agree.append((r.visibility == normals).mean())
        assert r.visibility.shape == (16, 16)
    assert min(agree) > 0.97


def test_visibility_stored(tiny_synth):
    with h5py.File(os.path.join(tiny_synth, "train", "labels.h5")) as f:
        assert f["visibility"].shape == (12, 16, 16)
        assert f["theta"].shape == (12, 8)
        assert f["landmarks/ibug68/points"].shape == (12, 68, 2)
        assert f["landmarks/aflw21/visible"].shape == (12, 21)
        assert 0.3 < f["visibility"][()].mean() <= 1.0
