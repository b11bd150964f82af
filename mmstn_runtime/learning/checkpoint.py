"""Checkpoints: atomic save, RNG state, and loading a trained localiser for inference."""
from __future__ import annotations

import contextlib
import copy
import io
import os
import random

import numpy as np
import torch

from mmstn_runtime.learning.builders import build_localiser, load_model
from mmstn_runtime.core.stn import MorphableSTN

__all__ = ["save_checkpoint", "rng_state", "set_rng_state", "load_for_inference"]


def save_checkpoint(path, obj) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``: a
    reader sees the old or the new checkpoint, never a partial one."""
    path = os.fspath(path)
    tmp = f"{path}.tmp.{os.getpid()}"
    buf = io.BytesIO()
    torch.save(obj, buf)
    try:
        with open(tmp, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def rng_state():
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s):
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def load_for_inference(checkpoint, model_path=None, device=None):
    """``(stn, localiser, cfg)`` from a checkpoint (the localiser in eval mode).

    ``model_path`` overrides the config's ``model.path`` (the model file must be the one the
    localiser was trained with, at the same grid size)."""
    ck = torch.load(os.fspath(checkpoint), map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "localiser" not in ck or "config" not in ck:
        raise ValueError(f"{checkpoint}: not an mmstn training checkpoint")
    cfg = copy.deepcopy(ck["config"])
    if model_path is not None:
        cfg["model"]["path"] = os.fspath(model_path)
    device = torch.device(device) if device is not None else torch.device("cpu")
    model = load_model(cfg, device)
    localiser = build_localiser(cfg, model)
    localiser.load_state_dict(ck["localiser"])
    localiser.to(device).eval()
    stn = MorphableSTN(model, localiser, cfg["model"]["landmark_set"], cfg["model"]["visibility"])
    return stn, localiser, cfg
