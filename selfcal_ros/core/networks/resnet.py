"""ResNet-18/34/50 encoders with torchvision's state_dict names (conv1, bn1, layerN.i.convK, ...downsample.0/1).

The classifier (avgpool + fc) is dropped: the encoder returns the five feature maps a U-Net decoder needs.
A torchvision ImageNet state_dict loads from a local file (its fc.* keys are ignored); nothing is downloaded.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn

from selfcal_ros.errors import UserError

# (block type, blocks per stage) from He et al. 2016, table 1.
ARCHITECTURES: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)), 50: ("bottleneck", (3, 4, 6, 3))}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_ch, ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    """torchvision's v1.5 bottleneck: the stride sits on the 3x3 conv."""

    expansion = 4

    def __init__(self, in_ch: int, ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.conv3 = nn.Conv2d(ch, ch * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(ch * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_ch, ch * 4, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def _downsample(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


class ResnetEncoder(nn.Module):
    """ResNet feature encoder.

    forward(x (B, 3 * num_input_images, H, W) in [0, 1]) -> 5 features at strides 2, 4, 8, 16, 32 with
    `num_ch_enc` channels ([64, 64, 128, 256, 512] for 18/34, [64, 256, 512, 1024, 2048] for 50).
    """

    def __init__(self, num_layers: int = 18, num_input_images: int = 1, weights_path: str | Path | None = None,
                 width: float = 1.0) -> None:
        """`width` multiplies every stage's channels (1.0 = torchvision's ResNet; < 1 gives a lighter encoder that
        ImageNet weights cannot initialise, e.g. the bundled default model)."""
        super().__init__()
        if num_layers not in ARCHITECTURES:
            raise UserError(f"ResNet-{num_layers} is not supported (choose 18, 34 or 50)")
        if not 0.0 < width <= 4.0:
            raise UserError(f"encoder width multiplier must be in (0, 4], got {width}")
        kind, blocks = ARCHITECTURES[num_layers]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.num_layers, self.num_input_images, self.width = num_layers, num_input_images, width
        stage_ch = [max(8, int(round(c * width))) for c in (64, 128, 256, 512)]
        self.conv1 = nn.Conv2d(3 * num_input_images, stage_ch[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stage_ch[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = stage_ch[0]
        for i, (ch, n) in enumerate(zip(stage_ch, blocks)):
            layers = []
            for j in range(n):
                layers.append(block(in_ch, ch, (1 if i == 0 else 2) if j == 0 else 1))
                in_ch = ch * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        e = block.expansion
        self.num_ch_enc = [stage_ch[0]] + [c * e for c in stage_ch]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if weights_path is not None:
            self.load_torchvision(weights_path)

    def load_torchvision(self, path: str | Path) -> None:
        """Load a local torchvision ResNet state_dict; conv1 is repeated over input images and divided by their count."""
        path = Path(path)
        if self.width != 1.0:
            raise UserError(f"ImageNet weights fit only a full-width encoder (width 1.0, not {self.width})")
        if not path.is_file():
            raise UserError(f"encoder weights not found: {path}")
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unreadable file is the user's mistake
            raise UserError(f"{path} is not a torch state_dict: {type(e).__name__}") from None
        if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
            sd = sd["state_dict"]
        if not isinstance(sd, dict):
            raise UserError(f"{path} does not hold a state_dict")
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
        own = self.state_dict()
        missing = sorted(set(own) - set(sd))
        unexpected = sorted(set(sd) - set(own))
        if missing or unexpected:
            raise UserError(f"{path} is not a ResNet-{self.num_layers} state_dict "
                            f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        w = sd["conv1.weight"]
        if self.num_input_images > 1 and w.shape[1] == 3:
            # Monodepth2: the pose encoder sees n stacked RGB frames; keep the response to a static scene equal.
            sd["conv1.weight"] = torch.cat([w] * self.num_input_images, 1) / self.num_input_images
        bad = [k for k in own if own[k].shape != sd[k].shape]
        if bad:
            raise UserError(f"{path}: shape mismatch for {bad[:3]} (is it ResNet-{self.num_layers}?)")
        self.load_state_dict(sd)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - 0.45) / 0.225  # Monodepth2's input normalisation
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [f0, f1, f2, f3, self.layer4(f3)]
