"""Fine matching inside superpoint patch pairs (SPEC 8.6-8.7): learnable-dustbin Sinkhorn and the
mutual top-k extraction of dense correspondences."""

from __future__ import annotations

import torch
from torch import nn

from coff.containers import Correspondences

MASKED_SCORE = 1e12


class LearnableSinkhorn(nn.Module):
    """Log-domain optimal transport with a dustbin row/column holding the learnable ``dustbin_score``
    (``alpha`` in the paper's code, init 1.0)."""

    def __init__(self, num_iterations: int = 100):
        super().__init__()
        self.num_iterations = num_iterations
        self.dustbin_score = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor) -> torch.Tensor:
        """``scores`` (P, M, N), masks (P, M) / (P, N) -> log-assignment (P, M+1, N+1)."""
        p, m, n = scores.shape
        dev = scores.device
        false = torch.zeros((p, 1), dtype=torch.bool, device=dev)
        row_invalid = torch.cat([~row_masks, false], dim=1)  # the dustbin itself is never masked
        col_invalid = torch.cat([~col_masks, false], dim=1)
        padded = torch.cat(
            [torch.cat([scores, self.dustbin_score.expand(p, m, 1)], dim=-1), self.dustbin_score.expand(p, 1, n + 1)],
            dim=1,
        )
        padded = padded.masked_fill(row_invalid.unsqueeze(2) | col_invalid.unsqueeze(1), -MASKED_SCORE)

        num_rows, num_cols = row_masks.float().sum(1), col_masks.float().sum(1)
        norm = -torch.log(num_rows + num_cols)  # (P,)
        log_mu = torch.cat([norm.unsqueeze(1).expand(p, m), (torch.log(num_cols) + norm).unsqueeze(1)], dim=1)
        log_nu = torch.cat([norm.unsqueeze(1).expand(p, n), (torch.log(num_rows) + norm).unsqueeze(1)], dim=1)
        log_mu = log_mu.masked_fill(row_invalid, -MASKED_SCORE)
        log_nu = log_nu.masked_fill(col_invalid, -MASKED_SCORE)

        u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
        for _ in range(self.num_iterations):
            u = log_mu - torch.logsumexp(padded + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(padded + u.unsqueeze(2), dim=1)
        return padded + u.unsqueeze(2) + v.unsqueeze(1) - norm.reshape(p, 1, 1)


class MutualTopKExtractor:
    """Dense correspondences from the assignment: entries among the top-k of their row and (if
    ``mutual``) of their column, above ``confidence_threshold``, between valid points (SPEC 8.7)."""

    def __init__(self, topk: int = 3, confidence_threshold: float = 0.05, mutual: bool = True, use_dustbin: bool = False,
                 use_global_score: bool = False):
        self.topk, self.confidence_threshold, self.mutual = topk, confidence_threshold, mutual
        self.use_dustbin, self.use_global_score = use_dustbin, use_global_score

    @torch.no_grad()
    def __call__(self, log_assignment, ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks,
                 node_scores: torch.Tensor | None = None) -> Correspondences:
        """``use_global_score`` multiplies each patch pair's scores by its superpoint score ``node_scores``."""
        scores = torch.exp(log_assignment if self.use_dustbin else log_assignment[:, :-1, :-1])
        k_row, k_col = min(self.topk, scores.shape[2]), min(self.topk, scores.shape[1])
        row_top, row_idx = scores.topk(k=k_row, dim=2)
        col_top, col_idx = scores.topk(k=k_col, dim=1)
        row_marks = torch.zeros_like(scores).scatter_(2, row_idx, row_top) > self.confidence_threshold
        col_marks = torch.zeros_like(scores).scatter_(1, col_idx, col_top) > self.confidence_threshold
        corr = (row_marks & col_marks) if self.mutual else (row_marks | col_marks)
        if self.use_dustbin:
            corr = corr[:, :-1, :-1]
            scores = scores[:, :-1, :-1]
        if self.use_global_score:
            scores = scores * node_scores.reshape(-1, 1, 1)
        corr &= ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1)
        patch, ref_pos, src_pos = torch.nonzero(corr, as_tuple=True)  # row-major: patches contiguous
        return Correspondences(
            ref_points=ref_knn_points[patch, ref_pos],
            src_points=src_knn_points[patch, src_pos],
            scores=scores[patch, ref_pos, src_pos],
            patch_index=patch,
        )
