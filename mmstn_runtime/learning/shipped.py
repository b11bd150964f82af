"""The localiser shipped with the project (``weights/``): where it lives, and how a training
checkpoint becomes such a file.

A shipped file holds what inference needs and nothing of the run's state: ``localiser`` (the
state dict, float32), ``config`` (the training config; ``model.path`` is where the model file is
expected, relative to the repository), ``n_params``, ``input_size``, ``model_fingerprint``
(sha256 of the model file's mean and basis, so a different model file is refused),
``weights_sha256`` (:func:`weights_digest` of the localiser: a damaged file is refused) and ``trained_on``
(a line on the training data and its terms), ``model_build`` (the command that builds the model
file). It loads with ``torch.load(weights_only=True)``.

Where they are found: in a source tree, ``weights/`` and the model under ``build/`` (``make
model``); in an installed wheel, the package data ``mmstn_runtime/resources/`` (``make wheel``
puts both there), found by :mod:`importlib.resources`, whatever the working directory.
"""
from __future__ import annotations

import hashlib
import os
from typing import Optional

import numpy as np
import torch

__all__ = ["REPO_ROOT", "DEFAULT_WEIGHTS", "WEIGHTS_NAME", "default_weights", "packaged_file",
           "shipped_model_path", "model_fingerprint", "weights_digest", "add_weights_digest",
           "export_weights"]

#: the repository (or source tree) this package sits in
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
WEIGHTS_NAME = "mmstn-300w-sfm.pt"
#: the localiser trained on 300-W by ``make weights`` (research use only: see weights/README.md)
DEFAULT_WEIGHTS = os.path.join(REPO_ROOT, "weights", WEIGHTS_NAME)


def packaged_file(name: str) -> Optional[str]:
    """``mmstn_runtime/resources/NAME`` of the installed package (a wheel's package data), or
    None where the package has no such file."""
    from importlib.resources import files

    p = files("mmstn_runtime").joinpath("resources", name)
    return os.fspath(p) if p.is_file() else None


def default_weights() -> Optional[str]:
    """The shipped localiser's path: ``weights/`` of the source tree, else the installed
    package's copy, else None."""
    if os.path.isfile(DEFAULT_WEIGHTS):
        return DEFAULT_WEIGHTS
    return packaged_file(WEIGHTS_NAME)


def shipped_model_path(path: str) -> str:
    """Where the model file of a shipped localiser is (its config's ``model.path``, relative to
    the repository): ``path`` itself when it exists, else under this source tree, else the
    installed package's copy of its file name; where none exists, the source-tree path (for
    the error that names it)."""
    if os.path.isabs(path) or os.path.exists(path):
        return path
    in_tree = os.path.join(REPO_ROOT, path)
    if os.path.exists(in_tree):
        return in_tree
    return packaged_file(os.path.basename(path)) or in_tree


def model_fingerprint(path) -> str:
    """sha256 of a model file's ``mean`` and ``basis`` datasets (float32 bytes, C order), read
    as stored: independent of the training grid's resampling (whose float rounding depends on
    the thread count).

    Raises:
        ModelFormatError: the file holds a link, virtual dataset or external storage
            (:func:`mmstn_format.safe_hdf5.unsafe_object`), checked before anything is read.
    """
    import h5py

    from mmstn_runtime.core.model import ModelFormatError
    from mmstn_format.safe_hdf5 import unsafe_object

    from mmstn_format.safe_hdf5 import probe_readable

    problem = probe_readable(path)
    if problem is not None:
        raise ModelFormatError(f"{os.fspath(path)}: {problem}")
    h = hashlib.sha256()
    with h5py.File(os.fspath(path), "r") as f:
        problem = unsafe_object(f)
        if problem:
            raise ModelFormatError(f"{os.fspath(path)}: {problem}")
        for key in ("mean", "basis"):
            h.update(np.ascontiguousarray(np.asarray(f[key][()], np.float32)).tobytes())
    return h.hexdigest()


def weights_digest(state: dict) -> str:
    """sha256 of a state dict: every tensor's name, dtype, shape and bytes, in name order (a
    flipped bit in any weight changes it)."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name]
        if not isinstance(t, torch.Tensor):
            continue
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def add_weights_digest(path) -> str:
    """Store :func:`weights_digest` in a shipped file made before it had one (atomically);
    returns the digest."""
    from mmstn_format.atomic import atomic_path

    obj = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    obj["weights_sha256"] = weights_digest(obj["localiser"])
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return obj["weights_sha256"]


def export_weights(checkpoint, out, trained_on: str, model_build: str = "") -> str:
    """Write the shipped form of a training checkpoint to ``out`` (atomically); returns ``out``."""
    from mmstn_format.atomic import atomic_path
    from mmstn_runtime.learning.checkpoint import load_for_inference

    stn, localiser, cfg = load_for_inference(checkpoint)
    state = {k: v.detach().float().clone() if v.is_floating_point() else v.clone()
             for k, v in localiser.state_dict().items()}
    obj = {"localiser": state, "config": cfg, "n_params": stn.model.n_params,
           "input_size": cfg["data"]["input_size"],
           "model_fingerprint": model_fingerprint(cfg["model"]["path"]),
           "trained_on": trained_on, "model_build": model_build, "format": "mmstn-localiser-1",
           "weights_sha256": weights_digest(state)}
    with atomic_path(out) as tmp:
        torch.save(obj, tmp)
    return os.fspath(out)


TRAINED_ON = ("300-W training set (LFPW, HELEN, AFW; 2,012 faces, 10 % held out by photo for "
              "validation) and two profilings of it (mmstn profile, seeds 0 and 1: 8,048 views each; "
              "configs/300w.toml, then the fine-tuning cycles of `make weights` to "
              "configs/300w-lp-wing-deep6.toml): research use only, not for commercial use (300-W terms)")
MODEL_BUILD = "make model-300w"


def main(argv=None) -> int:
    """``python -m mmstn_runtime.learning.shipped CHECKPOINT OUT [TRAINED_ON]``: export for
    weights/ (TRAINED_ON: the data and terms line stored in the file; default :data:`TRAINED_ON`)."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (2, 3):
        print("usage: python -m mmstn_runtime.learning.shipped CHECKPOINT OUT [TRAINED_ON]",
              file=sys.stderr)
        return 2
    try:
        export_weights(args[0], args[1], args[2] if len(args) == 3 else TRAINED_ON, MODEL_BUILD)
    except (ValueError, OSError) as e:
        print(f"Error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    print(f"wrote {args[1]} ({os.path.getsize(args[1]) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
