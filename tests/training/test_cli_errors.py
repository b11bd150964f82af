"""Bad checkpoints are one-line errors in every command that reads one."""

import pytest
from click.testing import CliRunner

from mmstn_runtime.cli.main import main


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
    assert len(lines) == 1 and lines[0].startswith(f"Error: {junk}: truncated or not a torch checkpoint (")
    assert not (tmp_path / "out").exists()


def test_resume_without_a_checkpoint_is_an_error(tmp_path, tiny_config, tiny_synth):
    """--resume promises to continue exactly; with nothing to continue from it must not start afresh."""
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", str(tiny_config), "--data", str(tiny_synth), "--out", str(run_dir),
                                       "--max-steps", "1", "--resume"])
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip() and line.startswith("Error")]
    assert lines == [f"Error: {run_dir / 'checkpoint.pt'}: --resume given but there is no checkpoint to continue from"]
    assert not (run_dir / "checkpoint.pt").exists()
