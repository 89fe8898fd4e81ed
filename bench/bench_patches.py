"""Benchmark of the superpoint patch builder (``bbox_largest``, SPEC 6.1) on the coff_3dmatch fixture pair.

Run from the repository root::

    PYTHONPATH=. python bench/bench_patches.py [--repeats 7] [--threads 2] [--fixture DIR]

``DIR`` defaults to ``$COFF_SHARED_DIR/fixtures/coff_3dmatch`` (``COFF_SHARED_DIR`` defaults to
``../shared`` beside the repository). Times (a) the builder with the six colour images already in
memory, (b) the same reading them from disk (Pillow), and (c) the box geometry alone (projection,
masked min/max, view choice, no pixels); each one warm-up run, then ``--repeats`` timed runs, median
printed. The official per-superpoint loop took about 1.06 s here (data pipeline 1.31 s with patches
vs 0.25 s without, 2 threads). Importable: ``time_builder`` does the timing, nothing runs at import.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from coff.cross_modal.patches import LargestBoxPatchBuilder  # noqa: E402
from tests.cross_modal.test_patches import load_fixture_pair  # noqa: E402

DEFAULT_FIXTURE = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared")) / "fixtures" / "coff_3dmatch"
OFFICIAL_PATCH_S = 1.31 - 0.25


def time_builder(run: Callable[[], object], repeats: int = 7, warmup: int = 1) -> list[float]:
    """Wall times of ``repeats`` calls of ``run`` after ``warmup`` untimed ones."""
    runs = []
    for i in range(warmup + repeats):
        start = time.perf_counter()
        run()
        if i >= warmup:
            runs.append(time.perf_counter() - start)
    return runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fixture", type=Path, default=DEFAULT_FIXTURE)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pair = load_fixture_pair(args.fixture.resolve())
    builder = LargestBoxPatchBuilder()
    pyramid, ref_views, src_views = pair.pyramid, pair.ref_views, pair.src_views
    patches = builder(pyramid, ref_views, src_views, pair.ref_images, pair.src_images)
    print(f"fixture {args.fixture.name}: {int(pyramid.lengths[-1].sum())} superpoints, "
          f"{patches.lengths.tolist()} patches; {args.threads} threads")

    support, rows = pyramid.points[-2].numpy(), pyramid.subsampling[-1].numpy()
    n_support, n_nodes = int(pyramid.lengths[-2][0]), int(pyramid.lengths[-1][0])

    def geometry():
        builder._select(support[:n_support], rows[:n_nodes], ref_views)
        builder._select(support[n_support:], rows[n_nodes:] - n_support, src_views)

    cases = {
        "(a) patches, images in memory": lambda: builder(pyramid, ref_views, src_views, pair.ref_images, pair.src_images),
        "(b) patches, images read from disk": lambda: builder(pyramid, ref_views, src_views),
        "(c) boxes and view choice only": geometry,
    }
    for name, run in cases.items():
        runs = time_builder(run, args.repeats)
        print(f"{name}: runs [{', '.join(f'{r * 1e3:.1f}' for r in runs)}] ms; median {statistics.median(runs) * 1e3:.1f} ms")
    print(f"official per-superpoint loop: ~{OFFICIAL_PATCH_S:.2f} s (pipeline 1.31 s with patches vs 0.25 s without)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
