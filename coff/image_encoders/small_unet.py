"""A light U-Net pixel encoder for CPU training: the contract of ``pri3d_res50unet`` (a preprocessed
(B, 3, H, W) image in [0, 1] -> a (B, C, H/2, W/2) map, i.e. 120x160 for 240x320) at about 1/50
of its size (3.5 M parameters with the default widths, vs 175 M).

Encoder: a stride-2 stem and three stride-2 stages of two residual blocks (ResNet basic blocks);
decoder: bilinear upsampling to the skip's size, concatenation, two 3x3 convs per level, back to
the stem's resolution; a 1x1 head. GroupNorm instead of BatchNorm, so a batch of one image trains
and every image is encoded independently of the others in its batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coff.checkpoints import packaged_pixel_encoder
from coff.checkpoints.official import fit_state_dict, load_torch_file, read_state_dict
from coff.registry import register


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


def _conv_norm_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), _norm(cout), nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv_norm_relu(cin, cout, stride)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm(cout)
        self.shortcut = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))
                         if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm2(self.conv2(self.conv1(x))) + self.shortcut(x))


class UpBlock(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.convs = nn.Sequential(_conv_norm_relu(cin + cskip, cout), _conv_norm_relu(cout, cout))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.convs(torch.cat([x, skip], dim=1))


@register("image_encoder", "small_unet")
class SmallUNet(nn.Module):
    """(B, 3, H, W) -> (B, out_channels, ceil(H/2), ceil(W/2)); ``widths`` = channels of the stem and
    of the three encoder stages; ``checkpoint``: a saved state dict (or ``{"model": state_dict}``), or a
    packaged coff model with this encoder written in (``coff.checkpoints.packaged_pixel_encoder``)."""

    def __init__(self, out_channels: int = 128, widths: tuple[int, int, int, int] = (32, 64, 128, 256),
                 checkpoint: str | None = None):
        super().__init__()
        if len(widths) != 4:
            raise ValueError(f"widths must list 4 channel counts (stem + 3 stages), got {widths}")
        w0, w1, w2, w3 = (int(w) for w in widths)
        self.out_channels = int(out_channels)
        self.stem = nn.Sequential(_conv_norm_relu(3, w0, 2), _conv_norm_relu(w0, w0))
        self.stages = nn.ModuleList(
            nn.Sequential(BasicBlock(cin, cout, 2), BasicBlock(cout, cout)) for cin, cout in ((w0, w1), (w1, w2), (w2, w3)))
        self.ups = nn.ModuleList([UpBlock(w3, w2, w2), UpBlock(w2, w1, w1), UpBlock(w1, w0, w0)])
        self.head = nn.Conv2d(w0, self.out_channels, 1)
        if checkpoint:
            loaded = load_torch_file(checkpoint, "small_unet checkpoint")
            state = packaged_pixel_encoder(loaded, "small_unet", checkpoint)
            self.load_state_dict(fit_state_dict(read_state_dict(loaded) if state is None else state, self,
                                                source=f"small_unet checkpoint {checkpoint}"))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
        skips = [self.stem(images)]
        for stage in self.stages:
            skips.append(stage(skips[-1]))
        x = skips.pop()
        for up in self.ups:
            x = up(x, skips.pop())
        return self.head(x)
