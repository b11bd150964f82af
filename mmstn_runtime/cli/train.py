"""Command line for learning and using the localiser: ``synth``, ``train``, ``eval``,
``normalize``, ``average`` and ``report``.

``from mmstn_runtime.cli.train import register; register(main_group)`` adds the commands to
the ``mmstn`` group; ``python -m mmstn_runtime.cli.train`` (or ``torchrun ... -m
mmstn_runtime.cli.train train ...``) runs them standalone. This module holds ``train`` and
``report``; the others are in :mod:`.synth`, :mod:`.evaluate` and :mod:`.normalize`, and what
they share in :mod:`.common`. A thin layer over :mod:`~mmstn_runtime.learning.synth`,
:mod:`~mmstn_runtime.learning.train`, :mod:`~mmstn_runtime.learning.evaluate` and
:mod:`~mmstn_runtime.learning.normalize`: library errors become ``Error: ...`` lines (exit 1).
"""
from __future__ import annotations

import logging

import click


from mmstn_runtime.cli.common import _fail, _one_line_os_errors, jaw_option
from mmstn_runtime.cli.synth import synth_cmd
from mmstn_runtime.cli.evaluate import eval_cmd
from mmstn_runtime.cli.normalize import average_cmd, normalize_cmd

__all__ = ["register", "cli", "COMMANDS"]


@click.command("train")
@click.argument("config", type=click.Path(exists=True, dir_okay=False))
@click.option("--data", "data", required=True, multiple=True, type=click.Path(exists=True),
              help="Dataset: folder (synthetic, profiled, iBUG, unlabelled; with train/ and val/ "
                   "inside, or split by data.val_fraction) or an AFLW .sqlite file. Repeatable: "
                   "the datasets are joined and split by photo together (profiled faces go "
                   "with their source photo, to training only).")
@click.option("--val", "val", default=None, type=click.Path(exists=True),
              help="Validation dataset (default: see --data).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoint.pt, metrics.csv, curves.png.")
@click.option("--max-steps", default=0, show_default=True, type=click.IntRange(min=0),
              help="Stop after N steps (0 = config).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR/checkpoint.pt exactly.")
@click.option("--overwrite", is_flag=True,
              help="Start afresh in a non-empty run folder (removes its checkpoint, metrics, "
                   "curves and TensorBoard log).")
@click.option("--strict", is_flag=True, help="Fail on an unreadable image instead of skipping it.")
@click.option("--progress/--no-progress", default=None, help="tqdm progress bar (default: config).")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override one config value (repeatable), checked like the file: "
                   "--set optim.lr=1e-3 --set run.max_minutes=3.")
@jaw_option
@_one_line_os_errors
def train_cmd(config, data, val, out_dir, max_steps, resume, overwrite, strict, progress,
              overrides, jaw):
    """Train the localiser with the paper's losses (landmark, prior, Siamese, symmetry).

    Runs on one process, or on N with torchrun (gloo on CPU, NCCL on GPU):
    torchrun --nproc_per_node=2 -m mmstn_runtime.cli.train train CONFIG ...

    A run folder that already holds files is refused unless --resume or --overwrite is given.

    Example: mmstn train configs/synthetic.toml --data data/synth --out runs/synthetic

    Example: mmstn train configs/quick.toml --data ../shared/data/300w/trainset --out runs/quick
    --set run.max_minutes=2
    """
    from mmstn_runtime.learning.data.readers import DatasetError
    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_runtime.learning.config import ConfigError, load_config
    from mmstn_runtime.learning.distributed import DistributedStartError
    from mmstn_runtime.learning.train import main

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(config, overrides)
        if strict:
            cfg["data"]["strict"] = True
        if jaw is not None:
            cfg["model"]["jaw"] = jaw
        data = data[0] if len(data) == 1 else list(data)
        result = main(cfg, data, out_dir, max_steps=max_steps or None, resume=resume, val=val,
                      progress=progress, overwrite=overwrite)
    except (ConfigError, DatasetError, ModelFormatError, ImportError, KeyError) as e:
        raise _fail(e) from None
    except (ValueError, DistributedStartError) as e:
        raise _fail(e) from None
    if result["rank"] == 0:
        v = result["val"]
        figs = ", ".join(f"{k} {v[k]:.4g}" for k in ("landmark_px", "yaw_deg") if k in v)
        if "nme" in v:
            figs += f"{', ' if figs else ''}NME {100 * v['nme']:.2f} %"
        click.echo(f"trained to step {result['step']} in {result['wall_s']:.0f} s"
                   + (f" (stopped by run.max_minutes = {cfg['run']['max_minutes']:g} before "
                      f"step {result['max_steps']})" if result.get("stopped_by_budget") else "")
                   + (f"; validation: {figs}" if figs else "")
                   + (f"; skipped {result['skipped']} unreadable image(s)" if result["skipped"] else ""))


@click.command("report")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("extra_dirs", nargs=-1, type=click.Path(exists=True, file_okay=False))
@_one_line_os_errors
def report_cmd(run_dir, extra_dirs):
    """Write RUN_DIR/report.html: one self-contained page (images inline) with the run's last
    validation, curves and config, and the metrics, CED and pictures of EXTRA_DIRS (the output
    folders of `mmstn eval` / `mmstn normalize` / bench/bench_300w.py).

    Example: mmstn report runs/300w runs/300w/eval-testset
    """
    from mmstn_runtime.learning.report import write_report

    try:
        click.echo(f"wrote {write_report(run_dir, extra_dirs)}")
    except ValueError as e:
        raise _fail(e) from None


COMMANDS = [synth_cmd, train_cmd, eval_cmd, normalize_cmd, average_cmd, report_cmd]


def register(group: click.Group) -> click.Group:
    """Add ``synth``, ``train``, ``eval``, ``normalize``, ``average`` and ``report`` to ``group``."""
    for cmd in COMMANDS:
        group.add_command(cmd)
    return group


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def cli():
    """mmstn training commands (standalone; the same commands are registered in `mmstn`)."""


register(cli)

if __name__ == "__main__":  # pragma: no cover
    cli()
