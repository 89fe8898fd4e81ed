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


def packaged_pixel_encoder(checkpoint, encoder_name: str, source: str | Path) -> dict[str, torch.Tensor] | None:
    """The float32 weights of the pixel encoder inside ``checkpoint`` (a loaded coff model checkpoint,
    read from ``source``: a package of ``python -m coff.tools.package_model --pixel-encoder``, e.g. the
    shipped model), for an encoder of plugin ``encoder_name``; None when it is no model checkpoint with
    a pixel encoder (an encoder checkpoint of its own, say). A run trained on precomputed pixel features
    holds a random encoder copy, so a model checkpoint that does not record where its encoder came from
    is refused."""
    config = checkpoint.get("config") if isinstance(checkpoint, dict) else None
    encoder = config.get("pixel_encoder") if isinstance(config, dict) else None
    if not isinstance(encoder, dict):
        return None
    package = checkpoint.get("package") if isinstance(checkpoint.get("package"), dict) else {}
    if not package.get("pixel_encoder") and not encoder.get("checkpoint"):
        raise CheckpointError(f"{source}: a {config.get('name')} model whose pixel encoder may be a random copy (its "
                              f"run trained on precomputed pixel features); pass the encoder checkpoint the features "
                              f"came from, or write it in with python -m coff.tools.package_model --pixel-encoder")
    if encoder.get("name") != encoder_name:
        raise CheckpointError(f"{source}: its pixel encoder is {encoder.get('name')!r}, not {encoder_name!r}")
    prefix = "pixel_encoder."
    return {k[len(prefix):]: v.float() if v.is_floating_point() else v
            for k, v in read_state_dict(checkpoint).items() if k.startswith(prefix)}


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
    "packaged_pixel_encoder",
    "read_state_dict",
    "save_checkpoint",
]
