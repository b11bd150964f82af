"""The one gate on a missing dependency or file (tests/conftest.py ``require``, issue 18): it
skips a test, and fails it under MMSTN_REQUIRE_DATA=1 (CI); every other skip in tests/ is a
genuinely conditional one (a CUDA device, FIFOs on the platform)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CASES = '''
import pytest
from tests.conftest import require, require_module, requires, skip_without


@pytest.fixture
def costly():
    raise RuntimeError("the fixture was set up")


@pytest.fixture
def dlib_like():
    return require_module("no_such_module_for_mmstn", "the module no_such_module_for_mmstn is not installed")


def test_module():
    require_module("no_such_module_for_mmstn", "the extra is not installed")


def test_module_in_a_fixture(dlib_like):
    pass


def test_file():
    skip_without("/no/such/file.pts")


def test_condition():
    require(False, "torchrun is not installed")


@requires(False, "make is missing")
def test_mark_before_fixtures(costly):
    pass


def test_present():
    require(True, "never shown")
    assert require_module("json").dumps(1) == "1"
    skip_without(__file__)


@requires(True, "never shown")
def test_present_mark():
    pass
'''


def _outcomes(tmp_path, env_value):
    """Run CASES in a fresh pytest with MMSTN_REQUIRE_DATA=env_value (None: unset); returns
    {test name: (outcome, message)} from its JUnit XML."""
    (tmp_path / "conftest.py").write_text("from tests.conftest import pytest_configure, pytest_runtest_setup  # noqa: F401\n")
    (tmp_path / "test_cases.py").write_text(CASES)
    env = {k: v for k, v in os.environ.items() if k != "MMSTN_REQUIRE_DATA"}
    env["PYTHONPATH"] = str(REPO)
    if env_value is not None:
        env["MMSTN_REQUIRE_DATA"] = env_value
    xml = tmp_path / "out.xml"
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                    "test_cases.py"], cwd=tmp_path, env=env, capture_output=True, timeout=120)
    out = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        kids = [k for k in case if k.tag in ("skipped", "failure", "error")]
        out[case.get("name")] = (kids[0].tag, kids[0].get("message", "")) if kids else ("passed", "")
    return out


GATED = {"test_module": "the extra is not installed",
         "test_module_in_a_fixture": "the module no_such_module_for_mmstn is not installed",
         "test_file": "/no/such/file.pts is not present",
         "test_condition": "torchrun is not installed",
         "test_mark_before_fixtures": "make is missing"}


def test_without_require_data_a_missing_thing_skips(tmp_path):
    for value in (None, "0"):
        got = _outcomes(tmp_path, value)
        for name, reason in GATED.items():
            assert got[name][0] == "skipped" and reason in got[name][1], (value, name, got[name])
        assert got["test_present"] == got["test_present_mark"] == ("passed", "")


def test_under_require_data_a_missing_thing_fails(tmp_path):
    got = _outcomes(tmp_path, "1")
    for name, reason in GATED.items():
        outcome, message = got[name]
        # a fixture's or a mark's gate fails in setup (an error), a test's own in the call
        assert outcome in ("failure", "error") and f"MMSTN_REQUIRE_DATA=1 but {reason}" in message, (name, got[name])
    assert "the fixture was set up" not in got["test_mark_before_fixtures"][1]  # the mark is checked first
    assert got["test_present"] == got["test_present_mark"] == ("passed", "")


#: the plain skips left in tests/: genuinely conditional ones (CUDA, FIFOs on the platform)
ALLOWED = [("runtime/conftest.py", "torch.cuda.is_available()"), ("", "mkfifo"), ("", "no FIFOs on this system")]


def test_every_other_skip_in_tests_is_genuinely_conditional():
    raw = re.compile(r"importorskip|pytest\.skip\(|skipif\(")
    found = []
    for path in sorted((REPO / "tests").rglob("*.py")):
        rel = path.relative_to(REPO / "tests").as_posix()
        if rel in ("conftest.py", "test_require.py"):
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if raw.search(line) and not any(rel.endswith(f) and s in line for f, s in ALLOWED):
                found.append(f"tests/{rel}:{n}: {line.strip()}")
    assert not found, "use tests/conftest.py require / require_module / requires / skip_without:\n" + "\n".join(found)
