"""Reading and writing checkpoints, including the official GeoTransformer/CoFF layouts (SPEC 15)."""

from coff.checkpoints.official import (
    CheckpointError,
    convert_official_state_dict,
    export_official_state_dict,
    load_official_checkpoint,
    read_state_dict,
)


def load_checkpoint(model, path) -> None:
    """Load weights into ``model`` from an official checkpoint of the model's layout."""
    load_official_checkpoint(model, path, layout=model.checkpoint_layout)

__all__ = [
    "CheckpointError",
    "convert_official_state_dict",
    "export_official_state_dict",
    "load_checkpoint",
    "load_official_checkpoint",
    "read_state_dict",
]
