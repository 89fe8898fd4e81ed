"""Per-pair claims, so that several ``coff eval`` processes sharing one results folder never run a
pair twice: a process claims a pair by creating ``<pair>.npz.claim`` exclusively, holding its pid,
host, time and a token, and removes it once the npz is written; a claim whose process died (same
host) or that is older than a timeout (another host) is stale and taken over."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

CLAIM_TIMEOUT_S = 3600.0  # a claim from another host older than this is stale (its process cannot be asked)
_UNREADABLE_CLAIM_S = 60.0  # a claim without readable content (being written, or garbage) counts this long


def claim_path(path: str | Path) -> Path:
    """The claim file of a pair's npz: ``<ref>_<src>.npz.claim``."""
    path = Path(path)
    return path.with_name(path.name + ".claim")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def read_claim(claim: Path) -> dict[str, Any] | None:
    """``{pid, host, time, token}`` of a claim file; None when there is none. A claim still being
    written (or unreadable) has pid, host and token None and its file's time."""
    try:
        text = claim.read_text()
        mtime = claim.stat().st_mtime
    except FileNotFoundError:
        return None
    try:
        data = json.loads(text)
        return {"pid": int(data["pid"]), "host": str(data["host"]), "time": float(data["time"]),
                "token": str(data["token"])}
    except (ValueError, KeyError, TypeError):
        return {"pid": None, "host": None, "time": mtime, "token": None}


def claim_is_fresh(info: Mapping[str, Any], timeout: float = CLAIM_TIMEOUT_S) -> bool:
    """True while the claiming process may still be running the pair: on this host, while its pid
    lives; on another host, for ``timeout`` seconds after the claim."""
    age = time.time() - info["time"]
    if info["pid"] is None:
        return age < _UNREADABLE_CLAIM_S
    if info["host"] == socket.gethostname():
        return _process_alive(info["pid"])
    return age < timeout


def describe_owner(info: Mapping[str, Any] | None) -> str:
    if info is None or info["pid"] is None:
        return "another process"
    return f"pid {info['pid']} on {info['host']}"


def _remove_stale_claim(claim: Path, stale: Mapping[str, Any]) -> None:
    """Delete a stale claim unless a racing process has replaced it by its own meanwhile: move it
    aside atomically (only one process wins), then check that the moved file is the stale one."""
    aside = claim.with_name(f"{claim.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.stale")
    try:
        os.rename(claim, aside)
    except FileNotFoundError:
        return  # another process took it over first
    try:
        if read_claim(aside) != stale:  # a fresh claim got moved: put it back (unless one exists again)
            with contextlib.suppress(FileExistsError):
                os.link(aside, claim)
    finally:
        with contextlib.suppress(FileNotFoundError):
            aside.unlink()


def try_claim(path: str | Path, timeout: float = CLAIM_TIMEOUT_S) -> str | None:
    """Claim the pair whose npz is ``path``: its token, or None when another process holds a fresh
    claim. A stale claim is taken over."""
    claim = claim_path(path)
    claim.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    for _ in range(5):  # a few rounds against processes racing for the same stale claim
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            info = read_claim(claim)
            if info is not None:
                if claim_is_fresh(info, timeout):
                    return None
                _remove_stale_claim(claim, info)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time(), "token": token}, f)
        return token
    return None


def release_claim(path: str | Path, token: str) -> None:
    """Remove the pair's claim if it is still the one ``token`` made."""
    claim = claim_path(path)
    info = read_claim(claim)
    if info is not None and info["token"] == token:
        with contextlib.suppress(FileNotFoundError):
            claim.unlink()


