"""Composing the Hydra config tree (``coff/conf``, linked as ``conf/`` at the repository root) without a Hydra app."""

from __future__ import annotations

from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path

from omegaconf import DictConfig


class ConfigError(ValueError):
    """A config override that does not compose (unknown group option, bad syntax, ...)."""


def config_dir() -> Path:
    return Path(str(files("coff.conf")))


def compose(config_name: str, overrides: Sequence[str] = ()) -> DictConfig:
    """The composed config ``config_name`` with Hydra command-line style ``overrides``."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
            return hydra_compose(config_name=config_name, overrides=list(overrides))
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(f"config '{config_name}' with overrides {list(overrides)}: {exc}") from exc
