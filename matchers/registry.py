"""The matcher registry: names -> matcher classes, with lazy loading.

Three sources, looked up in this order:

1. classes registered at run time with :func:`register` (including the built-ins once their module is imported);
2. built-in names, mapped to the module that registers them (imported on first use, so ``import matchers`` loads
   neither OpenCV nor torch, and ``get_matcher("sift")`` never loads torch);
3. third-party plug-ins declared in the ``peng_geo.matchers`` entry-point group, loaded on first use.

An entry point names a :class:`~matchers.base.Matcher` subclass or a factory ``factory(**config) -> Matcher``.
"""
from __future__ import annotations

import importlib
import threading
from importlib import metadata
from typing import Any, Callable, TypeVar

from matchers.base import Matcher
from matchers.errors import MatcherError, MatcherUnavailable

ENTRY_POINT_GROUP = "peng_geo.matchers"

# Built-in name -> module whose @register decorators define it. Plain data: adding a built-in is one line here.
_BUILTIN_MODULES: dict[str, str] = {
    "sift": "matchers.opencv",
    "rootsift": "matchers.opencv",
    "orb": "matchers.opencv",
    "akaze": "matchers.opencv",
    "loftr": "matchers.kornia_matchers",
    "disk_lightglue": "matchers.kornia_matchers",
    "mast3r": "matchers.mast3r",
}

_registry: dict[str, Callable[..., Matcher]] = {}
_lock = threading.RLock()

M = TypeVar("M", bound=type)


def register(name: str, *, replace: bool = False) -> Callable[[M], M]:
    """Class decorator: make ``cls`` available as ``get_matcher(name)``.

    Registering another class under a taken name raises, unless ``replace=True`` (re-registering the same class,
    e.g. on module reload, is allowed).
    """
    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise MatcherError(f"matcher name must be a non-empty identifier-like string, got {name!r}")

    def decorator(cls: M) -> M:
        if not (isinstance(cls, type) and issubclass(cls, Matcher)):
            raise MatcherError(f"@register({name!r}) needs a matchers.Matcher subclass, got {cls!r}")
        with _lock:
            existing = _registry.get(name)
            same = existing is not None and getattr(existing, "__qualname__", None) == cls.__qualname__ \
                and getattr(existing, "__module__", None) == cls.__module__
            if existing is not None and not same and not replace:
                raise MatcherError(f"a matcher named {name!r} is already registered ({existing!r}); "
                                   "pass replace=True to override it")
            cls.name = name
            _registry[name] = cls
        return cls

    return decorator


def _entry_points() -> dict[str, metadata.EntryPoint]:
    """Plug-ins of the entry-point group, by name (read each call: a test or user may add a distribution)."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _resolve(name: str) -> Callable[..., Matcher]:
    """The class or factory for ``name``, importing its module or plug-in if needed."""
    with _lock:
        if name in _registry:
            return _registry[name]
        if name in _BUILTIN_MODULES:
            importlib.import_module(_BUILTIN_MODULES[name])
            if name not in _registry:  # the module must register what the table promises
                raise MatcherError(f"built-in module {_BUILTIN_MODULES[name]} did not register {name!r}")
            return _registry[name]
        plugins = _entry_points()
        if name in plugins:
            return _load_plugin(name, plugins[name])
    raise MatcherError(f"unknown matcher {name!r}; known: {sorted(names())}")


def _load_plugin(name: str, entry_point: metadata.EntryPoint) -> Callable[..., Matcher]:
    try:
        target = entry_point.load()
    except Exception as exc:  # a broken plug-in must not break the registry; say which one and why
        dist = getattr(entry_point.dist, "name", "?")
        raise MatcherUnavailable(f"plug-in matcher {name!r} ({entry_point.value}, distribution {dist}) failed to "
                                 f"import: {type(exc).__name__}: {exc}") from exc
    if isinstance(target, type) and not issubclass(target, Matcher):
        raise MatcherError(f"plug-in {name!r} ({entry_point.value}) is a class but not a matchers.Matcher subclass")
    if not callable(target):
        raise MatcherError(f"plug-in {name!r} ({entry_point.value}) is neither a Matcher subclass nor a factory")
    if isinstance(target, type) and not target.name:
        target.name = name
    _registry[name] = target
    return target


def names() -> list[str]:
    """Every known matcher name (registered, built-in, plug-in), without importing anything."""
    return sorted(set(_registry) | set(_BUILTIN_MODULES) | set(_entry_points()))


def get_matcher(name: str, **config: Any) -> Matcher:
    """A configured matcher: ``get_matcher("sift", max_keypoints=4000, resize_max=1600)``.

    Raises:
        MatcherError: unknown name or config key, bad config value.
        MatcherUnavailable: a dependency, weights file or checkout is missing (the message says how to fix it).
    """
    target = _resolve(name)
    if isinstance(target, type):
        reason = target.availability(**config)
        if reason is not True:
            raise MatcherUnavailable(f"matcher {name!r} is unavailable: {reason}")
    matcher = target(**config)
    if not isinstance(matcher, Matcher):
        raise MatcherError(f"plug-in factory for {name!r} returned {type(matcher).__name__}, not a matchers.Matcher")
    return matcher


def available() -> dict[str, bool | str]:
    """``{name: True}`` for each matcher that can run here with its default config (env vars included),
    ``{name: "reason"}`` for each that cannot.

    Imports each built-in's module (cheap: heavy packages load only when a matcher is constructed) and each plug-in.
    To check a specific config (e.g. ``weights=...``), call ``get_matcher(name, **config)``: it raises
    :class:`MatcherUnavailable` with the same reason.
    """
    report: dict[str, bool | str] = {}
    for name in names():
        try:
            target = _resolve(name)
        except (MatcherError, MatcherUnavailable) as exc:
            report[name] = str(exc)
            continue
        if isinstance(target, type):
            try:
                report[name] = target.availability()
            except MatcherError as exc:
                report[name] = str(exc)
        else:
            report[name] = True  # a factory cannot be asked without calling it
    return report


def _unregister(name: str) -> None:
    """Remove ``name`` from the run-time registry (for tests and plug-in reloads)."""
    with _lock:
        _registry.pop(name, None)


__all__ = ["ENTRY_POINT_GROUP", "register", "get_matcher", "available", "names"]
