"""Config files: shipped configs load, unknown keys and bad values fail clearly."""
from __future__ import annotations

from pathlib import Path

import pytest

from mmstn_runtime.learning.config import ConfigError, DEFAULT_CONFIG, load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", ["synthetic.toml", "paper-aflw.toml"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / name)
    assert cfg["loss"]["landmark"] == 0.8998 and cfg["loss"]["prior"] == 0.1
    assert cfg["loss"]["siamese"] == 1e-4 and cfg["loss"]["symmetry"] == 1e-4
    assert cfg["optim"]["head_lr_mult"] == 4.0 and cfg["optim"]["batch_size"] == 32


def test_paper_defaults():
    """The defaults are the paper's recipe, in the original's normalisation."""
    assert DEFAULT_CONFIG["loss"] == {"normalisation": "original", "landmark": 0.8998,
                                      "prior": 0.1, "siamese": 1e-4, "symmetry": 1e-4,
                                      "equivariant_siamese": False, "siamese_sign": "true",
                                      "landmark_form": "squared", "wing_width": 10.0,
                                      "wing_curvature": 2.0}
    assert DEFAULT_CONFIG["localiser"]["compact_blocks"] == 0
    # the switches to the original's localiser are off by default (today's behaviour)
    assert DEFAULT_CONFIG["localiser"]["dropout"] == 0.5
    assert DEFAULT_CONFIG["localiser"]["head_init"] == "normal"
    assert DEFAULT_CONFIG["optim"]["head_lr_mult"] == 4.0
    assert DEFAULT_CONFIG["optim"]["batch_size"] == 32


@pytest.mark.parametrize("text, message", [
    ("[optim]\nlrr = 0.1\n", "unknown key 'optim.lrr' (known keys in [optim]: name, lr,"),
    ("[optimiser]\nlr = 0.1\n", "unknown section [optimiser]"),
    ("[optim]\nlr = 'fast'\n", "optim.lr must be float, got 'fast'"),
    ("[optim]\nbatch_size = 3.5\n", "optim.batch_size must be int, got 3.5"),
    ("[localiser]\nbackbone = 'vgg19'\n", "localiser.backbone must be one of compact, vgg16"),
    ("[localiser]\npool = 'max'\n", "localiser.pool must be one of avg, spatial, got 'max'"),
    ("[loss]\nlandmark_form = 'l1'\n", "loss.landmark_form must be one of squared, wing, got 'l1'"),
    ("[loss]\nwing_curvature = 0.0\n", "loss.wing_curvature must be > 0"),
    ("[localiser]\ncompact_blocks = -1\n", "localiser.compact_blocks must be >= 0"),
    ("[loss]\nsiamese_sign = 'repelem'\n",
     "loss.siamese_sign must be one of true, original, got 'repelem'"),
    ("[localiser]\nhead_init = 'xavier'\n",
     "localiser.head_init must be one of normal, original, got 'xavier'"),
    ("[localiser]\ndropout = 1.0\n", "localiser.dropout must be < 1, got 1.0"),
    ("[localiser]\ndropout = -0.1\n", "localiser.dropout must be >= 0.0, got -0.1"),
    ("[data\n", "not valid TOML"),
])
def test_errors_name_key_and_file(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert str(e.value).startswith(f"{path}: ")
    assert message in str(e.value)
    assert "\n" not in str(e.value)


def test_set_overrides_are_checked_like_the_file(tmp_path):
    """`mmstn train --set section.key=value`: TOML values over the file's, bare strings for
    paths; a bad key, type or range is the file's one-line error, named by --set."""
    import pytest

    from mmstn_runtime.learning.config import ConfigError, load_config, parse_override

    path = tmp_path / "c.toml"
    path.write_text('[optim]\nlr = 2e-3\n[model]\npath = "a.h5"\n')
    cfg = load_config(path, ["optim.lr=1e-3", "run.max_minutes=3", "model.path=build/b.h5",
                             "augment.enabled=true", "localiser.input_mean=[0.5, 0.5, 0.5]"])
    assert cfg["optim"]["lr"] == 1e-3 and cfg["run"]["max_minutes"] == 3.0
    assert cfg["model"]["path"] == "build/b.h5" and cfg["augment"]["enabled"] is True
    assert cfg["localiser"]["input_mean"] == [0.5, 0.5, 0.5]
    assert load_config(path)["optim"]["lr"] == 2e-3
    for text, message in (("optim.lrr=1", "--set optim.lrr=1: unknown key 'optim.lrr'"),
                          ("optim.lr=abc", "--set optim.lr=abc: optim.lr must be float, got 'abc'"),
                          ("optim.batch_size=0", "--set optim.batch_size=0: optim.batch_size must be >= 1"),
                          ("lr=1", "--set lr=1: expected section.key=value"),
                          ("optim.lr", "--set optim.lr: expected section.key=value")):
        with pytest.raises(ConfigError) as e:
            parse_override(text)
        assert str(e.value).startswith(message) and "\n" not in str(e.value), str(e.value)


def test_the_shipped_configs_load(tmp_path):
    import glob
    import os

    from mmstn_runtime.learning.config import load_config

    root = os.path.join(os.path.dirname(__file__), "..", "..", "configs")
    names = sorted(glob.glob(os.path.join(root, "*.toml")))
    assert any(n.endswith("quick.toml") for n in names)
    for name in names:
        load_config(name)
