"""Progress reporting shared by the stages: the per-step callback type (``StepProgress``) and
throttled lines on stderr (``ProgressLines``)."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable


# ``progress(stage, done, total)``: called once per frame (or pair) of a long loop
StepProgress = Callable[[str, int, int], None]


class ProgressLines:
    """Progress as plain lines on stderr, at most one per ``interval`` seconds: a fragment takes
    minutes on a loaded machine, so silence looks like a hang, but a line per frame would flood a log.
    ``force`` lines (one per fragment) always print and leave the step lines' timing alone."""

    def __init__(self, interval: float = 2.0, stream=None, clock: Callable[[], float] = time.monotonic):
        self.interval, self.stream, self.clock = interval, stream, clock
        self._last = -math.inf

    def __call__(self, text: str, force: bool = False) -> None:
        if not force:
            now = self.clock()
            if now - self._last < self.interval:
                return
            self._last = now
        print(text, file=self.stream or sys.stderr, flush=True)  # stderr looked up now: tests swap it
