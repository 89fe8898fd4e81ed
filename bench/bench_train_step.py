"""Benchmark of one GeoTransformer training step on the official training fixture (3DMatch redkitchen
0/6, the official seed-0 weights and pyramid, the fixture's replayed fine targets).

Run from the repository root::

    PYTHONPATH=. python bench/bench_train_step.py [--repeats 5] [--threads 2] [--fixture DIR] [--device cpu] [--profile N]

What ``coff train``'s step does (the Lightning module's targets, ``training_forward``, the registered
loss, ``backward``), timed apart: (a) GT targets, (b) forward + loss, (c) backward, and (d) the step
as a whole (a-c plus the Adam update). Each: one warm-up step, then ``--repeats`` timed steps at the
fixture's initial weights (lr 0, so every step sees the same weights and inputs); prints each run and
the median. ``--profile N``: afterwards, the N most expensive operators of one step (torch.profiler,
self CPU time). ``--default-malloc``: without the allocator setting of the ``coff`` command
(``coff.utils.allocator``). Measured on 2026-12-17, idle, 2 threads, medians of 5: step 10.6 s
(forward + loss 4.6 s, backward 5.6 s); 14.8 s with ``--default-malloc``; before issue 12's changes
18.36 s; the official code 18.76 s for forward + backward here (median, interleaved with ours).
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

from bench_pyramid import fixture_parser, peak_rss_mib  # noqa: E402

from coff.tools.run_train_fixture import fixture_training_module  # noqa: E402
from coff.utils.allocator import keep_freed_memory  # noqa: E402


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_train_steps(module, device: str, repeats: int, warmup: int = 1) -> dict[str, list[float]]:
    """Per-part times of ``warmup + repeats`` steps (the warm-up ones dropped)."""
    model, loss = module.model, module.loss
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=0.0)
    inputs = model.prepare(None).to(device)
    runs: dict[str, list[float]] = {"targets": [], "forward + loss": [], "backward": [], "step": []}
    for i in range(warmup + repeats):
        optimizer.zero_grad()
        start = time.perf_counter()
        targets = module._targets(inputs, i)
        _sync(device)
        targeted = time.perf_counter()
        out = model.training_forward(inputs, targets, module.training_options, training=True)
        total = loss(out, targets)["loss"]
        _sync(device)
        forwarded = time.perf_counter()
        total.backward()
        _sync(device)
        backwarded = time.perf_counter()
        optimizer.step()
        _sync(device)
        done = time.perf_counter()
        if i >= warmup:
            for name, seconds in (("targets", targeted - start), ("forward + loss", forwarded - targeted),
                                  ("backward", backwarded - forwarded), ("step", done - start)):
                runs[name].append(seconds)
    return runs


def profile_step(module, device: str, rows: int) -> str:
    from torch.profiler import ProfilerActivity, profile

    model, loss = module.model, module.loss
    inputs = model.prepare(None).to(device)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda") else [])
    with profile(activities=activities) as prof:
        targets = module._targets(inputs, 0)
        out = model.training_forward(inputs, targets, module.training_options, training=True)
        loss(out, targets)["loss"].backward()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main() -> int:
    parser = fixture_parser(__doc__.split("\n\n")[0], "geotransformer_train_3dmatch")
    parser.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest operators of a step")
    parser.add_argument("--default-malloc", action="store_true",
                        help="leave glibc's malloc as it is (coff train keeps freed memory: coff.utils.allocator)")
    args = parser.parse_args()
    kept = False if args.default_malloc else keep_freed_memory()
    torch.set_num_threads(args.threads)
    module, _ = fixture_training_module(args.fixture.resolve())
    module.to(args.device)
    print(f"fixture {args.fixture.name}; {args.threads} threads; {args.device}; freed memory kept: {kept}")
    for name, runs in time_train_steps(module, args.device, args.repeats).items():
        print(f"{name}: runs [{', '.join(f'{r:.3f}' for r in runs)}] s; median {statistics.median(runs):.3f} s")
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    if args.profile:
        print(profile_step(module, args.device, args.profile))
    return 0


if __name__ == "__main__":
    sys.exit(main())
