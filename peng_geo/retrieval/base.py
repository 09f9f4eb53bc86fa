"""Stage 1: score the primary nodes (junctions) of the city graph for a query.

One interface (hloc's plug-in point, adapted to a graph): a back end turns a query into :class:`NodeScores` -- a score
per primary node plus an invalid mask, and optionally a score per edge that orders stage 2. :func:`select_candidates`
then applies the paper's scheme: scores min-max scaled to confidences in [0, 1] over the valid nodes, and the top
``k`` nodes whose confidence exceeds ``theta_c`` are the candidates.
"""
from __future__ import annotations

import abc
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from peng_geo.errors import RetrievalError
from peng_geo.localisation import Candidate, Query


@dataclass(frozen=True)
class QueryFeatures:
    """What the pipeline extracted from the query once, for every stage: local features and the VLAD vector
    (``vlad`` (K*D,) float32, unit norm; zeros for an image without features)."""

    features: Any
    vlad: np.ndarray


@dataclass(frozen=True)
class NodeScores:
    """Scores of the primary nodes: ``nodes`` (P,) graph indices, ``scores`` (P,) larger is better, ``invalid`` (P,)
    True where a node must not be a candidate. ``edge_scores`` maps edge index -> score for back ends that see edges
    (stage 2 tries edges in descending order of it; otherwise by their nodes' confidence)."""

    nodes: np.ndarray
    scores: np.ndarray
    invalid: np.ndarray
    edge_scores: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.nodes)
        if np.shape(self.scores) != (n,) or np.shape(self.invalid) != (n,):
            raise RetrievalError(f"NodeScores needs nodes, scores and invalid of equal length, got {len(self.nodes)}, "
                                 f"{np.shape(self.scores)}, {np.shape(self.invalid)}")
        object.__setattr__(self, "invalid", np.asarray(self.invalid, bool) | ~np.isfinite(self.scores))


def select_candidates(scores: NodeScores, top_k: int, min_confidence: float) -> list[Candidate]:
    """The paper's C_k = {c_i | c_i > theta_c and i < k}, confidences min-max scaled over the valid nodes.

    A single valid node, or all valid nodes tied, get confidence 1 (nothing tells them apart)."""
    valid = np.flatnonzero(~scores.invalid)
    if valid.size == 0:
        return []
    s = scores.scores[valid].astype(float)
    span = float(s.max() - s.min())
    conf = (s - s.min()) / span if span > 0 else np.ones_like(s)
    order = np.argsort(-s, kind="stable")[:top_k]
    return [Candidate(int(scores.nodes[valid[i]]), float(s[i]), float(conf[i])) for i in order
            if conf[i] > min_confidence or (span == 0 and conf[i] >= min_confidence)]


@dataclass(frozen=True)
class BackendConfig:
    """The options of a retrieval back end: a back end declares its own frozen dataclass subclass as ``Config``, every
    option a field with its default, values checked in ``__post_init__`` (raise :class:`RetrievalError`). The empty
    base is the ``Config`` of a back end without options."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def make_backend_config(config_type: type[BackendConfig], options: dict[str, Any], backend: str) -> BackendConfig:
    """``config_type(**options)``, refusing an unknown option by name and listing the valid ones."""
    valid = sorted(f.name for f in fields(config_type))
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise RetrievalError(f"unknown config key(s) {unknown} for retrieval back end {backend!r}; valid keys: {valid}")
    return config_type(**options)


class RetrievalBackend(abc.ABC):
    """A stage-1 back end, configured by keyword options that become its typed ``Config`` (``self.config``).

    ``prepare(store)`` is called once with the reference store before the first query; ``score(query, features)``
    must not modify shared state (a pipeline may score queries from several threads)."""

    name: ClassVar[str] = ""
    Config: ClassVar[type[BackendConfig]] = BackendConfig

    def __init__(self, **options: Any) -> None:
        self.config = make_backend_config(self.Config, options, self.name)
        self.store = None

    def prepare(self, store: Any) -> None:
        self.store = store

    @abc.abstractmethod
    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        """Score every primary node for ``query``; raise RetrievalError when this back end cannot."""

    def assumptions(self, query: Query) -> tuple[str, ...]:
        """Sentences naming what this back end assumed about ``query`` because neither the query nor the config said
        (a default in use); the pipeline adds them to the result's ``assumed``."""
        return ()

    def _primaries(self) -> np.ndarray:
        return self.store.graph.primary_indices()


def nodes_from_edges(graph: Any, edge_scores: np.ndarray) -> np.ndarray:
    """Each primary node's score as the best score of its edges, (P,) over ``graph.primary_indices()``; -inf for a
    node without edges. Junctions are scored by their roads: a query mid-block is nearer its road than its nodes."""
    best = np.full(graph.num_nodes, -np.inf)
    for e in graph.edges:
        best[e.u] = max(best[e.u], edge_scores[e.index])
        best[e.v] = max(best[e.v], edge_scores[e.index])
    return best[graph.primary_indices()]
