"""Synthetic renders: determinism, labels consistent with the STN, exact visibility."""
from __future__ import annotations

import filecmp
import os

import h5py
import pytest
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


def _cli_synth(args):
    from click.testing import CliRunner

    from mmstn_runtime.cli.main import main

    return CliRunner().invoke(main, ["synth"] + [str(a) for a in args] + ["--no-progress"])


def test_synth_refuses_a_used_folder_and_overwrite_replaces_it_whole(tmp_path, tiny_model_path):
    """Issue 18: 5 renders into a folder of 8 left 3 orphan images read as part of the data."""
    out = tmp_path / "synth"
    assert _cli_synth([tiny_model_path, "-n", 8, "-o", out, "--size", 16]).exit_code == 0
    before = {f: (out / f).read_bytes() for f in _files(out)}
    r = _cli_synth([tiny_model_path, "-n", 5, "-o", out, "--size", 16, "--seed", 1])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {out}: holds files already (a data set?); give --overwrite to replace it, or "
        f"another folder")
    assert {f: (out / f).read_bytes() for f in _files(out)} == before
    r = _cli_synth([tiny_model_path, "-n", 5, "-o", out, "--size", 16, "--seed", 1, "--overwrite"])
    assert r.exit_code == 0, r.output
    assert _files(out) == ["images/" + f"{i:06d}.png" for i in range(5)] + ["labels.h5"]
    with h5py.File(out / "labels.h5") as f:
        assert len(f["images"]) == 5 and f.attrs["seed"] == 1
    assert sorted(os.listdir(tmp_path)) == ["synth"]  # no temporary folder left beside it
    (tmp_path / "empty").mkdir()  # an empty folder is fine
    assert _cli_synth([tiny_model_path, "-n", 2, "-o", tmp_path / "empty", "--size", 16]).exit_code == 0


def test_two_synth_runs_into_one_folder_never_mix(tmp_path, tiny_model_path, monkeypatch):
    """A run that finds the folder filled by another run when it finishes fails, writing
    nothing there (it wrote its images into the other run's folder)."""
    import mmstn_runtime.learning.synth as synth

    m = GeometryImageModel.from_file(tiny_model_path)
    out = tmp_path / "synth"
    render = synth.render_one
    other = []

    def render_while_another_run_writes(*args, **kwargs):
        if not other:  # the first render of the first run: the second run starts and ends now
            other.append(1)
            synthesize(m, 2, out, seed=7, settings=SynthSettings(size=16), progress=False)
        return render(*args, **kwargs)

    monkeypatch.setattr(synth, "render_one", render_while_another_run_writes)
    with pytest.raises(ValueError, match="filled by another writer during this run"):
        synthesize(m, 3, out, seed=0, settings=SynthSettings(size=16), progress=False)
    assert _files(out) == ["images/000000.png", "images/000001.png", "labels.h5"]
    with h5py.File(out / "labels.h5") as f:
        assert f.attrs["seed"] == 7
    assert sorted(os.listdir(tmp_path)) == ["synth"]


def test_synth_size_has_an_upper_limit(tmp_path, tiny_model_path):
    r = _cli_synth([tiny_model_path, "-n", 1, "-o", tmp_path / "s", "--size", 100000])
    assert r.exit_code == 2 and "100000 is not in the range 8<=x<=1024" in r.output
    with pytest.raises(ValueError, match="size must be 8 to 1024 pixels, got 100000"):
        synthesize(GeometryImageModel.from_file(tiny_model_path), 1, tmp_path / "s",
                   settings=SynthSettings(size=100000), progress=False)
    assert not (tmp_path / "s").exists()
