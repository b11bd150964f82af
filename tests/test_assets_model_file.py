"""Schema v1 round trip, validation, atomic writes, and the grid helpers."""

import dataclasses
import os

import h5py
import numpy as np
import pytest

from mmstn_assets import geometry_image, remesh
from mmstn_assets.errors import AssetError
from mmstn_assets.geometry_image import GeometryImage, LandmarkSet


def small_image(h=6, w=5, d=2) -> GeometryImage:
    rng = np.random.default_rng(3)
    uv = remesh.grid_uv(h, w)
    mean = np.column_stack([uv[:, 0] * 100 - 50, 50 - uv[:, 1] * 100, np.zeros(h * w)]).reshape(h, w, 3)
    return GeometryImage(
        mean=mean, basis=rng.normal(size=(d, h, w, 3)), basis_names=["id00", "exp00"], faces=remesh.grid_faces(h, w),
        valid=np.ones((h, w), np.uint8), landmarks={"ibug68": LandmarkSet(["a", "b"], np.array([[0.1, 0.2], [0.5, 0.5]]), np.array([True, False]))},
        source_vertices=rng.normal(size=(7, 3)), source_faces=np.array([[0, 1, 2], [2, 3, 4]]), source_uv=rng.uniform(size=(7, 2)),
        n_identity=1, n_expression=1, source="test", provenance={"inputs": []}, quality={"x": 1.0}, source_mirror=np.arange(7))


def test_round_trip(tmp_path):
    """Every dataset and attribute comes back (float32 in the file)."""
    image = small_image()
    path = tmp_path / "m.h5"
    geometry_image.write_model(path, image)
    back = geometry_image.read_model(path)
    np.testing.assert_allclose(back.mean, image.mean, rtol=1e-6)
    np.testing.assert_allclose(back.basis, image.basis, rtol=1e-6)
    np.testing.assert_array_equal(back.faces, image.faces)
    assert back.basis_names == image.basis_names and back.provenance == image.provenance and back.quality == image.quality
    assert back.landmarks["ibug68"].names == ["a", "b"] and back.landmarks["ibug68"].available.tolist() == [True, False]
    with h5py.File(path) as f:
        assert f.attrs["format"] == "mmstn-geometry-image" and f.attrs["format_version"] == 1 and f.attrs["units"] == "mm"
        assert f["mean"].dtype == np.float32 and f["faces"].dtype == np.int32 and f["valid"].dtype == np.uint8


def test_round_trip_every_field_non_square_unequal_counts(tmp_path):
    """7 x 4 grid, 3 identity + 1 expression components, two landmark sets of different
    lengths, asymmetric values: the assets reader and the runtime reader give back every field
    (a writer that swaps n_identity/n_expression, height/width, u/v or reorders the basis fails)."""
    import torch

    from mmstn_runtime.core.model import GeometryImageModel

    h, w, n_id, n_exp = 7, 4, 3, 1
    rng = np.random.default_rng(11)
    uv = remesh.grid_uv(h, w)
    mean = np.column_stack([uv[:, 0] * 90 - 45, 60 - uv[:, 1] * 120, rng.normal(size=h * w)]).reshape(h, w, 3)
    valid = np.ones((h, w), np.uint8)
    valid[3, 1] = 2
    image = GeometryImage(
        mean=mean, basis=rng.normal(size=(n_id + n_exp, h, w, 3)), basis_names=["id00", "id01", "id02", "exp00"],
        faces=remesh.grid_faces(h, w), valid=valid,
        landmarks={"ibug68": LandmarkSet(["a", "b", "c"], np.array([[0.1, 0.7], [0.3, 0.2], [0.9, 0.4]]), np.array([True, False, True])),
                   "aflw21": LandmarkSet(["e", "f"], np.array([[0.25, 0.75], [0.6, 0.05]]), np.array([False, True]))},
        source_vertices=rng.normal(size=(9, 3)), source_faces=np.array([[0, 1, 2], [2, 3, 4], [5, 6, 8]]),
        source_uv=rng.uniform(size=(9, 2)), n_identity=n_id, n_expression=n_exp, source="test",
        provenance={"inputs": [], "k": [1, 2]}, quality={"x": 1.5}, source_mirror=rng.permutation(9))
    path = tmp_path / "m.h5"
    geometry_image.write_model(path, image)

    back = geometry_image.read_model(path)
    for field in dataclasses.fields(GeometryImage):
        a, b = getattr(image, field.name), getattr(back, field.name)
        if field.name == "landmarks":
            assert set(a) == set(b)  # (HDF5 lists groups by name)
            for name in a:
                assert a[name].names == b[name].names, name
                np.testing.assert_allclose(b[name].uv, a[name].uv, rtol=1e-6, err_msg=name)
                np.testing.assert_array_equal(b[name].available, a[name].available, err_msg=name)
        elif isinstance(a, np.ndarray):
            assert b.shape == a.shape, field.name
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6, err_msg=field.name)
        else:
            assert a == b, field.name
    assert (back.height, back.width) == (7, 4)

    model = GeometryImageModel.from_file(path, dtype=torch.float64)
    assert (model.height, model.width, model.n_basis) == (h, w, n_id + n_exp)
    assert model.attrs["n_identity"] == n_id and model.attrs["n_expression"] == n_exp
    assert model.basis_names == image.basis_names
    np.testing.assert_allclose(model.mean.numpy(), image.mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.basis.numpy(), image.basis, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(model.faces.numpy(), image.faces)
    np.testing.assert_array_equal(model.valid.numpy(), image.valid)
    assert set(model.landmark_sets) == {"aflw21", "ibug68"}
    for name, marks in image.landmarks.items():
        got_uv, got_available = model.landmarks(name)
        np.testing.assert_allclose(got_uv.numpy(), marks.uv, rtol=1e-6)
        np.testing.assert_array_equal(got_available.numpy(), marks.available)
        assert model.landmark_names(name) == marks.names


def test_invalid_image_is_not_written_and_leaves_no_file(tmp_path):
    image = small_image()
    image.basis[0, 0, 0, 0] = np.nan
    path = tmp_path / "m.h5"
    with pytest.raises(AssetError, match="basis has NaN/Inf values"):
        geometry_image.write_model(path, image)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    """An exception in the middle of writing removes the temporary file; the old file stays."""
    path = tmp_path / "m.h5"
    path.write_bytes(b"old")
    real = h5py.Group.create_dataset

    def explode(self, name, **kwargs):
        if name == "faces":
            raise OSError("disk full")
        return real(self, name, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", explode)
    with pytest.raises(OSError, match="disk full"):
        geometry_image.write_model(path, small_image())
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["m.h5"]


def test_validate_file_reports_shape_disagreement(tmp_path):
    path = tmp_path / "m.h5"
    geometry_image.write_model(path, small_image())
    with h5py.File(path, "a") as f:
        f.attrs["height"] = 9
    assert geometry_image.validate_file(path) == ["mean is (6, 5, 3), attributes say (9, 5, 3)"]
    with pytest.raises(AssetError, match="m.h5: mean is"):
        geometry_image.read_model(path)


def test_grid_faces_point_to_plus_z_and_are_mirror_symmetric():
    """On a frontal grid (x from column, y from −row) every triangle's normal is +z; diagonals mirror."""
    h, w = 5, 7
    faces = remesh.grid_faces(h, w)
    rows, cols = np.divmod(np.arange(h * w), w)
    points = np.column_stack([cols, -rows, np.zeros(h * w)]).astype(float)
    normal = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    assert (normal[:, 2] > 0).all() and len(faces) == 2 * (h - 1) * (w - 1)
    mirror = rows * w + (w - 1 - cols)
    as_set = {tuple(sorted(f)) for f in faces.tolist()}
    assert all(tuple(sorted(f)) in as_set for f in mirror[faces].tolist())  # odd W: fully symmetric


def test_interpolate_grid_is_exact_for_bilinear_fields():
    h, w = 9, 11
    uv = remesh.grid_uv(h, w)
    field = (3 * uv[:, 0] + 2 * uv[:, 1] + 5 * uv[:, 0] * uv[:, 1]).reshape(h, w, 1)
    query = np.random.default_rng(0).uniform(size=(50, 2))
    expected = 3 * query[:, 0] + 2 * query[:, 1] + 5 * query[:, 0] * query[:, 1]
    np.testing.assert_allclose(remesh.interpolate_grid(field, query)[:, 0], expected, atol=1e-12)


def test_locate_gives_barycentric_weights_that_reproduce_linear_fields():
    """Weights sum to one and interpolate a linear function of uv exactly."""
    vertices = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    points = np.random.default_rng(1).uniform(size=(100, 2))
    location = remesh.locate(points, vertices, faces)
    np.testing.assert_allclose(np.asarray(location.weights.sum(axis=1)).ravel(), 1.0)
    linear = 2 * vertices[:, 0] - vertices[:, 1] + 0.5
    np.testing.assert_allclose(location.weights @ linear, 2 * points[:, 0] - points[:, 1] + 0.5, atol=1e-12)
    assert location.distance.max() < 1e-12


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    """A SIGKILLed build leaves ``.m.h5.<pid>.<random>.tmp``; the next write of m.h5 deletes it
    when that process is gone, and keeps a live writer's."""
    import subprocess
    import sys

    from mmstn_format.atomic import atomic_path as runtime_atomic_path

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".m.h5.{dead.pid}.abc123.tmp"
    stale.write_bytes(b"half a build")
    live = tmp_path / f".m.h5.{os.getppid()}.def456.tmp"  # our parent is alive
    live.write_bytes(b"another build in progress")
    recent = tmp_path / f".m.h5.{dead.pid}.ghi789.tmp"  # dead here, but touched a moment ago
    recent.write_bytes(b"perhaps a writer on another host")
    for old in (stale, live):
        os.utime(old, (1_000_000, 1_000_000))
    geometry_image.write_model(tmp_path / "m.h5", small_image())
    assert not stale.exists() and live.exists() and recent.exists()
    stale.write_bytes(b"half a fit output")
    os.utime(stale, (1_000_000, 1_000_000))
    with runtime_atomic_path(tmp_path / "m.h5") as temporary:
        temporary.write_bytes(b"x")
    assert not stale.exists() and live.exists() and recent.exists()
