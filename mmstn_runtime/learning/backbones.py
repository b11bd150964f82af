"""Image backbones in plain torch, with torchvision's parameter names, and strict weight loading.

PyPI's torchvision does not import beside every torch build (beside the CPU torch 2.13.0 used
here it fails with ``torchvision::nms does not exist``), so VGG-16, ResNet-18 and ResNet-50 are
defined here layer for layer as torchvision defines them (``torchvision.models.vgg16``,
``resnet18``, ``resnet50``; ResNet v1.5: the stride of a bottleneck is in its 3 x 3 conv). The
state-dict keys and shapes are torchvision's (``features.0.weight``, ``classifier.0.weight``;
``conv1.weight``, ``bn1.running_mean``, ``layer1.0.conv1.weight``, ``layer2.0.downsample.0.weight``,
``fc.weight``), so a state dict saved from torchvision, or converted to its names (e.g. VGG-Face),
loads with :func:`load_backbone_weights` without torchvision.

As localiser backbones (:func:`build_backbone`) the networks stop before their classifier:
VGG-16 at the second 4096-wide ReLU (``relu7``, as the paper: 4096 features), the ResNets after
the global average pooling (512 / 2048 features). Input ``(B, 3, H, W)`` in whatever units the
weights expect (the :class:`~mmstn_runtime.learning.localiser.Localiser` normalises it);
VGG-16 needs H, W >= 32 (five 2 x 2 poolings).
"""
from __future__ import annotations

import os
import pickle
from typing import Callable, Dict, List, Optional, Sequence, Type, Union

import torch
from torch import nn

__all__ = ["VGG", "ResNet", "BasicBlock", "Bottleneck", "vgg16", "resnet18", "resnet50",
           "MobileNetV2", "mobilenet_v2",
           "build_backbone", "load_backbone_weights", "WeightsError", "BACKBONE_FEATURES",
           "CLASSIFIER_KEYS"]

#: feature width of each backbone as a localiser backbone (before the head)
BACKBONE_FEATURES = {"vgg16": 4096, "resnet18": 512, "resnet50": 2048, "mobilenet_v2": 1280}

#: the classification layer of each network: present in a torchvision state dict (1000
#: ImageNet classes; 2622 identities for VGG-Face), not part of the localiser backbone
CLASSIFIER_KEYS = {"vgg16": ("classifier.6.weight", "classifier.6.bias"),
                   "resnet18": ("fc.weight", "fc.bias"), "resnet50": ("fc.weight", "fc.bias"),
                   "mobilenet_v2": ("classifier.1.weight", "classifier.1.bias")}

#: VGG-16 ("configuration D"): conv widths, "M" = 2 x 2 max pooling
VGG16_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
                512, 512, 512, "M")


class WeightsError(ValueError):
    """A weights file that cannot be read or does not fit the backbone (one-line message,
    ``<file>: <problem>``)."""


# --------------------------------------------------------------------------- VGG

class VGG(nn.Module):
    """VGG without batch normalisation, as ``torchvision.models.VGG``.

    ``features``: 3 x 3 convs (padding 1) + ReLU, max pooling at "M"; ``avgpool``: adaptive
    average pooling to 7 x 7; ``classifier``: Linear(25088, 4096), ReLU, Dropout,
    Linear(4096, 4096), ReLU, Dropout, and Linear(4096, num_classes) unless ``num_classes`` is
    None (then the output is the 4096 ReLU features and the last Dropout is left out, so
    ``classifier`` ends at ``relu7``).

    ``dropout=0`` puts an ``nn.Identity`` where each Dropout was (the same indices, so the same
    state-dict keys): the network the original trains, whose theta layer takes ``x36``
    (``dagnn_3dmmasstn_init.m`` lines 5 and 25 of anilbas/3DMMasSTN: MatConvNet's
    ``vgg-face.mat`` minus fc8 and softmax is 35 layers, conv1_1 to relu7, with no dropout).

    Args:
        layout: conv widths and "M", default :data:`VGG16_LAYOUT`.
        num_classes: width of the last layer, or None for no last layer.
        dropout: probability of the Dropout layers, in [0, 1); 0: none.
    """

    def __init__(self, layout: Sequence[Union[int, str]] = VGG16_LAYOUT,
                 num_classes: Optional[int] = 1000, dropout: float = 0.5):
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        drop = (lambda: nn.Dropout(dropout)) if dropout > 0 else nn.Identity  # noqa: E731
        layers: List[nn.Module] = []
        c = 3
        for v in layout:
            if v == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(c, int(v), kernel_size=3, padding=1), nn.ReLU(inplace=True)]
                c = int(v)
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        head: List[nn.Module] = [nn.Linear(c * 7 * 7, 4096), nn.ReLU(inplace=True),
                                 drop(), nn.Linear(4096, 4096), nn.ReLU(inplace=True)]
        if num_classes is not None:
            head += [drop(), nn.Linear(4096, num_classes)]
        self.classifier = nn.Sequential(*head)
        self.out_features = 4096 if num_classes is None else num_classes
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` -> ``(B, out_features)``."""
        return self.classifier(torch.flatten(self.avgpool(self.features(x)), 1))


def vgg16(num_classes: Optional[int] = 1000, dropout: float = 0.5) -> VGG:
    """VGG-16 (138,357,544 parameters with its 1000-class layer)."""
    return VGG(VGG16_LAYOUT, num_classes, dropout)


# --------------------------------------------------------------------------- ResNet

def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3 x 3 convs with BatchNorm and a shortcut (ResNet-18/34)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1,
                 downsample: Optional[nn.Module] = None):
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = nn.BatchNorm2d(width)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
    """1 x 1, 3 x 3 (with the stride), 1 x 1 convs with BatchNorm and a shortcut (ResNet-50)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1,
                 downsample: Optional[nn.Module] = None):
        super().__init__()
        self.conv1 = _conv1x1(cin, width)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = _conv1x1(width, width * self.expansion)
        self.bn3 = nn.BatchNorm2d(width * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNet(nn.Module):
    """ResNet as ``torchvision.models.ResNet``: conv1 7 x 7 / 2, bn1, ReLU, 3 x 3 / 2 max
    pooling, layer1..layer4 (64, 128, 256, 512 wide, stride 1, 2, 2, 2), global average
    pooling, and ``fc`` (Linear to ``num_classes``) unless ``num_classes`` is None (then the
    output is the pooled features, ``512 * block.expansion`` wide).
    """

    def __init__(self, block: Type[Union[BasicBlock, Bottleneck]], blocks: Sequence[int],
                 num_classes: Optional[int] = 1000):
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, 64, blocks[0])
        self.layer2 = self._make_layer(block, 128, blocks[1], stride=2)
        self.layer3 = self._make_layer(block, 256, blocks[2], stride=2)
        self.layer4 = self._make_layer(block, 512, blocks[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        features = 512 * block.expansion
        self.fc = nn.Linear(features, num_classes) if num_classes is not None else None
        self.out_features = features if num_classes is None else num_classes
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, block, width: int, n: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != width * block.expansion:
            downsample = nn.Sequential(_conv1x1(self.inplanes, width * block.expansion, stride),
                                       nn.BatchNorm2d(width * block.expansion))
        layers = [block(self.inplanes, width, stride, downsample)]
        self.inplanes = width * block.expansion
        layers += [block(self.inplanes, width) for _ in range(1, n)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` -> ``(B, out_features)``."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        x = torch.flatten(self.avgpool(x), 1)
        return x if self.fc is None else self.fc(x)


def resnet18(num_classes: Optional[int] = 1000) -> ResNet:
    """ResNet-18 (11,689,512 parameters with its 1000-class layer)."""
    return ResNet(BasicBlock, (2, 2, 2, 2), num_classes)


def resnet50(num_classes: Optional[int] = 1000) -> ResNet:
    """ResNet-50 v1.5 (25,557,032 parameters with its 1000-class layer)."""
    return ResNet(Bottleneck, (3, 4, 6, 3), num_classes)


class _ConvBNReLU6(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1):
        super().__init__(nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU6(inplace=True))


class InvertedResidual(nn.Module):
    """MobileNetV2's block as torchvision's: 1 x 1 expansion (unless t = 1), 3 x 3 depthwise
    conv with the stride, 1 x 1 linear projection; the identity added when shapes agree."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        hidden = cin * expand
        self.use_res_connect = stride == 1 and cin == cout
        layers: List[nn.Module] = [] if expand == 1 else [_ConvBNReLU6(cin, hidden, 1)]
        layers += [_ConvBNReLU6(hidden, hidden, stride=stride, groups=hidden),
                   nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout)]
        self.conv = nn.Sequential(*layers)
        self.out_channels = cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_res_connect else self.conv(x)


#: MobileNetV2 (width 1.0): (expansion t, channels c, repeats n, first stride s)
MOBILENET_V2_LAYOUT = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2),
                       (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1))


class MobileNetV2(nn.Module):
    """MobileNetV2 as ``torchvision.models.mobilenet_v2`` (width 1.0, its names: ``features.N``,
    ``classifier.1``): a 3 x 3 / 2 stem of 32, the 17 inverted residual blocks of
    :data:`MOBILENET_V2_LAYOUT`, a 1 x 1 conv to 1280, global average pooling, then dropout and
    ``classifier.1`` (Linear to ``num_classes``) unless ``num_classes`` is None (the output is
    then the 1280 pooled features). 3.5M parameters with 1000 classes, 2.2M without."""

    def __init__(self, num_classes: Optional[int] = 1000, dropout: float = 0.2):
        super().__init__()
        layers: List[nn.Module] = [_ConvBNReLU6(3, 32, stride=2)]
        c = 32
        for t, out, n, s in MOBILENET_V2_LAYOUT:
            for i in range(n):
                layers.append(InvertedResidual(c, out, s if i == 0 else 1, t))
                c = out
        layers.append(_ConvBNReLU6(c, 1280, 1))
        self.features = nn.Sequential(*layers)
        self.classifier = (nn.Sequential(nn.Dropout(dropout), nn.Linear(1280, num_classes))
                           if num_classes is not None else None)
        self.out_features = 1280 if num_classes is None else num_classes
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` -> ``(B, out_features)``."""
        x = torch.flatten(nn.functional.adaptive_avg_pool2d(self.features(x), 1), 1)
        return x if self.classifier is None else self.classifier(x)


def mobilenet_v2(num_classes: Optional[int] = 1000) -> MobileNetV2:
    """MobileNetV2 (3,504,872 parameters with its 1000-class layer, as torchvision's)."""
    return MobileNetV2(num_classes)


_CONSTRUCTORS: Dict[str, Callable[..., nn.Module]] = {"vgg16": vgg16, "resnet18": resnet18,
                                                      "resnet50": resnet50,
                                                      "mobilenet_v2": mobilenet_v2}


def build_backbone(name: str, weights: Optional[str] = None, dropout: float = 0.5) -> nn.Module:
    """The network ``name`` (one of :data:`BACKBONE_FEATURES`) without its classification
    layer, ``out_features`` wide, with the weights of the file ``weights`` when given
    (:func:`load_backbone_weights`). ``dropout``: the vgg16's Dropout between fc6 and fc7
    (0: none, the original's network); the other backbones have no Dropout before their
    features and ignore it."""
    if name not in _CONSTRUCTORS:
        raise ValueError(f"backbone must be one of {', '.join(_CONSTRUCTORS)}, got {name!r}")
    net = _CONSTRUCTORS[name](num_classes=None, **({"dropout": dropout} if name == "vgg16" else {}))
    net.backbone_name = name
    if weights is not None:
        load_backbone_weights(net, weights, name)
    return net


def _few(keys, n: int = 3) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:n]) + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def _read_state(path) -> Dict[str, torch.Tensor]:
    path = os.fspath(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise WeightsError(f"{path}: no such file") from None
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise WeightsError(f"{path}: not a torch state dict that loads with "
                           f"weights_only=True ({first})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: holds a {type(state).__name__}, not a state dict "
                           f"(a dict of tensors, or one under 'state_dict')")
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        k = bad[0]
        raise WeightsError(f"{path}: not a state dict: {len(bad)} entries are not tensors "
                           f"(e.g. {k!r}: {type(state[k]).__name__})")
    return state


def load_backbone_weights(net: nn.Module, path, name: Optional[str] = None) -> None:
    """Load a torchvision-named state dict into ``net`` (a :func:`build_backbone` network),
    strictly.

    The file is read with ``torch.load(weights_only=True)`` (no code from it runs); it holds
    a dict of tensors, or one under ``"state_dict"``. The classification layer of the full
    network (:data:`CLASSIFIER_KEYS`; any width, e.g. VGG-Face's 2622 identities) is ignored;
    BatchNorm ``num_batches_tracked`` counters may be absent. Every other key must match the
    backbone's keys and shapes: a missing or unexpected key, or a wrong shape, is a
    :class:`WeightsError` naming a few of them, and ``net`` is left unchanged.
    """
    name = name or getattr(net, "backbone_name", None)
    state = _read_state(path)
    path = os.fspath(path)
    own = net.state_dict()
    ignored = set(CLASSIFIER_KEYS.get(name, ()))
    given = {k: v for k, v in state.items() if k not in ignored}
    optional = {k for k in own if k.endswith("num_batches_tracked")}
    missing = set(own) - set(given) - optional
    unexpected = set(given) - set(own)
    if missing or unexpected:
        what = []
        if missing:
            what.append(f"{len(missing)} missing key(s) ({_few(missing)})")
        if unexpected:
            what.append(f"{len(unexpected)} unexpected key(s) ({_few(unexpected)})")
        raise WeightsError(f"{path}: does not fit the {name or 'backbone'}: "
                           f"{' and '.join(what)}; expected torchvision's names, "
                           f"e.g. {_few(own, 2)}")
    wrong = [k for k in given if tuple(given[k].shape) != tuple(own[k].shape)]
    if wrong:
        k = sorted(wrong)[0]
        raise WeightsError(f"{path}: does not fit the {name or 'backbone'}: {len(wrong)} "
                           f"tensor(s) of the wrong shape, e.g. {k} is "
                           f"{tuple(given[k].shape)}, expected {tuple(own[k].shape)}")
    full = dict(own)
    full.update(given)  # absent num_batches_tracked keep their value
    net.load_state_dict(full, strict=True)
