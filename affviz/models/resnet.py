"""ResNet-18 and ResNet-50 with torchvision's state-dict names, and the reference ports' image encoder (no
torchvision import). ResNet-50 (``Bottleneck`` blocks, the stride on the 3x3 conv) is IAG-Net 2D's backbone.

IAG-Net (``yyvhang/IAGNet``, ``model/IAGNet.py``) and GREAT (``yawen-shao/GREAT_code``, ``model/GREAT.py``) share
one ``Img_Encoder``: ``self.model = torchvision.models.resnet18()`` (its ``relu`` replaced by a non-inplace ReLU,
which holds no weights), called as ``conv1 -> bn1 -> relu -> maxpool -> layer1..layer4``; ``avgpool`` and ``fc``
are never called, but ``fc`` (Linear 512 -> 1000) stays in the module and so in every reference checkpoint
(``img_encoder.model.fc.weight`` / ``.bias``). :class:`ImgEncoder` reproduces that wrapper (``img_encoder.model.*``)
and returns the layer4 map, (B, 512, H/32, W/32) — (B, 512, 7, 7) at 224 x 224.

:class:`ResNet18` follows torchvision's layout: ``conv1`` 7x7/2 (no bias), ``bn1``, max-pool 3x3/2 (padding 1),
``layer1..4`` of two ``BasicBlock`` s each (3x3 convs without bias, the stride on the first conv of a block,
``downsample.0`` 1x1 conv + ``downsample.1`` BatchNorm where the shape changes), BatchNorm eps 1e-5.
"""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

__all__ = ["BasicBlock", "ResNet18", "ImgEncoder", "Bottleneck", "ResNet50"]


class BasicBlock(nn.Module):
    """torchvision's ``BasicBlock`` (expansion 1): names ``conv1, bn1, conv2, bn2, downsample.{0,1}``."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 with torchvision's module names (``conv1, bn1, layer1..4, fc``; ``relu``, ``maxpool``,
    ``avgpool`` hold no weights). :meth:`features` returns the layer4 map; :meth:`forward` the 1000 logits."""

    def __init__(self, num_classes: int = 1000):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU()  # the references replace torchvision's inplace ReLU by this one
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, num_classes)
        for m in self.modules():  # torchvision's initialisation (only matters for random-weight builds)
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def features(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) normalised images -> layer4 map (B, 512, H/32, W/32)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.avgpool(self.features(x)).flatten(1))


class ImgEncoder(nn.Module):
    """The references' ``Img_Encoder``: ``model`` = ResNet-18 (state dict ``model.*`` including the unused ``fc``);
    forward -> layer4 map (B, 512, 7, 7) for 224 x 224 inputs."""

    def __init__(self):
        super().__init__()
        self.model = ResNet18()

    def forward(self, img: Tensor) -> Tensor:
        return self.model.features(img)


class Bottleneck(nn.Module):
    """torchvision's ``Bottleneck`` (expansion 4, stride on ``conv2``): ``conv1..3, bn1..3, downsample.{0,1}``."""

    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int = 1):
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU()
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False),
                                            nn.BatchNorm2d(out_ch))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet50(nn.Module):
    """ResNet-50 with torchvision's names; :meth:`levels` -> [Res_1, Res_2, Res_3, Res_4] (strides 4 .. 32).
    ``fc`` is kept (unused) so torchvision's ImageNet state dict loads strictly."""

    def __init__(self, base_width: int = 64, blocks: Sequence[int] = (3, 4, 6, 3), num_classes: int = 1000):
        super().__init__()
        if len(blocks) != 4 or min(blocks) < 1 or base_width < 1:
            raise ValueError(f"ResNet needs 4 stages of >= 1 block and a positive width, got {blocks}, {base_width}")
        w = int(base_width)
        self.conv1 = nn.Conv2d(3, w, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = w
        for i, n in enumerate(blocks):
            width = w * 2 ** i
            layers = [Bottleneck(in_ch, width, 1 if i == 0 else 2)]
            in_ch = width * Bottleneck.expansion
            layers += [Bottleneck(in_ch, width) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        self.channels = [w * 2 ** i * Bottleneck.expansion for i in range(4)]
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(in_ch, num_classes)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def levels(self, x: Tensor) -> list[Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = []
        for name in ("layer1", "layer2", "layer3", "layer4"):
            x = getattr(self, name)(x)
            out.append(x)
        return out

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.avgpool(self.levels(x)[-1]).flatten(1))
