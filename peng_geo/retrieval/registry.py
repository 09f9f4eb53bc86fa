"""The stage-1 registry: built-in back ends by name, run-time registrations, and plug-ins of the
``peng_geo.retrieval`` entry-point group (an entry point names a RetrievalBackend subclass)."""
from __future__ import annotations

import importlib
from importlib import metadata
from typing import Any, Callable, TypeVar

from peng_geo.errors import RetrievalError
from peng_geo.retrieval.base import RetrievalBackend

ENTRY_POINT_GROUP = "peng_geo.retrieval"
_BUILTIN_MODULES = {"sameview": "peng_geo.retrieval.sameview", "gnss": "peng_geo.retrieval.gnss",
                    "oracle": "peng_geo.retrieval.oracle",
                    "crossview": "peng_geo.retrieval.crossview"}
_registry: dict[str, type[RetrievalBackend]] = {}
B = TypeVar("B", bound=type)


def register_backend(name: str, *, replace: bool = False) -> Callable[[B], B]:
    """Class decorator: make ``cls`` available as ``get_backend(name)``."""
    def decorator(cls: B) -> B:
        if not (isinstance(cls, type) and issubclass(cls, RetrievalBackend)):
            raise RetrievalError(f"@register_backend({name!r}) needs a RetrievalBackend subclass, got {cls!r}")
        existing = _registry.get(name)
        if existing is not None and existing is not cls and existing.__qualname__ != cls.__qualname__ \
                and not replace:
            raise RetrievalError(f"a retrieval back end named {name!r} is already registered ({existing!r})")
        cls.name = name
        _registry[name] = cls
        return cls
    return decorator


def _resolve(name: str) -> type[RetrievalBackend]:
    if name in _registry:
        return _registry[name]
    if name in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[name])
        return _registry[name]
    plugins = {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    if name in plugins:
        try:
            target = plugins[name].load()
        except Exception as exc:
            raise RetrievalError(f"plug-in retrieval back end {name!r} ({plugins[name].value}) failed to import: "
                                 f"{type(exc).__name__}: {exc}") from exc
        if not (isinstance(target, type) and issubclass(target, RetrievalBackend)):
            raise RetrievalError(f"plug-in {name!r} ({plugins[name].value}) is not a RetrievalBackend subclass")
        target.name = target.name or name
        _registry[name] = target
        return target
    raise RetrievalError(f"unknown retrieval back end {name!r}; known: {backend_names()}")


def backend_names() -> list[str]:
    plugins = {ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return sorted(set(_registry) | set(_BUILTIN_MODULES) | plugins)


def get_backend(name: str, **config: Any) -> RetrievalBackend:
    """A configured back end: ``get_backend("gnss")``, ``get_backend("oracle", recall=0.9)``."""
    return _resolve(name)(**config)
