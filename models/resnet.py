"""ResNet-18/34/50 trunks with torchvision's module names, so R3M's ``convnet`` weights load strictly.

torchvision is not usable on this machine, so the architecture is written out here.  It follows
torchvision's ``resnet18/34/50`` exactly (the v1.5 bottleneck: stride on the 3x3 conv), with the
final ``fc`` replaced by the identity as R3M does (``self.convnet.fc = Identity()``), so the module
maps (N, 3, H, W) normalised images to (N, 512) or (N, 2048) globally average-pooled features.
Parameter and buffer names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0`` ...)
match torchvision's state-dict keys one to one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pipeline.core.errors import UnknownNameError


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_planes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_planes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        # torchvision (and hence R3M) put the stride on the 3x3 conv ("ResNet v1.5").
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


@dataclass(frozen=True)
class ResNetSpec:
    block: type[BasicBlock] | type[Bottleneck]
    layers: tuple[int, int, int, int]

    @property
    def feature_dim(self) -> int:
        return 512 * self.block.expansion


RESNET_SPECS: dict[str, ResNetSpec] = {
    "resnet18": ResNetSpec(BasicBlock, (2, 2, 2, 2)),
    "resnet34": ResNetSpec(BasicBlock, (3, 4, 6, 3)),
    "resnet50": ResNetSpec(Bottleneck, (3, 4, 6, 3)),
}


class ResNetTrunk(nn.Module):
    """A torchvision-layout ResNet whose ``fc`` is the identity: returns pooled features."""

    def __init__(self, spec: ResNetSpec):
        super().__init__()
        self.spec = spec
        self._in_planes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, spec.layers[0], stride=1)
        self.layer2 = self._make_layer(128, spec.layers[1], stride=2)
        self.layer3 = self._make_layer(256, spec.layers[2], stride=2)
        self.layer4 = self._make_layer(512, spec.layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Identity()  # R3M removes the classifier; no parameters, no state-dict keys

    @property
    def feature_dim(self) -> int:
        return self.spec.feature_dim

    def _make_layer(self, planes: int, blocks: int, stride: int) -> nn.Sequential:
        block = self.spec.block
        downsample = None
        if stride != 1 or self._in_planes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self._in_planes, planes * block.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self._in_planes, planes, stride, downsample)]
        self._in_planes = planes * block.expansion
        layers += [block(self._in_planes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def build_resnet(arch: str) -> ResNetTrunk:
    """``arch`` is one of ``resnet18``, ``resnet34``, ``resnet50``."""
    if arch not in RESNET_SPECS:
        raise UnknownNameError(f"unknown ResNet architecture {arch!r}; known: {', '.join(RESNET_SPECS)}")
    return ResNetTrunk(RESNET_SPECS[arch])
