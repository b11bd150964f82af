"""``mmstn average-weights``: the mean of several localisers (learning/average_weights.py)."""
from __future__ import annotations

import os

import click

from mmstn_runtime.cli.common import _one_line_os_errors

__all__ = ["average_weights_cmd"]


@click.command("average-weights")
@click.argument("checkpoints", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False),
              help="The averaged checkpoint (refused when it exists, unless --overwrite).")
@click.option("--overwrite", is_flag=True, help="Replace OUT.")
@_one_line_os_errors
def average_weights_cmd(checkpoints, out, overwrite):
    """Average the localiser weights of CHECKPOINTS (runs of one architecture, model and input,
    e.g. the same fine-tuning with several seeds and one validation split, data.split_seed)
    into OUT, a checkpoint that eval, normalize, init_from and the weights export read.

    Example: mmstn average-weights runs/a/best.pt runs/b/best.pt -o runs/soup.pt
    """
    from mmstn_runtime.learning.average_weights import write_average
    from mmstn_runtime.learning.checkpoint import CheckpointError

    if os.path.exists(out) and not overwrite:
        raise click.ClickException(f"{out}: exists (give --overwrite to replace it)")
    try:
        write_average(checkpoints, out)
    except CheckpointError as e:
        raise click.ClickException(str(e).splitlines()[0]) from None
    click.echo(f"wrote {out}: the mean of {len(checkpoints)} localisers")
