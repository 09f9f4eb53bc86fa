"""Stage 1 and the compass filter on hand-made scores, graphs and headings."""
from __future__ import annotations

import numpy as np
import pytest

from peng_geo.localisation import Candidate, GnssFix, Query, QueryError, Truth
from peng_geo.localise.compass import candidate_edges
from peng_geo.retrieval import (NodeScores, RetrievalBackend, RetrievalError, backend_names, get_backend,
                                register_backend, select_candidates)
from test_references import _cross


def test_select_candidates_is_min_max_then_top_k_above_theta():
    s = NodeScores(np.array([10, 11, 12, 13, 14]), np.array([0.2, 0.9, 0.5, 0.8, np.nan]), np.array([0, 0, 0, 0, 0],
                   bool))
    c = select_candidates(s, top_k=3, min_confidence=0.5)
    # valid scores 0.2..0.9 -> confidences 0, 1, 3/7, 6/7; NaN is invalid
    assert [x.node for x in c] == [11, 13]
    assert c[0].confidence == 1.0 and abs(c[1].confidence - 6 / 7) < 1e-12
    assert [x.node for x in select_candidates(s, top_k=2, min_confidence=0.0)] == [11, 13]
    tied = NodeScores(np.array([1, 2]), np.array([0.3, 0.3]), np.zeros(2, bool))
    assert [x.confidence for x in select_candidates(tied, 5, 0.5)] == [1.0, 1.0]
    none = NodeScores(np.array([1]), np.array([0.3]), np.ones(1, bool))
    assert select_candidates(none, 5, 0.0) == []


def test_compass_keeps_edges_along_the_heading_either_way():
    g = _cross()
    centre = [i for i in g.primary_indices() if len(g.edges_at(i)) == 4][0]
    cand = [Candidate(int(centre), 1.0, 1.0)]
    bearing = {e.index: e.bearing_leaving(centre) for e in g.edges_at(centre)}
    north_south = sorted(k for k, b in bearing.items() if min(b % 180, 180 - b % 180) < 1)
    east_west = sorted(k for k in bearing if k not in north_south)
    assert sorted(c.edge for c in candidate_edges(g, cand, 10.0, 30.0)) == north_south    # 10 deg: N road and S road
    assert sorted(c.edge for c in candidate_edges(g, cand, 265.0, 30.0)) == east_west
    assert candidate_edges(g, cand, 45.0, 30.0) == []                                        # diagonal: nothing
    assert len(candidate_edges(g, cand, None, 30.0)) == 4                                    # no compass: all
    ordered = candidate_edges(g, cand, 10.0, 30.0, edge_scores={north_south[1]: 0.9, north_south[0]: 0.1})
    assert [c.edge for c in ordered] == [north_south[1], north_south[0]]


def test_gnss_distances_to_edges():
    g = _cross()
    xy = g.xy[g.index_of("n2")] + np.array([3.0, 0.0])      # 3 m east of the northern road
    d = g.distances_to_edges(xy)
    assert abs(np.sort(d)[0] - 3.0) < 1e-6


class _Store:
    def __init__(self, graph):
        self.graph = graph


def test_gnss_and_oracle_backends_score_the_right_junctions():
    g = _cross()
    centre = [i for i in g.primary_indices() if len(g.edges_at(i)) == 4][0]
    on_north_road = g.index_of("n2")                    # 20 m north of the junction (see _cross)
    far_north = g.index_of("n3")
    lat, lon = g.frame.to_latlon(g.xy[on_north_road] + np.array([1.0, 0.0]))
    q = Query(np.zeros((8, 8, 3), np.uint8), gnss=GnssFix(float(lat), float(lon), 5.0), id="q",
              truth=Truth(np.zeros(3), edge=g.edges_at(centre)[0].index))
    gnss = get_backend("gnss")
    gnss.prepare(_Store(g))
    s = gnss.score(q, None)
    best = s.nodes[np.argsort(-np.where(s.invalid, -np.inf, s.scores))[:2]]
    assert set(best) == {centre, far_north}             # the two ends of the road the fix is on
    oracle = get_backend("oracle")
    oracle.prepare(_Store(g))
    o = oracle.score(q, None)
    e = g.edges_at(centre)[0]
    assert set(o.nodes[o.scores == 1]) == {e.u, e.v}
    miss = get_backend("oracle", recall=0.0)
    miss.prepare(_Store(g))
    assert set(miss.score(q, None).nodes[miss.score(q, None).scores == 1]) != {e.u, e.v}
    with pytest.raises(RetrievalError, match="GNSS"):
        gnss.score(Query(np.zeros((8, 8, 3), np.uint8), id="nofix"), None)


def test_registry_and_plugins():
    assert {"sameview", "gnss", "oracle"} <= set(backend_names())
    with pytest.raises(RetrievalError, match="unknown retrieval back end"):
        get_backend("nope")
    with pytest.raises(RetrievalError, match="unknown config"):
        get_backend("gnss", sigma=3)

    @register_backend("test-constant")
    class Constant(RetrievalBackend):
        def score(self, query, features):
            nodes = self.store.graph.primary_indices()
            return NodeScores(nodes, np.ones(len(nodes)), np.zeros(len(nodes), bool))

    b = get_backend("test-constant")
    b.prepare(_Store(_cross()))
    assert len(select_candidates(b.score(None, None), 10, 0.5)) == 5


def test_query_validation():
    with pytest.raises(QueryError, match="heading"):
        Query(np.zeros((4, 4, 3), np.uint8), heading_deg=float("nan"))
    with pytest.raises(QueryError, match="sigma"):
        GnssFix(40.0, -74.0, -1.0)
    with pytest.raises(QueryError, match="finite"):
        GnssFix(float("nan"), -74.0, 3.0)
