"""What tells reported runs apart: the config keys whose values differ between them, with short
values (paths cut to the trailing parts that still tell them apart), for labels such as
``E16 [checkpoint=E16/model.pth, model.select=oracle_gt]``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import PurePath

#: Shown whenever they differ, even where a swapped plugin (``model.name``) would hide its arguments.
ALWAYS_SHOWN = ("model.name", "model.select", "checkpoint")
#: Where a run wrote and how it logged, not what it measured (``coff eval``'s own keys, Hydra's; a table's
#: rows and the extra subset rows it scores, and a table's checkpoints / roots, whose effect the other keys show).
BOOKKEEPING = ("out", "quiet", "hydra.", "subsets", "subsets.", "rows.", "checkpoints.", "roots.")


def differing_settings(configs: Sequence[Mapping[str, str]]) -> list[dict[str, str]]:
    """Per config, {key: short value} of the keys whose values are not the same in all ``configs``
    (a key a config lacks is left out of its dict; it reads as null, the value of an unset optional
    setting, so a key null wherever it is set, e.g. one added to the config since an older run, is not
    shown). Left out as well: the other arguments of a plugin that is swapped itself
    (``estimator.name`` differs: ``estimator.*`` come with it), and
    the copies an interpolation makes (``model.estimator: ${estimator}``: ``model.estimator.x``
    says what ``estimator.x`` says), and ``BOOKKEEPING`` keys."""
    keys = sorted({key for config in configs for key in config
                   if not any(key == skip or (skip.endswith(".") and key.startswith(skip)) for skip in BOOKKEEPING)})
    values = {key: [config.get(key) for config in configs] for key in keys}
    differing = [key for key in keys if len({"null" if value is None else value for value in values[key]}) > 1]
    swapped = [key[: -len("name")] for key in differing if key.endswith(".name")]
    differing = [key for key in differing if key in ALWAYS_SHOWN
                 or not any(key.startswith(plugin) and key != plugin + "name" for plugin in swapped)]
    differing = [key for key in differing
                 if not any(key.endswith("." + other) and values[other] == values[key] for other in differing)]
    shown = {key: short_values(values[key]) for key in differing}
    return [{key: shown[key][index] for key in differing if configs[index].get(key) is not None}
            for index in range(len(configs))]


def short_values(values: Sequence[str | None]) -> list[str | None]:
    """``values`` with each path (a value with a ``/``) cut to its fewest trailing parts that no
    other distinct value shares: ``screen/E16/model.pth`` and ``screen/E14/model.pth`` become
    ``E16/model.pth`` and ``E14/model.pth``."""
    distinct = {value for value in values if value is not None}
    short = {}
    for value in distinct:
        if "/" not in value:
            short[value] = value
            continue
        parts = PurePath(value).parts
        for count in range(1, len(parts) + 1):
            tail = "/".join(parts[-count:])
            if not any(other != value and "/".join(PurePath(other).parts[-count:]) == tail for other in distinct):
                break
        short[value] = tail
    return [None if value is None else short[value] for value in values]


def label(name: str, settings: Mapping[str, str]) -> str:
    """``name [key=value, ...]``, or ``name`` without settings."""
    return name + (" [" + ", ".join(f"{key}={value}" for key, value in settings.items()) + "]" if settings else "")
