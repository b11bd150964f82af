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
    assert "0.0812" in html and "4.25" in html and "9.5" not in html  # the last validation row
    assert "landmarks_300w.n_faces" in html and "554" in html and "optim.lr" in html
    assert html.index("curves.png") < html.index("ced.png")  # curves first
