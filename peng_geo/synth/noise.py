"""Reference metadata as real capture gives it: GNSS-like position errors and compass-like yaw errors.

Each edge is one drive: along it the errors follow a first-order Gauss-Markov process (exponential correlation over
``corr_m`` metres), so neighbouring references share most of their error, as consecutive GNSS fixes do; different
edges (drives) and junction nodes get independent errors. The ground truth stays exact in the manifest.

Phone-quality metadata of reference photos (:func:`pass_metadata_errors`, difficulty ``phone``): the same process
along each *capture pass* (``peng_geo.synth.photos.capture_passes``) in capture order instead of along each edge, and
:func:`heading_flips`: a seeded set of photos whose stored heading is turned by 180 degrees.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from peng_geo.graph.model import CityGraph

if TYPE_CHECKING:
    from peng_geo.synth.photos import CapturePass


def _gauss_markov(steps_m: np.ndarray, sigma: float, corr_m: float, rng: np.random.Generator,
                  dims: int) -> np.ndarray:
    """A stationary Gauss-Markov sequence (K, dims) with std ``sigma`` sampled after the given steps (K-1,)."""
    out = np.empty((len(steps_m) + 1, dims))
    out[0] = rng.normal(0, sigma, dims)
    for k, ds in enumerate(steps_m, start=1):
        rho = np.exp(-ds / corr_m)
        out[k] = rho * out[k - 1] + np.sqrt(1 - rho * rho) * rng.normal(0, sigma, dims)
    return out


def metadata_errors(graph: CityGraph, sigma_m: float, corr_m: float, yaw_sigma_deg: float,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (N, 2) east/north metres and yaw errors (N,) degrees for every node; zeros when both sigmas
    are zero. Deterministic in ``seed``."""
    n = graph.num_nodes
    dxy, dyaw = np.zeros((n, 2)), np.zeros(n)
    if sigma_m <= 0 and yaw_sigma_deg <= 0:
        return dxy, dyaw
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 30]))
    for i in graph.primary_indices():
        dxy[i] = rng.normal(0, sigma_m, 2)
        dyaw[i] = rng.normal(0, yaw_sigma_deg)
    for e in graph.edges:
        if not e.secondary:
            continue
        steps = np.diff(np.asarray(e.offsets_m))
        dxy[list(e.secondary)] = _gauss_markov(steps, sigma_m, corr_m, rng, 2)
        # A compass / heading filter drifts slowly and has some jitter of its own.
        dyaw[list(e.secondary)] = _gauss_markov(steps, yaw_sigma_deg, 2 * corr_m, rng, 1)[:, 0] \
            + rng.normal(0, 0.15 * yaw_sigma_deg, len(e.secondary))
    return dxy, dyaw


def pass_metadata_errors(graph: CityGraph, passes: list[CapturePass], sigma_m: float, corr_m: float,
                         yaw_sigma_deg: float, yaw_corr_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (N, 2) east/north metres and yaw errors (N,) degrees: along each capture pass (a
    ``CapturePass``: nodes in capture order, their ``along_m``) a Gauss-Markov sequence over the distance walked
    between its photos (``corr_m`` for position, ``yaw_corr_m`` plus 15 % jitter for the compass, as
    :func:`metadata_errors`); passes are independent of each other (two walks), and so are nodes in no pass (the
    junctions). Deterministic in ``seed``."""
    n = graph.num_nodes
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 31]))
    dxy, dyaw = rng.normal(0, sigma_m, (n, 2)), rng.normal(0, yaw_sigma_deg, n)   # the nodes in no pass keep these
    for p in passes:
        nodes, steps = list(p.nodes), np.abs(np.diff(np.asarray(p.along_m)))
        dxy[nodes] = _gauss_markov(steps, sigma_m, corr_m, rng, 2)
        dyaw[nodes] = _gauss_markov(steps, yaw_sigma_deg, yaw_corr_m, rng, 1)[:, 0] \
            + rng.normal(0, 0.15 * yaw_sigma_deg, len(nodes))
    return dxy, dyaw


def heading_flips(n: int, fraction: float, seed: int) -> np.ndarray:
    """(n,) bool: exactly ``round(fraction n)`` nodes, a seeded choice, whose stored heading is flipped by 180
    degrees (a phone held the other way round, a heading taken from the motion of a pass walked backwards)."""
    flipped = np.zeros(n, bool)
    k = int(round(fraction * n))
    if k:
        flipped[np.random.default_rng(np.random.SeedSequence([int(seed), 32])).choice(n, k, replace=False)] = True
    return flipped
