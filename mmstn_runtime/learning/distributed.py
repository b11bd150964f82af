"""Distributed training helpers: torchrun's environment, the device, global BatchNorm, all-reduce.

torchrun is detected from ``RANK`` / ``WORLD_SIZE`` (gloo on CPU, NCCL on CUDA).
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = ["dist_info", "pick_device", "AllReduceBatchNorm2d", "sync_batchnorm", "all_reduce"]


def dist_info():
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), \
            int(os.environ.get("LOCAL_RANK", 0))
    return 0, 1, 0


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
