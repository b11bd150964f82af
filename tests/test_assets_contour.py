"""The jaw contour curves of the asset pipeline (mmstn_assets.contour) on the real SFM."""

import shutil

import numpy as np
import pytest

from mmstn_assets import contour, geometry_image, pipeline, stage_file
from mmstn_assets.errors import AssetError
from tests.conftest import SFM_DIR, needs_sfm

pytestmark = needs_sfm


def test_build_writes_sixteen_curves(sfm_build):
    """16 curves (iBUG 1-8, 10-17; the chin is the fixed vertex), each starting on the
    boundary of the embedding (eos's contour lies on the SFM's outer boundary), nodes on the
    grid, one step apart, and stored in the file."""
    path, image, _ = sfm_build
    curves = image.contours["ibug68"]
    assert sorted(curves.point.tolist()) == list(range(8)) + list(range(9, 17))
    h, w = image.height, image.width
    for k in range(16):
        nodes = curves.uv[k, : curves.count[k]] * [w - 1, h - 1]
        np.testing.assert_allclose(nodes, np.rint(nodes), atol=1e-9)
        assert np.abs(np.diff(np.rint(nodes), axis=0)).max() == 1  # no gaps
        u, v = curves.uv[k, 0]
        assert min(u, 1 - u, 1 - v) < 1e-9  # the outer end is on the boundary (sides or bottom)
        assert curves.count[k] > 50
    np.testing.assert_allclose(np.linalg.norm(curves.outward, axis=1), 1.0)
    stored = geometry_image.read_model(path).contours["ibug68"]
    np.testing.assert_allclose(stored.uv, curves.uv, atol=1e-6)
    np.testing.assert_array_equal(stored.count, curves.count)


def test_remesh_from_the_stage_file_keeps_the_curves(sfm_build, tmp_path):
    """flatten -> embedding file -> remesh gives the same curves as build."""
    _, image, prepared = sfm_build
    stage_file.write_prepared(tmp_path / "embedding.h5", prepared)
    again = pipeline.to_geometry_image(stage_file.read_prepared(tmp_path / "embedding.h5"), 224)
    a, b = again.contours["ibug68"], image.contours["ibug68"]
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_allclose(a.uv, b.uv)
    np.testing.assert_allclose(a.frontal, b.frontal)


def test_source_without_contour_file_builds_without_curves(tmp_path):
    """Without the eos contour json the model has no curves (the jaw stays unavailable)."""
    folder = tmp_path / "sfm"
    shutil.copytree(SFM_DIR, folder, ignore=shutil.ignore_patterns("sfm_model_contours.json"))
    image, _ = pipeline.build("sfm", tmp_path / "model.h5", 64, 2, 1, show_progress=False, folder=folder)
    assert image.contours == {}
    assert geometry_image.read_model(tmp_path / "model.h5").contours == {}


def test_bad_contour_file_names_it(tmp_path):
    bad = tmp_path / "contours.json"
    bad.write_text('{"model_contour": {"right_contour": [1, 2]}}')
    with pytest.raises(AssetError) as err:
        contour.read_eos_contours(bad, 100)
    assert str(bad) in str(err.value) and "left_contour" in str(err.value)
    bad.write_text('{"model_contour": {"right_contour": [1, 2], "left_contour": [3, 400]}}')
    with pytest.raises(AssetError, match="outside 0..99"):
        contour.read_eos_contours(bad, 100)


def test_inspect_reports_the_curves(sfm_build):
    from click.testing import CliRunner

    from mmstn_assets.cli import main

    path, _, _ = sfm_build
    result = CliRunner().invoke(main, ["inspect", str(path)])
    assert result.exit_code == 0 and "jaw contour ibug68: 16 curves" in result.output
    result = CliRunner().invoke(main, ["inspect", str(path), "--json"])
    assert '"contour_curves": 16' in result.output
