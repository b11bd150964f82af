"""BFM-scale builds (53490 vertices) at 224×224 on the fixture files: quality figures, time, --uv, Make."""

import os
import shutil
import subprocess
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from mmstn_assets.errors import AssetError
from click.testing import CliRunner

from mmstn_assets import geometry_image, matlab, pipeline
from mmstn_assets.cli import main
from tests import bfm_fixtures as bf
from tests.conftest import requires, symmetric_disk

pytestmark = requires((bf.BFM_DIR / "BFM_UV.mat").is_file(), "../shared/data/bfm is not present")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return bf.bfm_files(tmp_path_factory)


@pytest.fixture(scope="module")
def ours(files):
    """(prepared, image, seconds) of the 3DDFA-expression BFM fixture with our own embedding."""
    start = time.perf_counter()
    prepared = pipeline.run_prepare("bfm2009", 5, 5, show_progress=False, bfm=files["bfm"], expressions=files["tddfa"])
    image = pipeline.to_geometry_image(prepared, 224)
    geometry_image.write_model(files["folder"] / "ours.h5", image)
    return prepared, image, time.perf_counter() - start


def test_acceptance_figures(ours):
    """The SFM build's figures: 0 flips, full coverage, mirror error and cell areas within the paper's, landmarks < 0.5 mm."""
    prepared, image, _ = ours
    q = image.quality
    assert prepared.report["symmetric_topology"] and prepared.report["weights"] == "cotangent"
    assert q["flipped_triangles"] == 0 and q["grid_coverage"] == 1.0 and q["nan_values"] == 0
    assert prepared.report["mirror_mode"] == "right half flattened, left half by mirror projection onto it"
    # measured 0.248 / 0.417 mm; bounds near that catch a fall-back to a worse embedding
    assert q["mirror_error_mm"]["p50"] <= 0.30 and q["mirror_error_mm"]["p95"] <= 0.50
    assert q["cell_area_ratio"]["p5"] >= 0.57 and q["cell_area_ratio"]["p95"] <= 1.78  # the paper's BFM figures
    for name in ("aflw21", "ibug68", "ibug68_eos"):
        assert q["landmark_error_mm"][name]["mean"] <= 0.15
    assert image.basis_names == ["id00", "id01", "id02", "id03", "id04", "exp00", "exp01", "exp02", "exp03", "exp04"]
    assert image.provenance["parameters"]["expression_scale"] == "as-is"
    assert int(image.landmarks["aflw21"].available.sum()) == 21  # the BFM has ears


def test_our_embedding_against_the_paper_uv(ours):
    """Our embedding of the fixture mesh is close to BFM_UV.mat (the figure reported in docs/bfm.md)."""
    prepared, _, _ = ours
    paper = matlab.read_paper_uv(bf.BFM_DIR / "BFM_UV.mat")
    difference = np.abs(prepared.uv[: len(paper)] - paper)
    assert difference.mean() < 0.02 and difference.max() < 0.1
    # the 'surface' mirror mode mirrors through the geometry, so mirror pairs are mirrored in uv up to the mean's asymmetry
    np.testing.assert_allclose(prepared.uv[prepared.mirror[:53490], 0], 1 - prepared.uv[:53490, 0], atol=2e-3)


def test_uv_paper_reproduces_the_given_embedding_exactly(files):
    """--uv paper: source uv equals (U, 1 − V) of BFM_UV.mat bit for bit; landmarks sit at their vertices' uv."""
    prepared = pipeline.run_prepare("bfm2009", 3, 2, show_progress=False, bfm=files["bfm"], expressions=files["tddfa"], uv="paper")
    paper = bf.paper_uv()
    np.testing.assert_array_equal(prepared.uv[:53490], np.column_stack([paper[:, 0], 1.0 - paper[:, 1]]))
    assert prepared.report["weights"] == "given" and prepared.report["flipped_triangles"] == 0
    assert prepared.provenance["parameters"]["uv"] == "given" and any(i["name"] == "BFM_UV.mat" for i in prepared.provenance["inputs"])
    marks = prepared.landmarks["ibug68"]
    np.testing.assert_array_equal(marks.uv, prepared.uv[marks.vertex])
    image = pipeline.to_geometry_image(prepared, 112)
    assert image.quality["grid_coverage"] == 1.0 and image.quality["flipped_triangles"] == 0


def test_uv_npy_on_a_mesh_with_a_hole(tmp_path):
    """A .npy embedding is used as given; closed-hole vertices get the Laplace extension of it."""
    vertices, faces, _ = symmetric_disk()
    uv = np.column_stack([(vertices[:, 0] + 50) / 100, (50 - vertices[:, 1]) / 100])
    np.save(tmp_path / "uv.npy", uv)
    from mmstn_assets.linear_model import LinearFaceModel
    from mmstn_assets.prepare import prepare

    model = LinearFaceModel(vertices, faces, np.zeros((1, len(vertices), 3)), np.zeros((0, len(vertices), 3)), ["id00"], [], {}, "generic", [])
    given, _ = pipeline.load_uv(tmp_path / "uv.npy")
    prepared = prepare(model, 1, 0, uv=given)
    np.testing.assert_array_equal(prepared.uv[: len(vertices)], uv)
    assert prepared.report["new_vertices"] > 0
    assert np.all((prepared.uv[len(vertices):] > 0.3) & (prepared.uv[len(vertices):] < 0.7))
    with pytest.raises(AssetError, match=r"the embedding must be \(169, 2\)"):
        prepare(model, 1, 0, uv=uv[:-1])


def test_uv_of_the_wrong_size_is_a_one_line_error(tmp_path):
    vertices, faces, _ = symmetric_disk()
    import trimesh

    trimesh.Trimesh(vertices, faces, process=False).export(tmp_path / "m.ply")
    np.savez(tmp_path / "b.npz", identity=np.zeros((1, len(vertices), 3)))
    result = CliRunner().invoke(main, ["build", "--source", "generic", "--mesh", str(tmp_path / "m.ply"), "--basis", str(tmp_path / "b.npz"),
                                       "--n-expression", "0", "--n-identity", "1", "--uv", "paper", "--quiet", "-o", str(tmp_path / "o.h5")])
    assert result.exit_code == 1
    assert result.output.strip().endswith("BFM_UV.mat: --uv: the embedding is (53490, 2), the generic mesh has 169 vertices")


def test_export_and_import_our_build(ours, tmp_path):
    """export-matlab → import-matlab gives the same model (float32) and landmark grid vertices."""
    _, image, _ = ours
    source = tmp_path / "ours.h5"
    geometry_image.write_model(source, image)
    runner = CliRunner()
    result = runner.invoke(main, ["export-matlab", str(source), "-o", str(tmp_path / "model.mat"), "--landmarks-dir", str(tmp_path / "lm")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "lm" / "Landmarks21_224.anl").is_file() and (tmp_path / "lm" / "Landmarks68_224.anl").is_file()
    result = runner.invoke(main, ["import-matlab", str(tmp_path / "model.mat"), "-o", str(tmp_path / "back.h5"), "--n-expression", "5",
                                  "--landmarks", f"aflw21={tmp_path / 'lm' / 'Landmarks21_224.anl'}"])
    assert result.exit_code == 0, result.output
    back = geometry_image.read_model(tmp_path / "back.h5")
    shift = np.asarray(back.provenance["imported_from"]["translation_mm"])
    np.testing.assert_allclose(back.mean - shift, image.mean, atol=1e-4)
    np.testing.assert_array_equal(back.basis, image.basis.astype(np.float32))
    assert back.basis_names == image.basis_names
    snapped = matlab.nearest_grid_vertex(image.landmarks["aflw21"].uv.astype(np.float64), 224)
    np.testing.assert_allclose(back.landmarks["aflw21"].uv, np.column_stack([snapped % 224, snapped // 224]) / 223.0, atol=1e-7)


@requires(shutil.which("make") is not None and (REPO / ".venv" / ".installed").is_file(),
          "make or an installed .venv (.venv/.installed, `make venv`) is missing")
def test_make_model_bfm2009_and_bfm2017(files, tmp_path):
    """`make model SOURCE=bfm2009 BFM=... EXP=... UV=paper` and `SOURCE=bfm2017 BFM=...` build and inspect."""
    build = tmp_path / "build"
    env = {**os.environ, "PATH": os.environ.get("PATH", "")}
    run = lambda *args: subprocess.run(["make", "-C", str(REPO), "-o", ".venv/.installed", "model", f"BUILD={build}", "SIZE=112", *args],  # noqa: E731
                                       capture_output=True, text=True, env=env, timeout=300)
    result = run("SOURCE=bfm2009", f"BFM={files['bfm']}", f"EXP={files['tddfa']}", "UV=paper")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "bfm2009 geometry image 112x112" in result.stdout and "schema v1: valid" in result.stdout
    with h5py.File(build / "model.h5") as f:
        assert f["basis"].shape == (10, 112, 112, 3)
    vertices, faces, _ = symmetric_disk(n=15)
    unit = np.linalg.qr(np.random.default_rng(5).normal(size=(3 * len(vertices), 12)))[0].T.reshape(12, -1, 3)
    h5 = bf.write_bfm2017_h5(tmp_path / "bfm2017-fixture.h5", vertices, faces, unit[:6], np.linspace(9, 1, 6), unit[6:], np.linspace(1, 0.1, 6))
    result = run("SOURCE=bfm2017", f"BFM={h5}")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "bfm2017 geometry image 112x112, 5 identity + 5 expression" in result.stdout
