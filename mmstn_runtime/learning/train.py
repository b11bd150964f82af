"""Training the localiser of the 3DMM-STN (the paper's recipe), on one process or with torchrun.

``main(config, data, out_dir, ...)`` as in torchvision's references/classification/train.py:
``train_one_epoch`` and :func:`mmstn_runtime.learning.evaluate.evaluate` are plain functions. The pieces
live in their own modules: :mod:`.config` (keys and defaults), :mod:`.builders` (model,
localiser, data, optimiser), :mod:`.objective` (the loss of a step), :mod:`.distributed`
(torchrun), :mod:`.checkpoint` (atomic save, resume state, inference loading) and
:mod:`.run_log` (metrics.csv, curves). Rank 0 alone writes the checkpoint, ``metrics.csv``, the
curve PNG and the TensorBoard log (when ``tensorboard`` is installed).
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import random
import shutil
import time
from typing import NamedTuple, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from mmstn_runtime.learning.builders import build_localiser, load_model, make_datasets, make_optimizer, make_scheduler
from mmstn_runtime.learning.checkpoint import (CheckpointError, load_localiser_state, read_checkpoint,
                                               rng_state, save_checkpoint, set_rng_state)
from mmstn_runtime.learning.config import ConfigError
from mmstn_runtime.learning.data import ResumableSampler, collate_with_flips
from mmstn_runtime.learning.data.readers import DatasetError
from mmstn_runtime.learning.distributed import (all_reduce, dist_info, init_process_group, pick_device,
                                                sync_batchnorm)
from mmstn_runtime.learning.objective import balance_warning, step_losses
from mmstn_format.atomic import write_text
from mmstn_runtime.learning.report import write_report
from mmstn_runtime.learning.run_log import append_metrics, truncate_metrics, write_curves, write_texture_sheet
from mmstn_runtime.core.stn import MorphableSTN

__all__ = ["main", "train_one_epoch"]

log = logging.getLogger("mmstn.train")


def resumed_from_checkpoint(out_dir, resume: bool) -> bool:
    """True when this run continues from ``out_dir/checkpoint.pt`` (its weights win over
    ``localiser.init_from``)."""
    return bool(resume) and os.path.isfile(os.path.join(os.fspath(out_dir), "checkpoint.pt"))


def init_localiser_from(localiser, path) -> None:
    """``localiser.init_from``: start from the localiser weights of a training checkpoint or a
    shipped file (fine-tuning; the same architecture and model size, checked strictly, except
    that a compact localiser with ``compact_blocks`` grows from one without: the blocks start as
    the identity; the optimiser and schedule start afresh).

    Raises:
        CheckpointError: unreadable, not an mmstn checkpoint, or another architecture."""
    from mmstn_runtime.learning.checkpoint import CheckpointError, load_localiser_state, read_checkpoint

    ck = read_checkpoint(path)
    if not isinstance(ck.get("localiser"), dict):
        raise CheckpointError(f"{path}: not an mmstn checkpoint (no localiser weights)")
    added = load_localiser_state(localiser, ck["localiser"], path, grow=True)
    log.info("localiser initialised from %s%s", path,
             f" ({added} tensors of residual blocks it lacks start as the identity)" if added else "")


def train_one_epoch(stn, localiser, optimizer, scheduler, loader, cfg, state, hooks) -> bool:
    """Run the rest of the current epoch (or until the step limit); returns True when the
    epoch ran to its end. ``state`` holds step, epoch, batch_in_epoch and the running sums;
    ``hooks`` has ``log(state)``, ``checkpoint(state)`` called on rank 0 decisions."""
    localiser.train()
    world = state["world"]
    clip = cfg["optim"]["grad_clip"]
    for batch in loader:
        if state["step"] >= state["max_steps"] or time.perf_counter() > state["deadline"]:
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
        n_images = all_reduce(torch.tensor([float(batch["images"].shape[0])]))[0].item()
        state["sums"] += np.concatenate([[(weights * terms).sum().item()], terms.cpu().numpy()])
        state["n_sum"] += 1
        state["images"] += n_images
        state["seconds"] += time.perf_counter() - t0
        hooks["after_step"](state)
    return True


# ----------------------------------------------------------------------------- main
RUN_OUTPUTS = ("checkpoint.pt", "best.pt", "metrics.csv", "curves.png", "tensorboard", "config.json",
               "report.html")


def check_run_folder(out_dir, resume: bool, overwrite: bool) -> None:
    """Refuse to train into a run folder that already holds files unless ``resume`` (continue
    it) or ``overwrite`` (start afresh, removing its previous outputs) is given."""
    if resume and overwrite:
        raise ValueError(f"{out_dir}: give --resume or --overwrite, not both")
    if resume or overwrite or not os.path.isdir(out_dir):
        return
    present = sorted(n for n in os.listdir(out_dir) if n != LOCK_NAME)  # a lock file alone: empty
    if present:
        raise ValueError(f"{out_dir}: the run folder is not empty ({', '.join(present[:3])}"
                         f"{', ...' if len(present) > 3 else ''}); give --resume to continue "
                         f"it or --overwrite to start afresh")


def _remove_previous_outputs(out_dir) -> None:
    for name in RUN_OUTPUTS:
        path = os.path.join(out_dir, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        elif os.path.lexists(path):
            os.remove(path)


def _restore(ck: dict, ckpt_path: str, localiser, optimizer, cfg, state, max_steps, rank):
    """Apply a resume checkpoint; returns ``(scheduler, horizon)``. CheckpointError (one line)
    when a part is missing or does not fit."""
    needed = ("localiser", "optimizer", "scheduler", "step", "epoch", "batch_in_epoch",
              "skipped", "horizon", "rng")
    absent = [k for k in needed if k not in ck]
    if absent:
        raise CheckpointError(f"{ckpt_path}: not a resumable mmstn checkpoint (no "
                              f"{', '.join(absent)})")
    load_localiser_state(localiser, ck["localiser"], ckpt_path)
    horizon = int(ck["horizon"])
    # the scheduler first: creating a LambdaLR sets every group's lr to lambda(0) x base; the
    # optimizer state loaded after it brings back the lr of the checkpoint's step
    scheduler = make_scheduler(cfg, optimizer, horizon)
    try:
        optimizer.load_state_dict(ck["optimizer"])
    except (ValueError, KeyError, RuntimeError) as e:
        raise CheckpointError(f"{ckpt_path}: the optimizer state does not fit "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    for k in ("step", "epoch", "batch_in_epoch", "skipped"):
        state[k] = int(ck[k])
    state["last_val"] = ck.get("last_val", {})
    state["wall0"] = float(ck.get("wall_s", 0.0))
    state["best_val"] = float(ck.get("best_val", math.inf))
    state["max_steps"] = max(max_steps, state["step"]) if max_steps else horizon
    scheduler.load_state_dict(ck["scheduler"])
    rng = ck["rng"]
    set_rng_state(rng[rank] if isinstance(rng, list) and rank < len(rng)
                  else rng[0] if isinstance(rng, list) else rng)
    return scheduler, horizon


def _label(data) -> str:
    """A dataset path, or several joined, for a message."""
    return os.fspath(data) if isinstance(data, (str, os.PathLike)) else " + ".join(map(os.fspath, data))


LOCK_NAME = ".lock"


def lock_run_folder(out_dir):
    """An exclusive ``flock`` on ``out_dir/.lock`` (the folder created), held until the
    returned file is closed: two trainings never share a run folder. The lock dies with its
    process, so a killed run leaves no stale lock (the file stays, empty of meaning).

    Raises:
        ValueError: another process holds it (one line naming the folder and its pid)."""
    import fcntl

    os.makedirs(out_dir, exist_ok=True)
    f = open(os.path.join(out_dir, LOCK_NAME), "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise ValueError(f"{out_dir}: another training is using this run folder (pid {holder}); "
                         f"wait for it or give another --out") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


def main(cfg: dict, data, out_dir, max_steps: Optional[int] = None, resume: bool = False,
         val=None, progress: Optional[bool] = None, overwrite: bool = False) -> dict:
    """Train; returns the last validation figures (rank 0) and the run summary.

    ``out_dir`` must be empty or absent unless ``resume`` (continue from its checkpoint) or
    ``overwrite`` (remove its checkpoint, metrics, curves and TensorBoard log first); rank 0
    holds the folder's lock (:func:`lock_run_folder`) for the whole run."""
    rank = dist_info()[0]
    check_run_folder(os.fspath(out_dir), resume, overwrite)
    lock = lock_run_folder(os.fspath(out_dir)) if rank == 0 else None
    try:
        return _train(cfg, data, out_dir, max_steps, resume, val, progress, overwrite)
    except BaseException:
        if rank == 0 and not resume and not overwrite:  # the folder was empty at the start
            _remove_failed_start(os.fspath(out_dir))
        raise
    finally:
        if lock is not None:
            lock.close()


def _remove_failed_start(out_dir) -> None:
    """After a run into an empty folder failed before its first checkpoint: remove what it
    wrote (config.json, metrics.csv, ...), which would refuse the retry and cannot be resumed.
    A run that wrote a checkpoint keeps everything (``--resume`` continues it)."""
    if not os.path.isdir(out_dir) or os.path.lexists(os.path.join(out_dir, "checkpoint.pt")):
        return
    try:
        _remove_previous_outputs(out_dir)
    except OSError as e:  # the run's own error is the one to report
        log.warning("could not remove the failed run's outputs in %s: %s", out_dir, e)


def _start_process(cfg: dict):
    """The process's rank, world size and device (the process group started under torchrun),
    threads, determinism and seeds of ``[run]``: ``(rank, world, device)``."""
    rank, world, local_rank = dist_info()
    device = pick_device(cfg, local_rank)
    if world > 1 and not dist.is_initialized():
        init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    rc = cfg["run"]
    if rc["threads"]:
        torch.set_num_threads(rc["threads"])
    if rc["deterministic"]:
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    random.seed(rc["seed"])
    np.random.seed(rc["seed"])
    torch.manual_seed(rc["seed"])
    return rank, world, device


def _horizon(cfg: dict, steps_per_epoch: int, max_steps: Optional[int]) -> int:
    """The run's last step: ``optim.epochs`` epochs, capped by ``optim.max_steps`` and the
    caller's ``max_steps`` (0 / None: no cap)."""
    horizon = cfg["optim"]["epochs"] * steps_per_epoch
    if cfg["optim"]["max_steps"]:
        horizon = min(horizon, cfg["optim"]["max_steps"])
    if max_steps:
        horizon = min(horizon, max_steps)
    return horizon


def _loaders(cfg: dict, train_ds, val_ds, sampler, local_B: int, seed: int):
    """``(train loader, validation loader or None)``.

    Each DataLoader iterator draws a base seed; from its own generator, not the global torch
    RNG, so starting an epoch's iterator mid-epoch after --resume leaves the global draws
    (the checkpointed RNG state) exactly as in an uninterrupted run."""
    loader = DataLoader(train_ds, batch_size=local_B, sampler=sampler,
                        generator=torch.Generator().manual_seed(seed),
                        num_workers=cfg["data"]["num_workers"], drop_last=True,
                        collate_fn=functools.partial(collate_with_flips, scheme=train_ds.scheme))
    if val_ds is None or not len(val_ds):
        return loader, None
    vds = val_ds
    if cfg["log"]["val_max_images"] and len(vds) > cfg["log"]["val_max_images"]:
        vds = torch.utils.data.Subset(vds, range(cfg["log"]["val_max_images"]))
    val_loader = DataLoader(vds, batch_size=max(local_B, 16), shuffle=False,
                            generator=torch.Generator().manual_seed(seed),
                            num_workers=cfg["data"]["num_workers"],
                            collate_fn=functools.partial(collate_with_flips, scheme=val_ds.scheme,
                                                         flips=False))
    return loader, val_loader


def _tensorboard(cfg: dict, out_dir: str, rank: int):
    """A SummaryWriter into ``out_dir/tensorboard`` on rank 0 when ``log.tensorboard`` (None
    when tensorboard is not installed)."""
    if rank != 0 or not cfg["log"]["tensorboard"]:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
        return SummaryWriter(os.path.join(out_dir, "tensorboard"))
    except Exception:  # tensorboard is optional
        return None


class _RunHooks:
    """What a run does between and after its steps, on the state dict of :func:`_train`:
    checkpoints (``checkpoint.pt``, and ``best.pt`` after a new best validation), metrics rows
    (``metrics.csv`` and TensorBoard), validation and the progress bar. ``t_start``: the run's
    clock starts when the hooks are made (just before the first step)."""

    def __init__(self, cfg, out_dir: str, rank: int, world: int, model, stn, localiser,
                 optimizer, scheduler, sched_horizon: int, val_loader, local_B: int,
                 steps_per_epoch: int, state: dict, progress: Optional[bool]):
        self.cfg, self.rank, self.world, self.model = cfg, rank, world, model
        self.stn, self.localiser, self.optimizer, self.val_loader = stn, localiser, optimizer, val_loader
        self.scheduler, self.sched_horizon = scheduler, sched_horizon
        self.local_B, self.steps_per_epoch, self.state = local_B, steps_per_epoch, state
        self.ckpt_path = os.path.join(out_dir, "checkpoint.pt")
        self.best_path = os.path.join(out_dir, "best.pt")
        self.metrics_path = os.path.join(out_dir, "metrics.csv")
        self.tb = _tensorboard(cfg, out_dir, rank)
        show = cfg["log"]["progress"] if progress is None else progress
        self.bar = None
        if rank == 0 and show:
            from tqdm import tqdm
            self.bar = tqdm(total=state["max_steps"], initial=state["step"], desc="train",
                            unit="step", dynamic_ncols=True)
        self.t_start, self.first_step = time.perf_counter(), state["step"]

    def wall_s(self) -> float:
        return self.state["wall0"] + time.perf_counter() - self.t_start

    def checkpoint(self) -> None:
        state, world = self.state, self.world
        rng = rng_state()
        if world > 1:
            gathered = [None] * world
            dist.all_gather_object(gathered, rng)
            rng = gathered
        if self.rank != 0:
            return
        seed = self.cfg["run"]["seed"]
        obj = {
            "localiser": self.localiser.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "step": state["step"],
            "epoch": state["epoch"], "batch_in_epoch": state["batch_in_epoch"],
            "sampler": {"epoch": state["epoch"], "skip": state["batch_in_epoch"] * self.local_B,
                        "seed": seed, "world_size": world},
            "horizon": self.sched_horizon, "skipped": state["skipped"], "config": self.cfg,
            "rng": rng, "last_val": state["last_val"], "world_size": world,
            "n_params": self.model.n_params, "input_size": self.cfg["data"]["input_size"],
            "wall_s": self.wall_s(), "best_val": state["best_val"]}
        save_checkpoint(self.ckpt_path, obj)
        if state.pop("new_best", False):  # the checkpoint with the best validation NME
            save_checkpoint(self.best_path, obj)  # the same bytes, written and fsynced alike

    def write_row(self, val_figures=None) -> None:
        if self.rank != 0:
            return
        state = self.state
        avg = state["sums"] / max(state["n_sum"], 1)
        row = {"step": state["step"], "epoch": state["epoch"], "wall_s": self.wall_s(),
               "lr": self.optimizer.param_groups[0]["lr"],
               "images_per_s": state["images"] / max(state["seconds"], 1e-9),
               "skipped": state["skipped"]}
        if state["n_sum"]:
            row.update(loss=avg[0], landmark=avg[1], prior=avg[2], symmetry=avg[3], siamese=avg[4])
        for k, v in (val_figures or {}).items():
            row["val_" + k] = v
        append_metrics(self.metrics_path, row)
        if self.tb is not None:
            for k, v in row.items():
                if k not in ("step",) and v not in (None, "") and not (isinstance(v, float) and math.isnan(v)):
                    self.tb.add_scalar(k, v, state["step"])
        state["sums"][:] = 0
        state["n_sum"] = 0
        state["images"] = 0.0
        state["seconds"] = 0.0

    def validate(self) -> dict:
        from mmstn_runtime.learning.evaluate import evaluate

        state, figs = self.state, {}
        if self.rank == 0 and self.val_loader is not None:
            figs = evaluate(self.stn, self.localiser, self.val_loader, state["device"])["summary"]
            state["last_val"] = figs
            score = figs.get("nme", math.nan)
            if not math.isfinite(score):
                score = figs.get("landmark_px", math.nan)
            if math.isfinite(score) and score < state["best_val"] and state["step"] > 0:
                state["best_val"] = score
                state["new_best"] = True
        if self.world > 1:
            dist.barrier()
        return figs

    def after_step(self, st) -> None:
        bar, log_cfg = self.bar, self.cfg["log"]
        if bar is not None:
            if math.isfinite(st["deadline"]):  # the bar's end (and ETA): the budget's last step
                now = time.perf_counter()
                done = st["step"] - self.first_step
                if done > 0:
                    reach = st["step"] + int(max(0.0, st["deadline"] - now) * done / (now - self.t_start))
                    bar.total = min(st["max_steps"], max(reach, st["step"]))
            bar.update(1)
            if st["n_sum"]:
                bar.set_postfix(loss=f"{st['sums'][0] / st['n_sum']:.4g}")
        epoch_end = st["batch_in_epoch"] >= self.steps_per_epoch
        val_next = epoch_end and log_cfg["val_every_epochs"] \
            and (st["epoch"] + 1) % log_cfg["val_every_epochs"] == 0
        if st["step"] % log_cfg["every"] == 0 and st["step"] < st["max_steps"] and not val_next:
            self.write_row()  # (a validation row follows at the end of an epoch: one row per step)
        if log_cfg["checkpoint_every"] and st["step"] % log_cfg["checkpoint_every"] == 0:
            self.checkpoint()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()


def _write_pictures(out_dir: str, stn, localiser, val_loader, skipped: int) -> None:
    """The run's pictures and report (rank 0): curves.png, val_textures.png, report.html; a
    failure to draw is a warning, never a lost run."""
    try:
        write_curves(os.path.join(out_dir, "metrics.csv"), os.path.join(out_dir, "curves.png"))
    except Exception as e:  # a plotting failure must not lose the run
        log.warning("could not write curves.png: %s", e)
    if val_loader is not None:
        try:  # the validation crops over their normalised textures, for the report
            write_texture_sheet(stn, localiser, val_loader, os.path.join(out_dir, "val_textures.png"))
        except Exception as e:
            log.warning("could not write val_textures.png: %s", e)
    try:
        write_report(out_dir)
    except Exception as e:
        log.warning("could not write report.html: %s", e)
    if skipped:
        log.warning("%d unreadable image(s) were skipped", skipped)


class _Parts(NamedTuple):
    """What a run trains (:func:`_build`): the model, the data sets, the localiser (bare, and
    as trained: wrapped for DDP when there are several processes), the STN, the optimizer."""
    model: object
    train_ds: object
    val_ds: object
    localiser: torch.nn.Module
    train_loc: torch.nn.Module
    stn: MorphableSTN
    optimizer: torch.optim.Optimizer


def _build(cfg: dict, data, val, out_dir: str, resume: bool, device, world: int, rank: int) -> _Parts:
    model = load_model(cfg, device)
    train_ds, val_ds = make_datasets(cfg, data, val, model.n_params)
    if train_ds.scheme is not None and len(model.landmarks(cfg["model"]["landmark_set"])[0]) \
            != train_ds.n_landmarks:
        raise DatasetError(f"{_label(data)}: landmarks are {train_ds.scheme} ({train_ds.n_landmarks} "
                           f"points) but model.landmark_set is {cfg['model']['landmark_set']!r}")
    localiser = build_localiser(cfg, model)
    if cfg["localiser"].get("init_from") and not resumed_from_checkpoint(out_dir, resume):
        init_localiser_from(localiser, cfg["localiser"]["init_from"])
    localiser = localiser.to(device)
    stn = MorphableSTN(model, None, cfg["model"]["landmark_set"], cfg["model"]["visibility"],
                       jaw=cfg["model"]["jaw"])
    train_loc = localiser
    if world > 1:
        sync_batchnorm(localiser, device)
        train_loc = torch.nn.parallel.DistributedDataParallel(
            localiser, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = make_optimizer(cfg, localiser)
    warning = balance_warning(cfg["loss"])
    if warning and rank == 0:
        log.warning("%s", warning)
    return _Parts(model, train_ds, val_ds, localiser, train_loc, stn, optimizer)


def _start(cfg: dict, parts: _Parts, state: dict, out_dir: str, ckpt_path: str, resume: bool,
           max_steps: Optional[int], rank: int, overwrite: bool):
    """A new run's scheduler, or the checkpoint's state restored (``--resume``; ``state`` in
    place); then config.json. Returns ``(scheduler, the schedule's horizon)``."""
    horizon = state["max_steps"]
    if resume and not os.path.isfile(ckpt_path):
        raise ValueError(f"{ckpt_path}: --resume given but there is no checkpoint to continue from")
    sched_horizon = horizon
    if resume:
        ck = read_checkpoint(ckpt_path)
        if ck.get("world_size", 1) != state["world"]:
            log.warning("checkpoint was written with %s process(es), resuming with %d: the "
                        "data order after the resume point differs", ck.get("world_size"), state["world"])
        scheduler, sched_horizon = _restore(ck, ckpt_path, parts.localiser, parts.optimizer, cfg, state,
                                            max_steps, rank)
        if rank == 0:
            truncate_metrics(os.path.join(out_dir, "metrics.csv"), state["step"])
            log.info("resumed from %s at step %d (epoch %d, batch %d)", ckpt_path,
                     state["step"], state["epoch"], state["batch_in_epoch"])
    else:
        scheduler = make_scheduler(cfg, parts.optimizer, horizon)
        if rank == 0 and overwrite:
            _remove_previous_outputs(out_dir)
    if rank == 0:
        write_text(os.path.join(out_dir, "config.json"), json.dumps(cfg, indent=1) + "\n")
    return scheduler, sched_horizon


def _epochs(cfg: dict, parts: _Parts, scheduler, loader, sampler, hooks, state: dict,
            local_B: int, steps_per_epoch: int) -> None:
    """Train epoch by epoch (``state`` in place) until the last step, a validation and
    checkpoint every ``log.val_every_epochs`` epochs; a run stopped early (its budget) ends."""
    while state["step"] < state["max_steps"]:
        sampler.set_epoch(state["epoch"], state["batch_in_epoch"] * local_B)
        finished = train_one_epoch(parts.stn, parts.train_loc, parts.optimizer, scheduler, loader, cfg,
                                   state, {"after_step": hooks.after_step})
        if finished and state["batch_in_epoch"] >= steps_per_epoch:
            state["epoch"] += 1
            state["batch_in_epoch"] = 0
            end = state["step"] >= state["max_steps"]
            if not end and cfg["log"]["val_every_epochs"] \
                    and state["epoch"] % cfg["log"]["val_every_epochs"] == 0:
                hooks.write_row(hooks.validate())
                hooks.checkpoint()
        elif not finished:
            break


def _train(cfg: dict, data, out_dir, max_steps: Optional[int], resume: bool, val,
           progress: Optional[bool], overwrite: bool) -> dict:
    rank, world, device = _start_process(cfg)
    seed = cfg["run"]["seed"]
    out_dir = os.fspath(out_dir)
    if rank == 0:
        os.makedirs(out_dir, exist_ok=True)
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    parts = _build(cfg, data, val, out_dir, resume, device, world, rank)
    B = cfg["optim"]["batch_size"]
    if B % world:
        raise ConfigError(f"optim.batch_size {B} must be divisible by the {world} processes")
    local_B = B // world
    sampler = ResumableSampler(parts.train_ds, world, rank, shuffle=True, seed=seed, drop_last=True)
    steps_per_epoch = len(sampler.base) // local_B
    if steps_per_epoch < 1:
        raise DatasetError(f"{_label(data)}: {len(parts.train_ds)} training images are fewer than one batch "
                           f"of {B}")
    horizon = _horizon(cfg, steps_per_epoch, max_steps)
    state = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "world": world, "device": device,
             "max_steps": horizon, "sums": np.zeros(5), "n_sum": 0, "images": 0.0,
             "seconds": 0.0, "skipped": 0, "last_val": {}, "wall0": 0.0, "best_val": math.inf}
    scheduler, sched_horizon = _start(cfg, parts, state, out_dir, ckpt_path, resume, max_steps, rank,
                                      overwrite)
    loader, val_loader = _loaders(cfg, parts.train_ds, parts.val_ds, sampler, local_B, seed)
    hooks = _RunHooks(cfg, out_dir, rank, world, parts.model, parts.stn, parts.localiser, parts.optimizer,
                      scheduler, sched_horizon, val_loader, local_B, steps_per_epoch, state, progress)
    t_start = hooks.t_start
    # run.max_minutes: a wall-clock budget for this invocation (0 = none); the run then ends
    # as at its last step (validation, checkpoint), with the schedule where it is
    budget = cfg["run"]["max_minutes"]
    state["deadline"] = t_start + 60.0 * budget if budget > 0 else math.inf
    if not resume and cfg["log"]["val_at_start"] and val_loader is not None:
        hooks.write_row(hooks.validate())  # the untrained localiser, for reference
    # --resume of a run already at its last step: its last row and checkpoint stand as written
    finished_before = resume and state["step"] >= state["max_steps"]
    _epochs(cfg, parts, scheduler, loader, sampler, hooks, state, local_B, steps_per_epoch)
    if finished_before:
        figs = dict(state["last_val"])
        if rank == 0:
            log.info("the run had already reached step %d: nothing to do", state["step"])
    else:
        figs = hooks.validate()
        hooks.write_row(figs)
        hooks.checkpoint()
    wall = time.perf_counter() - t_start
    hooks.close()
    if rank == 0:
        _write_pictures(out_dir, parts.stn, parts.localiser, val_loader, state["skipped"])
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return {"step": state["step"], "epoch": state["epoch"], "val": figs, "wall_s": wall,
            "skipped": state["skipped"], "rank": rank, "world_size": world,
            "max_steps": state["max_steps"],
            "stopped_by_budget": state["step"] < state["max_steps"] and budget > 0}
