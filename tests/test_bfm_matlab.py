"""The original code's model.mat and .anl landmark files, both ways; the .mat reader."""

import numpy as np
import pytest
import scipy.io
from click.testing import CliRunner

from mmstn_assets import anl, geometry_image, matlab
from mmstn_assets.cli import main
from mmstn_assets.errors import AssetError
from tests import bfm_fixtures as bf
from tests.conftest import requires

RES = 32


def original_model(path, res=RES, d=4, seed=0):
    """A model.mat as resampleModel.m writes it: vertex k at grid (row k // res, col k % res), mm, not centred.

    Vertex positions encode the grid: x = 3·col − 40 (subject's left = larger col), y = 60 − 4·row (row 0 on top).
    """
    rows, cols = np.divmod(np.arange(res * res), res)
    z = 30.0 - 0.02 * ((cols - res / 2) ** 2 + (rows - res / 2) ** 2)
    vertices = np.column_stack([3.0 * cols - 40.0, 60.0 - 4.0 * rows, z])  # (res², 3)
    basis = np.random.default_rng(seed).normal(size=(3 * res * res, d))
    scipy.io.savemat(path, {"nverts": float(res * res), "shapeMU": vertices.reshape(-1, 1), "shapePC": basis,
                            "faces": matlab.original_grid_faces(res).astype(np.float64)})
    return vertices, basis


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_vertex_order_and_frame(tmp_path):
    """Vertex k lands at row k // res, column k % res; the result is centred and its grid faces face +z."""
    vertices, basis = original_model(tmp_path / "model.mat")
    image = matlab.import_model(tmp_path / "model.mat", n_expression=1)
    mean = image.mean - np.asarray(image.provenance["imported_from"]["translation_mm"])
    np.testing.assert_allclose(mean[2, 5], vertices[2 * RES + 5])
    assert mean[0, 0, 1] > mean[-1, 0, 1] and mean[0, 0, 0] < mean[0, -1, 0]  # row 0 on top, column 0 the subject's right
    np.testing.assert_allclose(image.mean.reshape(-1, 3).mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(image.basis[3, 2, 5], basis[3 * (2 * RES + 5): 3 * (2 * RES + 5) + 3, 3])
    assert image.n_identity == 3 and image.basis_names[-1] == "exp00"
    m = image.mean.reshape(-1, 3)
    f = image.faces
    assert (np.cross(m[f[:, 1]] - m[f[:, 0]], m[f[:, 2]] - m[f[:, 0]])[:, 2] > 0).all()
    assert problems_free(image)


def problems_free(image) -> bool:
    return geometry_image.validate_arrays(image) == []


def test_import_export_round_trip(tmp_path):
    """model.mat → model.h5 → model.mat reproduces shapeMU, shapePC (float32) and the original's faces; .anl too."""
    vertices, basis = original_model(tmp_path / "model.mat")
    anl_in = tmp_path / "Landmarks21_32.anl"
    anl_in.write_text("%21 Landmark points res=32\n%\n" + "\n".join(str(i) for i in range(10, 31)) + "\n")
    result = run("import-matlab", tmp_path / "model.mat", "-o", tmp_path / "model.h5", "--n-expression", 2, "--landmarks", f"aflw21={anl_in}")
    assert result.exit_code == 0, result.output
    assert "32x32 grid, 2 identity + 2 expression components, landmark sets: aflw21" in result.output
    result = run("export-matlab", tmp_path / "model.h5", "-o", tmp_path / "again.mat", "--landmarks-dir", tmp_path / "out")
    assert result.exit_code == 0, result.output
    again = scipy.io.loadmat(tmp_path / "again.mat")
    np.testing.assert_allclose(again["shapeMU"].ravel(), vertices.ravel(), atol=1e-5)
    np.testing.assert_allclose(again["shapePC"], basis.astype(np.float32), rtol=0, atol=0)
    original = scipy.io.loadmat(tmp_path / "model.mat")
    np.testing.assert_array_equal(again["faces"], original["faces"])
    assert int(again["nverts"][0, 0]) == RES * RES
    index, available = anl.read_anl(tmp_path / "out" / "Landmarks21_32.anl", RES * RES)
    np.testing.assert_array_equal(index + 1, np.arange(10, 31))
    assert available.all()
    model = geometry_image.read_model(tmp_path / "model.h5")
    assert model.landmarks["aflw21"].names[0] == "LeftBrowLeftCorner"
    np.testing.assert_allclose(model.landmarks["aflw21"].uv[0], [9 / 31, 0.0])  # vertex 10 (1-based) = row 0, col 9


def test_original_faces_formula():
    faces = matlab.original_grid_faces(3)
    # MATLAB: i=1, j=1: [sub2ind(1,1), sub2ind(2,1), sub2ind(1,2)] = [1 2 4]; [sub2ind(2,2), sub2ind(1,2), sub2ind(2,1)] = [5 4 2]
    np.testing.assert_array_equal(faces[:2], [[1, 2, 4], [5, 4, 2]])
    assert len(faces) == 8 and faces.max() == 9


def test_anl_reader(tmp_path):
    path = tmp_path / "x.anl"
    path.write_text("%comment\n\n3\n% mmstn unavailable: 2\n7\n1\n")
    index, available = anl.read_anl(path, 10)
    np.testing.assert_array_equal(index, [2, 6, 0])
    np.testing.assert_array_equal(available, [True, False, True])
    anl.write_anl(tmp_path / "y.anl", index, ["header"], available)
    again = anl.read_anl(tmp_path / "y.anl", 10)
    np.testing.assert_array_equal(again[0], index)
    np.testing.assert_array_equal(again[1], available)
    path.write_text("0\n")
    with pytest.raises(AssetError, match=r"line 1: vertex 0 is outside 1..10 \(.anl indices are 1-based\)"):
        anl.read_anl(path, 10)
    path.write_text("4\n11\n")
    with pytest.raises(AssetError, match="line 2: vertex 11 is outside 1..10"):
        anl.read_anl(path, 10)
    path.write_text("4.5\n")
    with pytest.raises(AssetError, match="line 1: vertex 4.5"):
        anl.read_anl(path, 10)


@requires((bf.BFM_DIR / "Landmarks68_BFM.anl").is_file(), "../shared/data/bfm is not present")
def test_the_original_bfm_anl_files():
    index, available = anl.read_anl(bf.BFM_DIR / "Landmarks68_BFM.anl", 53490)
    assert len(index) == 68 and available.all() and index[30] == 8319  # 1-based 8320: the nose tip
    index, _ = anl.read_anl(bf.BFM_DIR / "Landmarks21_BFM.anl", 53490)
    assert len(index) == 21


def test_import_errors(tmp_path):
    scipy.io.savemat(tmp_path / "model.mat", {"nverts": 1024.0, "shapeMU": np.zeros((3072, 1))})
    line = run("import-matlab", tmp_path / "model.mat", "-o", tmp_path / "o.h5").output.strip()
    assert line == f"Error: {tmp_path / 'model.mat'}: missing variable 'shapePC' (expected nverts, shapeMU, shapePC)"
    scipy.io.savemat(tmp_path / "model.mat", {"nverts": 1000.0, "shapeMU": np.zeros((3000, 1)), "shapePC": np.zeros((3000, 1))})
    assert "nverts = 1000 is not the square of a grid size" in run("import-matlab", tmp_path / "model.mat", "-o", tmp_path / "o.h5").output
    original_model(tmp_path / "model.mat")
    (tmp_path / "bad.anl").write_text("1025\n")
    line = run("import-matlab", tmp_path / "model.mat", "-o", tmp_path / "o.h5", "--landmarks", f"x={tmp_path / 'bad.anl'}").output.strip()
    assert line == f"Error: {tmp_path / 'bad.anl'}: line 1: vertex 1025 is outside 1..1024 (.anl indices are 1-based)"
    result = run("import-matlab", tmp_path / "model.mat", "-o", tmp_path / "o.h5", "--landmarks", "nofile")
    assert result.exit_code == 2 and "expected NAME=FILE.anl" in result.output
    assert not (tmp_path / "o.h5").exists()
    (tmp_path / "junk.mat").write_bytes(b"\x00" * 300)
    assert "cannot read MATLAB file" in run("import-matlab", tmp_path / "junk.mat", "-o", tmp_path / "o.h5").output


def test_v73_model_mat(tmp_path):
    """import-matlab reads a v7.3 model.mat (HDF5, transposed storage) like the v5 one."""
    vertices, basis = original_model(tmp_path / "model.mat")
    bf.write_v73_mat(tmp_path / "v73.mat", {"nverts": np.array([[float(RES * RES)]]), "shapeMU": vertices.reshape(-1, 1), "shapePC": basis})
    a = matlab.import_model(tmp_path / "model.mat")
    b = matlab.import_model(tmp_path / "v73.mat")
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.basis, b.basis)
