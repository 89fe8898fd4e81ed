"""One registry mechanism for every plugin kind.

A plugin is a class or factory registered under a name in the registry of its kind::

    from coff.registry import register

    @register("backbone", "my_net")
    class MyNet(torch.nn.Module):
        def __init__(self, width: int = 64): ...

Hydra configs select it by that name and pass its arguments: ``{name: my_net, width: 32}``.

Third-party distributions add plugins through the entry-point group ``coff.plugins``. An entry point
either names a module (importing it runs its ``@register`` decorators), or is called
``<kind>.<name>`` and names the object to register, e.g. in ``pyproject.toml``::

    [project.entry-points."coff.plugins"]
    my_plugins = "my_package.plugins"            # a module that registers on import
    "backbone.tiny" = "my_package.nets:TinyNet"   # registered as backbone "tiny"
"""

from __future__ import annotations

import importlib
import inspect
import threading
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from importlib.metadata import entry_points
from typing import Any

ENTRY_POINT_GROUP = "coff.plugins"

#: Every plugin kind, in the order of the pipeline.
KINDS = (
    "dataset",
    "image_encoder",
    "view_selector",
    "patch_builder",
    "backbone",
    "fusion",
    "matcher",
    "estimator",
    "model",
    "loss",
    "metric",
)

# Modules holding the built-in plugins; imported on the first registry lookup so that
# `import coff` stays light.
_BUILTIN_MODULES = (
    "coff.data.datasets",
    "coff.image_encoders",
    "coff.cross_modal",
    "coff.backbones",
    "coff.fusion",
    "coff.matchers",
    "coff.estimators",
    "coff.models",
    "coff.losses",
    "coff.metrics",
)


class PluginError(LookupError):
    """An unknown plugin name, a bad plugin config, or a plugin that failed to load."""


class Registry:
    """Name -> class or factory, for one plugin kind."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Callable[..., Any]] = {}
        self._origins: dict[str, str] = {}

    def register(self, name: str, obj: Callable[..., Any] | None = None, *, origin: str | None = None):
        """Register ``obj`` under ``name``; usable as a decorator when ``obj`` is omitted."""

        def add(target: Callable[..., Any]) -> Callable[..., Any]:
            if not callable(target):
                raise PluginError(f"{self.kind} plugin '{name}' must be a class or a callable, got {target!r}")
            existing = self._entries.get(name)
            if existing is not None and existing is not target:
                raise PluginError(
                    f"{self.kind} plugin '{name}' is already registered by {self._origins[name]}; "
                    f"cannot register {_describe(target)} under the same name"
                )
            self._entries[name] = target
            self._origins[name] = origin or _describe(target)
            return target

        return add if obj is None else add(obj)

    def names(self) -> list[str]:
        _load_plugins()
        return sorted(self._entries)

    def origin(self, name: str) -> str:
        self.get(name)
        return self._origins[name]

    def get(self, name: str) -> Callable[..., Any]:
        _load_plugins()
        try:
            return self._entries[name]
        except KeyError:
            known = ", ".join(sorted(self._entries)) or "(none)"
            raise PluginError(f"unknown {self.kind} '{name}'; known {self.kind} plugins: {known}") from None

    def build(self, config: Mapping[str, Any] | str, **extra: Any) -> Any:
        """Instantiate from ``{name: ..., **kwargs}`` (or a bare name); ``extra`` adds keyword arguments."""
        if isinstance(config, str):
            name, kwargs = config, {}
        else:
            kwargs = {str(k): v for k, v in _to_container(config).items()}
            if "name" not in kwargs:
                raise PluginError(f"{self.kind} config has no 'name' key; got keys {sorted(kwargs)}")
            name = kwargs.pop("name")
        factory = self.get(name)
        kwargs.update(extra)
        _check_arguments(self.kind, name, factory, kwargs)
        return factory(**kwargs)

    def __contains__(self, name: str) -> bool:
        _load_plugins()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


REGISTRIES: dict[str, Registry] = {kind: Registry(kind) for kind in KINDS}


def registry(kind: str) -> Registry:
    try:
        return REGISTRIES[kind]
    except KeyError:
        raise PluginError(f"unknown plugin kind '{kind}'; known kinds: {', '.join(KINDS)}") from None


def register(kind: str, name: str, obj: Callable[..., Any] | None = None):
    """``@register("estimator", "svd")`` — shorthand for ``registry(kind).register(name)``."""
    return registry(kind).register(name, obj)


def build(kind: str, config: Mapping[str, Any] | str, **extra: Any) -> Any:
    return registry(kind).build(config, **extra)


_load_lock = threading.RLock()
_loaded = False


def _load_plugins() -> None:
    """Import the built-in plugin modules, then every ``coff.plugins`` entry point (once)."""
    global _loaded
    if _loaded:
        return
    with _load_lock:
        if _loaded:
            return
        _loaded = True  # set first: plugin modules may query registries while importing
        for module in _BUILTIN_MODULES:
            importlib.import_module(module)
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _load_entry_point(ep)


def reload_entry_points() -> None:
    """Load entry points again (after ``sys.path`` changed, e.g. a plugin installed at run time)."""
    _load_plugins()
    with _load_lock:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _load_entry_point(ep)


def _load_entry_point(ep) -> None:
    dist = getattr(getattr(ep, "dist", None), "name", None) or "unknown distribution"
    try:
        obj = ep.load()
    except Exception as exc:  # a broken third-party plugin must say which one it is
        raise PluginError(
            f"could not load plugin entry point '{ep.name} = {ep.value}' of {dist} "
            f"(group {ENTRY_POINT_GROUP}): {type(exc).__name__}: {exc}"
        ) from exc
    if inspect.ismodule(obj):
        return  # importing it registered its plugins
    kind, sep, name = ep.name.partition(".")
    if not sep or kind not in REGISTRIES or not name:
        raise PluginError(
            f"entry point '{ep.name} = {ep.value}' of {dist} names an object, so its name must be "
            f"'<kind>.<plugin name>' with kind one of {', '.join(KINDS)}"
        )
    REGISTRIES[kind].register(name, obj, origin=f"{ep.value} (entry point of {dist})")


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _to_container(config: Mapping[str, Any]) -> dict[str, Any]:
    try:
        from omegaconf import DictConfig, OmegaConf
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        return dict(config)
    if isinstance(config, DictConfig):
        return OmegaConf.to_container(config, resolve=True)  # type: ignore[return-value]
    return dict(config)


def _check_arguments(kind: str, name: str, factory: Callable[..., Any], kwargs: dict[str, Any]) -> None:
    """Fail on misspelt config keys (with the accepted ones) and on values of the wrong type (from the
    factory's annotations), instead of a TypeError from deep inside the plugin later."""
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return
    params = signature.parameters.values()
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        accepted = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        unknown = sorted(set(kwargs) - accepted)
        if unknown:
            raise PluginError(
                f"{kind} '{name}' got unknown argument(s) {', '.join(unknown)}; it accepts: "
                f"{', '.join(sorted(accepted)) or '(none)'}"
            )
    hints = _type_hints(factory)
    for key, value in kwargs.items():
        expected = hints.get(key)
        if expected is not None and not _matches(value, expected):
            raise PluginError(f"{kind}.{key}: expected {_type_name(expected)}, got {value!r} "
                              f"({type(value).__name__}) [{kind} '{name}']")


def check_config(kind: str, config: Mapping[str, Any]) -> None:
    """Check a plugin config and every nested plugin config in it (a mapping with a ``name`` under a
    key naming its kind, e.g. ``estimator:``), without building anything: bad names, keys and value
    types fail here, before any model loads."""
    kwargs = {str(k): v for k, v in _to_container(config).items()}
    if "name" not in kwargs:
        raise PluginError(f"{kind} config has no 'name' key; got keys {sorted(kwargs)}")
    name = kwargs.pop("name")
    _check_arguments(kind, name, registry(kind).get(name), kwargs)
    for key, value in kwargs.items():
        nested_kind = _NESTED_KINDS.get(key, key)
        if isinstance(value, Mapping) and "name" in value and nested_kind in REGISTRIES:
            check_config(nested_kind, value)


# Config keys that hold a plugin of another kind than their own name says.
_NESTED_KINDS = {"pixel_encoder": "image_encoder", "patch_encoder": "image_encoder"}


def _type_hints(factory: Callable[..., Any]) -> dict[str, Any]:
    target = factory.__init__ if inspect.isclass(factory) else factory
    try:
        return typing.get_type_hints(target)
    except Exception:  # annotations that do not resolve: no type checks, the plugin checks itself
        return {}


def _matches(value: Any, expected: Any) -> bool:
    """Whether a config value fits a simple annotation (int, float, bool, str, None, unions, lists,
    mappings); anything more elaborate is accepted and left to the plugin."""
    origin = typing.get_origin(expected)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, option) for option in typing.get_args(expected))
    if expected is type(None):
        return value is None
    if expected is bool:
        return isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if expected is str:
        return isinstance(value, str)
    if origin in (list, tuple, Sequence) or expected in (list, tuple):
        return isinstance(value, (list, tuple))
    if origin in (dict, Mapping) or expected in (dict, Mapping):
        return isinstance(value, Mapping)
    return True


def _type_name(expected: Any) -> str:
    if typing.get_origin(expected) in (typing.Union, types.UnionType):
        return " or ".join(_type_name(option) for option in typing.get_args(expected))
    if expected is type(None):
        return "null"
    return getattr(expected, "__name__", None) or str(expected)
