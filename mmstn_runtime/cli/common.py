"""What the localiser commands share: one-line errors, checkpoint and model loading, and the
click options of ``synth``, ``train``, ``eval``, ``normalize`` and ``average`` (their modules:
:mod:`.synth`, :mod:`.train`, :mod:`.evaluate`, :mod:`.normalize`)."""
from __future__ import annotations

import os

import click

from mmstn_runtime.core.model import JAW_CONVENTIONS


def _fail(e) -> click.ClickException:
    return click.ClickException(str(e).splitlines()[0] if str(e) else type(e).__name__)


def _load_model(path):
    import torch

    from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError
    try:
        return GeometryImageModel.from_file(path, dtype=torch.float32)
    except ModelFormatError as e:
        raise _fail(e) from None


def _resolve_checkpoint(checkpoint):
    """``checkpoint``, else the localiser shipped in weights/ (trained on 300-W, research use)."""
    if checkpoint is not None:
        return checkpoint
    from mmstn_runtime.learning.shipped import DEFAULT_WEIGHTS, default_weights

    found = default_weights()
    if found is None:
        raise click.UsageError(f"no --checkpoint given and no shipped localiser at {DEFAULT_WEIGHTS}")
    shown = os.path.relpath(found)
    shown = found if shown.startswith("..") else shown
    terms = os.path.join(os.path.dirname(found), "README.md")
    click.echo(f"using the shipped localiser {shown} (trained on 300-W: research use only, "
               f"{terms})", err=True)
    return found


def _load_checkpoint(checkpoint, model_path, jaw=None, device="cpu", flip_average=False):
    """``(stn, localiser, cfg)`` of ``checkpoint`` (default: the shipped file) or a one-line
    error; ``flip_average``: the localiser wrapped in learning/flip_average.FlipAveraged."""
    import pickle

    import torch

    checkpoint = _resolve_checkpoint(checkpoint)
    if device == "cuda" and not torch.cuda.is_available():
        raise click.ClickException("--device cuda: no CUDA device is available (torch "
                                   f"{torch.__version__})")
    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_runtime.learning.checkpoint import CheckpointError, load_for_inference
    try:
        stn, localiser, cfg = load_for_inference(checkpoint, model_path, device=device, jaw=jaw)
    except (ModelFormatError, CheckpointError) as e:
        raise _fail(e) from None
    except (ValueError, OSError, KeyError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise click.ClickException(f"{checkpoint}: not a readable mmstn checkpoint ({type(e).__name__}: {text})") from None
    if flip_average:
        from mmstn_runtime.learning.flip_average import FlipAveraged
        try:
            localiser = FlipAveraged(localiser, stn.model)
        except ValueError as e:  # a model whose geometry image is not mirror-symmetric
            raise click.ClickException(f"--flip-average: {e}") from None
    return stn, localiser, cfg


def _texture_stn(stn, cfg, size: int):
    """The STN that writes ``size`` x ``size`` textures: ``stn`` when its grid is that size,
    else the same model file resampled (``--texture-size``)."""
    from mmstn_runtime.core.stn import MorphableSTN
    from mmstn_runtime.learning.data.resample import resample_model

    if (stn.model.height, stn.model.width) == (size, size):
        return stn
    model = resample_model(_load_model(cfg["model"]["path"]), size).to(stn.model.mean.device)
    return MorphableSTN(model, landmark_set=stn.landmark_set, visibility=cfg["model"]["visibility"],
                        jaw=stn.jaw)


def _one_line_os_errors(command):
    """A filesystem error (read-only or missing folder, disk full) in ``command`` becomes
    ``Error: <file>: <reason>`` instead of a traceback."""
    import functools

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except OSError as e:
            where = e.filename or "output"
            raise click.ClickException(f"{where}: {e.strerror or e}") from None

    return run


def _threads(n):
    import torch
    if n:
        torch.set_num_threads(n)


checkpoint_option = click.option("--checkpoint", "checkpoint", default=None,
                                 type=click.Path(exists=True, dir_okay=False),
                                 help="checkpoint.pt of `mmstn train` (default: the localiser "
                                      "shipped in weights/, trained on 300-W).")
model_option = click.option("--model", "model_path", default=None,
                            type=click.Path(exists=True, dir_okay=False),
                            help="Model file (default: the one in the checkpoint's config).")
jaw_option = click.option(
    "--jaw", default=None, type=click.Choice(JAW_CONVENTIONS),
    help="Jaw convention of the landmarks: contour = the visible silhouette (300-W), 3d = fixed "
         "3D points, hidden or not (AFLW2000-3D, 300W-LP). Default: the config's model.jaw (contour).")
threads_option = click.option("--threads", default=0, show_default=True, type=click.IntRange(min=0, max=256),
                              help="torch CPU threads (0 = torch's default).")
device_option = click.option("--device", default="cpu", show_default=True,
                             type=click.Choice(["cpu", "cuda"]),
                             help="Where the localiser and the STN run.")
batch_option = click.option("--batch-size", default=16, show_default=True, type=click.IntRange(min=1),
                            help="Faces per localiser batch.")
texture_size_option = click.option(
    "--texture-size", default=224, show_default=True, type=click.IntRange(min=8, max=1024),
    help="Side of the written textures and masks, px (the model's geometry image resampled to "
         "it; the same option as `mmstn fit`).")
flip_average_option = click.option(
    "--flip-average", is_flag=True,
    help="Test-time flip averaging: the localiser also sees each crop mirrored, and the two "
         "thetas are averaged (the mirrored one mapped back) into one; twice the localiser's "
         "cost, the STN's once (docs/training.md, \"Large poses\").")
margin_option = click.option("--margin", default=None, type=float,
                             help="Crop side / extent of the face's landmarks (default: the "
                                  "localiser's training config, data.margin).")


