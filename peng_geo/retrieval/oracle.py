"""``oracle``: the true junctions (the two ends of the query's true edge), for ablations and upper bounds. With
``recall`` < 1 a query misses them (deterministically per query id and ``seed``): its candidates are then the
junctions of a random other edge, as a wrong retrieval would give."""
from __future__ import annotations

import hashlib
from typing import Any, ClassVar

import numpy as np

from peng_geo.localisation import Query
from peng_geo.retrieval.base import NodeScores, QueryFeatures, RetrievalBackend, RetrievalError
from peng_geo.retrieval.registry import register_backend


@register_backend("oracle")
class OracleRetrieval(RetrievalBackend):
    default_config: ClassVar[dict[str, Any]] = {"recall": 1.0, "seed": 0}

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        if query.truth is None or query.truth.edge is None:
            raise RetrievalError(f"query {query.id}: the oracle back end needs the true edge (Query.truth.edge)")
        g = self.store.graph
        digest = hashlib.sha256(f"{self.config['seed']}/{query.id}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        edge = int(query.truth.edge)
        if rng.random() >= float(self.config["recall"]):
            edge = int(rng.choice([k for k in range(len(g.edges)) if k != edge]))
        e = g.edges[edge]
        nodes = self._primaries()
        scores = np.isin(nodes, [e.u, e.v]).astype(float)
        return NodeScores(nodes, scores, np.zeros(len(nodes), bool), {edge: 1.0})
