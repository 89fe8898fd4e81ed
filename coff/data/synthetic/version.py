"""The synthetic generator's version, recorded as ``generator_version`` in a dataset's
``metadata/synthetic_config.txt``, so that a dataset made before a change of the generated data is
recognised when it is loaded (``warn_if_outdated``)."""

from __future__ import annotations

import warnings
from pathlib import Path

GENERATOR_VERSION = 2
CONFIG_FILE = Path("metadata") / "synthetic_config.txt"
VERSION_KEY = "generator_version"

# What each version changed in the generated data, for the warning about older datasets.
CHANGES = {
    2: "corridor walks turn round gradually at the corridor ends instead of reversing the camera from one frame "
       "to the next, which left the fragments starting at a reversal empty (seed 0: synth-016-corridor 18 and "
       "39); every corridor fragment near a turn differs",
}


class OutdatedSyntheticDatasetWarning(UserWarning):
    """A synthetic dataset made by an older generator than this code's: it still loads, but its data
    differ from what ``coff make-synthetic`` makes now."""


def recorded_version(root: str | Path) -> str | None:
    """The ``generator_version`` text of ``root``'s synthetic config: None when ``root`` is no
    synthetic dataset (no such file), ``""`` when the file records none (version 1 wrote none)."""
    path = Path(root) / CONFIG_FILE
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        if key.strip() == VERSION_KEY:
            return value.strip()
    return ""


def warn_if_outdated(root: str | Path) -> None:
    """Warn (``OutdatedSyntheticDatasetWarning``) when ``root`` is a synthetic dataset whose recorded
    generator version is older than ``GENERATOR_VERSION``, missing or unreadable."""
    found = recorded_version(root)
    if found is None or (found.isdigit() and int(found) >= GENERATOR_VERSION):
        return
    if found.isdigit():
        shown, since = found, int(found)
    elif found == "":
        shown, since = f"1 (no {VERSION_KEY} line)", 1
    else:
        shown, since = f"{found!r} (not a version number)", 0
    changes = "; ".join(f"version {v}: {text}" for v, text in sorted(CHANGES.items()) if v > since)
    warnings.warn(f"{root}: synthetic dataset made by generator version {shown} in {CONFIG_FILE}, the current "
                  f"version is {GENERATOR_VERSION}. Changed since: {changes}. It still evaluates; regenerate it "
                  f"with coff make-synthetic and the options of {CONFIG_FILE} for the current data.",
                  OutdatedSyntheticDatasetWarning, stacklevel=2)
