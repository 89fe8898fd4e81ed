"""Package a trained model for shipping: its ``model.pth`` (weights + model config, from ``coff
train``), with the weights of its frozen pixel encoder written in and optionally stored as float16.

A CoFF run trained on precomputed pixel features (``coff extract-pixel-features`` with a
pre-trained encoder) never loads that encoder into the model, so its ``model.pth`` holds a random
one; registering raw RGB-D input needs the encoder the features came from. ``--pixel-encoder``
puts those weights under ``pixel_encoder.`` and clears the config's path to them, so the package
stands alone.

    python -m coff.tools.package_model RUN/model.pth --pixel-encoder encoder.pth --out coff/weights/NAME.pth [--half]
    python -m coff.tools.package_model RUN/checkpoints/STEP.ckpt --run-config RUN/config.yaml --out geo.pth
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from coff.checkpoints import embedded_config, fit_state_dict, load_checkpoint, read_state_dict
from coff.checkpoints.official import CheckpointError
from coff.utils.atomic import atomic_path


def package(model_path: str | Path, out: str | Path, pixel_encoder: str | Path | None = None, half: bool = False,
            note: str = "", run_config: str | Path | None = None) -> dict:
    """Write the package; returns its config. The result is rebuilt and loaded once as a check.
    ``model_path`` may also be a Lightning checkpoint of the run (e.g. an intermediate step), with
    ``run_config`` the run's resolved ``config.yaml`` giving the model config."""
    from coff.registry import build

    if run_config is not None:
        import yaml

        config = yaml.safe_load(Path(run_config).read_text())["model"]
    else:
        config = embedded_config(model_path)
    if config is None:
        raise CheckpointError(f"{model_path}: no model config inside (a model.pth written by coff train has one; "
                              f"for a Lightning checkpoint pass the run's config.yaml)")
    state = read_state_dict(model_path)
    if pixel_encoder is not None:
        if "pixel_encoder" not in config:
            raise CheckpointError(f"{model_path}: model '{config.get('name')}' has no pixel encoder")
        encoder = read_state_dict(pixel_encoder)
        ours = {k for k in state if k.startswith("pixel_encoder.")}
        theirs = {f"pixel_encoder.{k}" for k in encoder}
        if ours != theirs:
            raise CheckpointError(f"{pixel_encoder}: its keys do not match the model's pixel encoder "
                                  f"({len(ours ^ theirs)} differ, e.g. {sorted(ours ^ theirs)[:3]})")
        state.update({f"pixel_encoder.{k}": v for k, v in encoder.items()})
        config = {**config, "pixel_encoder": {**config["pixel_encoder"], "checkpoint": None}}
    model = build("model", config)
    fit_state_dict(state, model, source=f"package of {model_path}")  # every key and shape, before writing
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    with atomic_path(out) as tmp:
        torch.save({"model": state, "config": config,
                    "package": {"source": Path(model_path).name, "note": note,
                                "stored_dtype": "float16" if half else "float32",
                                # where the pixel encoder's weights came from (coff.checkpoints.packaged_pixel_encoder)
                                "pixel_encoder": None if pixel_encoder is None else Path(pixel_encoder).name}}, tmp)
    load_checkpoint(model, out)
    return config


def main(argv: list[str] | None = None) -> int:
    import coff  # noqa: F401

    parser = argparse.ArgumentParser(prog="python -m coff.tools.package_model", description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="model.pth of a coff train run")
    parser.add_argument("--out", required=True)
    parser.add_argument("--pixel-encoder", help="checkpoint of the pixel encoder its features came from")
    parser.add_argument("--half", action="store_true", help="store floating-point weights as float16")
    parser.add_argument("--note", default="", help="provenance note stored in the package")
    parser.add_argument("--run-config", help="the run's config.yaml, when MODEL is a Lightning checkpoint (.ckpt)")
    args = parser.parse_args(argv)
    package(args.model, args.out, args.pixel_encoder, args.half, args.note, args.run_config)
    size = Path(args.out).stat().st_size / 2**20
    print(f"wrote {args.out} ({size:.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
