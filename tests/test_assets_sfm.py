"""The real Surrey Face Model build at 224×224: the acceptance figures of the asset pipeline."""

import eos
import numpy as np
import pytest

from mmstn_assets import geometry_image, pipeline, tolerances
from mmstn_assets.merge import blendshape_basis
from mmstn_assets.sources import read_sfm
from tests.conftest import SFM_DIR, needs_sfm

pytestmark = needs_sfm


def test_reader_matches_eos_rescaled_basis():
    """identity[k] equals eos's rescaled PCA basis column k (orthonormal × sqrt(eigenvalue))."""
    model = read_sfm(SFM_DIR)
    shape = eos.morphablemodel.load_model(str(SFM_DIR / "sfm_shape_3448.bin")).get_shape_model()
    rescaled = np.asarray(shape.get_rescaled_pca_basis())  # (3N, 63)
    np.testing.assert_allclose(model.identity.reshape(63, -1).T, rescaled, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(model.vertices.ravel(), np.asarray(shape.get_mean()), atol=1e-6)
    assert model.landmarks["ibug68"][1][30] == 114  # nose tip (iBUG 31) is SFM vertex 114


def test_blendshape_basis_is_orthogonal_and_keeps_the_second_moment():
    """Components are orthogonal and sum_k E_k E_k^T = (1/S) sum_i b_i b_i^T (alpha ~ N(0, I))."""
    rng = np.random.default_rng(0)
    offsets = rng.normal(size=(6, 40, 3))
    components, names = blendshape_basis(offsets, [f"b{i}" for i in range(6)])
    flat = components.reshape(6, -1)
    gram = flat @ flat.T
    np.testing.assert_allclose(gram - np.diag(np.diag(gram)), 0, atol=1e-10)
    b = offsets.reshape(6, -1)
    np.testing.assert_allclose(flat.T @ flat, b.T @ b / 6, atol=1e-10)
    assert names == [f"exp{k:02d}" for k in range(6)]


def test_acceptance_figures(sfm_build):
    """0 flips, full coverage, valid everywhere, mirror error and cell areas better than the paper's, landmarks < 0.1 mm."""
    _, image, prepared = sfm_build
    q = image.quality
    assert prepared.report["symmetric_topology"] and prepared.report["weights"] == "cotangent"
    assert q["flipped_triangles"] == 0
    assert q["grid_coverage"] == 1.0
    assert (image.valid >= 1).all() and (image.valid == 2).any()
    assert np.isfinite(image.mean).all() and np.isfinite(image.basis).all()
    assert prepared.report["mirror_mode"] == "right half flattened, left half by mirror projection onto it"
    # acceptance: median <= 0.66, p95 <= 1.29 mm (the paper's); measured 0.269 / 0.506, so the
    # bounds sit near the measurement to catch a fall-back to the topological embedding (0.50 / 1.15)
    assert q["mirror_error_mm"]["p50"] <= 0.30 and q["mirror_error_mm"]["p95"] <= 0.55
    # cell areas: the paper's BFM figures are p5 0.57, p95 1.78; measured here p1 0.499, p5 0.645,
    # p95 1.397, min 0.118: the bounds sit just outside the measurement
    assert q["cell_area_ratio"]["p5"] >= 0.63 and q["cell_area_ratio"]["p95"] <= 1.42
    assert q["cell_area_ratio"]["p1"] >= 0.48 and q["cell_area_ratio"]["min"] >= 0.11
    # landmarks vs their source vertices: measured mean 0.0896 mm, max 0.488 mm
    assert q["landmark_error_mm"]["ibug68"]["mean"] <= 0.10 and q["landmark_error_mm"]["ibug68"]["max"] <= 0.55
    assert image.mean.shape == (224, 224, 3) and image.basis.shape == (10, 224, 224, 3)


def test_centred_frame(sfm_build):
    """Mirror plane at x = 0 (mirror pairs have opposite x), centroid at y = z = 0, nose towards +z, forehead in row 0."""
    _, image, prepared = sfm_build
    v = prepared.vertices[: prepared.n_original]
    pairs = prepared.mirror[: prepared.n_original]
    assert abs(np.median(v[:, 0] + v[pairs, 0])) < 1e-6
    np.testing.assert_allclose(v[:, 1:].mean(0), 0, atol=1e-9)
    nose = prepared.landmarks["ibug68"].vertex[30]
    assert v[nose, 2] == v[:, 2].max() or v[nose, 2] > np.percentile(v[:, 2], 99)
    assert image.mean[0, :, 1].mean() > image.mean[-1, :, 1].mean()  # row 0 above the chin
    assert image.mean[:, 0, 0].mean() < 0 < image.mean[:, -1, 0].mean()  # column 0 on the subject's right (-x)


def test_remesh_is_linear(sfm_build):
    """remesh(source model(alpha)) equals the file's mean + basis·alpha to 1e-4 mm.

    The source model is evaluated at the grid's uv independently of remesh.py: matplotlib's
    trapezoid-map point location in the uv triangulation and barycentric weights from a 2×2 solve.
    """
    from matplotlib.tri import Triangulation

    path, image, prepared = sfm_build
    stored = geometry_image.read_model(path)
    uv, faces = prepared.uv, prepared.faces
    grid = pipeline.remesh.grid_uv(224, 224)
    # nudge the grid inside the square so boundary points are found by the point locator
    inside = 0.5 + (grid - 0.5) * (1 - 1e-9)
    triangle = Triangulation(uv[:, 0], uv[:, 1], faces).get_trifinder()(inside[:, 0], inside[:, 1])
    assert (triangle >= 0).all()
    corners = uv[faces[triangle]]  # (P, 3, 2)
    edges = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=-1)  # (P, 2, 2)
    l12 = np.linalg.solve(edges, (grid - corners[:, 0])[..., None])[..., 0]
    weights = np.column_stack([1 - l12.sum(1), l12])
    rng = np.random.default_rng(1)
    for _ in range(3):
        alpha = rng.normal(size=len(prepared.basis))
        shaped = prepared.vertices + np.tensordot(alpha, prepared.basis, axes=1)  # (N', 3) mm
        reference = np.einsum("pk,pkd->pd", weights, shaped[faces[triangle]]).reshape(224, 224, 3)
        from_file = stored.mean.astype(np.float64) + np.tensordot(alpha, stored.basis.astype(np.float64), axes=1)
        assert np.abs(reference - from_file).max() < tolerances.LINEARITY_MM


def test_file_landmarks_and_basis_match_the_source(sfm_build):
    """Read back from the file: the mean and every basis component interpolated at each
    landmark's stored (u, v) equal the source mesh at the landmark's vertex (a (v, u) swap,
    a scrambled or reordered basis is off by millimetres; measured: mean 0.090 / max 0.488 mm,
    per component at most 0.044 mm mean / 0.376 mm max, components' rms 0.6-5.7 mm)."""
    path, _, prepared = sfm_build
    stored = geometry_image.read_model(path)
    marks = prepared.landmarks["ibug68"]
    defined = marks.vertex >= 0
    uv = stored.landmarks["ibug68"].uv[defined].astype(np.float64)
    vertex = marks.vertex[defined]
    error = np.linalg.norm(pipeline.remesh.interpolate_grid(stored.mean.astype(np.float64), uv)
                           - prepared.vertices[vertex], axis=1)
    assert error.mean() <= 0.10 and error.max() <= 0.55, (error.mean(), error.max())
    assert len(stored.basis) == len(prepared.basis) == 10
    for k in range(len(prepared.basis)):
        error = np.linalg.norm(pipeline.remesh.interpolate_grid(stored.basis[k].astype(np.float64), uv)
                               - prepared.basis[k][vertex], axis=1)
        assert error.mean() <= 0.05 and error.max() <= 0.40, (k, error.mean(), error.max())


def test_two_builds_are_identical(sfm_build, tmp_path):
    """Determinism: every dataset of a second build equals the first bit for bit."""
    import h5py

    first, _, _ = sfm_build
    second = tmp_path / "again.h5"
    pipeline.build("sfm", second, 224, 5, 5, show_progress=False, folder=SFM_DIR)
    with h5py.File(first) as a, h5py.File(second) as b:
        names = []
        a.visit(lambda n: names.append(n) if isinstance(a[n], h5py.Dataset) else None)
        assert names
        for name in names:
            np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)
        for key in a.attrs:
            if key != "provenance":  # holds input paths, which differ between machines but not here
                assert a.attrs[key] == b.attrs[key], key


def test_landmark_sets(sfm_build):
    """ibug68: 52 available (no contour; the inner corners 61/65 derived); aflw21: 19, ears not."""
    from mmstn_assets.landmark_sets import INNER_CORNER_T

    _, image, _ = sfm_build
    ibug, aflw = image.landmarks["ibug68"], image.landmarks["aflw21"]
    assert int(ibug.available.sum()) == 52
    assert not ibug.available[[0, 7, 9, 16]].any() and ibug.available[[8, 60, 64]].all()
    # 61 = 49 + t (mean(62, 68) - 49) in uv, 65 likewise from 55, 64, 66 (t measured on 300-W)
    for p, c, m in ((60, 48, [61, 67]), (64, 54, [63, 65])):
        np.testing.assert_allclose(ibug.uv[p], ibug.uv[c] + INNER_CORNER_T * (ibug.uv[m].mean(0) - ibug.uv[c]),
                                   atol=1e-12)
    assert ibug.uv[60, 0] > ibug.uv[48, 0] and ibug.uv[64, 0] < ibug.uv[54, 0]  # inside the corners
    assert int(aflw.available.sum()) == 19
    assert not aflw.available[[12, 16]].any()
    # AFLW nose centre is iBUG 31 (nose tip); eye centre is the mean of four lid points
    np.testing.assert_allclose(aflw.uv[14], ibug.uv[30])
    np.testing.assert_allclose(aflw.uv[7], ibug.uv[[37, 38, 40, 41]].mean(0), atol=1e-7)
    # mirror pairs sit at mirrored uv, up to the mean's own asymmetry (~0.3 mm ≈ 0.002 in uv)
    np.testing.assert_allclose(ibug.uv[36], [1 - ibug.uv[45, 0], ibug.uv[45, 1]], atol=2e-3)
    np.testing.assert_allclose(ibug.uv[27:31, 0], 0.5, atol=1e-6)  # the nose bridge lies on the midline


@pytest.mark.parametrize("size", [32, 112])
def test_other_grid_sizes(sfm_build, size):
    _, _, prepared = sfm_build
    image = pipeline.to_geometry_image(prepared, size)
    assert image.mean.shape == (size, size, 3) and image.quality["grid_coverage"] == 1.0
