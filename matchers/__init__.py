"""Image pair -> correspondences. Knows nothing of cities or geometry; imports no other project package.

Quick start::

    import matchers
    m = matchers.get_matcher("sift", resize_max=1600)
    matches = m.match("a.jpg", "b.jpg")          # Matches: keypoints0/1 (N, 2) in original pixels, scores, timings
    f0 = m.extract("a.jpg")                       # separable features, cacheable in matchers.FeatureStore
    matchers.available()                          # {"sift": True, "loftr": "weights not found: put ...", ...}
    index = matchers.FeatureIndex([f1, f2, f3])   # references indexed once; one search per query:
    per_ref, seconds = index.match(f0)            # [Matches to f1, to f2, to f3]

``import matchers`` loads only numpy: OpenCV, torch, kornia and h5py load when a matcher or the store that needs
them is first used.
"""
from __future__ import annotations

from typing import Any

from matchers.base import (MAX_IMAGE_PIXELS, MIN_IMAGE_SIDE, FeatureMatcher, Features, ImageHeader, ImageLike, Matcher,
                           MatcherConfig, Matches, Resize, load_image, plan_resize, probe_image)
from matchers.errors import MatcherError, MatchersBaseError, MatcherUnavailable
from matchers.index import FeatureIndex
from matchers.registry import ENTRY_POINT_GROUP, available, get_matcher, names, register

_LAZY = {"FeatureStore": "matchers.store", "extract_to_store": "matchers.store"}


def __getattr__(name: str) -> Any:
    # The store needs h5py; load it only when asked for.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'matchers' has no attribute {name!r}")


__all__ = ["Features", "Matches", "FeatureIndex", "Matcher", "MatcherConfig", "FeatureMatcher", "ImageLike", "Resize",
           "plan_resize", "load_image",
           "probe_image", "ImageHeader", "MAX_IMAGE_PIXELS", "MIN_IMAGE_SIDE",
           "MatcherError", "MatcherUnavailable", "MatchersBaseError", "ENTRY_POINT_GROUP", "available",
           "get_matcher", "names", "register", "FeatureStore", "extract_to_store"]
