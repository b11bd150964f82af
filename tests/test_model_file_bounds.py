"""What a model file declares is bounded by its size, and its lengths must be in mm (issue 18).

An 843 KB file claiming huge datasets made `mmstn-assets inspect` take 6.3 GB and 14 s: a
chunked dataset may declare any shape and store one chunk, and gzip holds megabytes of zeros
in a few kilobytes. Every reader (inspect, GeometryImageModel.from_file, mmstn fit) refuses,
before reading any value, a file whose datasets and attributes claim more than
mmstn_format.safe_hdf5.MAX_EXPANSION times its size plus CLAIM_SLACK_BYTES. And the runtime
reads every length as mm, so it refuses a model whose ``units`` are not "mm" (inspect did;
the runtime loaded a file in cm without a word)."""
from __future__ import annotations

import re
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from mmstn_assets import geometry_image
from mmstn_assets.cli import main as assets_cli
from mmstn_format import safe_hdf5
from mmstn_runtime.cli.main import main as mmstn
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
from tests.test_assets_model_file import small_image

MB = 1 << 20


def _model(tmp_path, name="m.h5") -> Path:
    path = tmp_path / name
    geometry_image.write_model(path, small_image())
    return path


def _photo(tmp_path):
    """A 64 x 64 photo and 68 landmarks in it (fit needs one; the model is refused first)."""
    from PIL import Image

    image = tmp_path / "face.png"
    Image.fromarray(np.full((64, 64, 3), 128, np.uint8)).save(image)
    rng = np.random.default_rng(0)
    pts = tmp_path / "face.pts"
    pts.write_text("version: 1\nn_points: 68\n{\n"
                   + "".join(f"{x:.2f} {y:.2f}\n" for x, y in rng.uniform(16, 48, (68, 2)))
                   + "}\n")
    return image, pts


def _one_error(result):
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


def _sparse_60gb(f):
    # chunked, declared 60 GB, one chunk stored (the file grows by about 600 KB)
    d = f.create_dataset("extra/huge", shape=(100_000, 224, 224, 3), dtype="f4",
                         chunks=(1, 224, 224, 3))
    d[0] = 1.0


def _gzip_zeros(f):
    # 40 MB of zeros, gzip: about 40 KB in the file; under the previous per-dataset bound
    # (64 times the file's size plus 64 MB) it was read whole
    d = f.create_dataset("extra/zeros", shape=(10, MB), dtype="f4", chunks=(1, MB),
                         compression="gzip", compression_opts=1)
    for i in range(10):
        d[i] = 0.0


def _many_under_one_bound(f):
    # 12 datasets of 8 MB declared, none stored: each under the previous per-dataset bound,
    # 96 MB in all (the hostile probe's 16 GB in an 8 MB file took 81 s and 870 MB)
    for i in range(12):
        f.create_dataset(f"extra/x{i:02d}", shape=(2 * MB,), dtype="f4", chunks=(MB // 4,))


def _vlen_strings(f):
    # 2 M empty strings declared: 16 MB of pointers, 2 M Python objects when read
    f.create_dataset("extra/names", shape=(2 * MB,), dtype=h5py.string_dtype(), chunks=(4096,))


CASES = {"sparse 60 GB": (_sparse_60gb, "extra/huge", 60_211_200_000),
         "gzip zeros": (_gzip_zeros, "extra/zeros", 40 * MB),
         "many datasets": (_many_under_one_bound, "extra/x11", 8 * MB),
         "vlen strings": (_vlen_strings, "extra/names", 64 * 2 * MB)}


def _claiming(tmp_path, case) -> Path:
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        CASES[case][0](f)
        del f.attrs[safe_hdf5.CHECKSUM_ATTR]  # no checksum: only the bound can refuse it
    return model


@pytest.mark.parametrize("case", list(CASES))
def test_a_file_claiming_more_than_it_can_hold_is_refused_by_every_reader(case, tmp_path):
    model = _claiming(tmp_path, case)
    size = model.stat().st_size
    assert size < 2 * MB
    _, largest, largest_bytes = CASES[case]
    limit = safe_hdf5.MAX_EXPANSION * size + safe_hdf5.CLAIM_SLACK_BYTES
    message = re.escape(f"{model}: its datasets and attributes claim ") + r"\d+" + re.escape(
        f" bytes ({largest}: {largest_bytes}), more than a {size}-byte file can hold (at most "
        f"{limit}; refused before reading)")
    image, pts = _photo(tmp_path)
    start = time.monotonic()
    with pytest.raises(ModelFormatError, match="^" + message + "$"):
        GeometryImageModel.from_file(model)
    assert re.fullmatch("Error: " + message, _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model)])))
    assert re.fullmatch("Error: " + message, _one_error(CliRunner().invoke(assets_cli, ["inspect", str(model), "--json"])))
    result = CliRunner().invoke(mmstn, ["fit", str(model), "--image", str(image), "--landmarks", str(pts),
                                        "--out", str(tmp_path / "o")])
    assert re.fullmatch("Error: " + message, _one_error(result))
    assert not (tmp_path / "o").exists()
    assert time.monotonic() - start < 10  # about 0.3 s here, four readers


def test_the_bound_is_checked_before_any_value_is_read(tmp_path, monkeypatch):
    """The probe's child is forked, so a Dataset read that raises here raises there too: the
    refusal must come before any read (the previous probe read datasets while it visited)."""
    model = _claiming(tmp_path, "gzip zeros")

    def no_reading(self, *args, **kwargs):
        raise AssertionError("a value was read")

    monkeypatch.setattr(h5py.Dataset, "__getitem__", no_reading)
    assert safe_hdf5.probe_readable(model).startswith("its datasets and attributes claim ")


def test_the_bound_itself(tmp_path):
    """At the limit a file passes, one byte over it does not; what is counted: every dataset
    and attribute, vlen elements at 64 bytes."""
    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as f:
        f.attrs["a"] = np.zeros(10, np.float64)  # 80
        f.create_dataset("g/u8", shape=(1000,), dtype="u1", chunks=(100,))  # 1000
        f["g"].attrs["b"] = np.int32(1)  # 4
        f.create_dataset("s", shape=(3,), dtype=h5py.string_dtype(), chunks=(3,))  # 3 * 64
        f.create_dataset("e", shape=(0, 5), dtype="f8")  # 0
        assert safe_hdf5.claimed_bytes(f) == (80 + 1000 + 4 + 192, "g/u8", 1000)
        slack = safe_hdf5.CLAIM_SLACK_BYTES
        safe_hdf5.CLAIM_SLACK_BYTES = 1276 - 16 * 10
        try:
            assert safe_hdf5.claim_problem(f, 10) is None
            safe_hdf5.CLAIM_SLACK_BYTES -= 1
            assert safe_hdf5.claim_problem(f, 10) == (
                "its datasets and attributes claim 1276 bytes (g/u8: 1000), more than a 10-byte "
                "file can hold (at most 1275; refused before reading)")
        finally:
            safe_hdf5.CLAIM_SLACK_BYTES = slack


def test_a_compressed_model_still_loads(tmp_path):
    """A model repacked with gzip (a real 224 x 224 build shrinks 1.6 times) is not refused."""
    source = _model(tmp_path)
    packed = tmp_path / "packed.h5"
    with h5py.File(source, "r") as s, h5py.File(packed, "w") as f:
        for key, value in s.attrs.items():
            f.attrs[key] = value

        def copy(name, obj):
            if isinstance(obj, h5py.Dataset):
                f.create_dataset(name, data=obj[()], dtype=obj.dtype, compression="gzip", shuffle=True)
        s.visititems(copy)
    model = GeometryImageModel.from_file(packed)
    assert model.height == 6 and model.width == 5
    assert CliRunner().invoke(assets_cli, ["inspect", str(packed)]).exit_code == 0


@pytest.mark.parametrize("units, said", [
    ("cm", "units are 'cm', expected 'mm' (the runtime reads every length in mm)"),
    ("µm", "units are 'µm', expected 'mm' (the runtime reads every length in mm)"),
    (b"m", "units are 'm', expected 'mm' (the runtime reads every length in mm)"),
    ("MM", "units are 'MM', expected 'mm' (the runtime reads every length in mm)"),
    (None, "the units attribute is missing, expected 'mm'"),
    (np.array(["mm", "mm"], dtype=object), "the units attribute is not a string, expected 'mm'"),
    (2.0, "the units attribute is not a string, expected 'mm'")])
def test_the_runtime_refuses_a_model_not_in_mm(units, said, tmp_path):
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:  # attributes are outside the checksum
        if units is None:
            del f.attrs["units"]
        else:
            f.attrs["units"] = units
    with pytest.raises(ModelFormatError, match="^" + re.escape(f"{model}: {said}") + "$"):
        GeometryImageModel.from_file(model)
    image, pts = _photo(tmp_path)
    result = CliRunner().invoke(mmstn, ["fit", str(model), "--image", str(image), "--landmarks", str(pts),
                                        "--out", str(tmp_path / "o")])
    assert _one_error(result) == f"Error: {model}: {said}"


def test_a_model_in_mm_loads(tmp_path):
    model = _model(tmp_path)
    with h5py.File(model, "r+") as f:
        f.attrs["units"] = np.bytes_(b"mm")  # bytes or str: the same text
    assert GeometryImageModel.from_file(model).attrs["units"] == "mm"
