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

__all__ = ["CheckpointError", "save_checkpoint", "read_checkpoint", "rng_state", "set_rng_state",
           "load_for_inference", "load_localiser_state"]


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (truncated, not a checkpoint, unsafe pickle, another
    model); the one-line message names the file."""


def save_checkpoint(path, obj) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``: a
    reader sees the old or the new checkpoint, never a partial one."""
    path = os.fspath(path)
    remove_stale_temporaries(path)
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


def remove_stale_temporaries(path) -> list:
    """Delete ``<path>.tmp.<pid>`` files left by a saver that was killed (its process no
    longer exists); returns the removed paths. Temporaries of live processes are kept."""
    import glob

    removed = []
    for tmp in glob.glob(glob.escape(os.fspath(path)) + ".tmp.*"):
        pid = tmp.rsplit(".", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # alive
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError):
            continue  # alive (another user's), or not a pid
        with contextlib.suppress(OSError):
            os.unlink(tmp)
            removed.append(tmp)
    return removed


def _legacy_numpy_globals() -> list:
    """What checkpoints written before the RNG states were tensors need: numpy's plain-array
    reconstruction (ndarray, dtype, the uint32 dtype class). None of them runs code; an array of
    Python objects would still need its objects' classes, which stay refused."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct
    return [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def read_checkpoint(path) -> dict:
    """The checkpoint dict at ``path``, loaded with ``torch.load(weights_only=True)``: tensors,
    numbers, strings, lists and dicts only, so a crafted pickle cannot run code.

    Raises:
        CheckpointError: missing, empty, truncated, not a torch file, refused by the safe
            unpickler, or not a dict (one line naming the file).
    """
    import pickle
    import zipfile

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such checkpoint")
    if os.path.getsize(path) == 0:
        raise CheckpointError(f"{path}: the checkpoint is empty")
    try:
        with torch.serialization.safe_globals(_legacy_numpy_globals()):
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message: a long preamble line, the reason, then a pointer to the docs
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        lines = [ln.split("WeightsUnpickler error:", 1)[1].strip() if "WeightsUnpickler error:" in ln
                 else ln for ln in lines if not ln.startswith(("Weights only load failed",
                                                               "Check the documentation"))]
        why = next((ln for ln in lines if ln), type(e).__name__)
        if "global" in why.lower():  # the safe unpickler refused a class or function
            raise CheckpointError(f"{path}: not a safe mmstn checkpoint (refused to unpickle: "
                                  f"{why})") from None
        raise CheckpointError(f"{path}: truncated or not a torch checkpoint ({why})") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: truncated or not a torch checkpoint ({text})") from None
    if not isinstance(ck, dict):
        raise CheckpointError(f"{path}: not an mmstn checkpoint (holds a {type(ck).__name__})")
    return ck


def rng_state() -> dict:
    """The torch, numpy, python (and CUDA) RNG states as tensors and plain lists/ints, so the
    checkpoint loads with ``weights_only=True``."""
    np_state = np.random.get_state(legacy=False)
    py_version, py_internal, py_gauss = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"bit_generator": str(np_state["bit_generator"]),
                      "key": torch.from_numpy(np.asarray(np_state["state"]["key"], np.int64)),
                      "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                      "gauss": float(np_state["gauss"])},
            "python": [int(py_version), [int(v) for v in py_internal], py_gauss],
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s: dict) -> None:
    """Restore the states written by :func:`rng_state`."""
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    if not isinstance(n, dict):  # a legacy checkpoint: np.random.get_state()'s tuple
        np.random.set_state(tuple(n))
        random.setstate(tuple(tuple(v) if isinstance(v, list) else v for v in s["python"]))
        return _set_cuda_state(s)
    np.random.set_state({"bit_generator": n["bit_generator"],
                         "state": {"key": np.asarray(n["key"], dtype=np.uint32), "pos": int(n["pos"])},
                         "has_gauss": int(n["has_gauss"]), "gauss": float(n["gauss"])})
    version, internal, gauss = s["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    _set_cuda_state(s)


def _set_cuda_state(s: dict) -> None:
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def load_for_inference(checkpoint, model_path=None, device=None, jaw=None):
    """``(stn, localiser, cfg)`` from a checkpoint (the localiser in eval mode).

    ``model_path`` overrides the config's ``model.path`` (the model file must be the one the
    localiser was trained with, at the same grid size). ``jaw`` ("contour", "3d") is the jaw
    convention of the STN's landmarks (default: the config's ``model.jaw``, else contour); the
    same theta gives either."""
    ck = read_checkpoint(checkpoint)
    if "localiser" not in ck or "config" not in ck:
        raise CheckpointError(f"{checkpoint}: not an mmstn training checkpoint")
    if ck.get("weights_sha256"):
        from mmstn_runtime.learning.shipped import weights_digest

        if not isinstance(ck["localiser"], dict) or weights_digest(ck["localiser"]) != ck["weights_sha256"]:
            raise CheckpointError(f"{checkpoint}: the localiser's weights do not match their "
                                  f"sha256 (a damaged file); download or export it again")
    cfg = copy.deepcopy(ck["config"])
    if model_path is not None:
        cfg["model"]["path"] = os.fspath(model_path)
    elif ck.get("format") == "mmstn-localiser-1":  # a shipped file: the repo's, or the package's
        from mmstn_runtime.learning.shipped import shipped_model_path

        cfg["model"]["path"] = shipped_model_path(cfg["model"]["path"])
    device = torch.device(device) if device is not None else torch.device("cpu")
    if not os.path.isfile(cfg["model"]["path"]):
        hint = ck.get("model_build", "")
        raise CheckpointError(f"{cfg['model']['path']}: the model file of {checkpoint} is missing"
                              + (f"; build it with `{hint}`" if hint else ""))
    model = load_model(cfg, device)
    want = ck.get("model_fingerprint")
    if want:
        from mmstn_runtime.learning.shipped import model_fingerprint

        if model_fingerprint(cfg["model"]["path"]) != want:
            raise CheckpointError(f"{cfg['model']['path']}: not the model {checkpoint} was trained "
                                  f"with (its mean and basis differ)")
    localiser = build_localiser(cfg, model)
    load_localiser_state(localiser, ck["localiser"], checkpoint)
    localiser.to(device).eval()
    if jaw is not None:
        cfg["model"]["jaw"] = jaw
    stn = MorphableSTN(model, localiser, cfg["model"]["landmark_set"], cfg["model"]["visibility"],
                       jaw=cfg["model"].get("jaw", "contour"))
    return stn, localiser, cfg


def load_localiser_state(localiser, state: dict, checkpoint, grow: bool = False) -> int:
    """``localiser.load_state_dict(state)`` with a one-line CheckpointError naming the first
    mismatching tensor (a checkpoint of another model size or architecture).

    ``grow=True`` (fine-tuning, ``localiser.init_from``): the localiser may hold residual blocks
    the checkpoint lacks (``localiser.compact_blocks``); they keep their identity start, so the
    grown localiser computes what the checkpoint's did. Returns the number of such tensors."""
    from mmstn_runtime.learning.localiser import GROWN_PREFIX

    own = localiser.state_dict()
    added = {k for k in own if k.startswith(GROWN_PREFIX) and k not in state} if grow else set()
    check_localiser_state({k: v for k, v in own.items() if k not in added}, state, checkpoint)
    localiser.load_state_dict(state, strict=not added)
    return len(added)


def check_localiser_state(own: dict, state: dict, checkpoint) -> None:
    """A one-line CheckpointError naming the first tensor of ``state`` (the localiser weights of
    ``checkpoint``) whose shape differs from ``own``'s (a state dict), else the first that one of
    them lacks."""
    for key, value in state.items():
        if key in own and hasattr(value, "shape") and tuple(value.shape) != tuple(own[key].shape):
            raise CheckpointError(
                f"{checkpoint}: {key} is {tuple(value.shape)} in the checkpoint but "
                f"{tuple(own[key].shape)} here (a localiser of another model or input size)")
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        raise CheckpointError(
            f"{checkpoint}: the localiser does not match ("
            + (f"missing {missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")
               if missing else f"unexpected {unexpected[0]}") + ")")
