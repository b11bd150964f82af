"""The mean of several localisers' weights ("model soup", Wortsman et al., ICML 2022): runs
fine-tuned from one starting point with different seeds, averaged parameter by parameter.

The checkpoints must hold the same architecture (the same tensor names and shapes) for
the same model and input (``model.path``, ``landmark_set``, ``grid_size``, ``visibility``,
``data.input_size``, the ``[localiser]`` section but ``init_from`` and ``weights``), and have held
out the same validation photos (``data.val_fraction`` and the split's seed, ``data.split_seed``
or ``run.seed``): a mean scored on the first run's split would otherwise be scored on photos the
others trained on. Each file once. Floating tensors (parameters and
BatchNorm running statistics) are averaged in float64 and stored in their dtype; integer ones
(``num_batches_tracked``) take their maximum. The result is a training checkpoint without
optimiser state (``localiser``, ``config`` of the first, ``n_params``, ``input_size``,
``averaged_from``): ``mmstn eval --checkpoint``, ``localiser.init_from`` and
``python -m mmstn_runtime.learning.shipped`` read it.
"""
from __future__ import annotations

import os
from typing import Sequence

import torch

from mmstn_runtime.learning.builders import split_seed
from mmstn_runtime.learning.checkpoint import (CheckpointError, check_localiser_state, read_checkpoint,
                                               save_checkpoint)

__all__ = ["average_checkpoints", "write_average"]

#: config keys that must agree between the averaged runs (section, key)
_SAME = (("model", "path"), ("model", "landmark_set"), ("model", "grid_size"), ("model", "visibility"),
         ("data", "input_size"))
_LOCALISER_FREE = ("init_from", "weights")


def _localiser_section(cfg: dict) -> dict:
    return {k: v for k, v in cfg["localiser"].items() if k not in _LOCALISER_FREE}


def _check_same_run_kind(first, ck, path_first, path) -> None:
    a, b = first["config"], ck["config"]
    for section, key in _SAME:
        va, vb = a[section].get(key), b[section].get(key)
        if va != vb:
            raise CheckpointError(f"{path}: {section}.{key} is {vb!r}, but {va!r} in {path_first}: "
                                  "only localisers of one model and input can be averaged")
    split_a = (a["data"].get("val_fraction"), split_seed(a))
    split_b = (b["data"].get("val_fraction"), split_seed(b))
    if split_a != split_b:
        raise CheckpointError(f"{path}: held out another validation split (val_fraction, seed "
                              f"{split_b}, but {split_a} in {path_first}; runs of several seeds "
                              "share one with data.split_seed)")
    if _localiser_section(a) != _localiser_section(b):
        raise CheckpointError(f"{path}: its [localiser] differs from {path_first}'s: only one "
                              "architecture can be averaged")
    check_localiser_state(first["localiser"], ck["localiser"], path)


def average_checkpoints(paths: Sequence[str]) -> dict:
    """The checkpoint whose localiser is the mean of those of ``paths`` (at least 2).

    Raises:
        CheckpointError: fewer than two, unreadable, without a localiser and config, or of
            another model, input or architecture than the first (one line naming the file)."""
    paths = [os.fspath(p) for p in paths]
    if len(paths) < 2:
        raise CheckpointError("averaging needs at least two checkpoints")
    seen = set()
    for p in paths:
        real = os.path.realpath(p)
        if real in seen:
            raise CheckpointError(f"{p}: given twice (it would count double in the mean)")
        seen.add(real)
    cks = []
    for p in paths:
        ck = read_checkpoint(p)
        if not isinstance(ck.get("localiser"), dict) or not isinstance(ck.get("config"), dict):
            raise CheckpointError(f"{p}: not an mmstn checkpoint (no localiser weights and config)")
        if not all(isinstance(t, torch.Tensor) for t in ck["localiser"].values()):
            raise CheckpointError(f"{p}: its localiser holds something other than tensors")
        if cks:
            _check_same_run_kind(cks[0], ck, paths[0], p)
        cks.append(ck)
    state = {}
    for name, t0 in cks[0]["localiser"].items():
        ts = [ck["localiser"][name] for ck in cks]
        if t0.is_floating_point():
            state[name] = (sum(t.double() for t in ts) / len(ts)).to(t0.dtype)
        else:
            state[name] = torch.stack(ts).amax(0)
    first = cks[0]
    return {"localiser": state, "config": first["config"], "n_params": first.get("n_params"),
            "input_size": first["config"]["data"]["input_size"],
            "averaged_from": paths}


def write_average(paths: Sequence[str], out) -> str:
    """:func:`average_checkpoints` of ``paths`` written to ``out`` (atomically); returns ``out``."""
    save_checkpoint(out, average_checkpoints(paths))
    return os.fspath(out)
