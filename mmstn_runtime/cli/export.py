"""``mmstn export --onnx DIR``: the localiser (and the STN's sampler) as ONNX (learning/export_onnx.py)."""
from __future__ import annotations

import click

__all__ = ["export_cmd"]


@click.command("export")
@click.option("--onnx", "onnx_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created): localiser.onnx, stn.onnx, export.json.")
@click.option("--checkpoint", "checkpoint", default=None, type=click.Path(exists=True, dir_okay=False),
              help="checkpoint.pt of `mmstn train` (default: the localiser shipped in weights/, "
                   "trained on 300-W).")
@click.option("--model", "model_path", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Model file (default: the one in the checkpoint's config).")
@click.option("--stn/--no-stn", "with_stn", default=True, show_default=True,
              help="Also export the STN's sampler (images, theta -> texture, mask).")
@click.option("--overwrite", is_flag=True, help="Replace the files of an earlier export in DIR.")
def export_cmd(onnx_dir, checkpoint, model_path, with_stn, overwrite):
    """Export a trained localiser to ONNX for deployment (the optional extra mmstn[onnx]).

    localiser.onnx: images (B, 3, S, S) RGB in [0, 1], S the checkpoint's input size ->
    theta (B, 6 + D). stn.onnx: images (B, 3, S, S) and theta -> texture (B, 3, H', W') and
    mask (B, 1, H', W') on the model's grid (visibility "normals" or "none"; no landmarks).
    export.json: the shapes and theta's layout. The batch axis is dynamic. Existing files are
    refused unless --overwrite; each file is written atomically.

    Example: mmstn export --onnx onnx/

    Example: mmstn export --onnx onnx/ --checkpoint runs/300w/best.pt --no-stn
    """
    from mmstn_runtime.cli.common import _load_checkpoint
    from mmstn_runtime.learning.export_onnx import ExportError, export_loaded

    stn, localiser, cfg = _load_checkpoint(checkpoint, model_path)
    try:
        doc = export_loaded(stn, localiser, cfg, onnx_dir, with_stn=with_stn, overwrite=overwrite)
    except ExportError as e:
        raise click.ClickException(str(e)) from None
    except OSError as e:
        raise click.ClickException(f"{e.filename or onnx_dir}: {e.strerror or e}") from None
    files = [p for p in (doc["paths"]["localiser"], doc["paths"]["stn"], doc["paths"]["meta"]) if p]
    click.echo(f"exported to {onnx_dir}: " + ", ".join(files) + f" (opset {doc['opset']}, "
               f"input {doc['input_size']}x{doc['input_size']}, theta {doc['n_params']})")
