"""Bad checkpoints are one-line errors in every command that reads one."""

import pytest
from click.testing import CliRunner

from mmstn_runtime.cli import main


@pytest.mark.parametrize("command", ["eval", "normalize"])
def test_a_corrupt_checkpoint_is_a_one_line_error(command, tmp_path):
    junk = tmp_path / "checkpoint.pt"
    junk.write_bytes(b"not a checkpoint")
    data = tmp_path / "data"
    data.mkdir()
    extra = ["--out", str(tmp_path / "out")] if command == "normalize" else []
    result = CliRunner().invoke(main, [command, "--checkpoint", str(junk), str(data), *extra])
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {junk}: not a readable mmstn checkpoint (UnpicklingError")
    assert not (tmp_path / "out").exists()
