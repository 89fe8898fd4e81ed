"""Pri3D's "Res50UNet": the frozen pixel-wise image encoder of CoFF stage 1 (SPEC 5.1).

A torchvision-layout ResNet-50 (v1.5, stride on the bottleneck's 3x3 conv, no avg-pool / fc) under
``encoder``, and four up-projection blocks plus a 1x1 head under ``decoder``; the state-dict names
are torchvision's (``encoder.layer1.0.downsample.0.weight``) and Pri3D's (``decoder.up1.conv1_2``),
392 keys in all. A 240x320 image gives a (C, 120, 160) feature map. Built without torchvision.

BatchNorm (SPEC 5.1, 17.21): the official extractor never calls ``eval()``, so every BN normalises
with the statistics of the single image being encoded. ``bn_mode="batch_stats"`` reproduces that
(each image of a batch runs alone); ``"running_stats"`` uses the checkpoint's running statistics.
Neither mode updates the running statistics (the official forwards do, but never read them back), so
switching modes later still sees the checkpoint's values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from coff.checkpoints import packaged_pixel_encoder
from coff.checkpoints.official import CheckpointError, fit_state_dict, load_torch_file
from coff.registry import register

BN_MODES = ("batch_stats", "running_stats")


class ModeBatchNorm2d(nn.BatchNorm2d):
    """``nn.BatchNorm2d`` (same parameters and buffers) whose statistics come from ``bn_mode``, not
    from ``train()`` / ``eval()``; the running statistics are never updated."""

    bn_mode = "batch_stats"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bn_mode == "batch_stats":
            return F.batch_norm(x, None, None, self.weight, self.bias, True, 0.0, self.eps)
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)


def _check_bn_mode(bn_mode: str) -> None:
    if bn_mode not in BN_MODES:
        raise ValueError(f"bn_mode must be one of {', '.join(BN_MODES)}, got {bn_mode!r}")


def _set_bn_mode(module: nn.Module, bn_mode: str) -> None:
    _check_bn_mode(bn_mode)
    for m in module.modules():
        if isinstance(m, ModeBatchNorm2d):
            m.bn_mode = bn_mode


def _conv(cin: int, cout: int, k: int, stride: int = 1, bias: bool = False) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=bias)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.conv1 = _conv(inplanes, planes, 1)
        self.bn1 = ModeBatchNorm2d(planes)
        self.conv2 = _conv(planes, planes, 3, stride)
        self.bn2 = ModeBatchNorm2d(planes)
        self.conv3 = _conv(planes, out, 1)
        self.bn3 = ModeBatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = (nn.Sequential(_conv(inplanes, out, 1, stride), ModeBatchNorm2d(out))
                           if stride != 1 or inplanes != out else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


class ResNet50Encoder(nn.Module):
    """ResNet-50 trunk; ``forward`` returns the outputs of layer1..layer4."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = ModeBatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i, (planes, blocks, stride) in enumerate(((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)), start=1):
            layers = [Bottleneck(inplanes, planes, stride)]
            inplanes = planes * Bottleneck.expansion
            layers += [Bottleneck(inplanes, planes) for _ in range(blocks - 1)]
            setattr(self, f"layer{i}", nn.Sequential(*layers))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        feats = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            feats.append(x)
        return feats


class UpProjection(nn.Module):
    """Bilinear resize (align_corners=True), then ReLU(branch A + branch B) with A = 5x5-BN-ReLU-3x3-BN
    and B = 5x5-BN (SPEC 5.1)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = _conv(cin, cout, 5)
        self.bn1 = ModeBatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv1_2 = _conv(cout, cout, 3)
        self.bn1_2 = ModeBatchNorm2d(cout)
        self.conv2 = _conv(cin, cout, 5)
        self.bn2 = ModeBatchNorm2d(cout)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        a = self.bn1_2(self.conv1_2(self.relu(self.bn1(self.conv1(x)))))
        b = self.bn2(self.conv2(x))
        return self.relu(a + b)


class UNetDecoder(nn.Module):
    def __init__(self, out_channels: int):
        super().__init__()
        self.up1 = UpProjection(2048, 1024)
        self.up2 = UpProjection(1024, 512)
        self.up3 = UpProjection(512, 256)
        self.up4 = UpProjection(256, 128)
        self.conv0 = nn.Conv2d(128, out_channels, 1, bias=True)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x1, x2, x3, x4 = feats
        y = self.up1(x4, x3.shape[-2:]) + x3
        y = self.up2(y, x2.shape[-2:]) + x2
        y = self.up3(y, x1.shape[-2:]) + x1
        y = self.up4(y, (2 * x1.shape[-2], 2 * x1.shape[-1]))
        return self.conv0(y)


@register("image_encoder", "pri3d_res50unet")
class Res50UNet(nn.Module):
    """(B, 3, 240, 320) preprocessed images -> (B, out_channels, 120, 160) feature maps.

    ``bn_mode``: ``"batch_stats"`` (official: per-image BatchNorm statistics, each image of the batch
    encoded alone) or ``"running_stats"``. ``checkpoint``: a Pri3D checkpoint to load (SPEC 5.1 key
    rule, see ``load_pri3d_checkpoint``), or a packaged coff model with this encoder written in.
    """

    def __init__(self, out_channels: int = 128, bn_mode: str = "batch_stats", checkpoint: str | None = None):
        super().__init__()
        _check_bn_mode(bn_mode)
        self.out_channels = int(out_channels)
        self.encoder = ResNet50Encoder()
        self.decoder = UNetDecoder(self.out_channels)
        self.bn_mode = bn_mode
        _set_bn_mode(self, bn_mode)
        self.load_report: CheckpointReport | None = None
        if checkpoint:
            loaded = load_torch_file(checkpoint, "Pri3D checkpoint")
            packaged = packaged_pixel_encoder(loaded, "pri3d_res50unet", checkpoint)
            if packaged is not None:
                self.load_state_dict(fit_state_dict(packaged, self, source=f"pri3d_res50unet of {checkpoint}"))
            else:
                self.load_report = load_pri3d_checkpoint(self, checkpoint, loaded)

    def set_bn_mode(self, bn_mode: str) -> None:
        _set_bn_mode(self, bn_mode)
        self.bn_mode = bn_mode

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
        if self.bn_mode == "batch_stats" and images.shape[0] > 1:
            # batching would pool the BN statistics over several images (SPEC 5.1)
            return torch.cat([self.decoder(self.encoder(img[None])) for img in images])
        return self.decoder(self.encoder(images))


@dataclass
class CheckpointReport:
    """What ``load_pri3d_checkpoint`` did: model keys loaded, checkpoint keys skipped (with why), and
    model keys the checkpoint did not provide."""

    path: str
    loaded: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"{self.path}: loaded {len(self.loaded)} tensors, skipped {len(self.skipped)} checkpoint keys, "
                 f"{len(self.missing)} model keys not in the checkpoint"]
        lines += [f"  skipped {k}: {why}" for k, why in self.skipped.items()]
        lines += [f"  not in checkpoint: {k}" for k in self.missing]
        return "\n".join(lines)


def load_pri3d_checkpoint(model: nn.Module, path: str | Path, checkpoint=None) -> CheckpointReport:
    """Load a Pri3D checkpoint as the official ``resume_checkpoint`` does (SPEC 5.1): the state dict is
    under key ``model``; each key loses its first 9 characters (``backbone.``) and is loaded only if
    the stripped name exists in ``model`` with the same shape; everything else is skipped."""
    if checkpoint is None:  # else: already read from path
        checkpoint = load_torch_file(path, "Pri3D checkpoint")
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("model"), dict):
        found = sorted(checkpoint)[:10] if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise CheckpointError(f"{path}: a Pri3D checkpoint is a dict with the state dict under 'model'; found {found}")
    own = model.state_dict()
    report = CheckpointReport(str(path))
    accepted = {}
    for key, value in checkpoint["model"].items():
        name = key[9:]
        if name not in own:
            report.skipped[key] = f"no model key '{name}'"
        elif not isinstance(value, torch.Tensor) or value.shape != own[name].shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            report.skipped[key] = f"shape {shape} != model {tuple(own[name].shape)}"
        else:
            accepted[name] = value
            report.loaded.append(name)
    model.load_state_dict(accepted, strict=False)
    report.missing = [k for k in own if k not in accepted]
    return report
