"""mmstn-assets through click's CliRunner: every command, the generic source, and bad input.

Every bad input must give exit status 1, one line ``Error: <file>: <problem>``, and no output file.
"""

import json

import h5py
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from mmstn_assets.cli import main
from tests.conftest import SFM_DIR, needs_sfm, symmetric_disk

COMMANDS = ["fetch", "flatten", "remesh", "build", "inspect", "preview", "import-matlab", "export-matlab"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_line_error(result) -> str:
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert lines[0].startswith("Error: ")
    return lines[0]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_an_example(command):
    result = run(command, "--help")
    assert result.exit_code == 0
    assert "Example" in result.output and "mmstn-assets " + command in result.output


def write_generic(tmp_path, vertices, faces, identity, name="disk"):
    mesh_path, basis_path = tmp_path / f"{name}.ply", tmp_path / f"{name}.npz"
    trimesh.Trimesh(vertices, faces, process=False).export(mesh_path)
    np.savez(basis_path, identity=identity, identity_std=np.ones(len(identity)))
    return mesh_path, basis_path


@pytest.fixture
def disk(tmp_path):
    vertices, faces, _ = symmetric_disk()
    rng = np.random.default_rng(0)
    identity = rng.normal(size=(3, len(vertices), 3))
    return (vertices, faces, identity, *write_generic(tmp_path, vertices, faces, identity))


def test_generic_build_flatten_remesh_inspect(disk, tmp_path):
    """The stage commands give the same model as build; inspect prints the quality summary."""
    vertices, faces, identity, mesh_path, basis_path = disk
    out = tmp_path / "model.h5"
    result = run("build", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path,
                 "--n-identity", 3, "--n-expression", 0, "--size", 48, "--quiet", "-o", out)
    assert result.exit_code == 0, result.output
    embedding, staged = tmp_path / "emb.h5", tmp_path / "staged.h5"
    assert run("flatten", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path,
               "--n-identity", 3, "--n-expression", 0, "--quiet", "-o", embedding).exit_code == 0
    assert run("remesh", embedding, "--size", 48, "-o", staged).exit_code == 0
    with h5py.File(out) as a, h5py.File(staged) as b:
        np.testing.assert_array_equal(a["mean"][()], b["mean"][()])
        np.testing.assert_array_equal(a["basis"][()], b["basis"][()])
        assert a.attrs["source"] == "generic" and a["basis"].shape == (3, 48, 48, 3)
    summary = run("inspect", out)
    assert summary.exit_code == 0 and "schema v1: valid" in summary.output and "mirror error" in summary.output
    # a real build's stored figures agree with those inspect recomputes from its float32 arrays
    # (measured: within 2e-6 relative on an SFM build at 224)
    assert "(recomputed)" in summary.output and "disagrees" not in summary.output, summary.output
    doc = json.loads(run("inspect", out, "--json").output)
    assert doc["quality"]["grid_coverage"] == 1.0 and doc["quality_stored_disagrees"] == []


def test_preview_writes_pngs(disk, tmp_path):
    _, _, _, mesh_path, basis_path = disk
    out = tmp_path / "model.h5"
    assert run("build", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path, "--n-identity", 3, "--n-expression", 0, "--size", 32, "--quiet", "-o", out).exit_code == 0
    result = run("preview", out, "-o", tmp_path / "png", "--components", 1)
    assert result.exit_code == 0
    for name in ("embedding.png", "geometry_image.png", "renders.png"):
        data = (tmp_path / "png" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def _generic_error(tmp_path, vertices, faces, identity, expected):
    mesh_path, basis_path = write_generic(tmp_path, vertices, faces, identity, name="bad")
    out = tmp_path / "out.h5"
    line = one_line_error(run("build", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path,
                              "--n-expression", 0, "--n-identity", 1, "--quiet", "-o", out))
    assert expected in line
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))
    return line


def test_missing_file(tmp_path):
    line = one_line_error(run("build", "--source", "generic", "--mesh", tmp_path / "nope.ply", "--basis", tmp_path / "nope.npz", "--quiet", "-o", tmp_path / "o.h5"))
    assert line == f"Error: {tmp_path / 'nope.ply'}: file not found"


def test_two_components(tmp_path):
    vertices, faces, _ = symmetric_disk(hole=False)
    shifted = vertices + [200.0, 0, 0]
    both = np.concatenate([vertices, shifted])
    line = _generic_error(tmp_path, both, np.concatenate([faces, faces + len(vertices)]), np.zeros((1, len(both), 3)), "2 connected components, expected 1")
    assert "bad.ply: mesh has" in line


def test_non_manifold_mesh(tmp_path):
    vertices, faces, _ = symmetric_disk(hole=False)
    a = 6 * 13 + 6  # centre vertex of the 13 × 13 grid and its right neighbour: an interior edge
    b = a + 1
    assert np.sum((faces == a).any(1) & (faces == b).any(1)) == 2  # a third triangle makes it non-manifold
    extra = np.array([[0.0, 0.0, 80.0]])
    all_vertices = np.concatenate([vertices, extra])
    all_faces = np.concatenate([faces, [[a, b, len(vertices)]]])
    _generic_error(tmp_path, all_vertices, all_faces, np.zeros((1, len(all_vertices), 3)), "not manifold")


def test_nan_in_basis(tmp_path):
    vertices, faces, _ = symmetric_disk()
    identity = np.zeros((1, len(vertices), 3))
    identity[0, 5, 1] = np.nan
    line = _generic_error(tmp_path, vertices, faces, identity, "'identity' has NaN/Inf values")
    assert "bad.npz" in line


def test_basis_vertex_count_disagrees(tmp_path):
    vertices, faces, _ = symmetric_disk()
    line = _generic_error(tmp_path, vertices, faces, np.zeros((1, len(vertices) - 1, 3)), f"for the {len(vertices)}-vertex mesh")
    assert "bad.npz" in line


@needs_sfm
def test_truncated_bin(tmp_path):
    folder = tmp_path / "sfm"
    folder.mkdir()
    data = (SFM_DIR / "sfm_shape_3448.bin").read_bytes()
    (folder / "sfm_shape_3448.bin").write_bytes(data[:100_000])
    (folder / "expression_blendshapes_3448.bin").write_bytes((SFM_DIR / "expression_blendshapes_3448.bin").read_bytes())
    out = tmp_path / "o.h5"
    line = one_line_error(run("build", "--folder", folder, "--quiet", "-o", out))
    assert line.startswith(f"Error: {folder / 'sfm_shape_3448.bin'}: cannot read eos morphable model")
    assert not out.exists()


def test_inspect_rejects_an_unknown_format_version(disk, tmp_path):
    _, _, _, mesh_path, basis_path = disk
    out = tmp_path / "model.h5"
    assert run("build", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path, "--n-identity", 3, "--n-expression", 0, "--size", 32, "--quiet", "-o", out).exit_code == 0
    with h5py.File(out, "a") as f:
        f.attrs["format_version"] = 7
    line = one_line_error(run("inspect", out))
    assert line == f"Error: {out}: format_version 7 is not supported (this reader knows 1)"


def test_inspect_rejects_a_non_model(tmp_path):
    path = tmp_path / "x.h5"
    path.write_bytes(b"not hdf5")
    assert "not an HDF5 file" in one_line_error(run("inspect", path))
    with h5py.File(tmp_path / "y.h5", "w") as f:
        f.attrs["format"] = "other"
    assert "missing root attributes" in one_line_error(run("inspect", tmp_path / "y.h5"))


def test_size_out_of_range(tmp_path):
    result = run("build", "--size", 16, "-o", tmp_path / "o.h5")
    assert result.exit_code == 2 and "16 is not in the range 32<=x<=512" in result.output


@needs_sfm
def test_sfm_build_and_fetch_commands(tmp_path):
    out = tmp_path / "model.h5"
    result = run("build", "--folder", SFM_DIR, "--quiet", "-o", out)
    assert result.exit_code == 0 and "wrote" in result.output
    fetched = run("fetch", "sfm")
    assert fetched.exit_code == 0 and "sfm_shape_3448.bin" in fetched.output
    assert "no recipe named 'no-such-recipe'" in one_line_error(run("fetch", "no-such-recipe"))


def test_unwritable_output_is_a_one_line_error(disk, tmp_path):
    _, _, _, mesh_path, basis_path = disk
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    line = one_line_error(run("build", "--source", "generic", "--mesh", mesh_path, "--basis", basis_path,
                              "--n-identity", 3, "--n-expression", 0, "--size", 32, "--quiet", "-o", blocker / "model.h5"))
    assert line.startswith(f"Error: {blocker}")
