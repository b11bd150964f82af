"""BFM 2009 / 2017 and 3DDFA / Deep3DFaceRecon readers on fixture files in their exact formats."""

import numpy as np
import pytest
import scipy.io
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from click.testing import CliRunner

from mmstn_assets import matlab
from mmstn_assets.cli import main
from mmstn_assets.errors import AssetError
from mmstn_assets.sources import read_bfm2009, read_bfm2017, tddfa
from tests import bfm_fixtures as bf
from tests.conftest import requires, symmetric_disk

pytestmark = requires((bf.BFM_DIR / "BFM_UV.mat").is_file(), "../shared/data/bfm is not present")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return bf.bfm_files(tmp_path_factory)


@pytest.fixture(scope="module")
def bfm_3ddfa(files):
    return read_bfm2009(files["bfm"], files["tddfa"])


def one_line_error(*args) -> str:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    return lines[0]


def test_bfm2009_units_winding_and_scaling(files, bfm_3ddfa):
    """µm → mm, shapePC·shapeEV per component, tl 1-based and reversed to +z normals."""
    model = bfm_3ddfa
    np.testing.assert_allclose(model.vertices, files["vertices"] + np.array([1.0, -4.0, 25.0]), atol=1e-3)  # float32 µm
    np.testing.assert_array_equal(model.faces, files["faces"])
    assert model.parameters["tl_winding"].startswith("reversed")
    expected = files["identity_unit"] * files["stddev"][:, None, None]
    np.testing.assert_allclose(model.identity, expected, atol=1e-4 * np.abs(expected).max())
    v = model.vertices
    normal_z = np.cross(v[model.faces[:, 1]] - v[model.faces[:, 0]], v[model.faces[:, 2]] - v[model.faces[:, 0]])[:, 2]
    assert (normal_z > 0).mean() > 0.99
    assert model.n_vertices == 53490 and len(model.identity) == 8 and len(model.expression) == 29


def test_bfm2009_keeps_a_winding_that_already_faces_plus_z(tmp_path):
    vertices, faces, _ = symmetric_disk(hole=False)
    path = bf.write_bfm2009_mat(tmp_path / "small.mat", vertices, faces[:, [0, 2, 1]], np.eye(3 * len(vertices))[:2].reshape(2, -1, 3), [1.0, 2.0])
    model = read_bfm2009(path)
    np.testing.assert_array_equal(model.faces, faces)
    assert model.parameters["tl_winding"] == "as stored" and model.landmarks == {} and model.mirror_hint is None


def test_bfm2009_landmarks_and_mirror_hint(bfm_3ddfa):
    """aflw21 / ibug68 are the .anl's 1-based indices − 1; the hint is the paper UV's exact mirror pairing."""
    model = bfm_3ddfa
    aflw = np.loadtxt(bf.BFM_DIR / "Landmarks21_BFM.anl", comments="%", dtype=np.int64)
    ibug = np.loadtxt(bf.BFM_DIR / "Landmarks68_BFM.anl", comments="%", dtype=np.int64)
    np.testing.assert_array_equal(model.landmarks["aflw21"][1], aflw - 1)
    np.testing.assert_array_equal(model.landmarks["ibug68"][1], ibug - 1)
    assert model.landmarks["aflw21"][0][0] == "LeftBrowLeftCorner" and model.landmarks["ibug68"][0][30] == "nose_bridge4"
    assert model.landmarks["ibug68_eos"][1][30] == 8319  # eos: nose tip (iBUG 31)
    hint = model.mirror_hint
    assert (hint >= 0).all() and (hint[hint] == np.arange(len(hint))).all() and (hint == np.arange(len(hint))).sum() == 220


def test_paper_uv_orientation():
    """BFM_UV.mat has V = 1 at the forehead and U = 0 on the subject's right; read_paper_uv gives ours."""
    uv = matlab.read_paper_uv(bf.BFM_DIR / "BFM_UV.mat")
    ibug = np.loadtxt(bf.BFM_DIR / "Landmarks68_BFM.anl", comments="%", dtype=np.int64) - 1
    right_eye, left_eye, chin, brow = uv[ibug[36]], uv[ibug[45]], uv[ibug[8]], uv[ibug[19]]
    assert right_eye[0] < 0.5 < left_eye[0]  # column 0 is the subject's right
    assert brow[1] < right_eye[1] < chin[1]  # row 0 is the forehead
    np.testing.assert_allclose(uv[ibug[30], 0], 0.5)  # nose tip on the midline


def test_laplace_fill_reproduces_a_harmonic_field_exactly():
    """Cotangent weights have linear precision: on a planar mesh a linear field is harmonic, so the fill returns it exactly."""
    vertices, faces, _ = symmetric_disk(n=15, hole=False, curved=False)
    rng = np.random.default_rng(4)
    a = rng.normal(size=(3, 3))
    field = vertices @ a.T + rng.normal(size=3)  # (N, 3) linear in position
    rows, cols = np.divmod(np.arange(len(vertices)), 15)
    unmapped = (np.abs(rows - 7) <= 1) & (np.abs(cols - 7) <= 3)  # a mouth-like slit of 21 vertices
    mapping = np.flatnonzero(~unmapped)
    filled = tddfa.expressions_on_bfm(vertices, faces, field[mapping][None], mapping)[0]
    np.testing.assert_allclose(filled, field, atol=1e-9)


def test_3ddfa_expressions_on_bfm(files, bfm_3ddfa):
    """Mapped vertices carry w_exp (µm → mm, unscaled); the 275 others are the cotangent-harmonic extension."""
    model, mapping = bfm_3ddfa, files["map"]
    np.testing.assert_allclose(model.expression[:, mapping], files["w_exp"], atol=1e-5 * np.abs(files["w_exp"]).max())
    unmapped = np.setdiff1d(np.arange(53490), mapping)
    assert len(unmapped) == 275
    import igl

    laplacian = sp.csr_matrix(igl.cotmatrix(model.vertices, model.faces))
    l_uu = laplacian[unmapped][:, unmapped]
    l_uk = laplacian[unmapped][:, mapping]
    for k in (0, 13, 28):
        independent = spla.spsolve(l_uu.tocsc(), -(l_uk @ model.expression[k, mapping]))
        np.testing.assert_allclose(model.expression[k, unmapped], independent, atol=1e-9)
        rim = np.abs(model.expression[k, mapping]).max()
        assert np.abs(model.expression[k, unmapped]).max() <= rim  # no overshoot: a smooth fill
    assert model.parameters["expression_scale"] == "as-is" and model.parameters["expression_filled_vertices"] == 275


def test_3ddfa_sigma_scale(files, bfm_3ddfa):
    scaled = read_bfm2009(files["bfm"], files["tddfa"], expression_scale="sigma")
    np.testing.assert_allclose(scaled.expression, bfm_3ddfa.expression * files["sigma"][:, None, None], rtol=1e-6, atol=1e-9)
    assert scaled.parameters["expression_scale"] == "sigma"


def test_deep3dface_expressions(files):
    """Exp_Pca.bin components × std_exp (the format's default scale), µm → mm, on the mapped vertices."""
    model = read_bfm2009(files["bfm"], files["deep3d"])
    std = np.loadtxt(files["deep3d"].parent / "std_exp.txt")
    expected = files["exp_unit"] * std[:, None, None] / 1000.0
    np.testing.assert_allclose(model.expression[:, files["map"]], expected, atol=1e-6 * np.abs(expected).max())
    assert model.parameters["expression_format"] == "deep3dface" and model.parameters["expression_scale"] == "sigma"


def test_missing_field_is_a_one_line_error(files, tmp_path):
    vertices, faces = bf.bfm_like_mesh()
    path = bf.write_bfm2009_mat(tmp_path / "01_MorphableModel.mat", vertices[:10], faces[:1] % 10, np.zeros((1, 10, 3)), [1.0], drop=("shapeEV",))
    line = one_line_error("build", "--source", "bfm2009", "--bfm", path, "--quiet", "-o", tmp_path / "o.h5")
    assert line == f"Error: {path}: missing variable 'shapeEV' (expected shapeMU, shapePC, shapeEV, tl)"
    assert not (tmp_path / "o.h5").exists()


def test_map_beyond_the_mesh(files, tmp_path):
    bad = tmp_path / "map.mat"
    mapping = files["map"].copy()
    mapping[-1] = 53490
    scipy.io.savemat(bad, {"map_tddfa_to_basel": mapping[None].astype(np.uint16)})
    line = one_line_error("build", "--source", "bfm2009", "--bfm", files["bfm"], "--expressions", files["tddfa"],
                          "--expression-map", bad, "--quiet", "-o", tmp_path / "o.h5")
    assert line.startswith(f"Error: {bad}: map indices must be 0-based vertices 0..53489")


def test_exp_pca_size_disagrees_with_header(tmp_path):
    path = bf.write_exp_pca_bin(tmp_path / "Exp_Pca.bin", np.zeros((3, 53215, 3)), [1.0, 2.0, 3.0], truncate=8)
    with pytest.raises(AssetError, match="header says 3 components on 53215 vertices, i.e. 2554324 bytes; the file has 2554316") as err:
        tddfa.read_deep3dface(path)
    assert str(err.value).startswith(str(path))


def test_std_exp_count_disagrees(tmp_path):
    path = bf.write_exp_pca_bin(tmp_path / "Exp_Pca.bin", np.zeros((3, 53215, 3)), [1.0, 2.0])
    with pytest.raises(AssetError, match="expected 3 positive standard deviations"):
        tddfa.read_deep3dface(path)


def test_expression_vertex_count_disagrees(files, tmp_path):
    path = bf.write_tddfa_expressions(tmp_path / "Model_Expression.mat", np.zeros((2, 1000, 3)), [1.0, 2.0])
    with pytest.raises(AssetError, match=r"'w_exp' must be \(159645, E\) for 53215 vertices, got \(3000, 2\)"):
        read_bfm2009(files["bfm"], path)


def test_v73_mat_is_read_with_h5py(tmp_path):
    """A v7.3 (HDF5) 01_MorphableModel.mat reads like the v5 one; MATLAB's transposed storage is undone."""
    vertices, faces, _ = symmetric_disk(hole=False)
    unit = np.linalg.qr(np.random.default_rng(0).normal(size=(3 * len(vertices), 2)))[0].T.reshape(2, -1, 3)
    v5 = bf.write_bfm2009_mat(tmp_path / "v5.mat", vertices, faces, unit, [3.0, 2.0], dtype=np.float64)
    arrays = {k: v for k, v in scipy.io.loadmat(v5).items() if not k.startswith("__")}
    v73 = bf.write_v73_mat(tmp_path / "v73.mat", arrays)
    with pytest.raises(NotImplementedError):
        scipy.io.loadmat(v73)
    a, b = read_bfm2009(v5), read_bfm2009(v73)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.identity, b.identity)
    assert matlab.load_mat(v73, ["tl"])["tl"].shape == (len(faces), 3)


def test_bfm2017_statismo_layout(tmp_path):
    """pcaBasis · sqrt(pcaVariance), cells (3, M) transposed and re-wound to +z, expressions from the same file."""
    vertices, faces, _ = symmetric_disk(n=15)
    rng = np.random.default_rng(2)
    unit = np.linalg.qr(rng.normal(size=(3 * len(vertices), 6)))[0].T.reshape(6, -1, 3)
    path = bf.write_bfm2017_h5(tmp_path / "bfm2017-fixture.h5", vertices, faces, unit[:4], [4.0, 3.0, 2.0, 1.0], unit[4:], [0.25, 0.04], reverse_winding=True)
    model = read_bfm2017(path)
    np.testing.assert_allclose(model.vertices, vertices, atol=1e-4)
    np.testing.assert_array_equal(model.faces, faces)
    np.testing.assert_allclose(model.identity, unit[:4] * np.sqrt([4.0, 3.0, 2.0, 1.0])[:, None, None], atol=1e-6)
    np.testing.assert_allclose(model.expression, unit[4:] * np.array([0.5, 0.2])[:, None, None], atol=1e-6)
    assert model.parameters["cells_winding"] == "reversed" and model.source == "bfm2017"
    import h5py

    with h5py.File(path, "a") as f:
        del f["expression/model/pcaVariance"]
    with pytest.raises(AssetError, match="missing dataset 'expression/model/pcaVariance'"):
        read_bfm2017(path)
