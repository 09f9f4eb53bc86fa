"""A minimal third-party matcher: global translation by phase correlation, reported as a grid of matches.

It is what a plug-in looks like: a ``matchers.Matcher`` subclass, its options as a ``matchers.MatcherConfig``
dataclass, an ``availability`` check that imports nothing heavy, and coordinates in the original images' pixels. Registered through the
``peng_geo.matchers`` entry-point group (see ``peng_geo_example_plugin-0.1.0.dist-info/entry_points.txt``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from matchers import ImageLike, Matcher, MatcherConfig, MatcherError, Matches, load_image


@dataclass(frozen=True)
class PhaseShiftConfig(MatcherConfig):
    """``step``: the grid spacing of the reported matches, in pixels."""

    step: int = 16

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 1:
            raise MatcherError(f"step must be a positive integer, got {self.step!r}")


class PhaseShiftMatcher(Matcher):
    """Matches a ``step``-pixel grid of image 0 to image 1 shifted by the phase-correlation translation."""

    Config = PhaseShiftConfig

    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        import cv2

        start = time.perf_counter()
        grey0 = cv2.cvtColor(load_image(image0), cv2.COLOR_RGB2GRAY).astype(np.float64)
        grey1 = cv2.cvtColor(load_image(image1), cv2.COLOR_RGB2GRAY).astype(np.float64)
        height, width = min(grey0.shape[0], grey1.shape[0]), min(grey0.shape[1], grey1.shape[1])
        (dx, dy), response = cv2.phaseCorrelate(grey0[:height, :width], grey1[:height, :width])
        step = self.config.step
        xs, ys = np.meshgrid(np.arange(0, width, step, dtype=np.float64), np.arange(0, height, step, dtype=np.float64))
        keypoints0 = np.stack([xs.ravel(), ys.ravel()], axis=1)
        keypoints1 = keypoints0 + [dx, dy]
        inside = ((keypoints1 >= 0) & (keypoints1 <= [grey1.shape[1] - 1, grey1.shape[0] - 1])).all(axis=1)
        scores = np.full(int(inside.sum()), float(np.clip(response, 0.0, 1.0)))
        return Matches(keypoints0[inside], keypoints1[inside], scores, {"total_s": time.perf_counter() - start})
