"""`mmstn export --onnx`: the shipped localiser and the STN's sampler as ONNX, run by onnxruntime,
agree with torch (issue 17, the deployment path).

Needs the optional extra mmstn[onnx] (onnx, onnxscript, onnxruntime): a skip here, a failure in
CI (MMSTN_REQUIRE_DATA=1), whose set-up installs it (Makefile).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS
from tests.conftest import require_module, skip_without

#: max |onnxruntime - torch| on theta (px and radians) and on the texture ([0, 1] intensities);
#: measured here (torch 2.13, onnxruntime 1.32, 1 thread) on the test's draws: theta 1.5e-5 at
#: batch 16 and 3.8e-6 at batch 1 (its translations are about 64 px), texture 1.6e-5; over 9
#: draws at batch 1, 16 and 64: theta <= 2.3e-5, texture <= 1.9e-5, no mask texel differing
BOUND = 1e-4
BATCHES = (1, 16)


@pytest.fixture(scope="module")
def ort():
    for name in ("onnx", "onnxscript"):
        require_module(name, f"{name} (the optional extra mmstn[onnx]) is not installed")
    return require_module("onnxruntime", "onnxruntime (the optional extra mmstn[onnx]) is not installed")


@pytest.fixture(scope="module")
def shipped(sfm_300w_model):
    """(stn, localiser, cfg) of the shipped localiser, on the model built here."""
    skip_without(DEFAULT_WEIGHTS)
    from mmstn_runtime.learning.checkpoint import load_for_inference

    return load_for_inference(DEFAULT_WEIGHTS, model_path=sfm_300w_model)


@pytest.fixture(scope="module")
def exported(ort, sfm_300w_model, tmp_path_factory):
    """The folder `mmstn export --onnx DIR --model MODEL` wrote (the shipped localiser)."""
    from mmstn_runtime.cli.main import main as mmstn

    out = tmp_path_factory.mktemp("onnx") / "onnx"
    r = CliRunner().invoke(mmstn, ["export", "--onnx", str(out), "--model", str(sfm_300w_model)])
    assert r.exit_code == 0, r.output
    assert "exported to" in r.output.splitlines()[-1]
    return out


def session(ort, path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def random_images(batch, size, seed):
    return torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(seed))


def posed_thetas(localiser, images, seed, max_yaw_deg=60.0, max_pitch_deg=20.0):
    """The localiser's theta of ``images`` turned to a random pose: yaw in +-max_yaw, pitch in
    +-max_pitch (radians added to r), so the visibility mask has hidden texels."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        theta = localiser(images).clone()
    B = theta.shape[0]
    theta[:, 1] += (torch.rand(B, generator=g) * 2 - 1) * math.radians(max_yaw_deg)
    theta[:, 0] += (torch.rand(B, generator=g) * 2 - 1) * math.radians(max_pitch_deg)
    return theta


def test_the_export_writes_two_graphs_with_a_dynamic_batch(exported, shipped):
    import onnx

    _, localiser, cfg = shipped
    S = cfg["data"]["input_size"]
    names = sorted(os.listdir(exported))
    assert names == ["export.json", "localiser.onnx", "stn.onnx"], names  # no temporaries left
    doc = json.loads((exported / "export.json").read_text())
    assert doc["input_size"] == S and doc["n_params"] == localiser.head.out_features
    for name, inputs in (("localiser", ["images"]), ("stn", ["images", "theta"])):
        graph = onnx.load(str(exported / f"{name}.onnx")).graph
        assert [i.name for i in graph.input] == inputs
        for i in graph.input:
            batch = i.type.tensor_type.shape.dim[0]
            assert batch.dim_param and not batch.HasField("dim_value"), (name, i.name)


@pytest.mark.parametrize("batch", BATCHES)
def test_localiser_onnxruntime_matches_torch(exported, shipped, ort, batch):
    _, localiser, cfg = shipped
    images = random_images(batch, cfg["data"]["input_size"], seed=batch)
    with torch.no_grad():
        want = localiser(images).numpy()
    got = session(ort, exported / "localiser.onnx").run(["theta"], {"images": images.numpy()})[0]
    assert got.shape == want.shape
    diff = float(np.abs(got - want).max())
    assert diff <= BOUND, f"theta differs by {diff:.3g} at batch {batch}"  # measured <= 1.5e-5


@pytest.mark.parametrize("batch", BATCHES)
def test_stn_onnxruntime_matches_morphable_stn(exported, shipped, ort, batch):
    """The exported sampler against MorphableSTN.forward itself (not the export's module)."""
    stn, localiser, cfg = shipped
    images = random_images(batch, cfg["data"]["input_size"], seed=100 + batch)
    theta = posed_thetas(localiser, images, seed=batch)
    with torch.no_grad():
        want = stn(images, theta)
    texture, mask = session(ort, exported / "stn.onnx").run(
        ["texture", "mask"], {"images": images.numpy(), "theta": theta.numpy()})
    assert texture.shape == tuple(want.texture.shape) and mask.shape == tuple(want.mask.shape)
    visible = float(want.mask.mean())
    assert 0.2 < visible < 0.99, visible  # a posed face: some texels hidden, most seen
    flips = int((mask != want.mask.numpy()).sum())
    assert flips == 0, f"{flips} mask texels differ at batch {batch}"
    diff = float(np.abs(texture - want.texture.numpy()).max())
    assert diff <= BOUND, f"texture differs by {diff:.3g} at batch {batch}"  # measured <= 1.3e-5


def test_localiser_and_stn_chained_in_onnxruntime_match_torch(exported, shipped, ort):
    """The deployment pipeline: theta from localiser.onnx fed to stn.onnx."""
    stn, localiser, cfg = shipped
    images = random_images(3, cfg["data"]["input_size"], seed=7)
    theta = session(ort, exported / "localiser.onnx").run(None, {"images": images.numpy()})[0]
    texture = session(ort, exported / "stn.onnx").run(
        ["texture"], {"images": images.numpy(), "theta": theta})[0]
    with torch.no_grad():
        want = stn(images)
    assert float(np.abs(texture - want.texture.numpy()).max()) <= BOUND


def test_an_existing_export_is_refused_without_overwrite(exported, sfm_300w_model):
    from mmstn_runtime.cli.main import main as mmstn

    before = {p: (exported / p).stat().st_mtime_ns for p in os.listdir(exported)}
    r = CliRunner().invoke(mmstn, ["export", "--onnx", str(exported), "--model", str(sfm_300w_model)])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("Error: ") and "exists; pass --overwrite" in lines[-1], r.output
    assert not any(ln.startswith("Traceback") for ln in lines)
    assert {p: (exported / p).stat().st_mtime_ns for p in os.listdir(exported)} == before


def test_export_into_a_file_path_is_refused(sfm_300w_model, tmp_path):
    from mmstn_runtime.cli.main import main as mmstn

    target = tmp_path / "a-file"
    target.write_text("x")
    r = CliRunner().invoke(mmstn, ["export", "--onnx", str(target), "--model", str(sfm_300w_model)])
    assert r.exit_code != 0
    assert target.read_text() == "x"


def test_the_zbuffer_stn_is_refused_before_anything_is_written(ort, shipped, tmp_path):
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.learning.export_onnx import ExportError, export_loaded

    stn, localiser, cfg = shipped
    zb = MorphableSTN(stn.model, localiser, stn.landmark_set, "zbuffer", jaw=stn.jaw)
    try:
        export_loaded(zb, localiser, cfg, tmp_path / "o")
    except ExportError as e:
        assert "zbuffer" in str(e) and "--no-stn" in str(e)
    else:
        raise AssertionError("a zbuffer STN was exported")
    assert not (tmp_path / "o").exists()
