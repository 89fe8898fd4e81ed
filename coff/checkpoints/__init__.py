"""Reading and writing checkpoints: coff's own (``{"model": state_dict, ...}`` under this project's
module names) and the official GeoTransformer/CoFF layouts (SPEC 15), told apart by their keys."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from coff.checkpoints.official import (
    CheckpointError,
    convert_official_state_dict,
    export_official_state_dict,
    fit_state_dict,
    load_official_checkpoint,
    read_state_dict,
)
from coff.utils.atomic import atomic_path

log = logging.getLogger(__name__)


def load_checkpoint(model: torch.nn.Module, path: str | Path) -> None:
    """Load weights into ``model`` from a coff checkpoint or an official one of the model's layout."""
    state = read_state_dict(path)
    ours = model.state_dict()
    if any(key in ours for key in state):
        model.load_state_dict(fit_state_dict(state, model, source=f"checkpoint {path}"), strict=True)
    else:
        load_official_checkpoint(model, state, layout=model.checkpoint_layout, name=str(path))
        external = [p for p in getattr(model, "external_weight_prefixes", ())
                    if any(k.startswith(p) for k in ours)]
        if external:
            log.warning("%s is an official checkpoint without weights for %s; those parts keep the weights their "
                        "own config loaded (e.g. pixel_encoder.checkpoint=...), random if none", path, ", ".join(external))


def embedded_config(path: str | Path) -> dict | None:
    """The model config a coff checkpoint carries (``save_checkpoint(..., config=...)``), if any."""
    from coff.checkpoints.official import load_torch_file

    checkpoint = load_torch_file(path)
    config = checkpoint.get("config") if isinstance(checkpoint, dict) else None
    return config if isinstance(config, dict) else None


def save_checkpoint(model: torch.nn.Module, path: str | Path, **extra) -> None:
    """Write ``{"model": state_dict, **extra}`` atomically (``config=``: the model's config, so that
    the checkpoint alone rebuilds it)."""
    with atomic_path(path) as tmp:
        torch.save({"model": model.state_dict(), **extra}, tmp)


__all__ = [
    "CheckpointError",
    "convert_official_state_dict",
    "embedded_config",
    "export_official_state_dict",
    "fit_state_dict",
    "load_checkpoint",
    "load_official_checkpoint",
    "read_state_dict",
    "save_checkpoint",
]
