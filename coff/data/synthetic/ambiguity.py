"""Is a benchmark ambiguous the intended way? Geometry alone should fail on the planar pairs, colour
should not.

For every test pair of ``metadata/3DMatch.pkl`` and ``3DLoMatch.pkl`` (planar: ``planar_score >=
0.7``, SPEC 13):

* **FPFH + RANSAC** (``coff.models.classical.FeatureMatchingPipeline``, defaults) on the stored 2.5 cm
  points; a pair is registered when the mean distance between the source points under the estimate
  and under the ground truth is below 0.2 m (the paper's recall criterion);
* **ICP started near the truth**: the ground truth perturbed by ``rotation_deg`` (3) about a random
  axis and ``translation_m`` (0.1) in a random direction, refined by Open3D's
  ``registration_colored_icp`` (geometry + the fragments' ``rgb``, ``lambda_geometric`` 0.5) and, for
  comparison, by point-to-plane ICP (geometry only), both at 10, 5 and 2.5 cm (correspondences within
  1.5 voxels); converged when within ``converged_deg`` / ``converged_m`` (2 degrees, 5 cm) of the truth.

    python -m coff.data.synthetic.ambiguity ROOT [--pkl 3DMatch --pkl 3DLoMatch] [--max-pairs N] [--seed S]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coff.data.datasets.metadata import safe_unpickle
from coff.data.fragments.pairs import read_fragment_points


def transform_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of ``estimate`` against ``truth``."""
    cos = (np.trace(estimate[:3, :3].T @ truth[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def perturbed(truth: np.ndarray, rng: np.random.Generator, rotation_deg: float, translation_m: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(np.radians(rotation_deg) * axis / np.linalg.norm(axis)).as_matrix()
    delta[:3, 3] = translation_m * direction / np.linalg.norm(direction)
    return delta @ truth


def _cloud(xyz: np.ndarray, rgb: np.ndarray | None, voxel: float):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    if rgb is not None:
        cloud.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    return cloud


def refine(ref: tuple[np.ndarray, np.ndarray | None], src: tuple[np.ndarray, np.ndarray | None], start: np.ndarray,
           colored: bool, scales: tuple[float, ...] = (0.1, 0.05, 0.025), lambda_geometric: float = 0.5) -> np.ndarray:
    """Coarse-to-fine ICP of src onto ref from ``start``: coloured (Open3D's colored ICP, needs rgb;
    ``lambda_geometric`` weighs geometry against colour) or point-to-plane; correspondences within
    1.5 voxels at each scale. None when a level finds no correspondence."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    transform = start
    for voxel in scales:
        target, source = _cloud(*ref, voxel), _cloud(*src, voxel)
        criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=50)
        estimation = (reg.TransformationEstimationForColoredICP(lambda_geometric=lambda_geometric) if colored
                      else reg.TransformationEstimationPointToPlane())
        try:
            icp = reg.registration_colored_icp if colored else reg.registration_icp
            transform = icp(source, target, 1.5 * voxel, transform, estimation, criteria).transformation
        except RuntimeError:  # Open3D: "No correspondences found"
            return None
    return transform


@dataclass
class PairCheck:
    scene: str
    ref: int
    src: int
    benchmark: str
    overlap: float
    planar_score: float
    fpfh_registered: bool
    colored_icp_converged: bool
    point_to_plane_converged: bool

    @property
    def planar(self) -> bool:
        return self.planar_score >= 0.7


@dataclass
class AmbiguityReport:
    pairs: list[PairCheck] = field(default_factory=list)

    def rates(self, planar: bool, benchmark: str | None = None) -> dict[str, float]:
        chosen = [p for p in self.pairs if p.planar == planar and (benchmark is None or p.benchmark == benchmark)]
        n = len(chosen)
        mean = (lambda key: float(np.mean([getattr(p, key) for p in chosen])) if n else float("nan"))
        return {"pairs": n, "fpfh_ransac_recall": mean("fpfh_registered"),
                "colored_icp_converged": mean("colored_icp_converged"),
                "point_to_plane_icp_converged": mean("point_to_plane_converged")}

    def summary(self) -> str:
        lines = [f"{'subset':<28}{'pairs':>6}{'FPFH+RANSAC RR':>16}{'colour ICP':>12}{'pt-plane ICP':>14}"]
        for benchmark in (None, *sorted({p.benchmark for p in self.pairs})):
            for planar in (True, False):
                r = self.rates(planar, benchmark)
                name = f"{benchmark or 'all'} {'planar' if planar else 'non-planar'}"
                lines.append(f"{name:<28}{r['pairs']:>6}{r['fpfh_ransac_recall']:>16.3f}"
                             f"{r['colored_icp_converged']:>12.3f}{r['point_to_plane_icp_converged']:>14.3f}")
        return "\n".join(lines)


def check_ambiguity(root: str | Path, *, pkls: tuple[str, ...] = ("3DMatch", "3DLoMatch"), max_pairs: int | None = None,
                    seed: int = 0, rotation_deg: float = 3.0, translation_m: float = 0.1, converged_deg: float = 2.0,
                    converged_m: float = 0.05, recall_m: float = 0.2, progress: bool = True) -> AmbiguityReport:
    """Run the checks of the module docstring on the pairs of ``metadata/<pkl>.pkl`` under ``root``
    (the first ``max_pairs`` of each, in pkl order)."""
    from tqdm import tqdm

    from coff.models.classical import FeatureMatchingPipeline

    root = Path(root)
    pairs = []
    for benchmark in pkls:
        path = root / "metadata" / f"{benchmark}.pkl"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: benchmark metadata not found")
        entries = safe_unpickle(path)  # plain containers and numpy arrays only: a pickle can run code
        pairs += [(benchmark, e) for e in entries[:max_pairs]]
    pipeline = FeatureMatchingPipeline()
    report = AmbiguityReport()
    cache: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}

    def load(name: str):
        if name not in cache:
            cache[name] = read_fragment_points(root / "data" / name.replace(".pth", ".npz"))
        return cache[name]

    for k, (benchmark, entry) in enumerate(tqdm(pairs, desc="ambiguity check", unit="pair", disable=not progress)):
        ref, src = load(entry["pcd0"]), load(entry["pcd1"])
        truth = np.eye(4)
        truth[:3, :3], truth[:3, 3] = entry["rotation"], entry["translation"]
        estimate = pipeline.register_points(ref[0], src[0]).estimate.transform.numpy().astype(np.float64)
        points = src[0].astype(np.float64)
        gap = np.linalg.norm(points @ estimate[:3, :3].T + estimate[:3, 3] - (points @ truth[:3, :3].T + truth[:3, 3]), axis=1)
        start = perturbed(truth, np.random.default_rng([seed, k]), rotation_deg, translation_m)
        converged = []
        for colored in (True, False):
            refined = refine(ref, src, start, colored)
            errors = transform_errors(refined, truth) if refined is not None else (np.inf, np.inf)
            converged.append(errors[0] < converged_deg and errors[1] < converged_m)
        report.pairs.append(PairCheck(entry["scene_name"], entry["frag_id0"], entry["frag_id1"], benchmark,
                                      float(entry["overlap"]), float(entry.get("planar_score", float("nan"))),
                                      bool(gap.mean() < recall_m), *converged))
    return report


def main(argv: list[str] | None = None) -> int:
    import coff  # noqa: F401  (loads libusb before open3d)

    parser = argparse.ArgumentParser(prog="python -m coff.data.synthetic.ambiguity", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="benchmark root (threedmatch layout, with planar_score in the pkls)")
    parser.add_argument("--pkl", action="append", dest="pkls", metavar="NAME",
                        help="metadata pkl to check (repeatable; default: 3DMatch and 3DLoMatch)")
    parser.add_argument("--max-pairs", type=int, help="at most this many pairs per pkl")
    parser.add_argument("--seed", type=int, default=0, help="seed of the ICP start perturbations")
    args = parser.parse_args(argv)
    pkls = tuple(args.pkls) if args.pkls else ("3DMatch", "3DLoMatch")
    print(check_ambiguity(args.root, pkls=pkls, max_pairs=args.max_pairs, seed=args.seed).summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
