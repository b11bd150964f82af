import pytest
import torch

from mmstn_runtime.model import GeometryImageModel

from .fixture_model import write_fixture_model


@pytest.fixture(scope="session")
def model_path(tmp_path_factory):
    return str(write_fixture_model(tmp_path_factory.mktemp("model") / "fixture.h5"))


@pytest.fixture(scope="session")
def small_model_path(tmp_path_factory):
    return str(write_fixture_model(tmp_path_factory.mktemp("small") / "small.h5", 6, 7, 2))


@pytest.fixture(scope="session")
def model64(model_path):
    return GeometryImageModel.from_file(model_path, dtype=torch.float64)


@pytest.fixture(scope="session")
def model32(model_path):
    return GeometryImageModel.from_file(model_path)


@pytest.fixture(scope="session")
def small64(small_model_path):
    return GeometryImageModel.from_file(small_model_path, dtype=torch.float64)


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
