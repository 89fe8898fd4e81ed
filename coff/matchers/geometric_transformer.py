"""Geometric Transformer on superpoints (SPEC 8.3): geometric structure embedding, RPE self-attention
and sequential cross-attention."""

from __future__ import annotations

import math

import torch
from torch import nn

from coff.matchers.partition import pairwise_sq_distance


class SinusoidalEmbedding(nn.Module):
    """Sinusoidal embedding of a scalar, sin/cos *interleaved* (channel 2m = sin, 2m+1 = cos)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding needs an even dimension, got {dim}")
        self.dim = dim
        self.register_buffer("div_term", torch.exp(torch.arange(0, dim, 2).float() * (-math.log(10000.0) / dim)))

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        omegas = x.reshape(-1, 1) * self.div_term.reshape(1, -1)
        embedding = torch.empty((omegas.shape[0], self.dim // 2, 2), dtype=omegas.dtype, device=omegas.device)
        torch.sin(omegas, out=embedding[:, :, 0])
        torch.cos(omegas, out=embedding[:, :, 1])
        return embedding.reshape(*x.shape, self.dim)


class FirstMaximum(torch.autograd.Function):
    """The elementwise maximum of k tensors with the gradient of ``torch.stack(xs).max(0)`` (all of
    it to the first maximal input: at a tie, as on the diagonal i = j where every angle is 0, the
    official max gives it to neighbour 0), without building the stack: a running maximum and the
    index of the winner (uint8), a third of the memory and time of the stacked max and its backward."""

    @staticmethod
    def forward(ctx, *inputs: torch.Tensor) -> torch.Tensor:
        result = inputs[0]
        winner = torch.zeros(result.shape, dtype=torch.uint8, device=result.device) if any(ctx.needs_input_grad) else None
        for k, other in enumerate(inputs[1:], start=1):
            greater = other > result  # strictly: a tie keeps the earlier input
            result = torch.where(greater, other, result)
            if winner is not None:
                winner.masked_fill_(greater, k)
        ctx.save_for_backward(winner)
        ctx.count = len(inputs)
        return result

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (winner,) = ctx.saved_tensors
        zero = grad.new_zeros(())
        return tuple(torch.where(winner == k, grad, zero) for k in range(ctx.count))


class GeometricStructureEmbedding(nn.Module):
    """``r_ij = proj_d(emb(d_ij / sigma_d)) + max_x proj_a(emb(angle_ijx / sigma_a))`` over the k
    nearest other superpoints x of i."""

    def __init__(self, hidden_dim: int = 256, sigma_d: float = 0.2, sigma_a: float = 15.0, angle_k: int = 3,
                 reduction_a: str = "max"):
        super().__init__()
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        self.sigma_d, self.sigma_a, self.angle_k, self.reduction_a = sigma_d, sigma_a, angle_k, reduction_a
        self.factor_a = 180.0 / (sigma_a * math.pi)
        self.embedding = SinusoidalEmbedding(hidden_dim)
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    @torch.no_grad()
    def indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance indices (N, N) and angle indices (N, N, k) of superpoints ``points`` (N, 3)."""
        n = points.shape[0]
        if n <= self.angle_k:
            raise ValueError(f"the geometric embedding needs more than angle_k={self.angle_k} superpoints, got {n}")
        dist = torch.sqrt(pairwise_sq_distance(points, points))
        # the k+1 smallest distances, the first assumed to be the point itself
        knn = dist.topk(k=self.angle_k + 1, dim=1, largest=False)[1][:, 1:]
        ref_vectors = (points[knn] - points.unsqueeze(1)).unsqueeze(1).expand(n, n, self.angle_k, 3)
        anchor_vectors = (points.unsqueeze(0) - points.unsqueeze(1)).unsqueeze(2).expand(n, n, self.angle_k, 3)
        sin = torch.linalg.norm(torch.cross(ref_vectors, anchor_vectors, dim=-1), dim=-1)
        cos = torch.sum(ref_vectors * anchor_vectors, dim=-1)
        return dist / self.sigma_d, torch.atan2(sin, cos) * self.factor_a

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        d_indices, a_indices = self.indices(points)
        d_embedding = self.proj_d(self.embedding(d_indices))
        if self.reduction_a == "mean":
            return d_embedding + self.proj_a(self.embedding(a_indices)).mean(dim=2)
        per_neighbour = (self.proj_a(self.embedding(a_indices[:, :, k].contiguous())) for k in range(self.angle_k))
        if torch.is_grad_enabled():
            return d_embedding + FirstMaximum.apply(*per_neighbour)
        # inference: a running maximum holds one projection at a time
        a_embedding = next(per_neighbour)
        for other in per_neighbour:
            a_embedding = torch.maximum(a_embedding, other)
        return d_embedding + a_embedding


class MultiHeadAttention(nn.Module):
    """Multi-head attention; with ``relative=True`` adds the geometric term ``q·proj_p(r_ij)``."""

    def __init__(self, dim: int, num_heads: int, relative: bool):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden dim {dim} is not divisible by {num_heads} heads")
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.proj_q = nn.Linear(dim, dim)
        self.proj_k = nn.Linear(dim, dim)
        self.proj_v = nn.Linear(dim, dim)
        self.proj_p = nn.Linear(dim, dim) if relative else None

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (..., N, H*C) -> (H, ..., N, C)
        return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim).movedim(-2, 0)

    def _geometric_scores(self, q: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """``q_hn · proj_p(r_nm)_h`` (SPEC 8.3). Training: in the official order, so that training
        follows the official trajectory (tests/tools/test_run_train_fixture.py; the regrouped sum
        drifts to 1.8e-4 in 9 Adam steps). Inference: as ``(W_h^T q_hn) · r_nm + q_hn · b_h``, the same
        sum regrouped, which never builds the (N, M, dim) projection of the embedding, the costliest
        product of the transformer (forward parity 1e-5, tests/matchers)."""
        if torch.is_grad_enabled():
            return torch.einsum("hnc,hnmc->hnm", q, self._heads(self.proj_p(embedding)))  # p: (H, N, M, C)
        weight = self.proj_p.weight.reshape(self.num_heads, self.head_dim, -1)  # (H, C, D)
        bias = self.proj_p.bias.reshape(self.num_heads, self.head_dim)  # (H, C)
        projected = torch.matmul(q, weight)  # (H, N, D)
        scores = torch.matmul(projected.transpose(0, 1), embedding.transpose(1, 2)).transpose(0, 1)  # (H, N, M)
        return scores + torch.einsum("hnc,hc->hn", q, bias).unsqueeze(-1)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, embedding: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = self._heads(self.proj_q(x)), self._heads(self.proj_k(memory)), self._heads(self.proj_v(memory))
        scores = torch.einsum("hnc,hmc->hnm", q, k)
        if self.proj_p is not None:
            if embedding is None:
                raise ValueError("relative (RPE) attention needs the geometric embedding")
            scores = scores + self._geometric_scores(q, embedding)
        attention = torch.softmax(scores / self.head_dim**0.5, dim=-1)
        hidden = torch.matmul(attention, v)  # (H, N, C)
        return hidden.movedim(0, -2).reshape(x.shape[0], -1)


class TransformerLayer(nn.Module):
    """Post-norm attention + FFN block: ``y = LN(x + W h)``, ``out = LN(y + FFN(y))``."""

    def __init__(self, dim: int, num_heads: int, relative: bool):
        super().__init__()
        self.attention = MultiHeadAttention(dim, num_heads, relative)
        self.attention_proj = nn.Linear(dim, dim)
        self.attention_norm = nn.LayerNorm(dim)
        self.ffn_expand = nn.Linear(dim, 2 * dim)
        self.ffn_squeeze = nn.Linear(2 * dim, dim)
        self.ffn_norm = nn.LayerNorm(dim)

    def forward(self, x, memory, embedding=None):
        y = self.attention_norm(x + self.attention_proj(self.attention(x, memory, embedding)))
        return self.ffn_norm(y + self.ffn_squeeze(torch.relu(self.ffn_expand(y))))


class UnfusedLinear(nn.Linear):
    """Product, then bias (not one fused addmm). The official model feeds the backbone's non-contiguous
    (1, N, C) features to ``in_proj``, which torch computes this way; for C = 1024 the two orders differ
    in the last bits."""

    def forward(self, x):
        return torch.matmul(x, self.weight.t()) + self.bias


class GeometricTransformer(nn.Module):
    """``in_proj`` -> blocks of RPE self-attention / cross-attention -> ``out_proj``.

    Cross blocks are sequential (SPEC 18.6): ref attends to src first, then src attends to the
    *updated* ref.
    """

    def __init__(self, input_dim: int, hidden_dim: int = 256, output_dim: int = 256, num_heads: int = 4,
                 blocks=("self", "cross", "self", "cross", "self", "cross"), sigma_d: float = 0.2,
                 sigma_a: float = 15.0, angle_k: int = 3, reduction_a: str = "max"):
        super().__init__()
        unknown = [b for b in blocks if b not in ("self", "cross")]
        if unknown:
            raise ValueError(f"transformer blocks must be 'self' or 'cross', got {unknown}")
        self.blocks = list(blocks)
        self.embedding = GeometricStructureEmbedding(hidden_dim, sigma_d, sigma_a, angle_k, reduction_a)
        self.in_proj = UnfusedLinear(input_dim, hidden_dim)
        self.layers = nn.ModuleList(TransformerLayer(hidden_dim, num_heads, relative=b == "self") for b in self.blocks)
        self.out_proj = nn.Linear(hidden_dim, output_dim)

    def forward(self, ref_points, src_points, ref_feats, src_feats):
        ref_embedding, src_embedding = self.embedding(ref_points), self.embedding(src_points)
        ref, src = self.in_proj(ref_feats), self.in_proj(src_feats)
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                ref, src = layer(ref, ref, ref_embedding), layer(src, src, src_embedding)
            else:
                ref = layer(ref, src)
                src = layer(src, ref)
        return self.out_proj(ref), self.out_proj(src)
