"""LCD's PatchNet autoencoder, CoFF's patch encoder E2D_2 (SPEC 6.2).

The module names follow LCD/OFF (``encoder.conv1`` ... ``decoder.bn4``), so an official CoFF state
dict's ``patchnet.*`` entries and LCD's ``model.pth['patchnet']`` load with the prefix stripped.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from coff.checkpoints.official import CheckpointError, fit_state_dict, load_torch_file
from coff.registry import register


class PatchNetEncoder(nn.Module):
    """(B, 64, 64, 3) HWC in [0, 1] -> (B, D): four 4x4/2 convs with BN + ReLU, then a 4x4/4 conv."""

    def __init__(self, embedding_size: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 32, 4, 2, 1)
        self.conv2 = nn.Conv2d(32, 64, 4, 2, 1)
        self.conv3 = nn.Conv2d(64, 128, 4, 2, 1)
        self.conv4 = nn.Conv2d(128, 256, 4, 2, 1)
        self.conv5 = nn.Conv2d(256, embedding_size, 4, 4, 0)
        self.bn1 = nn.BatchNorm2d(32)
        self.bn2 = nn.BatchNorm2d(64)
        self.bn3 = nn.BatchNorm2d(128)
        self.bn4 = nn.BatchNorm2d(256)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        x = patches.permute(0, 3, 1, 2)
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.relu(self.bn3(self.conv3(x)))
        x = F.relu(self.bn4(self.conv4(x)))
        return self.conv5(x).flatten(1)


class PatchNetDecoder(nn.Module):
    """(B, D) -> (B, 64, 64, 3) HWC: the encoder mirrored with transposed convs, sigmoid output."""

    def __init__(self, embedding_size: int = 256):
        super().__init__()
        self.deconv1 = nn.ConvTranspose2d(embedding_size, 256, 4, 4, 0)
        self.deconv2 = nn.ConvTranspose2d(256, 128, 4, 2, 1)
        self.deconv3 = nn.ConvTranspose2d(128, 64, 4, 2, 1)
        self.deconv4 = nn.ConvTranspose2d(64, 32, 4, 2, 1)
        self.deconv5 = nn.ConvTranspose2d(32, 3, 4, 2, 1)
        self.bn1 = nn.BatchNorm2d(256)
        self.bn2 = nn.BatchNorm2d(128)
        self.bn3 = nn.BatchNorm2d(64)
        self.bn4 = nn.BatchNorm2d(32)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = z[:, :, None, None]
        x = F.relu(self.bn1(self.deconv1(x)))
        x = F.relu(self.bn2(self.deconv2(x)))
        x = F.relu(self.bn3(self.deconv3(x)))
        x = F.relu(self.bn4(self.deconv4(x)))
        return torch.sigmoid(self.deconv5(x)).permute(0, 2, 3, 1)


@register("image_encoder", "lcd_patchnet")
class PatchNet(nn.Module):
    """LCD PatchNet autoencoder: ``forward(patches)`` -> (features (B, D), reconstruction (B, 64, 64, 3)).

    ``patches``: (B, 64, 64, 3) float32 RGB in [0, 1] (``ImagePatches.images``). Features are
    L2-normalised (eps 1e-12) when ``normalize``; the decoder reconstructs from the normalised
    features. ``checkpoint``: an LCD ``model.pth`` to initialise from (``load_lcd_checkpoint``).
    """

    def __init__(self, embedding_size: int = 256, normalize: bool = True, checkpoint: str | None = None):
        super().__init__()
        self.embedding_size = int(embedding_size)
        self.normalize = bool(normalize)
        self.encoder = PatchNetEncoder(self.embedding_size)
        self.decoder = PatchNetDecoder(self.embedding_size)
        if checkpoint is not None:
            load_lcd_checkpoint(self, checkpoint)

    def encode(self, patches: torch.Tensor) -> torch.Tensor:
        """Features only (the decoder skipped): what inference needs."""
        z = self.encoder(patches)
        return F.normalize(z, p=2, dim=1, eps=1e-12) if self.normalize else z

    def forward(self, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # OFF runs the decoder in every forward; its output feeds no loss (SPEC 6.2).
        z = self.encode(patches)
        return z, self.decoder(z)


def load_lcd_checkpoint(model: PatchNet, path: str | Path) -> None:
    """Load LCD's ``model.pth`` (a dict whose ``patchnet`` entry is the autoencoder's state dict)
    into ``model``; CheckpointError names missing, unexpected and mis-shaped keys."""
    checkpoint = load_torch_file(path, "LCD checkpoint")
    if not isinstance(checkpoint, Mapping) or not isinstance(checkpoint.get("patchnet"), Mapping):
        found = sorted(map(str, checkpoint)) if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise CheckpointError(f"LCD checkpoint {path}: expected a dict with a 'patchnet' state dict, found {found}")
    state = fit_state_dict(checkpoint["patchnet"], model, source=f"LCD checkpoint {path} ('patchnet')",
                           hint=f" (PatchNet, embedding_size {model.embedding_size})")
    model.load_state_dict(state, strict=True)

