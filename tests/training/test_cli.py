"""The new commands: help texts, errors, and eval / normalize / average on a tiny run."""
from __future__ import annotations

import json
import os
import sqlite3

import click
import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.train import COMMANDS, cli, register
from mmstn_runtime.learning.config import load_config
from mmstn_runtime.learning.train import main

from .conftest import write_image


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_synth, tiny_model_path):
    from .conftest import TINY_CONFIG

    d = tmp_path_factory.mktemp("run")
    cfg_path = d / "tiny.toml"
    cfg_path.write_text(TINY_CONFIG.format(model=tiny_model_path))
    main(load_config(cfg_path), tiny_synth, d / "run", max_steps=4)
    return d / "run"


@pytest.mark.parametrize("name", ["synth", "train", "eval", "normalize", "average", "report"])
def test_help(name):
    r = CliRunner().invoke(cli, [name, "--help"])
    assert r.exit_code == 0, r.output
    assert "Example:" in r.output


def test_register_adds_every_command():
    @click.group()
    def group():
        pass

    register(group)
    assert set(group.commands) == {"synth", "train", "eval", "normalize", "average", "report"}
    assert len(COMMANDS) == 6


def test_train_unknown_key(tmp_path, tiny_synth):
    bad = tmp_path / "bad.toml"
    bad.write_text("[optim]\nlearning_rate = 0.1\n")
    r = CliRunner().invoke(cli, ["train", str(bad), "--data", tiny_synth, "--out",
                                 str(tmp_path / "run")])
    assert r.exit_code == 1
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {bad}: unknown key 'optim.learning_rate'")


def test_synth_cli(tmp_path, tiny_model_path):
    r = CliRunner().invoke(cli, ["synth", tiny_model_path, "-n", "2", "-o", str(tmp_path / "s"),
                                 "--size", "24", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert sorted(os.listdir(tmp_path / "s" / "images")) == ["000000.png", "000001.png"]


def test_eval_synthetic(tiny_run, tiny_synth, tmp_path):
    r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(tiny_run / "checkpoint.pt"),
                                 os.path.join(tiny_synth, "val"), "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    assert "NME (IOD)" in r.output and "yaw error (deg)" in r.output
    doc = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert doc["summary"]["n_images"] == 4 and "texture" in doc["summary"]
    assert (tmp_path / "ev" / "ced.png").is_file() and (tmp_path / "ev" / "per_landmark.csv").is_file()


def test_eval_bad_aflw(tiny_run, tmp_path):
    db = tmp_path / "aflw.sqlite"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE Faces (face_id INTEGER, file_id TEXT)")
    con.commit()
    con.close()
    r = CliRunner().invoke(cli, ["eval", "--checkpoint", str(tiny_run / "checkpoint.pt"), str(db)])
    assert r.exit_code == 1
    assert r.output.strip() == (f"Error: {db}: not an AFLW database: table 'FaceImages' is "
                                f"missing (expected tables Faces, FaceImages, FeatureCoords, "
                                f"FaceRect, FacePose)")


def test_normalize_and_average(tiny_run, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        write_image(photos / f"p{i}.png", (50, 40), seed=i)
    (photos / "broken.jpg").write_bytes(b"xx")
    out = tmp_path / "norm"
    r = CliRunner().invoke(cli, ["normalize", "--checkpoint", str(tiny_run / "checkpoint.pt"),
                                 str(photos), "--out", str(out), "--batch-size", "2", "--crop", "none"])
    assert r.exit_code == 0, r.output
    assert "normalised 3 face(s) of 3 image(s)" in r.output and "skipped 1 (unreadable or no face)" in r.output
    for i in range(3):
        for suffix in ("_texture.png", "_mask.png", ".json"):
            assert (out / f"p{i}{suffix}").is_file()
    doc = json.loads((out / "p0.json").read_text())
    assert len(doc["theta"]["alpha"]) == 2 and len(doc["landmarks"]) == 68
    assert (out / "contact_sheet.png").is_file()
    r = CliRunner().invoke(cli, ["average", str(out), "--out", str(tmp_path / "mean.png")])
    assert r.exit_code == 0, r.output
    assert "averaged 3 texture(s)" in r.output and (tmp_path / "mean.png").is_file()
    r = CliRunner().invoke(cli, ["average", str(photos), "--checkpoint",
                                 str(tiny_run / "checkpoint.pt"), "--out", str(tmp_path / "m2.png"),
                                 "--crop", "none"])
    assert r.exit_code == 0, r.output


def test_average_weights_by_mask():
    """Each grid point is the mean over the textures whose mask covers it."""
    import torch

    from mmstn_runtime.learning.normalize import average_textures

    a, b = torch.zeros(3, 2, 2), torch.ones(3, 2, 2)
    ma = torch.tensor([[[1.0, 1.0], [0.0, 0.0]]])
    mb = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    mean, cov = average_textures([a, b], [ma, mb])
    assert mean[:, 0, 0].tolist() == [0.5] * 3 and mean[:, 0, 1].tolist() == [0.0] * 3
    assert mean[:, 1, 0].tolist() == [1.0] * 3 and cov[0].tolist() == [[2, 1], [1, 0]]


def test_every_option_has_help_text():
    """Every option of every `mmstn` command says what it does in --help."""
    import click

    from mmstn_runtime.cli.main import main as mmstn

    missing = []

    def walk(cmd, path):
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                walk(sub, path + [name])
            return
        missing.extend(f"{' '.join(path)} {p.opts[0]}" for p in cmd.params
                       if isinstance(p, click.Option) and not p.help)

    walk(mmstn, ["mmstn"])
    assert not missing, missing


def test_normalize_skips_a_photo_with_a_bad_pts(tiny_run, tmp_path):
    """--crop auto in a folder: a malformed STEM.pts skips that photo (named and counted), the
    others are normalised; --strict makes it the error."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(2):
        write_image(photos / f"p{i}.png", (50, 40), seed=i)
    (photos / "p1.pts").write_text("version: 1\nn_points: 68\n{\n1 2\n}\n")
    args = ["normalize", "--checkpoint", str(tiny_run / "checkpoint.pt"), str(photos),
            "--crop", "auto"]
    r = CliRunner().invoke(cli, args + ["--out", str(tmp_path / "n")])
    # p0 has no .pts and no detector here: it is skipped too, but for another reason
    assert f"skipped {photos / 'p1.pts'}: n_points is 68 but 1 points follow" in r.output, r.output
    strict = ["normalize", "--checkpoint", str(tiny_run / "checkpoint.pt"), str(photos / "p1.png"),
              "--crop", "auto", "--out", str(tmp_path / "s"), "--strict"]
    r = CliRunner().invoke(cli, strict)
    assert r.exit_code == 1 and "p1.pts: n_points is 68" in r.output, r.output
