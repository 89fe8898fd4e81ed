"""Pair metadata of a scene's fragments: the overlap and ground truth of every pair, the benchmark
folders (``gt.log``, ``gt.info``, ``gt_overlap.log``, planar subsets), the metadata pkls and the split
files (SPEC 2.1, 13); and reading the written fragments back."""

from __future__ import annotations

import pickle
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coff.data.benchmark import (LogEntry, information_matrix, overlap_ratio, write_gt_info, write_gt_log,
                                 write_overlap_log)
from coff.data.fragments.frames import FrameError, read_pose
from coff.data.fragments.progress import StepProgress
from coff.utils.atomic import atomic_path, atomic_write_text

BENCHMARKS = ("3DMatch", "3DLoMatch")
PLANAR_BENCHMARKS = ("3DMatch_planar", "3DLoMatch_planar")
SPLITS = ("train", "val", "test")


def data_folder(split: str) -> str:
    """Val fragments live under ``data/train`` (SPEC 2.1)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return "test" if split == "test" else "train"


@dataclass(frozen=True)
class PairRules:
    """Which pairs are kept: 3DMatch ``overlap > high``; 3DLoMatch ``low <= overlap <= high``
    (train/val: every pair with ``overlap >= low``); planar subsets ``planar_score >= planar_threshold``
    (SPEC 13)."""

    low: float = 0.1
    high: float = 0.3
    planar_threshold: float = 0.7

    def benchmark(self, overlap: float) -> str | None:
        if overlap > self.high:
            return "3DMatch"
        if overlap >= self.low:
            return "3DLoMatch"
        return None


def read_fragment_points(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """xyz (and rgb, if stored) of a fragment written here (.npz or .ply)."""
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            return archive["xyz"], (archive["rgb"] if "rgb" in archive.files else None)
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    return (np.asarray(cloud.points, dtype=np.float32),
            np.asarray(cloud.colors, dtype=np.float32) if cloud.has_colors() else None)


def read_info(path: Path) -> tuple[str, str, int, int]:
    """``<scene> <seq> <first> <last>`` from line 1 of a ``cloud_bin_<k>.info.txt``."""
    tokens = path.read_text().split("\n", 1)[0].split()
    try:
        return tokens[0], tokens[1], int(tokens[2]), int(tokens[3])
    except (IndexError, ValueError):
        raise FrameError(f"{path}: line 1 must be '<scene> <seq> <first frame> <last frame>', got {tokens}") from None


def _scene_fragments(root: Path, scene: str, split: str, fmt: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{k: (xyz, first-frame pose)} of the scene's complete fragments; the pose from the first view's
    ``.pose.txt`` in ``image/`` (full precision)."""
    folder = root / "data" / data_folder(split) / scene
    out = {}
    for info in sorted(folder.glob("cloud_bin_*.info.txt")):
        k = int(info.name[len("cloud_bin_"):-len(".info.txt")])
        points = info.with_name(f"cloud_bin_{k}.{fmt}")
        if not points.is_file():
            continue
        _, seq, first, _ = read_info(info)
        out[k] = (read_fragment_points(points)[0], read_pose(root / "image" / scene / seq / f"frame-{first:06d}.pose.txt"))
    return dict(sorted(out.items()))


def _may_overlap(ref: np.ndarray, src: np.ndarray, transform: np.ndarray, radius: float) -> bool:
    """False when the bounding boxes (src's aligned, ref's grown by ``radius``) are apart or a cloud is empty."""
    if len(ref) == 0 or len(src) == 0:
        return False
    corners = np.array(np.meshgrid(*zip(src.min(axis=0), src.max(axis=0)))).reshape(3, -1).T
    box = corners @ transform[:3, :3].T + transform[:3, 3]
    return bool(np.all(box.max(axis=0) >= ref.min(axis=0) - radius) and np.all(box.min(axis=0) <= ref.max(axis=0) + radius))


def scene_pairs(fragments: dict[int, tuple[np.ndarray, np.ndarray]], rules: PairRules = PairRules(),
                planar: bool = False,
                progress: StepProgress | None = None) -> tuple[list[tuple[int, int, float]], list[dict]]:
    """All pairs ``i < j``: their overlaps (``gt_overlap.log``: the fraction of fragment-i points
    within 3.75 cm of the aligned fragment j) and, for those with ``overlap >= rules.low``, a record
    ``{i, j, transform (j -> i), overlap[, planar_score]}``. ``transform = inv(P_i) @ P_j``.
    ``progress(stage, pair, pairs)`` is called per pair."""
    from coff.data.planar import planar_score

    ids = sorted(fragments)
    overlaps, kept = [], []
    total = len(ids) * (len(ids) - 1) // 2
    for a, i in enumerate(ids):
        ref, pose_i = fragments[i]
        inv_i = np.linalg.inv(pose_i)
        for j in ids[a + 1:]:
            if progress is not None:
                progress("overlap of pair", len(overlaps) + 1, total)
            src, pose_j = fragments[j]
            transform = inv_i @ pose_j
            overlap = overlap_ratio(ref, src, transform) if _may_overlap(ref, src, transform, 0.0375) else 0.0
            overlaps.append((i, j, overlap))
            if overlap >= rules.low:
                record = {"i": i, "j": j, "transform": transform, "overlap": overlap}
                if planar:
                    record["planar_score"] = planar_score(ref, src, transform)
                kept.append(record)
    return overlaps, kept


def _pkl_entry(scene: str, split: str, pair: dict) -> dict:
    # GeoTransformer metadata: paths relative to data/, always spelt .pth (OFF swaps in .npz)
    folder = data_folder(split)
    entry = {"pcd0": f"{folder}/{scene}/cloud_bin_{pair['i']}.pth", "pcd1": f"{folder}/{scene}/cloud_bin_{pair['j']}.pth",
             "rotation": np.array(pair["transform"][:3, :3], dtype=np.float64),
             "translation": np.array(pair["transform"][:3, 3], dtype=np.float64),
             "overlap": float(pair["overlap"]), "scene_name": scene, "frag_id0": int(pair["i"]), "frag_id1": int(pair["j"])}
    if "planar_score" in pair:
        entry["planar_score"] = float(pair["planar_score"])
    return entry


def _write_pkl(path: Path, scenes: set[str], entries: list[dict]) -> None:
    """Replace the entries of ``scenes`` in a metadata pkl (others kept), sorted by (scene, frag ids)."""
    from coff.data.datasets.metadata import safe_unpickle  # lazy: the dataset package is heavy to import

    existing = []
    if path.is_file():  # refuses globals other than numpy arrays: a pickle can run code when loaded
        existing = [e for e in safe_unpickle(path) if e["scene_name"] not in scenes]
    merged = sorted(existing + entries, key=lambda e: (e["scene_name"], e["frag_id0"], e["frag_id1"]))
    with atomic_path(path) as tmp:
        tmp.write_bytes(pickle.dumps(merged, protocol=4))


def _write_splits(root: Path, scene_splits: dict[str, str]) -> None:
    """Put each scene into ``metadata/split/<split>_3dmatch.txt`` (and out of the other splits)."""
    for name in SPLITS:
        path = root / "metadata" / "split" / f"{name}_3dmatch.txt"
        scenes = set(path.read_text().split()) if path.is_file() else set()
        new = (scenes - set(scene_splits)) | {s for s, split in scene_splits.items() if split == name}
        if new != scenes or not path.is_file():
            atomic_write_text(path, "".join(f"{s}\n" for s in sorted(new)))


@dataclass
class SceneMetadata:
    """One scene's pairs (``pairs``: the records of ``scene_pairs``) and its metadata pkl entries
    (``entries``: pkl name -> GeoTransformer-format dicts)."""

    scene: str
    split: str
    pairs: list[dict]
    entries: dict[str, list[dict]]


def scene_metadata(root: str | Path, scene: str, split: str, *, fmt: str = "npz", rules: PairRules = PairRules(),
                   planar: bool = False, progress: StepProgress | None = None) -> SceneMetadata:
    """Compute the pairs of ``scene``'s fragments under ``root``; for the test split also write its
    benchmark folders: ``gt.log`` (header ``i j n``, ``n`` = highest fragment id + 1), ``gt.info``,
    ``gt_overlap.log`` (every pair). ``planar``: score every kept pair (``planar_score`` in its pkl
    entry) and write the planar subsets (``gt.log`` header ``i j <running count>``, ``gt.info`` as for
    the full benchmark; SPEC 2.1, 13). The pkls and split files are ``write_metadata``'s."""
    root = Path(root)
    fragments = _scene_fragments(root, scene, split, fmt)
    if not fragments:
        raise FrameError(f"{root / 'data' / data_folder(split) / scene}: no complete fragment")
    overlaps, pairs = scene_pairs(fragments, rules, planar, progress)
    if split != "test":
        return SceneMetadata(scene, split, pairs, {split: [_pkl_entry(scene, split, p) for p in pairs]})
    n = max(fragments) + 1
    subsets = {name: [p for p in pairs if rules.benchmark(p["overlap"]) == name] for name in BENCHMARKS}
    if planar:
        for name in BENCHMARKS:
            subsets[f"{name}_planar"] = [p for p in subsets[name] if p["planar_score"] >= rules.planar_threshold]
    for name, chosen in subsets.items():
        folder = root / "metadata" / "benchmarks" / name / scene
        infos = [information_matrix(fragments[p["i"]][0], fragments[p["j"]][0], p["transform"]) for p in chosen]
        counter = name.endswith("_planar")
        write_gt_log(folder / "gt.log", [LogEntry(p["i"], p["j"], c + 1 if counter else n, p["transform"])
                                         for c, p in enumerate(chosen)])
        write_gt_info(folder / "gt.info", [LogEntry(p["i"], p["j"], n, info) for p, info in zip(chosen, infos)])
        if not counter:
            write_overlap_log(folder / "gt_overlap.log", overlaps)
    return SceneMetadata(scene, split, pairs, {name: [_pkl_entry(scene, split, p) for p in chosen]
                                               for name, chosen in subsets.items()})


def write_metadata(root: str | Path, scenes: Sequence[SceneMetadata], names: Iterable[str] = ()) -> None:
    """Write the split files and metadata pkls for ``scenes`` (their entries replace theirs; other
    scenes' stay): ``train.pkl``, ``val.pkl``, ``3DMatch.pkl``, ``3DLoMatch.pkl`` (and the planar ones);
    the pkls in ``names`` are written even when they get no entry."""
    root = Path(root)
    _write_splits(root, {m.scene: m.split for m in scenes})
    names = sorted({name for m in scenes for name in m.entries} | set(names))
    written = {m.scene for m in scenes}
    for name in names:
        _write_pkl(root / "metadata" / f"{name}.pkl", written, [e for m in scenes for e in m.entries.get(name, [])])


def write_scene_metadata(root: str | Path, scene: str, split: str, *, fmt: str = "npz", rules: PairRules = PairRules(),
                         planar: bool = False, progress: StepProgress | None = None) -> list[dict]:
    """``scene_metadata`` and ``write_metadata`` for one scene; returns its kept pair records."""
    meta = scene_metadata(root, scene, split, fmt=fmt, rules=rules, planar=planar, progress=progress)
    write_metadata(root, [meta])
    return meta.pairs
