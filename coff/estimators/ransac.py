"""RANSAC on putative correspondences, through Open3D's ``registration_ransac_based_on_correspondence``.

As in GeoTransformer's evaluation helper, the correspondence points themselves are the two clouds
handed to Open3D (correspondence k pairs src row k with ref row k). Open3D 0.20 then scores a
hypothesis by its *fitness*: the fraction of src correspondence points with *any* ref correspondence
point within ``distance_threshold`` (a KD-tree search per hypothesis), and stops early once
``confidence`` is reached for the observed correspondence inlier ratio. (The official helper passes
``num_iterations`` as the confidence, which disables the early stop; ``confidence=1.0`` does the same.)

Reproducibility (measured with open3d 0.20 on 2 cores): Open3D draws the samples from its global
random engine (seeded here with ``seed`` before every call) on TBB worker threads, which
``OMP_NUM_THREADS`` does not limit. With several threads the early stop races: 30 repeats of one
call on 500 synthetic correspondences gave 3 different transforms (also with OMP_NUM_THREADS=1),
while ``confidence=1.0`` (no early stop) gave one. ``deterministic=True`` (the default) therefore runs
the call on one Open3D thread (``open3d.utility.set_max_threads(1)``, then the previous limit
again; an Open3D without that function runs as it is): then every repeat, in one process and across
processes, gave the same transform; on the 3DMatch demo pair that costs 0.15 s instead of 0.10 s per
call. The inlier refits usually reach the same fixed point
even from different RANSAC hypotheses.
"""

from __future__ import annotations

import numpy as np
import torch

from coff.containers import Correspondences, TransformEstimate
from coff.estimators.procrustes import apply_transform, degeneracy, weighted_procrustes
from coff.registry import register


@register("estimator", "ransac")
class RANSACEstimator:
    """``distance_threshold`` (m): inlier residual, also the inlier threshold of ``num_inliers``;
    ``max_iterations``, ``confidence``, ``ransac_n``: Open3D's RANSAC criteria and sample size
    (official: 50,000 iterations of 3-point samples); ``seed``: Open3D's global random seed, set before
    each call; ``edge_length_threshold``: reject a sample before scoring it unless its pairwise
    distances agree between src and ref to this ratio (Open3D's edge-length checker, with the distance
    checker at ``distance_threshold``; GeoTransformer's feature-RANSAC uses 0.9; None: no checkers, as
    the official correspondence RANSAC, which scored every hypothesis and took 40-110 s instead of
    0.1 s on the demo pair's 2,400 FPFH matches); ``refine_iterations``: at most this many Procrustes refits on
    the correspondences within ``distance_threshold`` of the current estimate, until the inlier set
    stops changing (0: Open3D's 3-point hypothesis as it is; refits took the 3DMatch demo pair from
    1-4.5 to 1.2 degrees for every seed); ``min_inliers``: fewer inliers marks the result failed (a low bar:
    wrong FPFH solutions on a hard 3DLoMatch pair still had up to 33); ``min_inlier_ratio``: so does a
    smaller fraction of the correspondences agreeing with the estimate (0: no such rule);
    ``deterministic``: see above; ``rank_rtol``: relative tolerance of the collinearity check.

    Correspondences that carry the clouds they were drawn from (``ref_cloud`` / ``src_cloud``, e.g.
    Predator's sampled points) are handed to Open3D as those clouds with the index pairs, so that a
    hypothesis is scored against the whole ref cloud: Open3D's feature-matching RANSAC, as Predator
    runs it (``registration_ransac_based_on_feature_matching`` finds the same pairs and then calls this).
    """

    def __init__(self, distance_threshold: float = 0.05, max_iterations: int = 50000, confidence: float = 0.999,
                 ransac_n: int = 3, seed: int = 7351, edge_length_threshold: float | None = 0.9,
                 refine_iterations: int = 20, min_inliers: int = 10, min_inlier_ratio: float = 0.0,
                 deterministic: bool = True, rank_rtol: float = 1e-6):
        if ransac_n < 3:
            raise ValueError(f"ransac_n must be >= 3 (a rigid transform needs 3 points), got {ransac_n}")
        if distance_threshold <= 0:
            raise ValueError(f"distance_threshold must be positive, got {distance_threshold}")
        self.distance_threshold = distance_threshold
        self.max_iterations = max_iterations
        self.confidence = confidence
        self.ransac_n = ransac_n
        self.seed = seed
        self.edge_length_threshold = edge_length_threshold
        self.refine_iterations = refine_iterations
        self.min_inliers = max(3, min_inliers)
        if not 0.0 <= min_inlier_ratio <= 1.0:
            raise ValueError(f"min_inlier_ratio must be in [0, 1], got {min_inlier_ratio}")
        self.min_inlier_ratio = float(min_inlier_ratio)
        self.deterministic = deterministic
        self.rank_rtol = rank_rtol

    @property
    def inlier_threshold(self) -> float:
        return self.distance_threshold

    def _open3d_ransac(self, src: np.ndarray, ref: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
        """Open3D's RANSAC on clouds ``src`` / ``ref`` with (src row, ref row) ``pairs`` (default: row k
        with row k)."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        checkers = []
        if self.edge_length_threshold is not None:
            checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(self.edge_length_threshold),
                        reg.CorrespondenceCheckerBasedOnDistance(self.distance_threshold)]
        if pairs is None:
            pairs = np.repeat(np.arange(src.shape[0], dtype=np.int32)[:, None], 2, axis=1)
        # open3d 0.20 has the process-wide limit; an Open3D without it runs (nondeterministically) as it is
        set_max_threads = getattr(o3d.utility, "set_max_threads", None) if self.deterministic else None
        if set_max_threads is not None:
            threads = o3d.utility.get_max_threads()
            set_max_threads(1)
        try:
            o3d.utility.random.seed(self.seed)
            result = reg.registration_ransac_based_on_correspondence(
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)),
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref)),
                o3d.utility.Vector2iVector(np.ascontiguousarray(pairs, dtype=np.int32)), self.distance_threshold,
                reg.TransformationEstimationPointToPoint(False), self.ransac_n, checkers,
                reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence))
        finally:
            if set_max_threads is not None:
                set_max_threads(threads)
        return np.array(result.transformation, dtype=np.float64)

    @torch.no_grad()
    def __call__(self, corr: Correspondences) -> TransformEstimate:
        device = corr.src_points.device
        src = corr.src_points.detach().to("cpu", torch.float64)
        ref = corr.ref_points.detach().to("cpu", torch.float64)
        if len(corr) < self.ransac_n:
            reason = f"only {len(corr)} correspondences (RANSAC with ransac_n={self.ransac_n} needs at least that many)"
        else:
            reason = degeneracy(corr.src_points, corr.ref_points, rtol=self.rank_rtol)
        if reason:
            return TransformEstimate(torch.eye(4, dtype=torch.float64, device=device), success=False, reason=reason,
                                     num_inliers=0)

        if corr.cloud_index is not None:
            clouds = [c.detach().to("cpu", torch.float64).numpy() for c in (corr.src_cloud, corr.ref_cloud)]
            pairs = corr.cloud_index.detach().cpu().numpy()[:, ::-1]  # (src row, ref row)
            transform = torch.from_numpy(self._open3d_ransac(*clouds, pairs))
        else:
            transform = torch.from_numpy(self._open3d_ransac(src.numpy(), ref.numpy()))
        inliers = self._inliers(src, ref, transform)
        for _ in range(self.refine_iterations):
            if degeneracy(src[inliers], ref[inliers], rtol=self.rank_rtol):
                break
            transform = weighted_procrustes(src[inliers], ref[inliers], eps=0.0)
            refitted = self._inliers(src, ref, transform)
            if torch.equal(refitted, inliers):
                break  # a fixed point: refitting on the same inliers gives the same transform
            inliers = refitted

        num_inliers = int(torch.count_nonzero(inliers))
        reason = ""
        if num_inliers < self.min_inliers:
            reason = f"only {num_inliers} correspondences agree with the RANSAC estimate (need >= {self.min_inliers})"
        elif num_inliers < self.min_inlier_ratio * len(corr):
            reason = (f"only {num_inliers} of {len(corr)} correspondences ({num_inliers / len(corr):.1%}) agree with "
                      f"the RANSAC estimate (need >= {self.min_inlier_ratio:.1%})")
        reason = reason or degeneracy(src[inliers], ref[inliers], rtol=self.rank_rtol)
        if reason:
            reason = f"no usable RANSAC consensus: {reason}"
        return TransformEstimate(transform.to(device), success=not reason, reason=reason, num_inliers=num_inliers)

    def _inliers(self, src: torch.Tensor, ref: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(ref - apply_transform(src, transform), dim=1) < self.distance_threshold
