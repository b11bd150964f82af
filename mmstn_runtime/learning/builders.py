"""What a training run is made of, built from its config: model, localiser, data, optimiser,
learning-rate schedule."""
from __future__ import annotations

import math
import os

import torch

from mmstn_runtime.learning.data import FaceDataset, open_records
from mmstn_runtime.learning.data.augment import AugmentSettings
from mmstn_runtime.learning.data.readers import DatasetError
from mmstn_runtime.learning.data.resample import resample_model
from mmstn_runtime.learning.data.split import split_by_image
from mmstn_runtime.learning.localiser import Localiser
from mmstn_runtime.core.model import GeometryImageModel, ModelFormatError

__all__ = ["load_model", "build_localiser", "make_datasets", "make_optimizer", "make_scheduler"]


def load_model(cfg, device=None) -> GeometryImageModel:
    """The model of ``cfg`` on the training grid (``model.grid_size``, 0 = the file's).

    Raises:
        ModelFormatError: ``model.source`` is set (e.g. "bfm2009") and the file was built
            from another source (its ``source`` attribute), one line naming both.
    """
    path = cfg["model"]["path"]
    model = GeometryImageModel.from_file(path, device=device)
    want, have = cfg["model"].get("source", ""), model.attrs.get("source", "")
    if want and have != want:
        raise ModelFormatError(f"{path}: built from {have or 'an unnamed source'}, but the config's "
                               f"model.source asks for {want} (build that model, or set "
                               f"model.path to it)")
    if cfg["model"]["grid_size"]:
        model = resample_model(model, cfg["model"]["grid_size"])
    model.landmarks(cfg["model"]["landmark_set"])
    return model


def build_localiser(cfg, model) -> Localiser:
    lc = cfg["localiser"]
    return Localiser.for_model(model, cfg["data"]["input_size"], backbone=lc["backbone"],
                               weights=lc["weights"] or None, fill=lc["fill"],
                               init_std=lc["init_std"],
                               # checkpoints written before these keys: today's defaults
                               head_init=lc.get("head_init", "normal"),
                               dropout=lc.get("dropout", 0.5),
                               # checkpoints written before the key existed used "avg"
                               pool=lc.get("pool", "avg"),
                               compact_blocks=lc.get("compact_blocks", 0),
                               # ... and before these, no input normalisation (the identity)
                               **Localiser.normalisation_kwargs(lc))


def _records(path, cfg):
    kind, recs = open_records(path, cfg["data"]["kind"], cfg["data"]["image_root"] or None,
                              cfg["model"]["landmark_set"], jaw=cfg["model"].get("jaw", "contour"))
    return recs


def split_seed(cfg) -> int:
    """The seed of the validation split: ``data.split_seed``, or ``run.seed`` when it is -1."""
    seed = cfg["data"].get("split_seed", -1)
    return cfg["run"]["seed"] if seed < 0 else seed


def make_datasets(cfg, data, val=None, n_params: int = 16):
    """(train, val) FaceDatasets: ``data/train`` + ``data/val`` when both exist, else ``data``
    split by ``data.val_fraction`` of its photos (:func:`split_by_image`, seeded by
    ``data.split_seed``, or ``run.seed`` when it is -1; all faces of a photo on one side), or
    ``val`` when given.

    ``data`` may be a list of datasets (e.g. 300-W and its profiled faces, ``mmstn profile``):
    their records are joined (the first's photos first, so the split of the first is the one it
    has alone) and split together by photo; a face made from another (``extra["source"]``)
    goes with its source photo, and only to training: validation keeps the real photos.
    ``data.real_repeat`` = k lists each real training face k times (a profiled face once)."""
    dc = cfg["data"]
    paths = [os.fspath(data)] if isinstance(data, (str, os.PathLike)) else [os.fspath(d) for d in data]
    if val is None and len(paths) == 1 and os.path.isdir(os.path.join(paths[0], "train")) \
            and os.path.exists(os.path.join(paths[0], "val")):
        paths, val = [os.path.join(paths[0], "train")], os.path.join(paths[0], "val")
    train_recs = [r for p in paths for r in _records(p, cfg)]
    data = paths[0]
    if val is not None:
        val_recs = _records(val, cfg)
    else:  # by photo: faces of one photo stay on one side
        train_recs, val_recs = split_by_image(train_recs, dc["val_fraction"], split_seed(cfg))
        val_recs = [r for r in val_recs if "source" not in r.extra]
    # data.real_repeat: each real photo's face k times per epoch, a profiled face once (so
    # that the few real faces are not drowned by their many profiled views)
    train_recs = [r for r in train_recs
                  for _ in range(1 if "source" in r.extra else dc.get("real_repeat", 1))]
    if not train_recs:
        raise DatasetError(f"{data}: no training images")
    kw = dict(size=dc["input_size"], crop=dc["crop"], margin=dc["margin"], n_params=n_params,
              cache=dc["cache"], strict=dc["strict"])
    augment = AugmentSettings.from_config(cfg["augment"])  # the training set only
    return FaceDataset(train_recs, augment=augment, **kw), \
        (FaceDataset(val_recs, **kw) if val_recs else None)


def make_optimizer(cfg, localiser):
    """The optimiser of ``[optim]`` over :meth:`Localiser.parameter_groups`: the head's weight
    and bias at ``head_lr_mult`` / ``head_bias_lr_mult`` times ``lr``, weight decay
    ``weight_decay`` everywhere except on the head's bias (0, as the original)."""
    oc = cfg["optim"]
    groups = localiser.parameter_groups(oc["lr"], oc["head_lr_mult"], oc["head_bias_lr_mult"],
                                        head_bias_weight_decay=0.0)
    if oc["name"] == "sgd":
        return torch.optim.SGD(groups, lr=oc["lr"], momentum=oc["momentum"],
                               weight_decay=oc["weight_decay"])
    if oc["name"] == "adamw":
        return torch.optim.AdamW(groups, lr=oc["lr"], weight_decay=oc["weight_decay"])
    return torch.optim.Adam(groups, lr=oc["lr"], weight_decay=oc["weight_decay"])


def make_scheduler(cfg, optimizer, horizon: int):
    oc = cfg["optim"]
    warm = oc["warmup_steps"]

    def factor(step):
        w = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        if oc["schedule"] == "cosine":
            return w * 0.5 * (1 + math.cos(math.pi * min(step, horizon) / max(horizon, 1)))
        if oc["schedule"] == "step":  # / 10 at 60 % and 85 % of the run
            return w * (0.1 ** (int(step >= 0.6 * horizon) + int(step >= 0.85 * horizon)))
        return w

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
