"""Benchmark of the data pipeline: ``coff.data.build_pyramid`` on one ref/src pair (3DMatch config).

Run from the repository root::

    PYTHONPATH=. python bench/bench_pyramid.py [--repeats 7] [--pair DIR]

``DIR`` holds ``ref.npy`` / ``src.npy`` (default: ``$COFF_SHARED_DIR/data/geotransformer_demo``, with
``COFF_SHARED_DIR`` defaulting to ``../shared`` beside the repository). Prints the per-run wall times, their median
(after one warm-up run), the CPU time per run and the peak RSS of the process. Importable: ``time_pyramid`` does
the timing and nothing runs at import.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from coff.data import build_pyramid  # noqa: E402

DEFAULT_PAIR = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared")) / "data" / "geotransformer_demo"


def time_pyramid(ref: np.ndarray, src: np.ndarray, repeats: int = 7, warmup: int = 1, **kwargs) -> dict:
    """Time ``build_pyramid(ref, src, **kwargs)``: ``warmup`` untimed runs, then ``repeats`` timed ones.

    Returns ``{"runs_s": [...], "median_s", "min_s", "cpu_s_per_run", "levels": [[n_ref, n_src], ...]}``.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    pyramid = None
    for _ in range(warmup):
        pyramid = build_pyramid(ref, src, **kwargs)
    runs = []
    cpu0 = time.process_time()
    for _ in range(repeats):
        t0 = time.perf_counter()
        pyramid = build_pyramid(ref, src, **kwargs)
        runs.append(time.perf_counter() - t0)
    cpu = (time.process_time() - cpu0) / repeats
    return {
        "runs_s": runs,
        "median_s": statistics.median(runs),
        "min_s": min(runs),
        "cpu_s_per_run": cpu,
        "levels": [p.tolist() for p in pyramid.lengths],
    }


def fixture_parser(description: str, fixture: str, repeats: int = 5) -> argparse.ArgumentParser:
    """The options every fixture benchmark takes: ``--fixture`` (default ``shared/fixtures/<fixture>``),
    ``--repeats``, ``--threads``, ``--device``."""
    shared = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared"))
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--fixture", type=Path, default=shared / "fixtures" / fixture)
    parser.add_argument("--repeats", type=int, default=repeats)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    return parser


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports ru_maxrss in KiB, macOS in bytes)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 1024


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed runs (default 7, at least 5 recommended)")
    parser.add_argument("--pair", type=Path, default=DEFAULT_PAIR, help="folder with ref.npy and src.npy")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    try:  # imported lazily by the first search; import it here so the baseline RSS below includes it
        import open3d.core  # noqa: F401
    except ImportError:  # pragma: no cover
        pass
    ref = np.load(args.pair / "ref.npy").astype(np.float32)
    src = np.load(args.pair / "src.npy").astype(np.float32)
    rss_before = peak_rss_mib()
    result = time_pyramid(ref, src, repeats=args.repeats)
    print(f"pair: {args.pair} (ref {len(ref)}, src {len(src)} points); levels {result['levels']}")
    print(f"torch threads: {torch.get_num_threads()}; cpu count: {os.cpu_count()}")
    print("build_pyramid runs [s]: " + ", ".join(f"{t:.4f}" for t in result["runs_s"]))
    print(f"build_pyramid median: {result['median_s']:.4f} s  (min {result['min_s']:.4f} s, "
          f"CPU {result['cpu_s_per_run']:.4f} s/run, {len(result['runs_s'])} runs after 1 warm-up)")
    print(f"peak RSS: {peak_rss_mib():.1f} MiB (after imports of torch/numpy/open3d and loading the pair: "
          f"{rss_before:.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
