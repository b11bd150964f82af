"""Fixtures of the training tests: a tiny model, tiny synthetic renders, a tiny config."""
from __future__ import annotations


import numpy as np
import pytest
from PIL import Image

from tests.runtime.fixture_model import write_fixture_model

TINY_CONFIG = """
[model]
path = "{model}"
landmark_set = "ibug68"

[data]
input_size = 32
crop = "none"

[loss]
# per-texel means: the loop tests need a loss that falls in 30 steps on 16 x 16 fixture renders;
# the default ("original") objective is tested term by term in test_objective.py
normalisation = "mean"

[optim]
name = "adam"
lr = 3e-3
batch_size = 4
epochs = 50
schedule = "constant"

[log]
every = 1
checkpoint_every = 3
val_every_epochs = 2
val_max_images = 4
tensorboard = false
progress = false

[run]
seed = 0
deterministic = true
threads = 1
"""


@pytest.fixture(scope="session")
def tiny_model_path(tmp_path_factory):
    """A 16 x 16 fixture model with D = 2 (ibug68 and aflw21 landmark sets)."""
    return str(write_fixture_model(tmp_path_factory.mktemp("tiny") / "tiny.h5", 16, 16, 2))


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory, tiny_model_path):
    """12 renders of 32 px (train) + 4 (val) of the tiny model."""
    from mmstn_runtime.core.model import GeometryImageModel
    from mmstn_runtime.learning.synth import SynthSettings, synthesize

    root = tmp_path_factory.mktemp("synth")
    m = GeometryImageModel.from_file(tiny_model_path)
    st = SynthSettings(size=32, max_yaw=30, max_pitch=10, max_roll=10)
    synthesize(m, 12, root / "train", seed=0, settings=st, progress=False)
    synthesize(m, 4, root / "val", seed=1, settings=st, progress=False)
    return str(root)


@pytest.fixture()
def tiny_config(tmp_path, tiny_model_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_CONFIG.format(model=tiny_model_path.replace("\\", "/")))
    return str(path)


def write_image(path, size=(40, 30), seed=0):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return str(path)
