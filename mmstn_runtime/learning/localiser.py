"""The localiser: an image CNN regressing theta (B, 6 + D).

Backbones: "compact" (a small built-in CNN that trains on CPU), and, where torchvision is
importable, "vgg16", "resnet18", "resnet50" (optionally with user weights from a ``.pth``).
The last layer starts with small weights and a bias that puts the face frontal at the image
centre, scaled so the model's width fills ``fill`` (60 %) of the input width.
"""
from __future__ import annotations

import math
from typing import List, Optional

import torch
from torch import nn

__all__ = ["Localiser", "compact_backbone", "theta_bias", "BACKBONES", "COMPACT_POOLS"]

BACKBONES = ("compact", "vgg16", "resnet18", "resnet50")


class _CoordChannels(nn.Module):
    """Appends two channels holding x and y in [-1, 1] (CoordConv)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        ys = torch.linspace(-1.0, 1.0, H, dtype=x.dtype, device=x.device)
        xs = torch.linspace(-1.0, 1.0, W, dtype=x.dtype, device=x.device)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.cat([x, gx.expand(B, 1, H, W), gy.expand(B, 1, H, W)], 1)


#: pooling of the compact backbone: "avg" (global average pooling, the first version) or
#: "spatial" (CoordConv input, a 4 x 4 grid of features flattened: keeps where things are)
COMPACT_POOLS = ("avg", "spatial")


def compact_backbone(in_channels: int = 3, width: int = 32, pool: str = "avg",
                     grid: int = 4, reduce: int = 64) -> nn.Module:
    """A five-stage stride-2 CNN (3 x 3 conv, BatchNorm, ReLU).

    ``pool="avg"``: global average pooling, features ``(B, 8 * width)``.
    ``pool="spatial"``: x / y coordinate channels on the input (CoordConv), a 1 x 1 conv to
    ``reduce`` channels and an adaptive average pooling to ``grid x grid`` (the identity at a
    128 px input), flattened: features ``(B, reduce * grid * grid)``, which keep the position
    of the face parts that a global average discards.
    """
    if pool not in COMPACT_POOLS:
        raise ValueError(f"pool must be one of {', '.join(COMPACT_POOLS)}, got {pool!r}")
    layers: List[nn.Module] = []
    c = in_channels
    if pool == "spatial":
        layers.append(_CoordChannels())
        c += 2
    for i, out in enumerate([width, width, 2 * width, 4 * width, 8 * width]):
        layers += [nn.Conv2d(c, out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(out),
                   nn.ReLU(inplace=True)]
        c = out
    if pool == "avg":
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    else:
        layers += [nn.Conv2d(c, reduce, 1, bias=False), nn.BatchNorm2d(reduce),
                   nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(grid), nn.Flatten()]
        c = reduce * grid * grid
    net = nn.Sequential(*layers)
    net.out_features = c
    return net


def _torchvision_backbone(name: str, weights_path: Optional[str]):
    try:
        from torchvision import models  # optional dependency: the [vision] extra
    except ImportError:
        raise ImportError(f"backbone {name!r} needs torchvision (pip install 'mmstn[vision]'); "
                          f"use backbone='compact' without it") from None
    net = getattr(models, name)(weights=None)
    if weights_path is not None:
        state = torch.load(weights_path, map_location="cpu", weights_only=True)
        net.load_state_dict(state.get("state_dict", state) if isinstance(state, dict) else state,
                            strict=False)
    if name.startswith("resnet"):
        out = net.fc.in_features
        net.fc = nn.Identity()
    else:  # vgg16: keep the classifier up to the second 4096 ReLU, as the paper does
        out = net.classifier[3].out_features
        net.classifier = nn.Sequential(*list(net.classifier.children())[:5])
    net.out_features = out
    return net


def theta_bias(n_basis: int, input_size, model_width_mm: float, fill: float = 0.6) -> torch.Tensor:
    """Theta of a frontal face at the image centre whose width is ``fill`` of the image width.

    Args:
        n_basis: D.
        input_size: (H, W) or an int for square inputs, pixels.
        model_width_mm: the model's width along x, mm.

    Returns:
        ``(6 + D,)``: r = 0, t = ((W - 1) / 2, (H - 1) / 2), log s = log(fill W / width), alpha = 0.
    """
    H, W = (input_size, input_size) if isinstance(input_size, int) else tuple(input_size)
    b = torch.zeros(6 + n_basis)
    b[3], b[4] = (W - 1) / 2.0, (H - 1) / 2.0
    b[5] = math.log(fill * W / model_width_mm)
    return b


class Localiser(nn.Module):
    """Backbone -> linear layer with ``6 + D`` outputs.

    Args:
        n_basis: D.
        input_size: input (H, W) (or int), used for the initial bias.
        model_width_mm: model width (``GeometryImageModel.width_mm()``), for the initial scale.
        backbone: one of ``BACKBONES``.
        weights: optional ``.pth`` state dict for a torchvision backbone.
        in_channels: image channels (compact backbone).
        init_std: standard deviation of the last layer's initial weights.
        pool: the compact backbone's pooling, one of ``COMPACT_POOLS``.
    """

    def __init__(self, n_basis: int, input_size=224, model_width_mm: float = 150.0,
                 backbone: str = "compact", weights: Optional[str] = None, in_channels: int = 3,
                 init_std: float = 1e-3, fill: float = 0.6, pool: str = "avg"):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {', '.join(BACKBONES)}, got {backbone!r}")
        if backbone == "compact":
            if weights is not None:
                raise ValueError("weights apply to torchvision backbones only; load a compact "
                                 "localiser with load_state_dict")
            self.backbone = compact_backbone(in_channels, pool=pool)
        else:
            self.backbone = _torchvision_backbone(backbone, weights)
        self.head = nn.Linear(self.backbone.out_features, 6 + n_basis)
        with torch.no_grad():
            self.head.weight.normal_(0.0, init_std)
            self.head.bias.copy_(theta_bias(n_basis, input_size, model_width_mm, fill))
        self.n_basis = n_basis

    @classmethod
    def for_model(cls, model, input_size=224, **kwargs) -> "Localiser":
        return cls(model.n_basis, input_size, model.width_mm(), **kwargs)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images (B, C, H, W)`` -> ``theta (B, 6 + D)``."""
        return self.head(self.backbone(images))

    def parameter_groups(self, lr: float, head_lr_mult: float = 4.0,
                         head_bias_lr_mult: Optional[float] = 8.0) -> List[dict]:
        """Optimizer parameter groups: backbone at ``lr``, the last layer's weight at
        ``lr * head_lr_mult`` and its bias at ``lr * head_bias_lr_mult`` (the original uses 4
        and 8); ``head_bias_lr_mult=None`` uses ``head_lr_mult`` for both."""
        bias_mult = head_lr_mult if head_bias_lr_mult is None else head_bias_lr_mult
        return [
            {"params": list(self.backbone.parameters()), "lr": lr},
            {"params": [self.head.weight], "lr": lr * head_lr_mult},
            {"params": [self.head.bias], "lr": lr * bias_mult},
        ]
