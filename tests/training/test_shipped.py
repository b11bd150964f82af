"""The shipped-localiser format: export from a run, weights-only load, model identity checks."""
from __future__ import annotations

import shutil

import pytest
import torch

from mmstn_runtime.learning.checkpoint import CheckpointError, load_for_inference
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.shipped import export_weights
from mmstn_runtime.learning.train import main
from tests.runtime.fixture_model import write_fixture_model


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny_synth):
    from tests.training.conftest import TINY_CONFIG

    d = tmp_path_factory.mktemp("ship")
    model = str(write_fixture_model(d / "model.h5", 16, 16, 2))
    (d / "tiny.toml").write_text(TINY_CONFIG.format(model=model))
    main(load_config(d / "tiny.toml"), tiny_synth, d / "run", max_steps=3)
    out = export_weights(d / "run" / "checkpoint.pt", d / "shipped.pt", "fixture renders", "make x")
    return d, out


def test_export_loads_weights_only_and_predicts_the_same(exported):
    d, out = exported
    obj = torch.load(out, map_location="cpu", weights_only=True)
    assert obj["format"] == "mmstn-localiser-1" and "optimizer" not in obj
    assert obj["trained_on"] == "fixture renders" and len(obj["model_fingerprint"]) == 64
    a = load_for_inference(d / "run" / "checkpoint.pt")[1]
    b = load_for_inference(out)[1]
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.allclose(a(x), b(x), atol=1e-6)


def test_another_model_file_is_refused(exported, tmp_path):
    d, out = exported
    other = write_fixture_model(tmp_path / "other.h5", 16, 16, 2)
    import h5py
    with h5py.File(other, "r+") as f:
        f["mean"][0, 0, 2] += 1.0  # one coordinate moved by 1 mm
    with pytest.raises(CheckpointError, match="not the model .* was trained with"):
        load_for_inference(out, other)
    shutil.copy(d / "model.h5", tmp_path / "same.h5")
    load_for_inference(out, tmp_path / "same.h5")


def test_a_missing_model_file_names_the_build_command(exported, tmp_path):
    d, out = exported
    obj = torch.load(out, map_location="cpu", weights_only=True)
    obj["config"]["model"]["path"] = str(tmp_path / "absent.h5")
    torch.save(obj, tmp_path / "moved.pt")
    with pytest.raises(CheckpointError, match=r"absent.h5: the model file of .* is missing; build it with `make x`"):
        load_for_inference(tmp_path / "moved.pt")


def test_fingerprint_refuses_an_external_link(exported, tmp_path):
    """The fingerprint reads the model's mean and basis: an external link there is refused
    before anything is read (one line naming the file and the link)."""
    import h5py
    import numpy as np

    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_runtime.learning.shipped import model_fingerprint

    d, _ = exported
    elsewhere = tmp_path / "elsewhere.h5"
    with h5py.File(d / "model.h5", "r") as src, h5py.File(elsewhere, "w") as f:
        f["basis"] = np.asarray(src["basis"][()])
    linked = tmp_path / "linked.h5"
    shutil.copy(d / "model.h5", linked)
    with h5py.File(linked, "r+") as f:
        del f["basis"]
        f["basis"] = h5py.ExternalLink(str(elsewhere), "/basis")
    with pytest.raises(ModelFormatError) as e:
        model_fingerprint(linked)
    assert str(e.value).startswith(f"{linked}: basis is an external link to {elsewhere}:/basis")
    assert len(model_fingerprint(d / "model.h5")) == 64


def test_a_flipped_bit_in_the_weights_is_refused(exported, tmp_path):
    """One bit of one float of the localiser changed: the stored sha256 no longer matches."""
    d, out = exported
    obj = torch.load(out, map_location="cpu", weights_only=True)
    assert len(obj["weights_sha256"]) == 64
    name = sorted(k for k, v in obj["localiser"].items() if v.is_floating_point())[0]
    raw = obj["localiser"][name].view(-1).view(torch.int32)
    raw[0] ^= 1  # the lowest mantissa bit
    torch.save(obj, tmp_path / "flipped.pt")
    with pytest.raises(CheckpointError, match="do not match their sha256"):
        load_for_inference(tmp_path / "flipped.pt")


def test_the_fingerprint_covers_the_basis(exported, tmp_path):
    """The model check hashes the basis too: a basis changed alone is refused."""
    d, out = exported
    other = tmp_path / "basis.h5"
    shutil.copy(d / "model.h5", other)
    import h5py
    with h5py.File(other, "r+") as f:
        f["basis"][0, 0, 0, 2] += 1e-3
    with pytest.raises(CheckpointError, match="not the model .* was trained with"):
        load_for_inference(out, other)


def test_the_shipped_file_carries_its_weights_digest():
    from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS, weights_digest
    from tests.conftest import skip_without

    skip_without(DEFAULT_WEIGHTS)
    obj = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    assert obj.get("weights_sha256") == weights_digest(obj["localiser"])
