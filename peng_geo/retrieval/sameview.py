"""``sameview``: stage 1 against the street-level reference views themselves (no learned weights).

Every view's VLAD vector (``references.vlad``) is compared with the query's; views facing away from the query's
compass heading (more than ``heading_window_deg``) are ignored when a heading is given. An edge scores the best
similarity of the views along it, a junction the best of its edges."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from peng_geo.errors import RetrievalError
from peng_geo.localisation import Query
from peng_geo.numbers import is_finite_number
from peng_geo.retrieval.base import BackendConfig, NodeScores, QueryFeatures, RetrievalBackend, nodes_from_edges
from peng_geo.retrieval.registry import register_backend


@dataclass(frozen=True)
class SameViewConfig(BackendConfig):
    """``heading_window_deg``: views whose heading differs from the query's compass heading by more are ignored
    (the compass is trusted this far; 180 keeps every view)."""

    heading_window_deg: float = 60.0

    def __post_init__(self) -> None:
        if not is_finite_number(self.heading_window_deg) or not 0 < self.heading_window_deg <= 180:
            raise RetrievalError(f"sameview: heading_window_deg must be a number in (0, 180], got "
                                 f"{self.heading_window_deg!r}")
        object.__setattr__(self, "heading_window_deg", float(self.heading_window_deg))


@register_backend("sameview")
class SameViewRetrieval(RetrievalBackend):
    Config = SameViewConfig

    def prepare(self, store: Any) -> None:
        super().prepare(store)
        g = store.graph
        node_of = store.index_views[0]
        rows, edges = [], []
        edges_of_node: dict[int, list[int]] = {}
        for e in g.edges:
            for n in (e.u, *e.secondary, e.v):
                edges_of_node.setdefault(n, []).append(e.index)
        for r, n in enumerate(node_of):
            for k in edges_of_node.get(int(n), []):
                rows.append(r)
                edges.append(k)
        self.pair_rows, self.pair_edges = np.array(rows, dtype=int), np.array(edges, dtype=int)

    def view_similarities(self, query: Query, features: QueryFeatures) -> np.ndarray:
        """(V,) cosine similarity of the query with every view, -inf for views facing away from its heading."""
        return self.store.similarities(features.vlad, query.heading_deg, self.config.heading_window_deg)

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        sims = self.view_similarities(query, features)
        g = self.store.graph
        edge_best = np.full(len(g.edges), -np.inf)
        np.maximum.at(edge_best, self.pair_edges, sims[self.pair_rows])
        node_scores = nodes_from_edges(g, edge_best)
        return NodeScores(self._primaries(), node_scores, ~np.isfinite(node_scores),
                          {int(k): float(s) for k, s in enumerate(edge_best) if np.isfinite(s)})
