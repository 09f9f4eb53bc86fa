"""``gnss``: stage 1 from a degraded GNSS fix (position and sigma). An edge scores the likelihood of the fix given a
camera on that road, exp(-d^2 / (2 sigma^2)) with d the distance from the fix to the edge's polyline; a junction the
best of its edges. Nodes further than ``max_sigmas`` sigma are invalid."""
from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from peng_geo.localisation import Query
from peng_geo.retrieval.base import NodeScores, QueryFeatures, RetrievalBackend, RetrievalError, nodes_from_edges
from peng_geo.retrieval.registry import register_backend


@register_backend("gnss")
class GnssRetrieval(RetrievalBackend):
    default_config: ClassVar[dict[str, Any]] = {"max_sigmas": 5.0}

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        if query.gnss is None:
            raise RetrievalError(f"query {query.id}: the gnss back end needs a GNSS fix (Query.gnss, or --gnss-sigma "
                                 "with known truth in an evaluation)")
        g = self.store.graph
        xy = g.frame.to_xy(query.gnss.lat, query.gnss.lon)
        d = g.distances_to_edges(xy)
        sigma = query.gnss.sigma_m
        edge_scores = np.exp(-0.5 * (d / sigma) ** 2)
        edge_scores[d > self.config["max_sigmas"] * sigma] = -np.inf
        node_scores = nodes_from_edges(g, edge_scores)
        return NodeScores(self._primaries(), node_scores, ~np.isfinite(node_scores),
                          {int(k): float(s) for k, s in enumerate(edge_scores) if np.isfinite(s)})
