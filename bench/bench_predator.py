"""Benchmark of the Predator forward on its parity fixture pair (3DLoMatch redkitchen 34 -> 21).

Run from the repository root::

    PYTHONPATH=. python bench/bench_predator.py [--repeats 5] [--threads 2] [--fixture DIR] [--device cpu]

The network (``PredatorModel.backbone``) with the fixture's recipe weights, in eval mode under
``torch.no_grad()`` with deterministic algorithms, on the fixture's own pyramid; one warm-up, then
``--repeats`` timed runs; prints every run, the median, the peak RSS, and whether the outputs are still
bit-identical to the official ones (descriptors, overlap and saliency scores). The official forward on
this pair: 6.12 s, median of 5 on an idle machine of this kind (2 threads, deterministic algorithms;
issue E). The sampling + RANSAC that follow are timed separately (``--ransac``).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
for path in (REPO_ROOT, REPO_ROOT / "bench"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_pyramid import fixture_parser, peak_rss_mib  # noqa: E402
from tests.fixture_utils import load_predator_fixture  # noqa: E402

OFFICIAL_FORWARD_S = 6.12


def main() -> int:
    parser = fixture_parser(__doc__.split("\n\n")[0], "predator_3dmatch")
    parser.add_argument("--ransac", action="store_true", help="also time sampling + RANSAC (5000 points, 50k iterations)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    fixture = load_predator_fixture(args.fixture.resolve())
    model = fixture.model.to(args.device)
    pyramid = fixture.pyramid.to(args.device)
    feats = model.input_features(pyramid)
    print(f"fixture {args.fixture.name}: {pyramid.points[0].shape[0]} points; {args.threads} threads; {args.device}")
    runs = []
    with torch.no_grad():
        for i in range(args.repeats + 1):
            start = time.perf_counter()
            out = model.backbone(feats, pyramid)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            if i:
                runs.append(time.perf_counter() - start)
    median = statistics.median(runs)
    print(f"forward: runs [{', '.join(f'{r:.3f}' for r in runs)}] s; median {median:.3f} s "
          f"({median / OFFICIAL_FORWARD_S:.2f}x the official {OFFICIAL_FORWARD_S} s); peak RSS {peak_rss_mib():.0f} MiB")
    n_tgt = int(pyramid.lengths[0][0])
    official_order = {name: torch.cat([t[n_tgt:], t[:n_tgt]]).cpu().numpy()
                      for name, t in (("feats_f", out.feats), ("scores_overlap", out.overlap), ("scores_saliency", out.saliency))}
    exact = (np.array_equal(official_order["feats_f"][::2], fixture.outputs["feats_f_rows_step2"])
             and all(np.array_equal(official_order[k], fixture.outputs[k]) for k in ("scores_overlap", "scores_saliency")))
    print(f"outputs bit-identical to the official: {exact}")
    if args.ransac:
        with torch.no_grad():
            start = time.perf_counter()
            result = model(pyramid)
            total = time.perf_counter() - start
        print(f"forward + sampling + RANSAC: {total:.3f} s; success {result.registration_success} "
              f"({result.registration_reason or 'ok'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
