import h5py
import numpy as np
import pytest
import torch

from mmstn_runtime.core.geometry import vertex_normals
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError

from .conftest import cuda
from .fixture_model import write_fixture_model


class TestFromFile:
    def test_shapes(self, model32):
        m = model32
        assert (m.height, m.width, m.n_basis, m.n_params) == (32, 32, 4, 10)
        assert m.mean.shape == (32, 32, 3) and m.mean.dtype == torch.float32
        assert m.basis.shape == (4, 32, 32, 3)
        assert m.faces.dtype == torch.long and m.faces.shape == (2 * 31 * 31, 3)
        assert m.valid.shape == (32, 32) and m.valid.dtype == torch.uint8
        assert m.basis_names == ["id00", "id01", "exp00", "exp01"]
        assert m.landmark_sets == ["aflw21", "ibug68"]
        uv, av = m.landmarks("ibug68")
        assert uv.shape == (68, 2) and av.shape == (68,) and av.dtype == torch.bool
        assert int(av.sum()) == 52

    def test_dtype_and_trainable(self, model_path):
        m = GeometryImageModel.from_file(model_path, dtype=torch.float64, trainable_basis=True)
        assert isinstance(m.mean, torch.nn.Parameter) and m.basis.dtype == torch.float64
        assert {n for n, _ in m.named_parameters()} == {"mean", "basis"}
        assert m.landmarks("ibug68")[0].dtype == torch.float64

    def test_buffers_not_parameters(self, model32):
        assert list(model32.parameters()) == []

    def test_fixture_faces_point_plus_z(self, model64):
        """The fixture's face orientation (k, k+W, k+1), (k+1, k+W, k+W+1) gives +z normals."""
        n = vertex_normals(model64.mean[None], model64.faces)
        assert bool((n[..., 2] > 0).all())

    def test_unknown_set(self, model32):
        with pytest.raises(KeyError, match=r"landmark set 'nope' is not in the model \(it has: aflw21, ibug68\)"):
            model32.landmarks("nope")

    @cuda
    def test_cuda(self, model_path):
        m = GeometryImageModel.from_file(model_path, device="cuda")
        assert m.mean.is_cuda and m.landmarks("ibug68")[0].is_cuda


class TestFormatErrors:
    def test_wrong_format(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1, format_name="other")
        with pytest.raises(ModelFormatError) as e:
            GeometryImageModel.from_file(p)
        assert str(e.value) == f"{p}: format is 'other', expected 'mmstn-geometry-image'"
        assert isinstance(e.value, ValueError)

    def test_wrong_major(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1, format_version=2)
        with pytest.raises(ModelFormatError, match=r"format_version 2 is not supported, expected 1$"):
            GeometryImageModel.from_file(p)

    def test_minor_version_string_ok(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1, format_version="1.2")
        assert GeometryImageModel.from_file(p).height == 4

    def test_not_hdf5(self, tmp_path):
        p = tmp_path / "x.h5"
        p.write_text("hello")
        with pytest.raises(ModelFormatError, match=r"x.h5: not an HDF5 file$"):
            GeometryImageModel.from_file(p)

    def test_missing_file(self, tmp_path):
        with pytest.raises(ModelFormatError, match="no such model file"):
            GeometryImageModel.from_file(tmp_path / "none.h5")

    def test_missing_dataset(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1)
        with h5py.File(p, "a") as f:
            del f["basis"]
        with pytest.raises(ModelFormatError, match=r"dataset 'basis' is missing$"):
            GeometryImageModel.from_file(p)

    def test_misshapen_basis(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1)
        with h5py.File(p, "a") as f:
            del f["basis"]
            f["basis"] = np.zeros((1, 4, 5, 3), np.float32)
        with pytest.raises(ModelFormatError, match=r"basis has shape \(1, 4, 5, 3\), expected \(D, 4, 4, 3\)"):
            GeometryImageModel.from_file(p)

    def test_nan_uv_marked_unavailable(self, tmp_path):
        p = write_fixture_model(tmp_path / "x.h5", 4, 4, 1)
        with h5py.File(p, "a") as f:
            uv = f["landmarks/ibug68/uv"][()]
            uv[20] = np.nan
            f["landmarks/ibug68/uv"][...] = uv
        uv, av = GeometryImageModel.from_file(p).landmarks("ibug68")
        assert not bool(av[20]) and bool(torch.isfinite(uv).all())
