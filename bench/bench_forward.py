"""Benchmark of the learned model's forward pass on the GeoTransformer parity fixture pair.

Run from the repository root::

    PYTHONPATH=. python bench/bench_forward.py [--repeats 5] [--threads 2] [--fixture DIR] [--device cpu]

Builds the model from the fixture's config.json and official weights, then times
``model(pyramid)`` in eval mode under ``torch.no_grad()`` on the fixture's own pyramid: one warm-up,
then ``--repeats`` timed runs. Prints each run, the median, and the process's peak RSS (which also
counts the model and the loaded fixture). The official code took 6.72 s (median of 3, 2 threads)
on this machine kind.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from tests.fixture_utils import load_fixture  # noqa: E402

DEFAULT_FIXTURE = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared")) / "fixtures" / "geotransformer_3dmatch"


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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fixture", type=Path, default=DEFAULT_FIXTURE)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    fixture = load_fixture(args.fixture.resolve())
    model = fixture.model.to(args.device)
    runs = time_forward(model, fixture.pyramid.to(args.device), args.repeats)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"forward ({args.device}, {args.threads} threads): runs {[round(r, 3) for r in runs]} s; "
          f"median {statistics.median(runs):.3f} s; peak RSS {peak_mib:.0f} MiB")
    if args.device.startswith("cuda"):
        print(f"peak CUDA memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
