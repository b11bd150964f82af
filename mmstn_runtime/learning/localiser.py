"""The localiser: an image CNN regressing theta (B, 6 + D).

Backbones: "compact" (a small built-in CNN that trains on CPU), "vgg16", "resnet18",
"resnet50" (plain-torch networks with torchvision's parameter names,
:mod:`mmstn_runtime.learning.backbones`, optionally with user weights from a ``.pth``).
The images arrive as ``(B, C, H, W)`` RGB in [0, 1] (what the STN samples); the localiser
first puts them into the units its backbone's weights expect (:class:`InputNormalisation`:
channel order, 0-1 or 0-255 range, mean and std; the identity by default).
The last layer starts with small weights and a bias that puts the face frontal at the image
centre, scaled so the model's width fills ``fill`` (60 %) of the input width.
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import torch
from torch import nn

from mmstn_runtime.learning.backbones import BasicBlock, build_backbone

__all__ = ["Localiser", "InputNormalisation", "compact_backbone", "theta_bias", "BACKBONES", "GROWN_PREFIX",
           "COMPACT_POOLS", "CHANNEL_ORDERS", "INPUT_RANGES", "KNOWN_INPUT_NORMALISATIONS",
           "HEAD_INITS", "original_head_std"]

BACKBONES = ("compact", "vgg16", "resnet18", "resnet50", "mobilenet_v2")

#: the last layer's initial weights: "normal" N(0, init_std²); "original" the original's
#: xavier x 0.001 (:func:`original_head_std`)
HEAD_INITS = ("normal", "original")

#: channel order the backbone's weights expect ("bgr": Caffe-converted weights)
CHANNEL_ORDERS = ("rgb", "bgr")
#: intensity range the backbone's weights expect: 1 ([0, 1]) or 255 ([0, 255])
INPUT_RANGES = (1.0, 255.0)

#: documented input normalisations of published weights, as the ``[localiser]`` keys
#: (channel_order, input_range, input_mean, input_std); mean and std are in the units of
#: input_range, in the weights' channel order
KNOWN_INPUT_NORMALISATIONS = {
    # no normalisation: the compact backbone, and every checkpoint written before the keys
    "identity": {"channel_order": "rgb", "input_range": 1.0, "input_mean": [0.0, 0.0, 0.0],
                 "input_std": [1.0, 1.0, 1.0]},
    # torchvision's ImageNet weights (VGG-16, ResNet-18/50): RGB in [0, 1]
    "imagenet-torchvision": {"channel_order": "rgb", "input_range": 1.0,
                             "input_mean": [0.485, 0.456, 0.406],
                             "input_std": [0.229, 0.224, 0.225]},
    # VGG-Face as MatConvNet's vgg-face.mat (what the original code loads): RGB in 0-255,
    # meta.normalization.averageImage subtracted, no std
    "vgg-face-matconvnet": {"channel_order": "rgb", "input_range": 255.0,
                            "input_mean": [129.1863, 104.7624, 93.5940],
                            "input_std": [1.0, 1.0, 1.0]},
    # VGG-Face as the Oxford Caffe release (VGG_FACE.caffemodel): the same mean, BGR order
    "vgg-face-caffe": {"channel_order": "bgr", "input_range": 255.0,
                       "input_mean": [93.5940, 104.7624, 129.1863],
                       "input_std": [1.0, 1.0, 1.0]},
}


class InputNormalisation(nn.Module):
    """``images (B, C, H, W)`` RGB in [0, 1] -> what the backbone's weights expect:
    ``(reorder(images) * input_range - mean) / std``.

    ``reorder`` reverses the channels for ``channel_order="bgr"``; ``mean`` and ``std``
    (``(C,)``) are in the units of ``input_range`` (1 or 255) and in the backbone's channel
    order. Mean and std are non-persistent buffers: they follow ``.to(device)`` but are not
    in the state dict (the config holds them), so checkpoints written before they existed
    load unchanged. The identity (the default) returns its input as it is.
    """

    def __init__(self, channels: int = 3, mean: Optional[Sequence[float]] = None,
                 std: Optional[Sequence[float]] = None, channel_order: str = "rgb",
                 input_range: float = 1.0):
        super().__init__()
        mean = [0.0] * channels if mean is None else [float(v) for v in mean]
        std = [1.0] * channels if std is None else [float(v) for v in std]
        if channel_order not in CHANNEL_ORDERS:
            raise ValueError(f"channel_order must be one of {', '.join(CHANNEL_ORDERS)}, "
                             f"got {channel_order!r}")
        if float(input_range) not in INPUT_RANGES:
            raise ValueError(f"input_range must be 1 or 255, got {input_range!r}")
        if len(mean) != channels or len(std) != channels:
            raise ValueError(f"input_mean and input_std need {channels} values (one per "
                             f"channel), got {len(mean)} and {len(std)}")
        if not all(math.isfinite(v) for v in mean) or not all(math.isfinite(v) and v > 0 for v in std):
            raise ValueError(f"input_mean must be finite and input_std positive, got {mean} "
                             f"and {std}")
        if channel_order == "bgr" and channels != 3:
            raise ValueError(f"channel_order 'bgr' needs 3 channels, got {channels}")
        self.channel_order = channel_order
        self.input_range = float(input_range)
        self.register_buffer("mean", torch.tensor(mean).view(1, channels, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, channels, 1, 1), persistent=False)
        self.identity = (channel_order == "rgb" and self.input_range == 1.0
                         and all(v == 0.0 for v in mean) and all(v == 1.0 for v in std))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if self.identity:
            return images
        x = images.flip(1) if self.channel_order == "bgr" else images
        mean, std = self.mean.to(x.dtype), self.std.to(x.dtype)
        return (x * self.input_range - mean) / std

    def extra_repr(self) -> str:
        return (f"channel_order={self.channel_order!r}, input_range={self.input_range:g}, "
                f"mean={self.mean.flatten().tolist()}, std={self.std.flatten().tolist()}")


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


#: the state-dict prefix of the compact backbone's residual blocks (``Localiser.backbone.refine``)
GROWN_PREFIX = "backbone.refine."


class _CompactWithBlocks(nn.Sequential):
    """The compact backbone's layers (the same names, so a state dict of the plain backbone
    loads into it) with residual blocks after some of its ReLUs, held in ``refine`` (a
    ModuleDict keyed by the index of the ReLU they follow)."""

    def __init__(self, layers: List[nn.Module], refine: Dict[int, nn.Module]):
        super().__init__(*layers)
        self.refine = nn.ModuleDict({str(k): v for k, v in refine.items()})

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for name, layer in self._modules.items():
            if name == "refine":
                continue
            x = layer(x)
            if name in self.refine:
                x = self.refine[name](x)
        return x


def _identity_blocks(channels: int, n: int) -> nn.Sequential:
    """``n`` ResNet basic blocks (two 3 x 3 convs, stride 1) whose last BatchNorm scale is 0:
    each is the identity on a ReLU's output (``relu(x + 0) = x`` for ``x >= 0``) until it
    learns, so a grown localiser starts as the function it was grown from."""
    blocks = [BasicBlock(channels, channels) for _ in range(n)]
    for b in blocks:
        nn.init.zeros_(b.bn2.weight)
    return nn.Sequential(*blocks)


def compact_backbone(in_channels: int = 3, width: int = 32, pool: str = "avg",
                     grid: int = 4, reduce: int = 64, blocks: int = 0) -> nn.Module:
    """A five-stage stride-2 CNN (3 x 3 conv, BatchNorm, ReLU).

    ``blocks > 0``: that many residual basic blocks (stride 1, the stage's width) after each of
    the last four stages (at 32, 16, 8 and 4 px of a 128 px input), initialised to the identity
    (:func:`_identity_blocks`); the plain layers keep their names, so ``localiser.init_from`` can
    grow a trained plain localiser into one with blocks (``blocks = 1``: 1,568,640 more
    parameters; 105 M multiply-adds a 128 px image against the plain backbone's 30 M).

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
    if blocks < 0:
        raise ValueError(f"blocks must be >= 0, got {blocks}")
    refine: Dict[int, nn.Module] = {}
    for i, out in enumerate([width, width, 2 * width, 4 * width, 8 * width]):
        layers += [nn.Conv2d(c, out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(out),
                   nn.ReLU(inplace=True)]
        c = out
        if blocks and i >= 1:
            refine[len(layers) - 1] = _identity_blocks(out, blocks)
    if pool == "avg":
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
    else:
        layers += [nn.Conv2d(c, reduce, 1, bias=False), nn.BatchNorm2d(reduce),
                   nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(grid), nn.Flatten()]
        c = reduce * grid * grid
    net = _CompactWithBlocks(layers, refine) if refine else nn.Sequential(*layers)
    net.out_features = c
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


def original_head_std(in_features: int) -> float:
    """The std of the original's theta layer at initialisation: ``xavier(1, 1, 4096, 16)`` of
    MatConvNet (``randn * sqrt(2 / (h w in))``) times 0.001 (``dagnn_3dmmasstn_init.m`` lines 7-8
    of anilbas/3DMMasSTN), for ``in_features`` inputs: ``sqrt(2 / in) · 1e-3`` (2.2e-5 at 4096)."""
    return math.sqrt(2.0 / in_features) * 1e-3


class Localiser(nn.Module):
    """Backbone -> linear layer with ``6 + D`` outputs.

    Args:
        n_basis: D.
        input_size: input (H, W) (or int), used for the initial bias.
        model_width_mm: model width (``GeometryImageModel.width_mm()``), for the initial scale.
        backbone: one of ``BACKBONES``.
        weights: optional ``.pth`` state dict with torchvision's names for the vgg16 / resnet
            backbones, loaded strictly (:func:`~mmstn_runtime.learning.backbones.load_backbone_weights`).
        in_channels: image channels (compact backbone; the others take 3).
        init_std: standard deviation of the last layer's initial weights (``head_init="normal"``).
        head_init: "normal" (weights N(0, init_std²)) or "original" (the original's xavier x
            0.001: N(0, (sqrt(2 / features) 1e-3)²), :func:`original_head_std`; ``init_std`` is
            not used). The bias is :func:`theta_bias` either way (the original's bias is 0
            but for t = 112 at 224 px, ``dagnn_3dmmasstn_init.m`` line 9; in our
            parameterisation, with log s and not the original's 0.99^logs, the same frontal
            start at the image centre is ``theta_bias``).
        dropout: the vgg16 backbone's Dropout between fc6 and fc7; 0: none (the original's).
        pool: the compact backbone's pooling, one of ``COMPACT_POOLS``.
        compact_blocks: the compact backbone's residual blocks per stage (``blocks`` of
            :func:`compact_backbone`; 0: none, as the files shipped before 2026-12-21; the one
            shipped since has 1).
        input_mean, input_std: ``(C,)`` per-channel mean and std of :class:`InputNormalisation`
            in ``input_range`` units and the backbone's channel order (None: 0 and 1).
        channel_order: "rgb" or "bgr", the order the backbone's weights expect.
        input_range: 1 or 255, the intensity range the backbone's weights expect.
    """

    def __init__(self, n_basis: int, input_size=224, model_width_mm: float = 150.0,
                 backbone: str = "compact", weights: Optional[str] = None, in_channels: int = 3,
                 init_std: float = 1e-3, fill: float = 0.6, pool: str = "avg",
                 input_mean: Optional[Sequence[float]] = None,
                 input_std: Optional[Sequence[float]] = None, channel_order: str = "rgb",
                 input_range: float = 1.0, head_init: str = "normal", dropout: float = 0.5,
                 compact_blocks: int = 0):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {', '.join(BACKBONES)}, got {backbone!r}")
        if head_init not in HEAD_INITS:
            raise ValueError(f"head_init must be one of {', '.join(HEAD_INITS)}, got {head_init!r}")
        if compact_blocks and backbone != "compact":
            raise ValueError(f"compact_blocks applies to the compact backbone only, not {backbone!r}")
        if backbone == "compact":
            if weights is not None:
                raise ValueError("weights apply to the vgg16 and resnet backbones only; load a "
                                 "compact localiser with load_state_dict")
        elif in_channels != 3:
            raise ValueError(f"backbone {backbone!r} takes 3 channels, got in_channels={in_channels}")
        self.normalise = InputNormalisation(in_channels, input_mean, input_std, channel_order,
                                            input_range)
        if backbone == "compact":
            self.backbone = compact_backbone(in_channels, pool=pool, blocks=compact_blocks)
        else:
            self.backbone = build_backbone(backbone, weights, dropout)
        self.head = nn.Linear(self.backbone.out_features, 6 + n_basis)
        std = original_head_std(self.backbone.out_features) if head_init == "original" else init_std
        with torch.no_grad():
            self.head.weight.normal_(0.0, std)
            self.head.bias.copy_(theta_bias(n_basis, input_size, model_width_mm, fill))
        self.n_basis = n_basis

    @classmethod
    def for_model(cls, model, input_size=224, **kwargs) -> "Localiser":
        return cls(model.n_basis, input_size, model.width_mm(), **kwargs)

    @staticmethod
    def normalisation_kwargs(localiser_cfg: dict) -> dict:
        """The :class:`InputNormalisation` arguments from a config's ``[localiser]`` table; a
        table without the keys (a checkpoint written before they existed) gives the
        identity."""
        ident = KNOWN_INPUT_NORMALISATIONS["identity"]
        get = lambda k: localiser_cfg.get(k, ident[k])  # noqa: E731
        return {"input_mean": list(get("input_mean")), "input_std": list(get("input_std")),
                "channel_order": get("channel_order"), "input_range": float(get("input_range"))}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images (B, C, H, W)`` RGB in [0, 1] -> ``theta (B, 6 + D)``."""
        return self.head(self.backbone(self.normalise(images)))

    def parameter_groups(self, lr: float, head_lr_mult: float = 4.0,
                         head_bias_lr_mult: Optional[float] = 8.0,
                         head_bias_weight_decay: float = 0.0) -> List[dict]:
        """Optimizer parameter groups: backbone at ``lr``, the last layer's weight at
        ``lr * head_lr_mult`` and its bias at ``lr * head_bias_lr_mult`` (the original uses 4
        and 8); ``head_bias_lr_mult=None`` uses ``head_lr_mult`` for both.

        The bias group carries its own ``weight_decay`` (default 0: the original's
        ``thetab_weightDecay = 0``; the bias is theta of the mean face, decaying it would pull
        the start towards r = t = log s = 0); the other groups take the optimiser's."""
        bias_mult = head_lr_mult if head_bias_lr_mult is None else head_bias_lr_mult
        return [
            {"params": list(self.backbone.parameters()), "lr": lr},
            {"params": [self.head.weight], "lr": lr * head_lr_mult},
            {"params": [self.head.bias], "lr": lr * bias_mult,
             "weight_decay": float(head_bias_weight_decay)},
        ]
