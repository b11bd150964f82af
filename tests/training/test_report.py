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
