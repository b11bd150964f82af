"""report.html: one self-contained page of a run and its evaluation folders."""
from __future__ import annotations

import base64
import json

from click.testing import CliRunner
from PIL import Image

from mmstn_runtime.cli.main import main as mmstn


def test_report_inlines_the_run_and_eval_folders(tmp_path):
    run, ev = tmp_path / "run", tmp_path / "eval"
    run.mkdir()
    ev.mkdir()
    (run / "config.json").write_text(json.dumps({"optim": {"lr": 0.002}}))
    (run / "metrics.csv").write_text("step,val_landmark_px,val_nme\n0,9.5,0.2\n10,4.25,0.0812\n")
    Image.new("RGB", (8, 6), (10, 200, 30)).save(run / "curves.png")
    Image.new("RGB", (5, 5), (200, 10, 30)).save(ev / "ced.png")
    (ev / "metrics.json").write_text(json.dumps({"landmarks_300w": {"n_faces": 554}}))
    r = CliRunner().invoke(mmstn, ["report", str(run), str(ev)])
    assert r.exit_code == 0, r.output
    html = (run / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    assert base64.b64encode((ev / "ced.png").read_bytes()).decode() in html
    # the last validation row, NME in % as the curves plot it (8.12, not 0.0812)
    assert "val_nme (%)" in html and "8.12" in html and "0.0812" not in html
    assert "4.25" in html and "9.5" not in html
    assert "landmarks_300w.n_faces" in html and "554" in html and "optim.lr" in html
    assert html.index("curves.png") < html.index("ced.png")  # curves first


def test_a_run_writes_validation_textures_into_its_report(tmp_path, tiny_config, tiny_synth):
    """The run folder's val_textures.png: 4 validation crops (the tiny set) over their
    normalised textures, inline in report.html."""
    from mmstn_runtime.learning.config import load_config
    from mmstn_runtime.learning.train import main

    main(load_config(tiny_config), tiny_synth, tmp_path / "run", max_steps=3)
    sheet = Image.open(tmp_path / "run" / "val_textures.png")
    assert sheet.size == (4 * 96, 2 * 96)  # 4 faces in a row: crop above texture
    a = __import__("numpy").asarray(sheet.convert("L"), float)
    assert a[:96].std() > 5 and a[96:].std() > 5  # pictures, not blank cells
    html = (tmp_path / "run" / "report.html").read_text()
    assert "val_textures.png" in html


def test_report_inlines_only_real_pngs_inside_the_folder(tmp_path):
    """Issue 18: leak.png -> a file outside the run folder was inlined as base64; so was a
    non-PNG named .png."""
    import os

    run = tmp_path / "run"
    run.mkdir()
    secret = tmp_path / "secret.txt"
    secret.write_text("hostname-and-secrets")
    os.symlink(secret, run / "leak.png")
    outside = tmp_path / "outside.png"
    Image.new("RGB", (4, 4), (1, 2, 3)).save(outside)
    os.symlink(outside, run / "outside_link.png")  # a real PNG, but outside the folder
    (run / "fake.png").write_text("not a png")
    Image.new("RGB", (8, 6), (10, 200, 30)).save(run / "curves.png")
    os.symlink(run / "curves.png", run / "curves_link.png")  # inside: fine
    r = CliRunner().invoke(mmstn, ["report", str(run)])
    assert r.exit_code == 0, r.output
    html = (run / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    for name in ("leak.png", "outside_link.png", "fake.png"):
        assert name not in html
    assert base64.b64encode(secret.read_bytes()).decode() not in html


def test_report_on_a_malformed_metrics_csv_is_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("step,val_landmark_px\n0,abc\n")
    r = CliRunner().invoke(mmstn, ["report", str(run)])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {run / 'metrics.csv'}: not a readable metrics.csv (ValueError: could not convert "
        f"string to float: 'abc')")
    (run / "metrics.csv").write_bytes(b"step,val_landmark_px\n0,\xff\xfe\n")
    r = CliRunner().invoke(mmstn, ["report", str(run)])
    assert r.exit_code == 1 and "not a readable metrics.csv (UnicodeDecodeError" in r.output
    (run / "metrics.csv").unlink()
    (run / "config.json").write_text("{not json")
    r = CliRunner().invoke(mmstn, ["report", str(run)])
    assert r.exit_code == 1 and r.output.strip() == (
        f"Error: {run / 'config.json'}: not a readable config.json (JSONDecodeError)")
    assert not (run / "report.html").exists()
