"""Planar ("ambiguous geometry") subsets of a benchmark in OFF's layout (SPEC 13).

For every pair of ``<root>/metadata/<benchmark>.pkl``: the plane-inlier ratio ``r`` of the pair's
overlap (``coff.data.planar.planar_score``, seeded); pairs with ``r >= tau2`` make the subset
``<name>`` (default ``<benchmark>_planar``), written as the official files are:

* ``<root>/metadata/<name>.pkl`` (GeoTransformer format, pairs grouped by scene in first-seen order);
* ``<root>/metadata/benchmarks/<name>/<scene>/gt.log``: header ``ref src <running count>`` (count
  1, 2, ... per scene; ``src ref <count>`` for ScanNet++), matrix = the pkl transform;
* ``.../gt.info``: the original benchmark's block of each pair, copied (where the original has one).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from coff.data.benchmark import LogEntry, read_gt_info, write_gt_info, write_gt_log
from coff.data.datasets.metadata import MetadataError, load_pairs, pair_transform, write_pairs
from coff.data.datasets.threedmatch import read_fragment, resolve_fragment
from coff.data.planar import planar_score


@dataclass
class PlanarSubsetResult:
    """What ``make_planar_subset`` found and wrote; ``scores`` has one row per input pair."""

    name: str
    num_pairs: int
    kept: list[dict]
    scores: list[dict] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)

    def per_scene(self) -> dict[str, tuple[int, int]]:
        """{scene: (planar pairs, pairs)} in input order."""
        counts: dict[str, list[int]] = {}
        for row in self.scores:
            c = counts.setdefault(row["scene"], [0, 0])
            c[0] += int(row["planar"])
            c[1] += 1
        return {scene: (a, b) for scene, (a, b) in counts.items()}


def make_planar_subset(root: str | Path, benchmark: str, *, name: str | None = None, tau1: float = 0.1,
                       tau2: float = 0.7, overlap_radius: float = 0.1, iterations: int = 1000, seed: int = 0,
                       drop_full_overlap: bool = False, ref_first: bool = True, overwrite: bool = False,
                       progress: bool = False) -> PlanarSubsetResult:
    """Score every pair of ``benchmark`` and write the planar subset (module docstring).

    ``tau1``: plane inlier distance (m); ``tau2``: minimum inlier ratio (0.7; 0.8 for IndoorLRS);
    ``overlap_radius``: the overlap's nearest-neighbour radius (m); ``seed``: the RANSAC seed of every
    pair (OFF's RANSAC is unseeded, so the released subsets may differ near the threshold).
    ``drop_full_overlap``: skip pairs whose stored overlap is exactly 1 (OFF's IndoorLRS script).
    ``ref_first``: gt.log headers ``ref src`` (3DMatch, IndoorLRS); False: ``src ref`` (ScanNet++).
    """
    from tqdm import tqdm

    root = Path(root)
    name = name or f"{benchmark}_planar"
    if name == benchmark:
        raise ValueError(f"the subset name {name!r} is the benchmark's own name; it would overwrite the benchmark")
    metadata_dir = root / "metadata"
    source_pkl = metadata_dir / f"{benchmark}.pkl"
    out_pkl = metadata_dir / f"{name}.pkl"
    out_dir = metadata_dir / "benchmarks" / name
    existing = [p for p in (out_pkl, out_dir) if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(map(str, existing))} already exist(s); pass overwrite to replace")
    pairs = load_pairs(source_pkl)
    if not pairs:
        raise MetadataError(f"{source_pkl}: holds no pairs")

    result = PlanarSubsetResult(name, len(pairs), [])
    for entry in tqdm(pairs, desc=f"planar {benchmark}", unit="pair", disable=not progress):
        ref, _, _ = read_fragment(resolve_fragment(root / "data", entry["pcd0"]), False)
        src, _, _ = read_fragment(resolve_fragment(root / "data", entry["pcd1"]), False)
        score = planar_score(ref, src, pair_transform(entry), overlap_radius=overlap_radius, plane_threshold=tau1,
                             iterations=iterations, seed=seed)
        full = entry["overlap"] is not None and entry["overlap"] >= 1.0
        planar = score >= tau2 and not (drop_full_overlap and full)
        result.scores.append({"scene": entry["scene_name"], "ref": entry["frag_id0"], "src": entry["frag_id1"],
                              "score": score, "planar": planar})
        if planar:
            result.kept.append(entry)

    scenes = list(dict.fromkeys(e["scene_name"] for e in pairs))
    kept = [e for scene in scenes for e in result.kept if e["scene_name"] == scene]
    result.kept = kept
    if out_dir.exists():
        shutil.rmtree(out_dir)
    for scene in scenes:
        entries = [e for e in kept if e["scene_name"] == scene]
        if not entries:
            continue
        ids = [(e["frag_id0"], e["frag_id1"]) if ref_first else (e["frag_id1"], e["frag_id0"]) for e in entries]
        log = [LogEntry(i, j, count, pair_transform(e)) for count, ((i, j), e) in enumerate(zip(ids, entries), 1)]
        write_gt_log(out_dir / scene / "gt.log", log)
        result.written.append(out_dir / scene / "gt.log")
        original_info = metadata_dir / "benchmarks" / benchmark / scene / "gt.info"
        if original_info.is_file():
            blocks = {(b.i, b.j): b for b in read_gt_info(original_info)}
            missing = [ij for ij in ids if ij not in blocks]
            if missing:
                raise MetadataError(f"{original_info}: no information-matrix block for pairs {missing[:5]} of {source_pkl}")
            write_gt_info(out_dir / scene / "gt.info", [blocks[ij] for ij in ids])
            result.written.append(out_dir / scene / "gt.info")
    write_pairs(out_pkl, kept)
    result.written.append(out_pkl)
    return result
