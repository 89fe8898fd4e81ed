"""Pair metadata of the benchmark datasets (SPEC 2.1-2.3): reading the ``.pkl`` files safely,
converting Predator's format to GeoTransformer's, writing them, and pairs straight from ``gt.log``.

The GeoTransformer format (what every loader here works with) is a list of dicts, one per pair:
``pcd0`` (ref fragment, relative to ``data/``), ``pcd1`` (src), ``rotation`` (3, 3) and
``translation`` (3,) mapping src into ref, ``overlap``, ``scene_name``, ``frag_id0``, ``frag_id1``.
Predator's format is a dict of parallel lists ``src``, ``tgt``, ``rot``, ``trans``, ``overlap`` with
``tgt = rot @ src + trans``, i.e. tgt = ref.
"""

from __future__ import annotations

import codecs
import collections
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np

from coff.data.benchmark import BenchmarkFileError, read_gt_log, read_overlap_log
from coff.utils.atomic import atomic_path


class MetadataError(ValueError):
    """Pair metadata that cannot be used; the message names the file and the problem."""


def _numpy_globals() -> dict[tuple[str, str], Any]:
    core = getattr(np, "_core", None) or np.core  # numpy 2 / numpy 1
    allowed = {}
    for package in ("numpy.core", "numpy._core"):  # files written by either numpy name the module their way
        allowed[(f"{package}.multiarray", "_reconstruct")] = core.multiarray._reconstruct
        allowed[(f"{package}.multiarray", "scalar")] = core.multiarray.scalar
        allowed[(f"{package}.numeric", "_frombuffer")] = core.numeric._frombuffer  # pickle protocol 5
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    return allowed


_SAFE_GLOBALS = {
    **_numpy_globals(),
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): codecs.encode,  # how protocol-2 pickles store bytes (numpy array data)
}


class _SafeUnpickler(pickle.Unpickler):
    """Builds only plain Python containers, numbers, strings and numpy arrays/scalars."""

    def __init__(self, file, source: Path):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str):
        try:
            return _SAFE_GLOBALS[(module, name)]
        except KeyError:
            raise MetadataError(
                f"{self.source}: refusing to unpickle '{module}.{name}': metadata files may hold only plain "
                f"Python containers, numbers, strings and numpy arrays (a pickle can run code when loaded, so "
                f"nothing else is built)") from None


def safe_unpickle(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise MetadataError(f"{path}: metadata file not found")
    try:
        with open(path, "rb") as f:
            return _SafeUnpickler(f, path).load()
    except MetadataError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as exc:
        raise MetadataError(f"{path}: not a readable pickle file ({type(exc).__name__}: {exc})") from None


def fragment_id(path: str) -> int:
    """The first integer in a fragment's file name (``cloud_bin_12.pth`` -> 12), as OFF's converter."""
    found = re.findall(r"\d+", Path(path).name)
    if not found:
        raise MetadataError(f"fragment path {path!r}: its file name holds no fragment number")
    return int(found[0])


def _describe(obj: Any) -> str:
    if isinstance(obj, dict):
        return f"a dict with keys {sorted(map(str, obj))[:12]}"
    if isinstance(obj, (list, tuple)):
        first = f", the first of type {type(obj[0]).__name__}" if obj else ""
        return f"a {type(obj).__name__} of {len(obj)} elements{first}"
    return f"a {type(obj).__name__}"


def _matrix(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise MetadataError(f"{what}: not numeric ({type(value).__name__})") from None
    if array.size != int(np.prod(shape)):
        raise MetadataError(f"{what}: expected shape {shape}, got {array.shape}")
    array = array.reshape(shape)  # Predator stores translations as (3, 1)
    if not np.isfinite(array).all():
        raise MetadataError(f"{what}: contains NaN or infinite values")
    return array


_GEOTRANSFORMER_KEYS = ("pcd0", "pcd1", "rotation", "translation")
_PREDATOR_KEYS = ("src", "tgt", "rot", "trans")


def _check_entry(entry: dict, source: str) -> dict:
    missing = [k for k in _GEOTRANSFORMER_KEYS if k not in entry]
    if missing:
        raise MetadataError(f"{source}: missing keys {missing} (has {sorted(map(str, entry))})")
    out = dict(entry)
    out["pcd0"], out["pcd1"] = str(entry["pcd0"]), str(entry["pcd1"])
    out["rotation"] = _matrix(entry["rotation"], (3, 3), f"{source}: rotation")
    out["translation"] = _matrix(entry["translation"], (3,), f"{source}: translation")
    out["scene_name"] = str(entry.get("scene_name") or Path(out["pcd0"]).parent.name)
    out["frag_id0"] = int(entry["frag_id0"]) if "frag_id0" in entry else fragment_id(out["pcd0"])
    out["frag_id1"] = int(entry["frag_id1"]) if "frag_id1" in entry else fragment_id(out["pcd1"])
    overlap = entry.get("overlap")
    out["overlap"] = None if overlap is None else float(overlap)
    return out


def predator_to_geotransformer(data: dict, source: str = "metadata") -> list[dict]:
    """Predator's dict of lists as GeoTransformer's list of dicts (OFF ``pkl_Predator2GeoTrans.py``:
    ``pcd0 = tgt``, ``pcd1 = src``, translation squeezed to (3,), scene = the folder of ``tgt``)."""
    lengths = {k: len(data[k]) for k in (*_PREDATOR_KEYS, "overlap") if k in data}
    if len(set(lengths.values())) != 1:
        raise MetadataError(f"{source}: Predator-format lists of different lengths {lengths}")
    overlaps = data.get("overlap")
    pairs = []
    for i in range(lengths["src"]):
        entry = {"pcd0": data["tgt"][i], "pcd1": data["src"][i], "rotation": data["rot"][i],
                 "translation": data["trans"][i], "overlap": None if overlaps is None else overlaps[i]}
        pairs.append(_check_entry(entry, f"{source}: pair {i}"))
    return pairs


def load_pairs(path: str | Path) -> list[dict]:
    """A metadata ``.pkl`` in either format, as checked GeoTransformer-format dicts (float64
    ``rotation`` (3, 3) and ``translation`` (3,), int fragment ids, ``overlap`` float or None)."""
    path = Path(path)
    data = safe_unpickle(path)
    if isinstance(data, list) and all(isinstance(e, dict) for e in data):
        return [_check_entry(e, f"{path}: pair {i}") for i, e in enumerate(data)]
    if isinstance(data, dict) and all(k in data for k in _PREDATOR_KEYS):
        return predator_to_geotransformer(data, str(path))
    raise MetadataError(
        f"{path}: unknown metadata format: found {_describe(data)}; expected a list of pair dicts "
        f"(GeoTransformer: {', '.join(_GEOTRANSFORMER_KEYS)}, ...) or a dict of lists (Predator: "
        f"{', '.join(_PREDATOR_KEYS)}, overlap)")


def write_pairs(path: str | Path, pairs: list[dict]) -> None:
    """Write GeoTransformer-format metadata (plain dicts, numpy float64 arrays), atomically."""
    out = []
    for p in pairs:
        entry = {"pcd0": p["pcd0"], "pcd1": p["pcd1"],
                 "rotation": np.asarray(p["rotation"], dtype=np.float64),
                 "translation": np.asarray(p["translation"], dtype=np.float64).reshape(3),
                 "overlap": p.get("overlap"), "scene_name": p["scene_name"],
                 "frag_id0": int(p["frag_id0"]), "frag_id1": int(p["frag_id1"])}
        out.append(entry)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        pickle.dump(out, f)


def pair_transform(entry: dict) -> np.ndarray:
    """The 4x4 src -> ref transform of a metadata entry."""
    transform = np.eye(4)
    transform[:3, :3] = entry["rotation"]
    transform[:3, 3] = entry["translation"]
    return transform


def pairs_from_gt_logs(benchmark_dir: str | Path, split: str = "test", fragment_name: str = "cloud_bin_{}.pth",
                       ref_first: bool = True) -> list[dict]:
    """GeoTransformer-format pairs from a benchmark folder ``<benchmark_dir>/<scene>/gt.log`` (scenes
    in sorted order, pairs in file order), for users who have the benchmark files but no ``.pkl``.

    ``ref_first``: a block ``i j`` maps j into i, so i is the ref (3DMatch, IndoorLRS); False for
    ScanNet++, whose block ``i j`` maps i into j (SPEC 1). Paths are ``<split>/<scene>/<fragment_name>``;
    ``overlap`` comes from ``gt_overlap.log`` where it exists (None otherwise). The transforms are
    the ``gt.log`` ones, not the slightly refined ``.pkl`` ones (SPEC 2.1).
    """
    benchmark_dir = Path(benchmark_dir)
    if not benchmark_dir.is_dir():
        raise MetadataError(f"{benchmark_dir}: benchmark folder not found")
    scenes = sorted(p for p in benchmark_dir.iterdir() if (p / "gt.log").is_file())
    if not scenes:
        raise MetadataError(f"{benchmark_dir}: no <scene>/gt.log below it")
    pairs = []
    for scene_dir in scenes:
        scene = scene_dir.name
        try:
            entries = read_gt_log(scene_dir / "gt.log")
            overlap_file = scene_dir / "gt_overlap.log"
            overlaps = read_overlap_log(overlap_file) if overlap_file.is_file() else {}
        except BenchmarkFileError as exc:
            raise MetadataError(str(exc)) from None
        for e in entries:
            ref, src = (e.i, e.j) if ref_first else (e.j, e.i)
            pairs.append({
                "pcd0": f"{split}/{scene}/{fragment_name.format(ref)}",
                "pcd1": f"{split}/{scene}/{fragment_name.format(src)}",
                "rotation": e.matrix[:3, :3].copy(), "translation": e.matrix[:3, 3].copy(),
                "overlap": overlaps.get((e.i, e.j)), "scene_name": scene, "frag_id0": ref, "frag_id1": src,
            })
    return pairs
