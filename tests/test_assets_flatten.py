"""Flattening on analytic cases: a mirror-symmetric synthetic disk with a hole."""

import igl
import numpy as np
import pytest

from mmstn_assets import flatten, remesh, symmetry, topology
from mmstn_assets.errors import AssetError
from tests.conftest import symmetric_disk


def _closed(curved=True):
    vertices, faces, mirror = symmetric_disk(curved=curved)
    closed = topology.close_holes(faces, len(vertices), mirror)
    known = np.arange(closed.n_vertices) < len(vertices)
    values = np.zeros((closed.n_vertices, 3))
    values[: len(vertices)] = vertices
    full = topology.laplace_extend(topology.graph_laplacian(closed.faces, closed.n_vertices), known, values)
    return full, closed


class TestMirrorMap:
    def test_finds_the_exact_topological_symmetry_without_a_hint(self):
        """On an exactly symmetric mesh the map is x -> -x and maps faces to faces."""
        vertices, faces, mirror = symmetric_disk()
        found, plane, topological = symmetry.mirror_map(vertices, faces)
        assert topological
        np.testing.assert_array_equal(found, mirror)
        np.testing.assert_allclose(plane.normal, [1, 0, 0], atol=1e-12)
        assert abs(plane.offset) < 1e-9

    def test_centring_recovers_a_rigid_motion(self):
        """A rotated, shifted copy is brought back to x = 0 mirror plane and y = z = 0 centroid."""
        vertices, faces, _ = symmetric_disk()
        angle = 0.3
        rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        moved = vertices @ rotation.T + [12.0, -3.0, 40.0]
        mirror, plane, topological = symmetry.mirror_map(moved, faces)
        assert topological
        back = symmetry.centring(moved, plane).apply(moved)
        np.testing.assert_allclose(back[:, 0], -back[mirror, 0], atol=1e-9)
        np.testing.assert_allclose(back[:, 1:].mean(0), 0, atol=1e-9)


class TestCloseHoles:
    def test_fill_keeps_symmetry_and_makes_a_disk(self):
        """The ring fill extends the mirror map, maps faces to faces and leaves one boundary loop."""
        full, closed = _closed()
        assert closed.holes == [10]
        assert symmetry.is_face_symmetric(closed.faces, closed.mirror)
        np.testing.assert_array_equal(closed.mirror[closed.mirror], np.arange(closed.n_vertices))
        assert len(topology.boundary_loops(closed.faces)) == 1
        measures = topology.require_manifold_surface(full, closed.faces)
        assert measures["genus"] == 0
        normals = igl.per_face_normals(full, closed.faces, np.array([0.0, 0.0, 1.0]))
        assert (normals[:, 2] > 0).all(), "fill faces must be wound like the mesh (+z)"

    def test_laplace_extend_reproduces_a_harmonic_field_exactly(self):
        """A linear field is cotangent-harmonic on a planar mesh: fixing it outside the hole recovers it inside."""
        full, closed = _closed(curved=False)
        laplacian = igl.cotmatrix(full, closed.faces)
        field = np.column_stack([2.0 * full[:, 0] - 0.5 * full[:, 1] + 3.0, full[:, 1]])
        known = np.arange(closed.n_vertices) < closed.n_original
        guess = np.where(known[:, None], field, 0.0)
        np.testing.assert_allclose(topology.laplace_extend(laplacian, known, guess), field, atol=1e-9)


class TestSymmetricEmbedding:
    def test_planar_square_is_mapped_affinely(self):
        """A planar square disk maps exactly to ((x + 50)/100, (50 − y)/100): the analytic answer."""
        full, closed = _closed(curved=False)
        emb = flatten.symmetric_embedding(full, closed.faces, closed.mirror, True)
        expected = np.column_stack([(full[:, 0] + 50) / 100, (50 - full[:, 1]) / 100])
        np.testing.assert_allclose(emb.uv, expected, atol=1e-10)
        assert emb.weights == "cotangent" and emb.flipped == 0

    @pytest.mark.parametrize("mode", sorted(flatten.MODES))
    def test_curved_disk_is_exactly_mirror_symmetric(self, mode):
        """uv(mirror(i)) = (1 − u_i, v_i); midline on u = 0.5; corners hit; full coverage; no flips."""
        full, closed = _closed()
        emb = flatten.symmetric_embedding(full, closed.faces, closed.mirror, mode != "both-halves", mode=mode)
        assert emb.mode == flatten.MODES[mode]
        uv = emb.uv
        np.testing.assert_allclose(uv[closed.mirror], np.column_stack([1 - uv[:, 0], uv[:, 1]]), atol=1e-12)
        np.testing.assert_allclose(uv[emb.midline, 0], 0.5, atol=1e-15)
        assert emb.flipped == 0
        for corner in ([0, 0], [1, 0], [0, 1], [1, 1]):
            assert np.min(np.linalg.norm(uv - corner, axis=1)) < 1e-12
        loop = topology.boundary_loops(closed.faces)[0]
        on_side = np.minimum.reduce([uv[loop, 0], 1 - uv[loop, 0], uv[loop, 1], 1 - uv[loop, 1]])
        np.testing.assert_allclose(on_side, 0, atol=1e-12)
        location = remesh.locate(remesh.grid_uv(40, 40), uv, closed.faces)
        assert location.distance.max() < 1e-12

    def test_the_three_mirror_modes_agree_on_symmetric_geometry(self):
        """Reflection, mirror projection and two mirrored solves give one embedding on an exactly symmetric mesh."""
        full, closed = _closed()
        runs = [flatten.symmetric_embedding(full, closed.faces, closed.mirror, True, mode=m).uv for m in ("topological", "surface")]
        runs.append(flatten.symmetric_embedding(full, closed.faces, closed.mirror, False, mode="both-halves").uv)
        for uv in runs[1:]:
            np.testing.assert_allclose(uv, runs[0], atol=1e-9)

    def test_surface_mode_mirrors_through_the_geometry_on_an_asymmetric_mesh(self):
        """With a non-symmetric triangulation, surface mode still maps mirror points to mirrored uv."""
        vertices, faces, _ = symmetric_disk(n=15, hole=False)
        rows, cols = np.divmod(np.arange(len(vertices)), 15)
        # re-triangulate the left half with the right half's diagonal: topology is no longer symmetric
        right_cells = [f for f in faces.tolist() if cols[f].min() < 7]
        retriangulated = []
        for r0 in range(14):
            for c0 in range(7, 14):
                a, b, d, e = r0 * 15 + c0, r0 * 15 + c0 + 1, (r0 + 1) * 15 + c0, (r0 + 1) * 15 + c0 + 1
                retriangulated += [(a, d, e), (a, e, b)]
        asym_faces = np.asarray(right_cells + retriangulated, dtype=np.int64)
        mirror, plane, topological = symmetry.mirror_map(vertices, asym_faces)
        assert not topological
        emb = flatten.symmetric_embedding(vertices, asym_faces, mirror, False, mode="surface")
        assert emb.mode == flatten.MODES["surface"] and emb.flipped == 0
        # vertices are exact mirrors of each other, so their uv must be exactly mirrored
        true_mirror = rows * 15 + (14 - cols)
        np.testing.assert_allclose(emb.uv[true_mirror], np.column_stack([1 - emb.uv[:, 0], emb.uv[:, 1]]), atol=1e-9)

    def test_mean_value_fallback_is_used_when_cotangent_folds(self, monkeypatch):
        """A folded cotangent solve is detected by igl.flipped_triangles and replaced by mean-value weights."""
        full, closed = _closed()
        real_harmonic = flatten.igl.harmonic

        def folded(vertices, faces, boundary, boundary_uv, k):
            uv = real_harmonic(vertices, faces, boundary, boundary_uv, k)
            interior = np.setdiff1d(np.arange(len(uv)), boundary)
            uv[interior[len(interior) // 2]] = [0.01, 0.99]  # drag one interior vertex across its neighbours
            return uv

        monkeypatch.setattr(flatten.igl, "harmonic", folded)
        emb = flatten.symmetric_embedding(full, closed.faces, closed.mirror, True)
        assert emb.flipped_cotangent > 0
        assert emb.weights == "mean-value"
        assert emb.flipped == 0

    def test_mean_value_weights_are_positive_and_reproduce_planar_linear_fields(self):
        """Floater's weights are > 0 off the diagonal, rows sum to 0, and linear fields are harmonic on a plane."""
        full, closed = _closed(curved=False)
        laplacian = flatten.mean_value_laplacian(full, closed.faces).tocoo()
        off = laplacian.row != laplacian.col
        assert (laplacian.data[off] > 0).all()
        np.testing.assert_allclose(np.asarray(laplacian.sum(axis=1)).ravel(), 0, atol=1e-9)
        inner = np.setdiff1d(np.arange(closed.n_vertices), topology.boundary_loops(closed.faces)[0])
        residual = (laplacian.tocsr() @ full[:, :2])[inner]
        np.testing.assert_allclose(residual, 0, atol=1e-9)

    def test_rejects_a_mesh_without_mirror_fixed_boundary_vertices(self):
        vertices, faces, mirror = symmetric_disk(hole=False)
        wrong = np.arange(len(vertices))  # every vertex "fixed" breaks the boundary rule
        with pytest.raises(AssetError, match="mirror-fixed vertices, expected 2"):
            flatten.symmetric_embedding(vertices, faces, wrong, True)


def test_mirrored_pair_of_holes_takes_the_geometric_path():
    """Two holes that are each other's mirror image: the closed mesh is not symmetric, the build still is sound."""
    from mmstn_assets import pipeline
    from mmstn_assets.linear_model import LinearFaceModel
    from mmstn_assets.prepare import prepare

    vertices, faces, _ = symmetric_disk(n=17, hole=False)
    rows, cols = np.divmod(np.arange(len(vertices)), 17)
    cell_r, cell_c = rows[faces].min(1), cols[faces].min(1)
    holes = ((cell_r == 5) & ((cell_c == 3) | (cell_c == 12)))  # one cell on each side, mirrored
    kept = faces[~holes]
    model = LinearFaceModel(vertices=vertices, faces=kept, identity=np.zeros((1, len(vertices), 3)),
                            expression=np.zeros((0, len(vertices), 3)), identity_names=["id00"], expression_names=[],
                            landmarks={}, source="test", inputs=[])
    prepared = prepare(model, 1, 0)
    assert prepared.report["holes_closed"] == [4, 4]
    assert not prepared.report["symmetric_topology"]
    image = pipeline.to_geometry_image(prepared, 40)
    assert image.quality["flipped_triangles"] == 0 and image.quality["grid_coverage"] == 1.0
    assert image.quality["mirror_error_mm"]["p95"] < 1e-6  # the geometry is exactly symmetric


def test_flip_ears_removes_an_ear_on_a_straight_side_and_keeps_orientation():
    """An ear (apex in one triangle) mid-side would be a zero-area uv triangle; the flip removes it."""
    vertices = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [1, 1, 0], [1, -0.1, 0]], dtype=float)
    faces = np.array([[0, 5, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    flipped, count = topology.flip_ears(faces)
    assert count == 1
    assert sorted(map(sorted, flipped.tolist())) == sorted(map(sorted, [[0, 5, 4], [5, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]))
    normals = igl.per_face_normals(vertices, flipped, np.array([0.0, 0.0, 1.0]))
    assert (normals[:, 2] > 0).all()
    assert topology.flip_ears(flipped)[1] == 0
