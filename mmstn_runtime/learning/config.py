"""Training configuration: every key a TOML config may set, its default and its checks.

``load_config(path)`` reads a TOML file and merges it with :data:`DEFAULT_CONFIG`; an unknown
section or key, a value of the wrong type or outside its choices is a :class:`ConfigError`
with a one-line message naming the file and the key.
"""
from __future__ import annotations

import copy
import os
from typing import Dict

from mmstn_runtime.core.losses import LANDMARK_FORMS, NORMALISATIONS, SIAMESE_SIGNS
from mmstn_runtime.core.model import JAW_CONVENTIONS
from mmstn_runtime.learning.localiser import (BACKBONES, CHANNEL_ORDERS, COMPACT_POOLS, HEAD_INITS,
                                              INPUT_RANGES)

__all__ = ["ConfigError", "DEFAULT_CONFIG", "merge_config", "load_config", "parse_override"]

#: every key a config may set, with its default (the paper's recipe where it has one)
DEFAULT_CONFIG: Dict[str, dict] = {
    "model": {"path": "build/model.h5", "source": "", "landmark_set": "ibug68", "grid_size": 0,
              "visibility": "normals", "jaw": "contour"},
    "data": {"kind": "auto", "input_size": 224, "crop": "auto", "margin": 1.3,
             "val_fraction": 0.1, "cache": False, "num_workers": 0, "strict": False,
             "image_root": "", "real_repeat": 1,
             # the seed of the photos held out by val_fraction (-1: run.seed), so that runs of
             # several seeds can share one validation split (and be compared or averaged on it)
             "split_seed": -1},
    "augment": {"enabled": False, "scale": 0.1, "rotate_deg": 15.0, "translate": 0.05,
                "brightness": 0.3, "contrast": 0.3, "saturation": 0.3, "grayscale": 0.05,
                "occlusion": 0.3, "occlusion_size": 0.4},
    "localiser": {"backbone": "compact", "weights": "", "init_from": "", "fill": 0.6, "init_std": 1e-3,
                  "pool": "spatial",
                  # residual blocks per stage of the compact backbone (0: none; a plain
                  # checkpoint grows into them through init_from, localiser.compact_backbone)
                  "compact_blocks": 0,
                  # switches to the original's localiser (docs/training.md, "Localiser"): the
                  # vgg16 backbone's Dropout between fc6 and fc7 (0: none, as the original's
                  # x36), and the head's initial weights ("original": xavier x 0.001)
                  "dropout": 0.5, "head_init": "normal",
                  # what the backbone's weights expect (identity: the images as the STN samples
                  # them, RGB in [0, 1]); mean / std in input_range units, backbone channel order
                  "channel_order": "rgb", "input_range": 1.0, "input_mean": [0.0, 0.0, 0.0],
                  "input_std": [1.0, 1.0, 1.0]},
    "loss": {"normalisation": "original", "landmark": 0.8998, "prior": 0.1, "siamese": 1e-4,
             "symmetry": 1e-4,
             # the landmark term per point: "squared" |p - y|^2 px^2 (the paper's), or "wing"
             # (Feng et al., CVPR 2018) of the distance, w ln(1 + d / eps) below w, px of the input
             "landmark_form": "squared", "wing_width": 10.0, "wing_curvature": 2.0,
             "equivariant_siamese": False,
             # "original": the flipped image's gradient has the image's sign, as the original's
             # repelem (layer/vl_nnsiamese.m; docs/runtime.md)
             "siamese_sign": "true"},
    "optim": {"name": "adam", "lr": 1e-4, "momentum": 0.9, "weight_decay": 0.0,
              "head_lr_mult": 4.0, "head_bias_lr_mult": 8.0, "batch_size": 32, "epochs": 30,
              "max_steps": 0, "schedule": "cosine", "warmup_steps": 0, "grad_clip": 0.0},
    "log": {"every": 10, "checkpoint_every": 500, "val_every_epochs": 1, "val_max_images": 0,
            "val_at_start": True, "tensorboard": True, "progress": True},
    "run": {"seed": 0, "deterministic": False, "threads": 0, "device": "auto", "max_minutes": 0.0},
}

_CHOICES = {
    ("model", "visibility"): ("normals", "zbuffer", "none"),
    # the jaw convention of the labels (core/model.py JAW_CONVENTIONS): the visible silhouette
    # (300-W) or fixed 3D points (AFLW2000-3D, 300W-LP's pt3d)
    ("model", "jaw"): JAW_CONVENTIONS,
    # "": any; else the model file's source attribute (mmstn-assets --source, or "matlab" for a
    # model imported from the original code's model.mat by mmstn-assets import-matlab)
    ("model", "source"): ("", "sfm", "generic", "bfm2009", "bfm2017", "matlab"),
    ("loss", "normalisation"): NORMALISATIONS,
    ("loss", "siamese_sign"): SIAMESE_SIGNS,
    ("loss", "landmark_form"): LANDMARK_FORMS,
    ("localiser", "head_init"): HEAD_INITS,
    ("data", "kind"): ("auto", "ibug", "aflw", "unlabelled", "synthetic"),
    ("data", "crop"): ("auto", "rect", "landmarks", "none"),
    ("localiser", "backbone"): BACKBONES,
    ("localiser", "pool"): COMPACT_POOLS,
    ("localiser", "channel_order"): CHANNEL_ORDERS,
    ("localiser", "input_range"): INPUT_RANGES,
    ("optim", "name"): ("adam", "sgd", "adamw"),
    ("optim", "schedule"): ("cosine", "constant", "step"),
    ("run", "device"): ("auto", "cpu", "cuda"),
}


#: smallest allowed value of numeric keys (inclusive), and keys that must be strictly positive
_MINIMUM = {
    ("model", "grid_size"): 0, ("data", "input_size"): 16, ("data", "num_workers"): 0,
    ("data", "val_fraction"): 0.0, ("data", "real_repeat"): 1, ("data", "split_seed"): -1, ("localiser", "init_std"): 0.0,
    ("localiser", "dropout"): 0.0,
    ("loss", "landmark"): 0.0, ("loss", "prior"): 0.0, ("loss", "siamese"): 0.0,
    ("loss", "symmetry"): 0.0, ("optim", "momentum"): 0.0, ("optim", "weight_decay"): 0.0,
    ("optim", "batch_size"): 1, ("optim", "epochs"): 1, ("optim", "max_steps"): 0,
    ("optim", "warmup_steps"): 0, ("optim", "grad_clip"): 0.0, ("log", "every"): 1,
    ("log", "checkpoint_every"): 0, ("log", "val_every_epochs"): 0,
    ("log", "val_max_images"): 0, ("run", "threads"): 0, ("localiser", "compact_blocks"): 0,
}
_POSITIVE = {("data", "margin"), ("localiser", "fill"), ("optim", "lr"), ("optim", "head_lr_mult"),
             ("optim", "head_bias_lr_mult"), ("loss", "wing_width"), ("loss", "wing_curvature")}
_BELOW_ONE = {("data", "val_fraction"), ("optim", "momentum"), ("localiser", "dropout")}
#: largest allowed value (inclusive): past these a run allocates without bound (a 100000 px grid
#: or input asked for 240 GB), starts thousands of threads, or overflows at step 1 (lr 1e300)
_MAXIMUM = {
    ("model", "grid_size"): 1024, ("data", "input_size"): 1024, ("data", "num_workers"): 64,
    ("data", "real_repeat"): 1000, ("run", "threads"): 256, ("optim", "batch_size"): 4096,
    ("optim", "lr"): 10.0, ("optim", "head_lr_mult"): 1e4, ("optim", "head_bias_lr_mult"): 1e4,
    ("loss", "landmark"): 1e12, ("loss", "prior"): 1e12, ("loss", "siamese"): 1e12,
    ("loss", "symmetry"): 1e12, ("localiser", "init_std"): 10.0, ("data", "margin"): 100.0,
    ("localiser", "fill"): 100.0, ("localiser", "compact_blocks"): 8,
    ("loss", "wing_width"): 1e4, ("loss", "wing_curvature"): 1e4,
}


class ConfigError(ValueError):
    """A config file with an unknown key or a value of the wrong kind (one-line message)."""


def merge_config(user: dict, source: str = "<config>") -> dict:
    """Defaults updated by ``user``; unknown sections/keys and wrong types raise ConfigError."""
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    for section, values in user.items():
        if section not in cfg:
            raise ConfigError(f"{source}: unknown section [{section}] "
                              f"(known: {', '.join(cfg)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table, got {values!r}")
        for key, value in values.items():
            if key not in cfg[section]:
                raise ConfigError(f"{source}: unknown key '{section}.{key}' (known keys in "
                                  f"[{section}]: {', '.join(cfg[section])})")
            default = cfg[section][key]
            name = f"{section}.{key}"
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif isinstance(default, float):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                value = float(value) if ok else value
            elif isinstance(default, list):  # a list of numbers of the default's length
                ok = isinstance(value, list) and len(value) == len(default) and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
                if not ok:
                    raise ConfigError(f"{source}: {name} must be a list of {len(default)} "
                                      f"numbers, got {value!r}")
                value = [float(v) for v in value]
            else:
                ok = isinstance(value, str)
            if not ok:
                raise ConfigError(f"{source}: {name} must be {type(default).__name__}, "
                                  f"got {value!r}")
            choices = _CHOICES.get((section, key))
            if choices is not None and value not in choices:
                raise ConfigError(f"{source}: {name} must be one of {', '.join(map(str, choices))}, "
                                  f"got {value!r}")
            _check_range(section, key, value, source)
            cfg[section][key] = value
    return cfg


def _check_range(section: str, key: str, value, source: str) -> None:
    import math

    name = f"{section}.{key}"
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{source}: {name} must be finite, got {value!r}")
    low = _MINIMUM.get((section, key))
    if low is not None and value < low:
        raise ConfigError(f"{source}: {name} must be >= {low}, got {value!r}")
    if (section, key) in _POSITIVE and not value > 0:
        raise ConfigError(f"{source}: {name} must be > 0, got {value!r}")
    if (section, key) in _BELOW_ONE and not value < 1:
        raise ConfigError(f"{source}: {name} must be < 1, got {value!r}")
    high = _MAXIMUM.get((section, key))
    if high is not None and value > high:
        raise ConfigError(f"{source}: {name} must be <= {high:g}, got {value!r}")


def parse_override(text: str) -> tuple:
    """``"section.key=value"`` (``mmstn train --set``) -> ``(section, key, value)``; the value
    is read as a TOML value (``3e-3``, ``true``, ``"a"``, ``[1, 2]``), else taken as a bare
    string (``build/model.h5``). Checked like the config file (:func:`merge_config`).

    Raises:
        ConfigError: not ``section.key=value``, an unknown key, or a wrong type or range.
    """
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import tomli as tomllib
    name, sep, raw = text.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not section or not key:
        raise ConfigError(f"--set {text}: expected section.key=value (e.g. optim.lr=1e-3)")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    merge_config({section: {key: value}}, f"--set {text}")  # the same checks, named by --set
    return section, key, value


def load_config(path, overrides=()) -> dict:
    """Read a TOML config and merge it with :data:`DEFAULT_CONFIG` (see :func:`merge_config`),
    then ``overrides`` (``"section.key=value"``, :func:`parse_override`) over the file's values.
    Relative paths in it (``model.path``, ``localiser.weights``) are tried from the current
    folder, then from the config's folder."""
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import tomli as tomllib
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            user = tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    for text in overrides:
        section, key, value = parse_override(text)
        user.setdefault(section, {})[key] = value
    cfg = merge_config(user, path)
    base = os.path.dirname(os.path.abspath(path))
    for section, key in (("model", "path"), ("localiser", "weights"), ("localiser", "init_from")):
        p = cfg[section][key]
        if p and not os.path.isabs(p) and not os.path.exists(p) \
                and os.path.exists(os.path.join(base, p)):
            cfg[section][key] = os.path.join(base, p)
    return cfg
