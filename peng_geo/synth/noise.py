"""Reference metadata as real capture gives it: GNSS-like position errors and compass-like yaw errors.

Each edge is one drive: along it the errors follow a first-order Gauss-Markov process (exponential correlation over
``corr_m`` metres), so neighbouring references share most of their error, as consecutive GNSS fixes do; different
edges (drives) and junction nodes get independent errors. The ground truth stays exact in the manifest.
"""
from __future__ import annotations

import numpy as np

from peng_geo.graph.model import CityGraph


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
