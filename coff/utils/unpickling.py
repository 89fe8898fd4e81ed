"""One-line reasons for torch's weights-only unpickler refusing a file.

``torch.load(weights_only=True)`` never runs a pickle's code, but its refusal is a long multi-line
message that suggests ``weights_only=False``; the readers show these short ones instead.
"""

from __future__ import annotations

import pickle
import pickletools
import re
from pathlib import Path

_TORCH_REFUSAL = "Weights only load failed"
_PICKLE_PROTOCOL_OPCODE = b"\x80"  # how a pickle of protocol 2 or later begins


def _opcode_name(code: int) -> str:
    op = pickletools.code2op.get(chr(code)) if 0 <= code < 256 else None
    return f"{op.name} ({code})" if op is not None else str(code)


def looks_like_pickle(path: str | Path) -> bool:
    """Whether ``path`` begins as a pickle of protocol 2 or later does (all that torch and numpy write)."""
    with open(path, "rb") as f:
        return f.read(1) == _PICKLE_PROTOCOL_OPCODE


def load_failure_detail(exc: BaseException) -> str:
    """``exc`` of ``torch.load`` in one line: torch's own reason without its advice, else the message."""
    text = str(exc)
    if _TORCH_REFUSAL in text:
        inner = text.split("WeightsUnpickler error:", 1)[-1]
        lines = [line.strip() for line in inner.splitlines()
                 if line.strip() and _TORCH_REFUSAL not in line and not line.startswith("Check the documentation")]
        text = lines[0] if lines else "refused by the weights-only loader"
    return f"{type(exc).__name__}: {' '.join(text.split())}"


def weights_only_refusal(exc: BaseException, path: str | Path, allowed: str) -> str | None:
    """``refusing to load it: it is a pickle that needs 'X' (only <allowed> are allowed, ...)`` when
    ``exc`` is torch's weights-only unpickler refusing what the file ``path`` holds, else None (e.g. a
    corrupt file, or one that is no pickle at all)."""
    text = str(exc)
    if not isinstance(exc, pickle.UnpicklingError) or _TORCH_REFUSAL not in text:
        return None
    if found := re.search(r"GLOBAL (\S+)", text):
        what = f"needs '{found.group(1)}'"
    elif found := re.search(r"but got <class '([^']+)'>", text):
        what = f"builds a '{found.group(1)}'"
    elif found := re.search(r"Unsupported operand (\d+)", text):
        if not looks_like_pickle(path):  # any other bytes read as pickle instructions: not a pickle
            return None
        what = f"uses the instruction {_opcode_name(int(found.group(1)))}, which the safe loader does not support"
    else:
        what = f"the safe loader refuses ({load_failure_detail(exc).split(': ', 1)[-1]})"
    return (f"refusing to load it: it is a pickle that {what} (only {allowed} are allowed, since a pickle can run "
            f"code when loaded)")
