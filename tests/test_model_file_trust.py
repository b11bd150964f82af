"""A model file may only hold its own data, must be finite, and must match its checksum:
both readers (mmstn_assets.geometry_image and mmstn_runtime.core.model) refuse the rest with
a one-line error."""
from __future__ import annotations

import inspect
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmstn_assets import geometry_image
from mmstn_assets.cli import main as assets_cli
from mmstn_format import safe_hdf5 as shared_safe
from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
from tests.test_assets_model_file import small_image

ROOT = Path(__file__).resolve().parents[1]
SECRET = ["root:x:0:0:root:/root:/bin/bash", "daemon:x:1:1"]


def _model(tmp_path) -> Path:
    path = tmp_path / "m.h5"
    geometry_image.write_model(path, small_image())
    return path


def _secret_file(tmp_path) -> Path:
    """Another HDF5 file whose strings a crafted model would show as its basis names."""
    path = tmp_path / "secret.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("names", data=np.array(SECRET, dtype=object), dtype=h5py.string_dtype())
    return path


def _point_basis_names_elsewhere(model, secret, how):
    with h5py.File(model, "r+") as f:
        del f["basis_names"]
        if how == "external link":
            f["basis_names"] = h5py.ExternalLink(str(secret), "names")
        elif how == "soft link":
            f["elsewhere"] = np.array(SECRET, dtype=object).astype(h5py.string_dtype())
            f["basis_names"] = h5py.SoftLink("/elsewhere")
        elif how == "virtual dataset":
            layout = h5py.VirtualLayout(shape=(2,), dtype=h5py.string_dtype())
            layout[:] = h5py.VirtualSource(str(secret), "names", shape=(2,))
            f.create_virtual_dataset("basis_names", layout)
        else:
            raise AssertionError(how)


def _one_error(result):
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


@pytest.mark.parametrize("how", ["external link", "soft link", "virtual dataset"])
def test_inspect_refuses_links_out_of_the_file(how, tmp_path):
    model, secret = _model(tmp_path), _secret_file(tmp_path)
    _point_basis_names_elsewhere(model, secret, how)
    result = CliRunner().invoke(assets_cli, ["inspect", str(model), "--json"])
    assert "root:x" not in result.output
    line = _one_error(result)
    assert line.startswith(f"Error: {model}: basis_names is a"), line
    assert how.split()[0] in line
    with pytest.raises(ModelFormatError, match="basis_names is a"):
        GeometryImageModel.from_file(model)


@pytest.mark.parametrize("how", ["external link", "soft link", "virtual dataset"])
def test_the_runtime_refuses_links_without_the_probe(how, tmp_path, monkeypatch):
    """Where there is no fork (Windows) the child-process probe does not run: the reader's own
    check still refuses links out of the file before any dataset is read."""
    from mmstn_runtime.core import model as model_module

    model, secret = _model(tmp_path), _secret_file(tmp_path)
    _point_basis_names_elsewhere(model, secret, how)
    monkeypatch.setattr(model_module, "probe_readable", lambda path: None)
    with pytest.raises(ModelFormatError, match=f"{re.escape(str(model))}: basis_names is a"):
        GeometryImageModel.from_file(model)


def test_external_storage_is_refused(tmp_path):
    """A dataset whose raw data lives in another file (here: any local file) is not read."""
    model = _model(tmp_path)
    raw = tmp_path / "raw.bin"
    raw.write_bytes(np.full(6 * 5 * 3, 7.0, np.float32).tobytes())
    with h5py.File(model, "r+") as f:
        del f["mean"]
        f.create_dataset("mean", shape=(6, 5, 3), dtype=np.float32, external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
    line = _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)]))
    assert line.startswith(f"Error: {model}: mean has external storage in"), line
    with pytest.raises(ModelFormatError, match="mean has external storage"):
        GeometryImageModel.from_file(model)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_external_storage_on_a_fifo_does_not_hang(tmp_path):
    model = _model(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with h5py.File(model, "r+") as f:
        del f["mean"]
        f.create_dataset("mean", shape=(6, 5, 3), dtype=np.float32, external=[(str(fifo), 0, h5py.h5f.UNLIMITED)])
    code = ("import sys; from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError\n"
            "try:\n    GeometryImageModel.from_file(sys.argv[1])\n"
            "except ModelFormatError as e:\n    print(e)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for args in ([sys.executable, "-m", "mmstn_assets.cli", "inspect", str(model)],
                 [sys.executable, "-c", code, str(model)]):
        try:
            done = subprocess.run(args, capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{args[1:3]} hung on a FIFO")
        assert "mean has external storage" in done.stdout + done.stderr, done.stdout + done.stderr


def test_a_nan_in_mean_is_refused_by_the_runtime(tmp_path):
    """(Written with h5py, no checksum, as an old or foreign file would be.)"""
    from tests.runtime.fixture_model import write_fixture_model

    path = write_fixture_model(tmp_path / "nan.h5", 8, 8, 2)
    with h5py.File(path, "r+") as f:
        f["mean"][3, 4, 1] = np.nan
    with pytest.raises(ModelFormatError, match=r"'mean' has 1 NaN/Inf value"):
        GeometryImageModel.from_file(path)
    result = CliRunner().invoke(mmstn, ["synth", str(path), "-n", "1", "-o", str(tmp_path / "s"),
                                        "--size", "24", "--no-progress"])
    assert _one_error(result).startswith(f"Error: {path}: dataset 'mean' has 1 NaN/Inf")
    assert not (tmp_path / "s").exists()


def test_an_all_nan_basis_is_refused_by_fit(tmp_path):
    from tests.runtime.fixture_model import write_fixture_model

    path = write_fixture_model(tmp_path / "nan.h5", 8, 8, 2)
    with h5py.File(path, "r+") as f:
        f["basis"][...] = np.nan
    image = tmp_path / "face.png"
    from PIL import Image
    Image.new("RGB", (64, 64)).save(image)
    pts = tmp_path / "face.pts"
    pts.write_text("version: 1\nn_points: 68\n{\n" + "".join(f"{10 + i % 9 * 5} {10 + i // 9 * 5}\n" for i in range(68)) + "}\n")
    result = CliRunner().invoke(mmstn, ["fit", str(path), "--image", str(image), "--landmarks", str(pts),
                                        "--out", str(tmp_path / "out")])
    assert _one_error(result).startswith(f"Error: {path}: dataset 'basis' has 384 NaN/Inf"), result.output
    assert not (tmp_path / "out").exists()


def test_flipped_bits_are_caught_by_the_checksum(tmp_path):
    """A finite but corrupted value (1e27 mm) is caught by inspect and by from_file."""
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        f["basis"][1, 2, 3, 0] = 1e27
    line = _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)]))
    assert line == (f"Error: {model}: the datasets do not match the stored datasets_sha256 "
                    "(the file is corrupt or was changed after it was written)")
    with pytest.raises(ModelFormatError, match="do not match the stored datasets_sha256"):
        GeometryImageModel.from_file(model)


def test_the_checksum_covers_a_dataset_added_later(tmp_path):
    """Any dataset counts, also one this code does not know (e.g. a future contour set)."""
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        f["contours/right"] = np.arange(4, dtype=np.int32)
    assert geometry_image.validate_file(model)[0].startswith("the datasets do not match")
    with pytest.raises(ModelFormatError, match="do not match"):
        GeometryImageModel.from_file(model)


def test_a_fresh_file_verifies_and_both_packages_agree(tmp_path):
    model = _model(tmp_path)
    result = CliRunner().invoke(assets_cli, ["inspect", str(model)])
    assert result.exit_code == 0 and "valid, checksum verified" in result.output, result.output
    with h5py.File(model) as f:
        stored = f.attrs["datasets_sha256"]
        assert geometry_image.datasets_sha256(f) == shared_safe.datasets_sha256(f) == stored
    GeometryImageModel.from_file(model)


def test_a_file_without_checksum_still_loads(tmp_path):
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        del f.attrs["datasets_sha256"]
        f["basis"][0, 0, 0, 0] = 5.0  # undetectable without a checksum, and accepted
    result = CliRunner().invoke(assets_cli, ["inspect", str(model)])
    assert result.exit_code == 0 and "no checksum" in result.output, result.output
    result = CliRunner().invoke(assets_cli, ["inspect", str(model), "--json"])
    assert '"checksum": "no checksum"' in result.output
    GeometryImageModel.from_file(model)


@pytest.mark.parametrize("edit, message", [
    (lambda f: f.attrs.__setitem__("format_version", "one"), "attribute format_version is 'one', expected an integer"),
    (lambda f: f.attrs.__setitem__("height", "six"), "attribute height is 'six', expected an integer"),
    (lambda f: (f.__delitem__("mean"), f.create_group("mean")), "mean is a group, expected a dataset"),
])
def test_inspect_on_malformed_attributes_is_one_line(edit, message, tmp_path):
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        edit(f)
    assert _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)])) == f"Error: {model}: {message}"


@pytest.mark.parametrize("reader", ["bfm2017", "matlab v7.3", "embedding"])
def test_the_other_hdf5_readers_refuse_links_out_of_the_file(reader, tmp_path):
    from mmstn_assets import matlab, stage_file
    from mmstn_assets.errors import AssetError
    from mmstn_assets.sources import bfm2017

    secret = _secret_file(tmp_path)
    path = tmp_path / "input.h5"
    with h5py.File(path, "w") as f:
        f["shape/model/mean"] = h5py.ExternalLink(str(secret), "names")
    read = {"bfm2017": lambda: bfm2017.read_bfm2017(path),
            "matlab v7.3": lambda: matlab._load_v73(path, None),
            "embedding": lambda: stage_file.read_prepared(path)}[reader]
    with pytest.raises(AssetError, match="shape/model/mean is an external link to"):
        read()


def test_the_asset_readers_use_the_shared_safe_hdf5():
    """One copy of the link/VDS/external checks and the checksum: every asset module that
    reads or writes HDF5 uses mmstn_format.safe_hdf5's functions (torch-free)."""
    from mmstn_assets import matlab, stage_file
    from mmstn_assets.sources import bfm2017

    assert geometry_image.unsafe_object is shared_safe.unsafe_object
    assert geometry_image.datasets_sha256 is shared_safe.datasets_sha256
    assert stage_file.unsafe_object is shared_safe.unsafe_object
    from mmstn_runtime.core import model as runtime_model

    assert runtime_model.unsafe_object is shared_safe.unsafe_object  # the reader's, the same
    for module in (matlab, bfm2017):  # imported where used
        assert "from mmstn_format.safe_hdf5 import unsafe_object" in inspect.getsource(module)


def _crafted(tmp_path, edit) -> Path:
    """A valid model edited by ``edit(f)`` with its checksum rewritten, as a crafted or
    damaged-then-resaved file would be: only the value checks can catch it."""
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        edit(f)
        f.attrs["datasets_sha256"] = shared_safe.datasets_sha256(f)
    return model


def _set(key, index, value):
    def edit(f):
        a = f[key][()]
        a[index] = value
        del f[key]
        f[key] = a
    return edit


@pytest.mark.parametrize("key, index, value", [
    ("mean", (1, 1, 0), 3e38), ("basis", (0, 1, 1, 2), -3e38), ("mean", (2, 3, 2), 2e4),
    ("source/vertices", (3, 1), 3e38)])
def test_a_finite_absurd_length_is_refused_by_both_readers(key, index, value, tmp_path):
    """Issue 18: 3e38 in mean or basis is finite, passed inspect and broke training at step 1.
    Lengths are bounded by mmstn_format.ranges.MAX_ABS_MM (1e4 mm; 2e4 is just over it)."""
    from mmstn_format.ranges import MAX_ABS_MM

    model = _crafted(tmp_path, _set(key, index, value))
    line = _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)]))
    assert line == f"Error: {model}: {key} holds |value| {abs(value):.3g} mm, over the {MAX_ABS_MM:g} mm a face model may hold"
    if key != "source/vertices":  # the runtime does not read the source mesh
        with pytest.raises(ModelFormatError, match="^" + re.escape(f"{model}: dataset '{key}' holds |value| {abs(value):.3g} mm, over")):
            GeometryImageModel.from_file(model)
        result = CliRunner().invoke(mmstn, ["synth", str(model), "-n", "1", "-o", str(tmp_path / "s"),
                                            "--size", "24", "--no-progress"])
        assert _one_error(result).startswith(f"Error: {model}: dataset '{key}' holds |value|")
    image = small_image()  # and the writer refuses to write it
    getattr(image, key.replace("source/", "source_"))[index] = value
    with pytest.raises(geometry_image.AssetError, match=rf"refusing to write an invalid model: {key} holds"):
        geometry_image.write_model(tmp_path / "again.h5", image)
    assert not (tmp_path / "again.h5").exists()


def test_lengths_at_the_bound_are_accepted(tmp_path):
    from mmstn_format.ranges import MAX_ABS_MM

    model = _crafted(tmp_path, lambda f: (_set("mean", (1, 1, 0), MAX_ABS_MM)(f), _set("basis", (0, 0, 0, 0), -MAX_ABS_MM)(f)))
    assert CliRunner().invoke(assets_cli, ["inspect", str(model)]).exit_code == 0
    GeometryImageModel.from_file(model)


def test_landmark_uv_outside_the_unit_square_is_refused_by_both_readers(tmp_path):
    """The runtime clamped it silently into [0, 1] (a point moved to the grid's edge)."""
    model = _crafted(tmp_path, _set("landmarks/ibug68/uv", (0, 0), 1.5))
    assert _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)])) == \
        f"Error: {model}: landmarks/ibug68/uv must lie in [0, 1]"
    with pytest.raises(ModelFormatError, match="^" + re.escape(f"{model}: landmarks/ibug68/uv must lie in [0, 1], holds 0.2..1.5") + "$"):
        GeometryImageModel.from_file(model)
    # NaN still marks an undefined point for the runtime (unavailable), as before
    (tmp_path / "nan").mkdir()
    model = _crafted(tmp_path / "nan", _set("landmarks/ibug68/uv", (0, 0), np.nan))
    assert GeometryImageModel.from_file(model).landmarks("ibug68")[1].tolist() == [False, False]


@pytest.mark.parametrize("key, value, shown", [
    ("units", np.array(["mm", "mm"], dtype=object), "an array of shape (2,)"),
    ("provenance", np.array([1.0, 2.0]), "an array of shape (2,)"),
    ("quality", np.array([[1, 2], [3, 4]]), "an array of shape (2, 2)"),
    ("format", np.array(["mmstn-geometry-image"] * 3, dtype=object), "an array of shape (3,)"),
    ("source", np.array(["sfm", "bfm"], dtype=object), "an array of shape (2,)"),
    ("provenance", 3.0, "3.0")])
def test_text_attributes_stored_as_arrays_are_one_line(key, value, shown, tmp_path):
    """Issue 18: provenance or units stored as an array gave a traceback in inspect."""
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        f.attrs[key] = value
    for args in (["inspect", str(model)], ["inspect", str(model), "--json"]):
        assert _one_error(CliRunner().invoke(assets_cli, args)) == \
            f"Error: {model}: attribute {key} is {shown}, expected a string"


@pytest.mark.parametrize("text, message", [("[1, 2]", "provenance is JSON but not an object"),
                                           ("{", "provenance is not JSON")])
def test_provenance_that_is_not_a_json_object_is_one_line(text, message, tmp_path):
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        f.attrs["provenance"] = text
    assert _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)])) == f"Error: {model}: {message}"


def test_inspect_recomputes_the_cheap_quality_figures(tmp_path):
    """Issue 18: inspect printed the stored quality attribute (which no checksum covers) as
    fact. The figures it can get from the arrays are recomputed and shown (labelled); the
    others are labelled "stored"; a stored value that disagrees is named."""
    import json

    from mmstn_assets import quality

    model = _model(tmp_path)
    image = geometry_image.read_model(model)
    honest = quality.recompute(image.mean, image.valid)
    lie = {**honest, "flipped_triangles": 0, "grid_coverage": 1.0, "valid_fraction": 0.5,
           "mirror_error_mm": {**honest["mirror_error_mm"], "max": 2.5}}
    with h5py.File(model, "r+") as f:
        f.attrs["quality"] = json.dumps(lie)
    out = CliRunner().invoke(assets_cli, ["inspect", str(model)])
    assert out.exit_code == 0, out.output
    m = honest["mirror_error_mm"]
    assert f"mirror error mm: median {m['p50']:.3f}, p95 {m['p95']:.3f}, max {m['max']:.3f} (recomputed)" in out.output
    assert "valid 100.00 % (hole 0.00 %), NaN 0 (recomputed)" in out.output
    assert "flipped triangles 0, grid coverage 100.00 % (stored)" in out.output
    assert m["max"] == 0.0  # the small model is mirror-symmetric
    disagree = out.output.splitlines()[-1]
    assert disagree.startswith("  the stored quality disagrees with the file's arrays (shown: recomputed): ")
    assert "valid_fraction stored 0.5, recomputed 1" in disagree and "mirror_error_mm.max stored 2.5, recomputed 0" in disagree
    doc = json.loads(CliRunner().invoke(assets_cli, ["inspect", str(model), "--json"]).output)
    assert doc["quality"]["valid_fraction"] == 1.0 and doc["quality"]["mirror_error_mm"] == m
    assert doc["quality_recomputed"] == sorted(quality.RECOMPUTED) and len(doc["quality_stored_disagrees"]) == 2
    # the figures as the build stores them (float64 before the float32 write) agree
    with h5py.File(model, "r+") as f:
        f.attrs["quality"] = json.dumps(quality.recompute(small_image().mean, small_image().valid))
    out = CliRunner().invoke(assets_cli, ["inspect", str(model)])
    assert out.exit_code == 0 and "disagrees" not in out.output and "(recomputed)" in out.output
