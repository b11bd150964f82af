"""A damaged model file ends every reader with one line in bounded time (issue 18): zeroed
4 KiB blocks and flipped bytes of a small real model, each read by the runtime
(GeometryImageModel.from_file) and the assets (validate_file, as `mmstn-assets inspect`) in
one child process with a wall-clock limit. Before the probe (mmstn_format.safe_hdf5.
probe_readable) zeroing bytes 4096-8192 made libhdf5 spin forever reading the attributes."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tests.conftest import build_sfm

CASES_SCRIPT = r"""
import json, sys
import mmstn_format.safe_hdf5 as safe
safe.PROBE_SECONDS = 2.0  # the fuzz's bound per read (the default is 20 s)
from mmstn_assets.geometry_image import validate_file
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
for path in sys.argv[1:]:
    out = {"path": path}
    try:
        GeometryImageModel.from_file(path)
        out["runtime"] = "ok"
    except ModelFormatError as e:
        out["runtime"] = "error: " + str(e)
    except BaseException as e:
        out["runtime"] = "TRACEBACK " + type(e).__name__ + ": " + str(e)[:200]
    try:
        problems = validate_file(path)
        out["assets"] = "ok" if not problems else "error: " + problems[0]
    except BaseException as e:
        out["assets"] = "TRACEBACK " + type(e).__name__ + ": " + str(e)[:200]
    print(json.dumps(out), flush=True)
"""


def test_damaged_model_files_end_in_one_line_in_bounded_time(tmp_path):
    path = build_sfm(tmp_path / "m64.h5", 5, 5, size=64)[0]
    data = bytearray(path.read_bytes())
    cases = []
    blocks = sorted(set(range(0, min(len(data), 16 * 4096), 4096)) | set(range(0, len(data), 32 * 4096)))
    for start in blocks:
        d = bytearray(data)
        d[start:start + 4096] = bytes(len(d[start:start + 4096]))
        cases.append((f"zero{start}", d))
    rng = np.random.default_rng(0)
    for pos in sorted(rng.choice(min(len(data), 64 * 1024), 24, replace=False)):
        d = bytearray(data)
        d[pos] ^= 0xFF
        cases.append((f"flip{pos}", d))
    files = []
    for name, d in cases:
        p = tmp_path / f"{name}.h5"
        p.write_bytes(bytes(d))
        files.append(str(p))
    r = subprocess.run([sys.executable, "-c", CASES_SCRIPT, *files], capture_output=True,
                       text=True, timeout=300)  # about 15 s with the probe; without, forever
    assert r.returncode == 0, r.stderr[-2000:]
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(results) == len(files)
    for res in results:
        for side in ("runtime", "assets"):
            assert not res[side].startswith("TRACEBACK"), res
            assert "\n" not in res[side]
    by_name = {res["path"].rsplit("/", 1)[1][:-3]: res for res in results}
    spun = by_name["zero4096"]  # the block the hostile probe zeroed
    assert "did not finish" in spun["runtime"] and "did not finish" in spun["assets"], spun
    assert by_name["zero0"]["runtime"].endswith("not an HDF5 file")


def test_a_fifo_given_as_a_model_is_one_line_without_opening_it(tmp_path):
    """Issue 18: a FIFO given as MODEL; it is never opened (an open would block), and the line
    says what it is (it said "file not found" / "no such model file")."""
    import os

    import pytest

    from mmstn_assets.geometry_image import validate_file
    from mmstn_format.safe_hdf5 import probe_readable
    from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError

    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs on this system")
    fifo = tmp_path / "model.h5"
    os.mkfifo(fifo)
    assert probe_readable(fifo) == "not a regular file (a FIFO)"
    assert validate_file(fifo) == ["not a regular file (a FIFO)"]
    with pytest.raises(ModelFormatError) as e:
        GeometryImageModel.from_file(fifo)
    assert str(e.value) == f"{fifo}: not a regular file (a FIFO)"
    assert validate_file(tmp_path / "none.h5") == ["file not found"]
