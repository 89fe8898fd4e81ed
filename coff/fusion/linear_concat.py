from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from coff.registry import register


@dataclass
class FusedRows:
    """What fusing some superpoint rows produced: the new feature matrix and, per fused row, the MLP
    input ``[f3D, f2D]`` and output."""

    feats: torch.Tensor
    mlp_input: torch.Tensor
    fused: torch.Tensor


@register("fusion", "linear_concat")
class LinearConcatFusion(nn.Module):
    """CoFF stage-2 fusion (SPEC 7.2): ``f* = Linear([f3D_norm, f2D])`` for the chosen superpoints,
    replacing their rows. ``renormalize=False`` keeps the official unnormalised rows (SPEC 17.2)."""

    uses_images = True

    def __init__(self, geometric_dim: int | None = 256, image_dim: int = 256, output_dim: int | None = 256,
                 renormalize: bool = False):
        super().__init__()
        if geometric_dim is None or output_dim is None:  # null in a config: the model fills in its node width
            raise ValueError("linear_concat needs geometric_dim and output_dim (a model fills null ones with its node width)")
        if output_dim != geometric_dim:
            raise ValueError(f"fused rows replace geometric rows: output_dim ({output_dim}) must equal geometric_dim ({geometric_dim})")
        self.linear = nn.Linear(geometric_dim + image_dim, output_dim)
        self.renormalize = renormalize

    def forward(self, feats: torch.Tensor, nodes: torch.Tensor, image_feats: torch.Tensor) -> FusedRows:
        """``feats`` (N, C) normalised superpoint features; ``nodes`` (P,) rows to fuse (repeats allowed:
        the last one wins, as in the official CPU run); ``image_feats`` (P, D) their patch features."""
        mlp_input = torch.cat([feats[nodes], image_feats], dim=1)
        fused = self.linear(mlp_input)
        if self.renormalize:
            fused = nn.functional.normalize(fused, p=2, dim=1)
        last = _last_occurrence(nodes)
        out = feats.clone()
        out[nodes[last]] = fused[last]
        return FusedRows(out, mlp_input, fused)


def _last_occurrence(index: torch.Tensor) -> torch.Tensor:
    """Positions of the last occurrence of each distinct value of ``index``."""
    positions = torch.arange(index.numel(), device=index.device)
    last = torch.full((int(index.max()) + 1 if index.numel() else 0,), -1, dtype=torch.long, device=index.device)
    last.scatter_reduce_(0, index, positions, reduce="amax")
    return last[last >= 0]
