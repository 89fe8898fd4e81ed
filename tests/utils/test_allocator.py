"""coff.utils.allocator: with freed memory kept, the large temporaries of a repeated step come from
the heap without fresh page faults (the saving of bench/bench_train_step.py); without it glibc maps
and faults them in anew every step."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

PROBE = """
import resource, sys, torch
from coff.utils.allocator import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else False
faults = []
for _ in range(10):  # one "step": large temporaries of several sizes (488 MB in all), written and freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = torch.ones(50_000_000); b = torch.ones(25_000_000); del a
    c = torch.ones(40_000_000); d = torch.ones(10_000_000); del b, c, d
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(applied, min(faults[-3:]))  # the heap settles within a few steps, how fast varies
"""


def _faults(mode: str, env: dict[str, str] | None = None) -> tuple[bool, int]:
    done = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})
    assert done.returncode == 0, done.stderr[-2000:]
    applied, faults = done.stdout.split()
    return applied == "True", int(faults)


GLIBC_ONLY = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="glibc's malloc only")


@GLIBC_ONLY
def test_a_freed_large_tensor_is_reused_without_page_faults():
    applied, kept = _faults("keep")
    _, default = _faults("default")
    assert applied
    assert default > 100_000  # every step faults its ~122 000 pages of 4 KiB in anew
    # measured 0 once the heap has settled (from the 3rd to the 6th step, it varies with its layout): the heap
    # serves them again; a few steps' tens of thousands of faults before that are the free lists settling
    assert kept < default // 10


@GLIBC_ONLY
def test_coff_keep_freed_memory_0_leaves_malloc_as_it_is():
    applied, faults = _faults("keep", {"COFF_KEEP_FREED_MEMORY": "0"})
    assert not applied and faults > 100_000
