"""Distributed training helpers: torchrun's environment, the device, global BatchNorm, all-reduce.

torchrun is detected from ``RANK`` / ``WORLD_SIZE`` (gloo on CPU, NCCL on CUDA).
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = ["DistributedStartError", "dist_info", "init_process_group", "pick_device", "AllReduceBatchNorm2d", "sync_batchnorm", "all_reduce"]


def dist_info():
    """``(rank, world_size, local_rank)`` from torchrun's environment, else ``(0, 1, 0)``.

    Raises:
        ValueError: one of RANK and WORLD_SIZE without the other (torchrun sets both: a
            rank run as one silent process would train alone), a non-integer value,
            WORLD_SIZE < 1, RANK outside 0..WORLD_SIZE-1 or a negative LOCAL_RANK (one line
            naming the variables).
    """
    given = [n for n in ("RANK", "WORLD_SIZE") if n in os.environ]
    if len(given) == 1:
        other = "WORLD_SIZE" if given[0] == "RANK" else "RANK"
        raise ValueError(f"environment: {given[0]}={os.environ[given[0]]!r} is set but {other} is "
                         f"not (torchrun sets both; unset {given[0]} for one process)")
    if given:
        names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
        raw = [os.environ["RANK"], os.environ["WORLD_SIZE"], os.environ.get("LOCAL_RANK", "0")]
        try:
            rank, world, local = (int(v) for v in raw)
        except ValueError:
            shown = ", ".join(f"{n}={v!r}" for n, v in zip(names, raw))
            raise ValueError(f"environment: {shown}: expected integers") from None
        if world < 1:
            raise ValueError(f"environment: WORLD_SIZE={world} must be at least 1")
        if not 0 <= rank < world:
            raise ValueError(f"environment: RANK={rank} must be in 0..{world - 1} "
                             f"(WORLD_SIZE={world})")
        if local < 0:
            raise ValueError(f"environment: LOCAL_RANK={local} must be >= 0")
        return rank, world, local
    return 0, 1, 0


class DistributedStartError(RuntimeError):
    """The processes of a torchrun launch did not all join (one-line message)."""


def init_process_group(backend: str) -> None:
    """``dist.init_process_group`` that gives up after ``$MMSTN_DIST_TIMEOUT_S`` seconds
    (default 300) with a one-line DistributedStartError naming the missing peers, instead of waiting
    30 minutes for a process that will never come."""
    import datetime

    timeout = float(os.environ.get("MMSTN_DIST_TIMEOUT_S", "300") or 300)
    try:
        dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout))
    except (RuntimeError, ValueError, OSError) as e:  # DistStoreError is a RuntimeError
        where = f"{os.environ.get('MASTER_ADDR', '?')}:{os.environ.get('MASTER_PORT', '?')}"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DistributedStartError(
            f"distributed start: the {os.environ.get('WORLD_SIZE')} processes did not all "
            f"join at {where} within {timeout:g} s (rank {os.environ.get('RANK')}; a peer is "
            f"missing or RANK/WORLD_SIZE disagree; {first[:160]})") from None


def pick_device(cfg, local_rank: int) -> torch.device:
    want = cfg["run"]["device"]
    if want == "cuda" or (want == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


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


def all_reduce(x: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized():
        x = x.clone()
        dist.all_reduce(x)
    return x
