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


@pytest.mark.parametrize("sigma", [0.01, 0.5, 2.0, 30.0])
def test_gnss_scores_the_road_a_camera_beside_it_is_on_for_any_sigma(sigma):
    """A camera 3 m beside the centre line of the northern road (a lane, a pavement): whatever the fix's sigma, the
    two ends of that road are the best junctions, every score finite, and the best one exactly 1. Before, sigma 0.5
    put the road 6 sigma away (beyond max_sigmas) and a sigma of 0.01 underflowed every score."""
    g = _cross()
    centre = [i for i in g.primary_indices() if len(g.edges_at(i)) == 4][0]
    far_north = g.index_of("n3")
    lat, lon = g.frame.to_latlon(g.xy[g.index_of("n2")] + np.array([3.0, 0.0]))
    q = Query(np.zeros((8, 8, 3), np.uint8), gnss=GnssFix(float(lat), float(lon), sigma), id="q")
    gnss = get_backend("gnss")
    gnss.prepare(_Store(g))
    s = gnss.score(q, None)
    north_road = [e.index for e in g.edges_at(centre) if far_north in (e.u, e.v)][0]
    assert s.edge_scores[north_road] == 1.0
    assert all(0.0 <= v <= 1.0 for v in s.edge_scores.values())
    top = select_candidates(s, 2, 0.5)
    assert {c.node for c in top} == {centre, far_north}
    assert any("6 m of a road" in a for a in gnss.assumptions(q))    # the default corridor is announced


def test_gnss_likelihoods_keep_their_order_where_the_absolute_ones_underflow():
    """A fix 4 m beyond the northern road's 6 m corridor and 14 m and more beyond the others', sigma 0.1 m, every
    road allowed (max_sigmas huge): exp(-d^2 / 2 sigma^2) is 0.0 in floating point for all of them, which made every
    junction tie; relative likelihoods keep the nearest road first."""
    g = _cross()
    lat, lon = g.frame.to_latlon(g.xy[g.index_of("n2")] + np.array([10.0, 0.0]))
    q = Query(np.zeros((8, 8, 3), np.uint8), gnss=GnssFix(float(lat), float(lon), 0.1), id="q")
    gnss = get_backend("gnss", max_sigmas=1e9, road_half_width_m=6.0)
    gnss.prepare(_Store(g))
    assert gnss.assumptions(q) == ()                                # the width was given: nothing assumed
    s = gnss.score(q, None)
    assert np.exp(-0.5 * (4.0 / 0.1) ** 2) == 0.0                   # the old score of the best road
    far_north = g.index_of("n3")
    centre = [i for i in g.primary_indices() if len(g.edges_at(i)) == 4][0]
    assert {c.node for c in select_candidates(s, 3, 0.5)} == {centre, far_north}    # the rest score ~0
    with pytest.raises(RetrievalError, match="road_half_width_m"):
        get_backend("gnss", road_half_width_m=-1.0)
    with pytest.raises(RetrievalError, match="max_sigmas"):
        get_backend("gnss", max_sigmas=True)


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


def test_candidates_are_strictly_above_theta_c():
    """The paper's C_k = {c_i | c_i > theta_c}: confidences 0, 0.5, 1 with theta_c 0.5 keep only the best."""
    scores = NodeScores(np.arange(3), np.array([0.0, 1.0, 2.0]), np.zeros(3, bool))
    assert [c.node for c in select_candidates(scores, 5, 0.5)] == [2]
    assert [(c.node, c.confidence) for c in select_candidates(scores, 5, 0.49)] == [(2, 1.0), (1, 0.5)]


def test_query_validation():
    with pytest.raises(QueryError, match="heading"):
        Query(np.zeros((4, 4, 3), np.uint8), heading_deg=float("nan"))
    for sigma in (-1.0, 0.0):             # a zero sigma is no fix: its likelihood is a delta nobody can meet
        with pytest.raises(QueryError, match="sigma"):
            GnssFix(40.0, -74.0, sigma)
    with pytest.raises(QueryError, match="finite"):
        GnssFix(float("nan"), -74.0, 3.0)


def test_numbers_of_numpy_types_are_numbers_and_booleans_are_not():
    """heading=np.float32(290.0) was refused and heading=True taken as 1 deg; numpy numbers are now numbers (stored
    as Python floats, JSON-ready) everywhere a float is, and booleans are refused everywhere."""
    from peng_geo.localise.config import ConfigError, PipelineConfig
    image = np.zeros((4, 4, 3), np.uint8)
    q = Query(image, heading_deg=np.float32(290.0), heading_sigma_deg=np.int64(3),
              gnss=GnssFix(np.float32(40.5), np.float64(-74.0), np.float16(2.0)))
    assert q.heading_deg == 290.0 and type(q.heading_deg) is float and type(q.heading_sigma_deg) is float
    assert type(q.gnss.sigma_m) is float and abs(q.gnss.lat - 40.5) < 1e-6
    for flag in (True, np.bool_(False)):
        with pytest.raises(QueryError, match="heading_deg must be a finite number"):
            Query(image, heading_deg=flag)
        with pytest.raises(QueryError, match="sigma_m must be a finite number"):
            GnssFix(40.0, -74.0, flag)
    config = PipelineConfig(top_k=np.int64(3), heading_tolerance_deg=np.float32(20.0), min_confidence=np.float64(0.4))
    assert config.to_dict()["top_k"] == 3 and type(config.top_k) is int and type(config.heading_tolerance_deg) is float
    for bad in ({"top_k": True}, {"top_k": 2.0}, {"min_confidence": True}, {"default_hfov_deg": np.bool_(True)}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            PipelineConfig(**bad)


def test_gnss_edge_scores_are_the_corridor_likelihoods_relative_to_the_best():
    """Values, not a ranking: a fix at (10, 20) m (east of the northern road's n2), sigma 10 m, the default 6 m
    corridor. Distances by hand: northern road (x = 0, y 0..30) 10 m -> 4 m beyond its corridor; eastern road (y = 0,
    x 0..30) 20 -> 14 m; western and southern roads end at the junction, sqrt(10^2 + 20^2) = 22.36 -> 16.36 m. Each
    edge's score is exp(-(d^2 - 4^2) / (2 * 10^2)), the northern road's 1."""
    g = _cross()
    centre = [i for i in g.primary_indices() if len(g.edges_at(i)) == 4][0]
    lat, lon = g.frame.to_latlon(g.xy[centre] + np.array([10.0, 20.0]))
    q = Query(np.zeros((8, 8, 3), np.uint8), gnss=GnssFix(float(lat), float(lon), 10.0), id="q")
    gnss = get_backend("gnss")
    gnss.prepare(_Store(g))
    scores = gnss.score(q, None).edge_scores
    by_direction = {}
    for e in g.edges_at(centre):
        far = g.xy[e.other_end(centre)] - g.xy[centre]
        by_direction["north" if far[1] > 1 else "south" if far[1] < -1 else "east" if far[0] > 1 else "west"] = e.index
    off = {"north": 4.0, "east": 14.0, "west": np.hypot(10, 20) - 6.0, "south": np.hypot(10, 20) - 6.0}
    for direction, edge in by_direction.items():
        expected = np.exp(-(off[direction] ** 2 - 4.0 ** 2) / (2 * 10.0 ** 2))
        assert scores[edge] == pytest.approx(expected, rel=1e-4), direction
