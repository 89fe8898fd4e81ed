"""Weighted Procrustes (SPEC 8.7) and small rigid-transform helpers.

Every transform maps src into ref (SPEC 1): ``p_ref = R p_src + t``; applied to row-vector points as
``p @ R^T + t``.
"""

from __future__ import annotations

import torch


def weighted_procrustes(src_points: torch.Tensor, ref_points: torch.Tensor, weights: torch.Tensor | None = None,
                        weight_threshold: float = 0.0, eps: float = 1e-5) -> torch.Tensor:
    """The rigid transform (4, 4) — or (B, 4, 4) for (B, N, 3) inputs — best mapping src onto ref.

    Follows the official GeoTransformer formula operation by operation (float32 parity): weights
    below ``weight_threshold`` are zeroed, ``w <- w / (sum w + eps)``, so the result is also defined
    for all-zero weights (then it is meaningless: check degeneracy first). The SVD runs on a CPU copy
    as in the official code; the result has the inputs' dtype and device.
    """
    batched = src_points.ndim == 3
    if not batched:
        src_points, ref_points = src_points.unsqueeze(0), ref_points.unsqueeze(0)
        if weights is not None:
            weights = weights.unsqueeze(0)
    if weights is None:
        weights = torch.ones_like(src_points[:, :, 0])
    weights = weights.to(src_points.dtype)
    weights = torch.where(torch.lt(weights, weight_threshold), torch.zeros_like(weights), weights)
    weights = weights / (torch.sum(weights, dim=1, keepdim=True) + eps)
    weights = weights.unsqueeze(2)  # (B, N, 1)

    src_centroid = torch.sum(src_points * weights, dim=1, keepdim=True)  # (B, 1, 3)
    ref_centroid = torch.sum(ref_points * weights, dim=1, keepdim=True)
    src_centered = src_points - src_centroid
    ref_centered = ref_points - ref_centroid

    H = src_centered.transpose(1, 2) @ (weights * ref_centered)  # (B, 3, 3) = sum w (y - ybar)(x - xbar)^T
    U, _, Vh = torch.linalg.svd(H.cpu())  # H = U S V^T
    Ut, V = U.transpose(1, 2), Vh.transpose(1, 2)
    eye = torch.eye(3, dtype=H.dtype).unsqueeze(0).repeat(H.shape[0], 1, 1)
    eye[:, -1, -1] = torch.sign(torch.det(V @ Ut))  # no reflections
    R = (V @ eye @ Ut).to(src_points.device)

    t = ref_centroid.transpose(1, 2) - R @ src_centroid.transpose(1, 2)  # (B, 3, 1)
    transform = torch.eye(4, dtype=src_points.dtype, device=src_points.device).repeat(H.shape[0], 1, 1)
    transform[:, :3, :3] = R
    transform[:, :3, 3] = t.squeeze(2)
    return transform if batched else transform.squeeze(0)


def apply_transform(points, transform):
    """``points @ R^T + t`` for points (..., N, 3) and a transform (4, 4) or (B, 4, 4).

    Works on torch tensors and on numpy arrays alike.
    """
    rotation = transform[..., :3, :3]
    translation = transform[..., None, :3, 3]
    return points @ rotation.swapaxes(-1, -2) + translation


def degeneracy(src_points: torch.Tensor, ref_points: torch.Tensor, weights: torch.Tensor | None = None,
               rtol: float = 1e-6) -> str:
    """Why a rigid transform cannot be determined from these correspondences ("" if it can).

    It can be when at least 3 correspondences have positive weight and both weighted, centred clouds
    have rank >= 2 (not all points coincident or on one line). A singular value counts as zero below
    ``rtol`` times the largest one, or below 10 rounding units of the input dtype at the cloud's
    distance from the origin (float32 points on a line far from the origin are not exactly collinear).
    """
    rounding = 10 * torch.finfo(src_points.dtype).eps if src_points.dtype.is_floating_point else 0.0
    src = src_points.detach().to("cpu", torch.float64)
    ref = ref_points.detach().to("cpu", torch.float64)
    w = torch.ones(src.shape[0], dtype=torch.float64) if weights is None else weights.detach().to("cpu", torch.float64)
    if not (torch.isfinite(src).all() and torch.isfinite(ref).all() and torch.isfinite(w).all()):
        return "the correspondences contain NaN or infinite coordinates or weights"
    w = w.clamp(min=0.0)
    num_positive = int(torch.count_nonzero(w))
    if num_positive < 3:
        return f"only {num_positive} correspondences with a positive weight (need >= 3)"
    w = w / w.sum()
    for name, points in (("src", src), ("ref", ref)):
        centroid = (w.unsqueeze(1) * points).sum(0)
        singular = torch.linalg.svdvals((points - centroid) * w.sqrt().unsqueeze(1))
        floor = rounding * float((w.unsqueeze(1) * points.square()).sum().sqrt())
        if float(singular[0]) <= floor:
            return f"all {name} correspondence points coincide"
        if float(singular[1]) <= max(rtol * float(singular[0]), floor):
            return f"the {name} correspondence points are collinear"
    return ""
