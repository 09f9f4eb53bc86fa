"""``gnss``: stage 1 from a degraded GNSS fix (position and sigma).

An edge scores the likelihood of the fix given a camera somewhere on that road. A camera is not on the road's centre
line: a car drives in a lane and a phone is carried along the pavement, metres to the side (the synthetic city's
cameras sit up to 2.7 m off it, KITTI's car 2-4 m). So the distance that matters is the one from the fix to the road's
corridor, ``d = max(0, distance to the polyline - road_half_width_m)``, and the log-likelihood is ``-d^2 / (2
sigma^2)``. Without the corridor a precise fix (sigma 0.5 m) put every road more than ``max_sigmas`` sigma away and
stage 1 returned nothing: the users with the best GNSS got no answer at all.

Scores are the likelihood relative to the best edge, ``exp(loglik - max loglik)``: exact for any sigma > 0 (an
absolute ``exp(-d^2 / 2 sigma^2)`` underflows to 0 for every edge once d/sigma > 38), and, as a positive rescaling,
they give the same min-max confidences and edge order as the absolute likelihood wherever that did not underflow.
A junction scores the best of its edges; roads whose corridor is further than ``max_sigmas`` sigma are invalid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peng_geo.errors import RetrievalError
from peng_geo.localisation import Query
from peng_geo.numbers import is_finite_number
from peng_geo.retrieval.base import BackendConfig, NodeScores, QueryFeatures, RetrievalBackend, nodes_from_edges
from peng_geo.retrieval.registry import register_backend

#: The default half-width of the corridor a camera may be in about a road's centre line (metres): a lane or a
#: pavement on a two-lane street. Announced in each result's ``assumed`` when not set explicitly.
DEFAULT_ROAD_HALF_WIDTH_M = 6.0


@dataclass(frozen=True)
class GnssConfig(BackendConfig):
    """``max_sigmas``: roads whose corridor is further than this many sigma from the fix are invalid;
    ``road_half_width_m``: the corridor's half-width (None: :data:`DEFAULT_ROAD_HALF_WIDTH_M`, announced)."""

    max_sigmas: float = 5.0
    road_half_width_m: float | None = None

    def __post_init__(self) -> None:
        if not is_finite_number(self.max_sigmas) or not self.max_sigmas > 0:
            raise RetrievalError(f"gnss back end: max_sigmas must be a finite number > 0, got {self.max_sigmas!r}")
        object.__setattr__(self, "max_sigmas", float(self.max_sigmas))
        if self.road_half_width_m is not None:
            if not is_finite_number(self.road_half_width_m) or self.road_half_width_m < 0:
                raise RetrievalError(f"gnss back end: road_half_width_m must be a finite number >= 0 (metres), got "
                                     f"{self.road_half_width_m!r}")
            object.__setattr__(self, "road_half_width_m", float(self.road_half_width_m))


@register_backend("gnss")
class GnssRetrieval(RetrievalBackend):
    Config = GnssConfig

    @property
    def road_half_width_m(self) -> float:
        width = self.config.road_half_width_m
        return DEFAULT_ROAD_HALF_WIDTH_M if width is None else width

    def assumptions(self, query: Query) -> tuple[str, ...]:
        if self.config.road_half_width_m is not None:
            return ()
        return (f"gnss: the camera is within {DEFAULT_ROAD_HALF_WIDTH_M:g} m of a road's centre line "
                "(retrieval_config road_half_width_m)",)

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        if query.gnss is None:
            raise RetrievalError(f"query {query.id}: the gnss back end needs a GNSS fix (Query.gnss, or --gnss-sigma "
                                 "with known truth in an evaluation)")
        g = self.store.graph
        xy = g.frame.to_xy(query.gnss.lat, query.gnss.lon)
        off_road = np.maximum(g.distances_to_edges(xy) - self.road_half_width_m, 0.0)
        sigmas = off_road / query.gnss.sigma_m
        log_likelihood = -0.5 * sigmas ** 2
        log_likelihood[sigmas > self.config.max_sigmas] = -np.inf
        finite = np.isfinite(log_likelihood)
        edge_scores = np.full(len(log_likelihood), -np.inf)
        if finite.any():
            edge_scores[finite] = np.exp(log_likelihood[finite] - log_likelihood[finite].max())
        node_scores = nodes_from_edges(g, edge_scores)
        return NodeScores(self._primaries(), node_scores, ~np.isfinite(node_scores),
                          {int(k): float(s) for k, s in enumerate(edge_scores) if np.isfinite(s)})
