"""Training the localiser of the 3DMM-STN (the paper's recipe), on one process or with torchrun.

``main(config, data, out_dir, ...)`` as in torchvision's references/classification/train.py:
``train_one_epoch`` and :func:`mmstn_runtime.evaluate.evaluate` are plain functions; torchrun
is detected from ``RANK`` / ``WORLD_SIZE`` (gloo on CPU, NCCL on CUDA); rank 0 alone writes the
checkpoint (a dict of state dicts + step + config + RNG and sampler state, saved to a temporary
file and moved into place with ``os.replace``), ``metrics.csv``, the curve PNG and the
TensorBoard log (when ``tensorboard`` is installed).

Loss (per step, over the global batch of B images followed by their B flips):
``w_l landmark + w_p prior + w_si siamese + w_sy symmetry`` with the functions of
:mod:`mmstn_runtime.losses` (the original's normalisation). Under DDP each rank's loss is
rescaled so that the averaged gradient equals the gradient of the one-process loss over the
global batch: sums (landmark, prior) are multiplied by W, normalised losses (symmetry,
Siamese) use the all-reduced mask count of the global batch.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import functools
import io
import logging
import math
import os
import random
import time
from typing import Dict, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from .data import FaceDataset, ResumableSampler, collate_with_flips, open_records
from .data.readers import DatasetError
from .data.resample import resample_model
from .localiser import BACKBONES, COMPACT_POOLS, Localiser
from .losses import landmark_loss, prior_loss, siamese_loss, symmetry_loss
from .model import GeometryImageModel
from .stn import MorphableSTN

__all__ = ["ConfigError", "DEFAULT_CONFIG", "load_config", "merge_config", "main",
           "train_one_epoch", "build_localiser", "load_for_inference", "save_checkpoint",
           "METRIC_COLUMNS", "write_curves"]

log = logging.getLogger("mmstn.train")

#: every key a config may set, with its default (the paper's recipe where it has one)
DEFAULT_CONFIG: Dict[str, dict] = {
    "model": {"path": "build/model.h5", "landmark_set": "ibug68", "grid_size": 0,
              "visibility": "normals"},
    "data": {"kind": "auto", "input_size": 224, "crop": "auto", "margin": 1.3,
             "val_fraction": 0.1, "cache": False, "num_workers": 0, "strict": False,
             "image_root": ""},
    "localiser": {"backbone": "compact", "weights": "", "fill": 0.6, "init_std": 1e-3,
                  "pool": "spatial"},
    "loss": {"landmark": 0.8998, "prior": 0.1, "siamese": 1e-4, "symmetry": 1e-4,
             "equivariant_siamese": False},
    "optim": {"name": "adam", "lr": 1e-4, "momentum": 0.9, "weight_decay": 0.0,
              "head_lr_mult": 4.0, "head_bias_lr_mult": 8.0, "batch_size": 32, "epochs": 30,
              "max_steps": 0, "schedule": "cosine", "warmup_steps": 0, "grad_clip": 0.0},
    "log": {"every": 10, "checkpoint_every": 500, "val_every_epochs": 1, "val_max_images": 0,
            "val_at_start": True, "tensorboard": True, "progress": True},
    "run": {"seed": 0, "deterministic": False, "threads": 0, "device": "auto"},
}

_CHOICES = {
    ("model", "visibility"): ("normals", "zbuffer", "none"),
    ("data", "kind"): ("auto", "ibug", "aflw", "unlabelled", "synthetic"),
    ("data", "crop"): ("auto", "rect", "landmarks", "none"),
    ("localiser", "backbone"): BACKBONES,
    ("localiser", "pool"): COMPACT_POOLS,
    ("optim", "name"): ("adam", "sgd", "adamw"),
    ("optim", "schedule"): ("cosine", "constant", "step"),
    ("run", "device"): ("auto", "cpu", "cuda"),
}

METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "landmark", "prior", "siamese", "symmetry",
                  "images_per_s", "skipped", "val_landmark_px", "val_nme", "val_yaw_deg",
                  "val_pitch_deg", "val_roll_deg", "val_alpha", "val_texture"]


class ConfigError(ValueError):
    """A config file with an unknown key or a value of the wrong kind (one-line message)."""


# ----------------------------------------------------------------------------- config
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
            else:
                ok = isinstance(value, str)
            if not ok:
                raise ConfigError(f"{source}: {name} must be {type(default).__name__}, "
                                  f"got {value!r}")
            choices = _CHOICES.get((section, key))
            if choices is not None and value not in choices:
                raise ConfigError(f"{source}: {name} must be one of {', '.join(choices)}, "
                                  f"got {value!r}")
            cfg[section][key] = value
    return cfg


def load_config(path) -> dict:
    """Read a TOML config and merge it with :data:`DEFAULT_CONFIG` (see :func:`merge_config`).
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
    cfg = merge_config(user, path)
    base = os.path.dirname(os.path.abspath(path))
    for section, key in (("model", "path"), ("localiser", "weights")):
        p = cfg[section][key]
        if p and not os.path.isabs(p) and not os.path.exists(p) \
                and os.path.exists(os.path.join(base, p)):
            cfg[section][key] = os.path.join(base, p)
    return cfg


# ----------------------------------------------------------------------------- building blocks
def _dist_info():
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), \
            int(os.environ.get("LOCAL_RANK", 0))
    return 0, 1, 0


def _device(cfg, local_rank: int) -> torch.device:
    want = cfg["run"]["device"]
    if want == "cuda" or (want == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def load_model(cfg, device=None) -> GeometryImageModel:
    """The model of ``cfg`` on the training grid (``model.grid_size``, 0 = the file's)."""
    model = GeometryImageModel.from_file(cfg["model"]["path"], device=device)
    if cfg["model"]["grid_size"]:
        model = resample_model(model, cfg["model"]["grid_size"])
    model.landmarks(cfg["model"]["landmark_set"])
    return model


def build_localiser(cfg, model) -> Localiser:
    lc = cfg["localiser"]
    return Localiser.for_model(model, cfg["data"]["input_size"], backbone=lc["backbone"],
                               weights=lc["weights"] or None, fill=lc["fill"],
                               init_std=lc["init_std"],
                               # checkpoints written before the key existed used "avg"
                               pool=lc.get("pool", "avg"))


def _records(path, cfg):
    kind, recs = open_records(path, cfg["data"]["kind"], cfg["data"]["image_root"] or None,
                              cfg["model"]["landmark_set"])
    return recs


def make_datasets(cfg, data, val=None, n_params: int = 16):
    """(train, val) FaceDatasets: ``data/train`` + ``data/val`` when both exist, else ``data``
    split by ``data.val_fraction`` (a seeded permutation), or ``val`` when given."""
    dc = cfg["data"]
    if val is None and os.path.isdir(os.path.join(data, "train")) \
            and os.path.exists(os.path.join(data, "val")):
        data, val = os.path.join(data, "train"), os.path.join(data, "val")
    train_recs = _records(data, cfg)
    if val is not None:
        val_recs = _records(val, cfg)
    else:
        perm = np.random.default_rng(cfg["run"]["seed"]).permutation(len(train_recs))
        n_val = int(round(dc["val_fraction"] * len(train_recs)))
        val_recs = [train_recs[i] for i in sorted(perm[:n_val])]
        train_recs = [train_recs[i] for i in sorted(perm[n_val:])]
    if not train_recs:
        raise DatasetError(f"{data}: no training images")
    kw = dict(size=dc["input_size"], crop=dc["crop"], margin=dc["margin"], n_params=n_params,
              cache=dc["cache"], strict=dc["strict"])
    return FaceDataset(train_recs, **kw), (FaceDataset(val_recs, **kw) if val_recs else None)


def make_optimizer(cfg, localiser):
    oc = cfg["optim"]
    groups = localiser.parameter_groups(oc["lr"], oc["head_lr_mult"], oc["head_bias_lr_mult"])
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


class AllReduceBatchNorm2d(torch.nn.BatchNorm2d):
    """BatchNorm over the global batch of all processes, for any backend (gloo on CPU).

    ``nn.SyncBatchNorm`` needs CUDA; this one all-reduces the per-channel sums, sums of
    squares and counts with the differentiable ``torch.distributed.nn.functional.all_reduce``,
    so forward and backward equal those of one process holding the whole batch (up to
    rounding). Same parameters and buffers as ``BatchNorm2d``: its state dict loads into a
    plain localiser.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not (dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce as diff_all_reduce

        C = x.shape[1]
        n_local = torch.tensor([x.numel() / C], dtype=x.dtype, device=x.device)
        stats = torch.cat([x.sum((0, 2, 3)), (x * x).sum((0, 2, 3)), n_local])
        stats = diff_all_reduce(stats)
        n = stats[-1]
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp_min(0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                mom = self.momentum if self.momentum is not None else \
                    1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - mom).add_(mom * mean.detach())
                self.running_var.mul_(1 - mom).add_(mom * var.detach() * n / (n - 1).clamp_min(1))
        y = (x - mean[None, :, None, None]) * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y


def sync_batchnorm(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """BatchNorm layers over the global batch: ``nn.SyncBatchNorm`` on CUDA, else
    :class:`AllReduceBatchNorm2d` (in place, parameters and buffers kept)."""
    if device.type == "cuda":
        return torch.nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in list(module.named_children()):
        if type(child) is torch.nn.BatchNorm2d:
            new = AllReduceBatchNorm2d(child.num_features, child.eps, child.momentum,
                                       child.affine, child.track_running_stats)
            new.load_state_dict(child.state_dict())
            new.to(child.weight.device if child.affine else device)
            setattr(module, name, new)
        else:
            sync_batchnorm(child, device)
    return module


# ----------------------------------------------------------------------------- the loss
def _all_reduce(x: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized():
        x = x.clone()
        dist.all_reduce(x)
    return x


def step_losses(stn, localiser, batch, cfg, world: int):
    """Forward one batch; returns (loss for backward, per-term global values (4,) no grad).

    The global values are what one process would compute on the global batch.
    """
    lc = cfg["loss"]
    B = batch["n"]
    images = batch["images"]
    theta = localiser(images)
    out = stn(images, theta)
    avail = stn.landmark_available.to(images.dtype)
    conf = batch["confidence"] * avail[None]
    target = torch.where(conf[..., None] > 0, batch["landmarks"], torch.zeros_like(batch["landmarks"]))
    lm = landmark_loss(out.landmarks, target, conf)
    pr = prior_loss(out.theta[:, 6:])
    C = out.texture.shape[1]
    m = out.mask
    sym = symmetry_loss(out.texture, m)
    n_sym = (m.sum() * C).clamp_min(1).detach()
    if images.shape[0] == 2 * B:
        si = siamese_loss(out.texture[:B], out.texture[B:], m[:B], m[B:], lc["equivariant_siamese"])
        n_si = ((m[:B].sum() + m[B:].sum()) * C).clamp_min(1).detach()
    else:
        si, n_si = out.texture.new_zeros(()), out.texture.new_ones(())
    counts = _all_reduce(torch.stack([n_sym, n_si]).double())
    # this rank's share of each global loss term
    share = torch.stack([lm, pr, sym * (n_sym / counts[0].to(sym.dtype)),
                         si * (n_si / counts[1].to(si.dtype))])
    weights = torch.tensor([lc["landmark"], lc["prior"], lc["symmetry"], lc["siamese"]],
                           dtype=share.dtype, device=share.device)
    loss = world * (weights * share).sum()
    terms = _all_reduce(share.detach().double())  # landmark, prior, symmetry, siamese
    return loss, terms, weights.double()


def train_one_epoch(stn, localiser, optimizer, scheduler, loader, cfg, state, hooks) -> bool:
    """Run the rest of the current epoch (or until the step limit); returns True when the
    epoch ran to its end. ``state`` holds step, epoch, batch_in_epoch and the running sums;
    ``hooks`` has ``log(state)``, ``checkpoint(state)`` called on rank 0 decisions."""
    localiser.train()
    world = state["world"]
    clip = cfg["optim"]["grad_clip"]
    delay = float(os.environ.get("MMSTN_TEST_STEP_DELAY", "0") or 0)  # test hook: slow steps
    for batch in loader:
        if state["step"] >= state["max_steps"]:
            return False
        t0 = time.perf_counter()
        state["skipped"] += batch["n_skipped"]
        for p in batch.get("skipped", []):
            log.warning("skipped unreadable image %s", p)
        if batch["n"] == 0:
            state["batch_in_epoch"] += 1
            continue
        batch = {k: (v.to(state["device"]) if isinstance(v, torch.Tensor) else v)
                 for k, v in batch.items()}
        loss, terms, weights = step_losses(stn, localiser, batch, cfg, world)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if clip > 0:
            torch.nn.utils.clip_grad_norm_(localiser.parameters(), clip)
        optimizer.step()
        scheduler.step()
        state["step"] += 1
        state["batch_in_epoch"] += 1
        n_images = _all_reduce(torch.tensor([float(batch["images"].shape[0])]))[0].item()
        state["sums"] += np.concatenate([[(weights * terms).sum().item()], terms.cpu().numpy()])
        state["n_sum"] += 1
        state["images"] += n_images
        state["seconds"] += time.perf_counter() - t0
        if delay:
            time.sleep(delay)
        hooks["after_step"](state)
    return True


# ----------------------------------------------------------------------------- checkpoints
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


def _rng_state():
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def _set_rng_state(s):
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


# ----------------------------------------------------------------------------- logging
def _truncate_metrics(path, step: int) -> None:
    """Drop rows after ``step`` (written by a run that was killed after its last checkpoint)."""
    if not os.path.isfile(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = [r for r in rows if int(r["step"]) <= step]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, METRIC_COLUMNS)
        w.writeheader()
        w.writerows(rows)


def _append_metrics(path, row: dict) -> None:
    new = not os.path.isfile(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, METRIC_COLUMNS)
        if new:
            w.writeheader()
        w.writerow({k: ("" if row.get(k) is None else row[k]) for k in METRIC_COLUMNS})


def write_curves(metrics_csv, png_path) -> None:
    """Loss terms (weighted, log scale) and validation figures against the step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return

    def col(name):
        xs, ys = [], []
        for r in rows:
            if r.get(name) not in (None, ""):
                xs.append(int(r["step"]))
                ys.append(float(r[name]))
        return xs, ys

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name in ("loss", "landmark", "prior", "symmetry", "siamese"):
        x, y = col(name)
        if x and any(v > 0 for v in y):
            axes[0].semilogy(x, y, label=name)
    axes[0].set_title("training loss terms (unweighted; loss = weighted sum)")
    axes[0].set_xlabel("step")
    axes[0].legend(fontsize=8)
    for name, ax in (("val_landmark_px", axes[1]), ("val_yaw_deg", axes[2]),
                     ("val_pitch_deg", axes[2]), ("val_roll_deg", axes[2])):
        x, y = col(name)
        if x:
            ax.plot(x, y, "o-", ms=3, label=name)
    x, y = col("val_nme")
    if x:
        ax2 = axes[1].twinx()
        ax2.plot(x, [100 * v for v in y], "s--", ms=3, color="tab:red", label="val NME %")
        ax2.set_ylabel("NME (%)")
        ax2.legend(loc="upper center", fontsize=8)
    axes[1].set_title("validation landmark error (px)")
    axes[2].set_title("validation pose error (deg, mean abs)")
    for ax in axes[1:]:
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path + ".tmp.png", dpi=90)
    plt.close(fig)
    os.replace(png_path + ".tmp.png", png_path)


# ----------------------------------------------------------------------------- main
def main(cfg: dict, data, out_dir, max_steps: Optional[int] = None, resume: bool = False,
         val=None, progress: Optional[bool] = None) -> dict:
    """Train; returns the last validation figures (rank 0) and the run summary."""
    from .evaluate import evaluate

    rank, world, local_rank = _dist_info()
    distributed = world > 1
    device = _device(cfg, local_rank)
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    rc = cfg["run"]
    if rc["threads"]:
        torch.set_num_threads(rc["threads"])
    if rc["deterministic"]:
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    seed = rc["seed"]
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    out_dir = os.fspath(out_dir)
    if rank == 0:
        os.makedirs(out_dir, exist_ok=True)
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    metrics_path = os.path.join(out_dir, "metrics.csv")

    model = load_model(cfg, device)
    train_ds, val_ds = make_datasets(cfg, os.fspath(data), val, model.n_params)
    if train_ds.scheme is not None and len(model.landmarks(cfg["model"]["landmark_set"])[0]) \
            != train_ds.n_landmarks:
        raise DatasetError(f"{data}: landmarks are {train_ds.scheme} ({train_ds.n_landmarks} "
                           f"points) but model.landmark_set is {cfg['model']['landmark_set']!r}")
    localiser = build_localiser(cfg, model).to(device)
    stn = MorphableSTN(model, None, cfg["model"]["landmark_set"], cfg["model"]["visibility"])
    train_loc = localiser
    if distributed:
        sync_batchnorm(localiser, device)
        train_loc = torch.nn.parallel.DistributedDataParallel(
            localiser, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = make_optimizer(cfg, localiser)
    B = cfg["optim"]["batch_size"]
    if B % world:
        raise ConfigError(f"optim.batch_size {B} must be divisible by the {world} processes")
    local_B = B // world
    sampler = ResumableSampler(train_ds, world, rank, shuffle=True, seed=seed, drop_last=True)
    steps_per_epoch = len(sampler.base) // local_B
    if steps_per_epoch < 1:
        raise DatasetError(f"{data}: {len(train_ds)} training images are fewer than one batch "
                           f"of {B}")
    horizon = cfg["optim"]["epochs"] * steps_per_epoch
    if cfg["optim"]["max_steps"]:
        horizon = min(horizon, cfg["optim"]["max_steps"])
    if max_steps:
        horizon = min(horizon, max_steps)
    state = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "world": world, "device": device,
             "max_steps": horizon, "sums": np.zeros(5), "n_sum": 0, "images": 0.0,
             "seconds": 0.0, "skipped": 0, "last_val": {}}
    if resume and not os.path.isfile(ckpt_path):
        raise ValueError(f"{ckpt_path}: --resume given but there is no checkpoint to continue from")
    resumed = resume
    sched_horizon = horizon
    if resumed:
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck.get("world_size", 1) != world:
            log.warning("checkpoint was written with %s process(es), resuming with %d: the "
                        "data order after the resume point differs", ck.get("world_size"), world)
        localiser.load_state_dict(ck["localiser"])
        optimizer.load_state_dict(ck["optimizer"])
        for k in ("step", "epoch", "batch_in_epoch", "skipped"):
            state[k] = ck[k]
        state["last_val"] = ck.get("last_val", {})
        sched_horizon = ck["horizon"]
        state["max_steps"] = max(max_steps, ck["step"]) if max_steps else sched_horizon
        scheduler = make_scheduler(cfg, optimizer, sched_horizon)
        scheduler.load_state_dict(ck["scheduler"])
        rng = ck["rng"]
        _set_rng_state(rng[rank] if isinstance(rng, list) and rank < len(rng)
                       else rng[0] if isinstance(rng, list) else rng)
        if rank == 0:
            _truncate_metrics(metrics_path, state["step"])
            log.info("resumed from %s at step %d (epoch %d, batch %d)", ckpt_path,
                     state["step"], state["epoch"], state["batch_in_epoch"])
    else:
        scheduler = make_scheduler(cfg, optimizer, horizon)
        if rank == 0 and os.path.exists(metrics_path):
            os.remove(metrics_path)

    loader = DataLoader(train_ds, batch_size=local_B, sampler=sampler,
                        num_workers=cfg["data"]["num_workers"], drop_last=True,
                        collate_fn=functools.partial(collate_with_flips, scheme=train_ds.scheme))
    val_loader = None
    if val_ds is not None and len(val_ds):
        vds = val_ds
        if cfg["log"]["val_max_images"] and len(vds) > cfg["log"]["val_max_images"]:
            vds = torch.utils.data.Subset(vds, range(cfg["log"]["val_max_images"]))
        val_loader = DataLoader(vds, batch_size=max(local_B, 16), shuffle=False,
                                num_workers=cfg["data"]["num_workers"],
                                collate_fn=functools.partial(collate_with_flips, scheme=val_ds.scheme,
                                                               flips=False))
    tb = None
    if rank == 0 and cfg["log"]["tensorboard"]:
        try:
            from torch.utils.tensorboard import SummaryWriter
            tb = SummaryWriter(os.path.join(out_dir, "tensorboard"))
        except Exception:  # tensorboard is optional
            tb = None
    show = cfg["log"]["progress"] if progress is None else progress
    bar = None
    if rank == 0 and show:
        from tqdm import tqdm
        bar = tqdm(total=state["max_steps"], initial=state["step"], desc="train", unit="step",
                   dynamic_ncols=True)

    def checkpoint():
        rng = _rng_state()
        if distributed:
            gathered = [None] * world
            dist.all_gather_object(gathered, rng)
            rng = gathered
        if rank == 0:
            save_checkpoint(ckpt_path, {
                "localiser": localiser.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "step": state["step"],
                "epoch": state["epoch"], "batch_in_epoch": state["batch_in_epoch"],
                "sampler": {"epoch": state["epoch"], "skip": state["batch_in_epoch"] * local_B,
                            "seed": seed, "world_size": world},
                "horizon": sched_horizon, "skipped": state["skipped"], "config": cfg,
                "rng": rng, "last_val": state["last_val"], "world_size": world,
                "n_params": model.n_params, "input_size": cfg["data"]["input_size"]})

    def write_row(val_figures=None):
        if rank != 0:
            return
        n = max(state["n_sum"], 1)
        avg = state["sums"] / n
        row = {"step": state["step"], "epoch": state["epoch"],
               "lr": optimizer.param_groups[0]["lr"],
               "images_per_s": state["images"] / max(state["seconds"], 1e-9),
               "skipped": state["skipped"]}
        if state["n_sum"]:
            row.update(loss=avg[0], landmark=avg[1], prior=avg[2], symmetry=avg[3], siamese=avg[4])
        for k, v in (val_figures or {}).items():
            row["val_" + k] = v
        _append_metrics(metrics_path, row)
        if tb is not None:
            for k, v in row.items():
                if k not in ("step",) and v not in (None, "") and not (isinstance(v, float) and math.isnan(v)):
                    tb.add_scalar(k, v, state["step"])
        state["sums"][:] = 0
        state["n_sum"] = 0
        state["images"] = 0.0
        state["seconds"] = 0.0

    def validate():
        figs = {}
        if rank == 0 and val_loader is not None:
            figs = evaluate(stn, localiser, val_loader, device)["summary"]
            state["last_val"] = figs
        if distributed:
            dist.barrier()
        return figs

    def after_step(st):
        if bar is not None:
            bar.update(1)
            if st["n_sum"]:
                bar.set_postfix(loss=f"{st['sums'][0] / st['n_sum']:.4g}")
        epoch_end = st["batch_in_epoch"] >= steps_per_epoch
        val_next = epoch_end and cfg["log"]["val_every_epochs"] \
            and (st["epoch"] + 1) % cfg["log"]["val_every_epochs"] == 0
        if st["step"] % cfg["log"]["every"] == 0 and st["step"] < st["max_steps"] and not val_next:
            write_row()  # (a validation row follows at the end of an epoch: one row per step)
        if cfg["log"]["checkpoint_every"] and st["step"] % cfg["log"]["checkpoint_every"] == 0:
            checkpoint()

    t_start = time.perf_counter()
    if not resumed and cfg["log"]["val_at_start"] and val_loader is not None:
        write_row(validate())  # the untrained localiser, for reference
    while state["step"] < state["max_steps"]:
        skip = state["batch_in_epoch"] * local_B
        sampler.set_epoch(state["epoch"], skip)
        finished = train_one_epoch(stn, train_loc, optimizer, scheduler, loader, cfg, state,
                                   {"after_step": after_step})
        if finished and state["batch_in_epoch"] >= steps_per_epoch:
            state["epoch"] += 1
            state["batch_in_epoch"] = 0
            end = state["step"] >= state["max_steps"]
            if not end and cfg["log"]["val_every_epochs"] \
                    and state["epoch"] % cfg["log"]["val_every_epochs"] == 0:
                write_row(validate())
                checkpoint()
        elif not finished:
            break
    figs = validate()
    write_row(figs)
    checkpoint()
    wall = time.perf_counter() - t_start
    if bar is not None:
        bar.close()
    if tb is not None:
        tb.close()
    if rank == 0:
        try:
            write_curves(metrics_path, os.path.join(out_dir, "curves.png"))
        except Exception as e:  # a plotting failure must not lose the run
            log.warning("could not write curves.png: %s", e)
        if state["skipped"]:
            log.warning("%d unreadable image(s) were skipped", state["skipped"])
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return {"step": state["step"], "epoch": state["epoch"], "val": figs, "wall_s": wall,
            "skipped": state["skipped"], "rank": rank, "world_size": world}


# ----------------------------------------------------------------------------- inference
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
