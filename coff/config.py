"""Composing the Hydra config tree (``coff/conf``, linked as ``conf/`` at the repository root) outside a Hydra app or inside one of coff's."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path

from omegaconf import DictConfig


class ConfigError(ValueError):
    """A config override that does not compose (unknown group option, bad syntax, ...)."""


def config_dir() -> Path:
    return Path(str(files("coff.conf")))


def compose(config_name: str, overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """The composed config ``config_name`` with Hydra command-line style ``overrides`` (and with its
    ``hydra`` node: ``return_hydra_config``)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    import yaml

    for override in overrides:
        if "=" not in override and not override.startswith("~"):
            raise ConfigError(f"override '{override}': expected key=value (e.g. estimator=svd or "
                              f"estimator.max_iterations=5000)")
    # inside a coff Hydra app (coff eval -m) Hydra is initialised on this tree already, and only once
    # at a time: compose in its context
    inside_app = GlobalHydra.instance().is_initialized()
    try:
        with contextlib.nullcontext() if inside_app else initialize_config_dir(config_dir=str(config_dir()),
                                                                                version_base=None):
            return hydra_compose(config_name=config_name, overrides=list(overrides),
                                 return_hydra_config=return_hydra_config)
    except yaml.YAMLError as exc:  # e.g. a config file with a !!python tag, which is refused, never run
        raise ConfigError(f"config '{config_name}': a config file is not plain YAML: {one_line(str(exc))}") from None
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(f"config '{config_name}' with overrides {list(overrides)}: {one_line(str(exc))}") from None


def one_line(message: str) -> str:
    """Hydra's multi-line message in one line: the config search path dropped, option lists joined."""
    message = message.split("Config search path:")[0]
    parts, options = [], []
    for line in (line.strip() for line in message.splitlines()):
        if not line:
            continue
        if line.startswith("Available options in"):
            parts.append(line.rstrip(":") + ":")
        elif parts and parts[-1].endswith(":") and " " not in line:
            options.append(line)
        else:
            if options:
                parts[-1] += " " + ", ".join(options)
                options = []
            parts.append(line)
    if options:
        parts[-1] += " " + ", ".join(options)
    return "; ".join(parts)
