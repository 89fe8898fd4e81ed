"""Benchmark of the geometric core on the GeoTransformer parity fixture pair (3DMatch redkitchen 0/6):
(a) our pyramid build and (b) the learned model's forward pass.

Run from the repository root::

    PYTHONPATH=. python bench/bench_core.py [--repeats 5] [--threads 2] [--fixture DIR] [--device cpu]

(a) ``coff.data.build_pyramid`` on the fixture's level-0 ref/src points; (b) the model built from the
fixture's config.json and official weights, ``model(pyramid)`` in eval mode under ``torch.no_grad()``
on the fixture's own pyramid. Each: one warm-up, then ``--repeats`` timed runs; prints every run, the
median and the process's peak RSS after each part (the second includes the model and the fixture).
The official code took 0.25 s (pipeline) and 6.72 s (forward) here (2 threads, median of 3).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
for path in (REPO_ROOT, REPO_ROOT / "bench"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_pyramid import fixture_parser, peak_rss_mib, time_pyramid  # noqa: E402
from tests.fixture_utils import load_fixture  # noqa: E402



def time_forward(model, pyramid, repeats: int = 5, warmup: int = 1) -> list[float]:
    runs = []
    with torch.no_grad():
        for i in range(warmup + repeats):
            start = time.perf_counter()
            model(pyramid)
            if pyramid.points[0].is_cuda:
                torch.cuda.synchronize()
            if i >= warmup:
                runs.append(time.perf_counter() - start)
    return runs


def _report(name: str, runs: list[float]) -> None:
    print(f"{name}: runs [{', '.join(f'{r:.3f}' for r in runs)}] s; median {statistics.median(runs):.3f} s; "
          f"peak RSS so far {peak_rss_mib():.0f} MiB")


def main() -> int:
    parser = fixture_parser(__doc__.split("\n\n")[0], "geotransformer_3dmatch")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    fixture = load_fixture(args.fixture.resolve())
    ref, src = (t.numpy() for t in fixture.pyramid.split(0, fixture.pyramid.points[0]))
    print(f"fixture {args.fixture.name}: ref {len(ref)}, src {len(src)} points; {args.threads} threads; {args.device}")
    _report("(a) pyramid build", time_pyramid(ref, src, repeats=args.repeats,
                                               neighbor_limits=fixture.model.pyramid_settings.neighbor_limits)["runs_s"])
    model = fixture.model.to(args.device)
    _report("(b) model forward", time_forward(model, fixture.pyramid.to(args.device), args.repeats))
    if args.device.startswith("cuda"):
        print(f"peak CUDA memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
