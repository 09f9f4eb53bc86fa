"""Exceptions raised by :mod:`matchers`.

Two kinds, because a caller reacts to them differently:

* :class:`MatcherError` -- the call can never work as made (an unreadable image, an array of the wrong shape or dtype,
  an unknown matcher name or config key). Fix the input.
* :class:`MatcherUnavailable` -- the call is fine but this installation lacks something (a Python package, a weights
  file, a MASt3R checkout). The message says which file to put where, or which env var / config key to set.

Both derive from the base :class:`MatchersBaseError` only (not from :class:`ValueError` or :class:`RuntimeError`):
a handler for them catches exactly this package's errors, never a numpy or OpenCV error passing through, and
``peng_geo.errors`` re-exports the family.
"""
from __future__ import annotations


class MatchersBaseError(Exception):
    """Base class of every exception raised by :mod:`matchers`."""


class MatcherError(MatchersBaseError):
    """Bad input: a missing or corrupt image file, an empty / 4-D / float array, an unknown name or config key."""


class MatcherUnavailable(MatchersBaseError):
    """A matcher cannot run here: a dependency, a weights file or a checkout is missing (the message says how to fix)."""


__all__ = ["MatchersBaseError", "MatcherError", "MatcherUnavailable"]
