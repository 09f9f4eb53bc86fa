"""``oracle``: the true junctions (the two ends of the query's true edge), for ablations and upper bounds. With
``recall`` < 1 a query misses them (deterministically per query id and ``seed``): its candidates are then the
junctions of a random other edge, as a wrong retrieval would give."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from peng_geo.errors import RetrievalError
from peng_geo.localisation import Query
from peng_geo.numbers import is_finite_number, is_integer
from peng_geo.retrieval.base import BackendConfig, NodeScores, QueryFeatures, RetrievalBackend
from peng_geo.retrieval.registry import register_backend


@dataclass(frozen=True)
class OracleConfig(BackendConfig):
    """``recall``: the fraction of queries given their true junctions; ``seed``: which queries miss them."""

    recall: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not is_finite_number(self.recall) or not 0.0 <= self.recall <= 1.0:
            raise RetrievalError(f"oracle: recall must be a number in [0, 1], got {self.recall!r}")
        if not is_integer(self.seed):
            raise RetrievalError(f"oracle: seed must be an integer, got {self.seed!r}")
        object.__setattr__(self, "recall", float(self.recall))
        object.__setattr__(self, "seed", int(self.seed))


@register_backend("oracle")
class OracleRetrieval(RetrievalBackend):
    Config = OracleConfig

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        if query.truth is None or query.truth.edge is None:
            raise RetrievalError(f"query {query.id}: the oracle back end needs the true edge (Query.truth.edge)")
        g = self.store.graph
        digest = hashlib.sha256(f"{self.config.seed}/{query.id}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        edge = int(query.truth.edge)
        if rng.random() >= self.config.recall:
            edge = int(rng.choice([k for k in range(len(g.edges)) if k != edge]))
        e = g.edges[edge]
        nodes = self._primaries()
        scores = np.isin(nodes, [e.u, e.v]).astype(float)
        return NodeScores(nodes, scores, np.zeros(len(nodes), bool), {edge: 1.0})
