import pytest
import torch

from mmstn_runtime.core.model import GeometryImageModel

from .fixture_model import write_fixture_model


@pytest.fixture(scope="session", autouse=True)
def one_intra_op_thread():
    """The runtime tests run many small tensor operations, which on a busy 2-core machine
    stall on the thread pool (the localiser gradcheck took 97 s on 2 threads, 0.65 s on 1)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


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


@pytest.fixture(scope="session")
def sfm_model_path(sfm_build):
    """The real Surrey Face Model at 224 x 224, D = 5 + 5: the session's one SFM build
    (tests/conftest.py ``sfm_build``), never modified (tests copy it first)."""
    return str(sfm_build[0])


@pytest.fixture(scope="session")
def sfm_model(sfm_model_path):
    return GeometryImageModel.from_file(sfm_model_path)
