"""The panorama-graph builder and the CityGraph queries, on hand-made graphs with known answers and on the real
Manhattan Touchdown graph."""
import json
import math

import numpy as np
import pytest

from peng_geo.errors import GraphError, GraphFormatError
from peng_geo.geo import LocalFrame, angle_diff_deg, distance_m, initial_bearing_deg
from peng_geo.graph import build_from_panos, build_grid_graph
from peng_geo.graph.io import load_graph, save_graph

FRAME = LocalFrame(40.75, -73.98)

# Hand-made graph (local metres). J: a junction with three arms, a loop that returns to it, and dead ends A, B, C.
# A separate ring r1..r4 without any junction, and a tiny two-node component t1-t2.
POSITIONS = {
    "J": (0, 0), "a1": (10, 0), "a2": (20, 0), "A": (30, 0),       # J -> A east, two secondaries
    "b1": (0, 10), "B": (0, 20),                                    # J -> B north, one secondary
    "C": (-12, 0),                                                  # J -> C west, no secondary
    "l1": (-5, -10), "l2": (0, -15), "l3": (5, -10),                # loop J -> l1 -> l2 -> l3 -> J
    "r1": (100, 100), "r2": (110, 100), "r3": (110, 110), "r4": (100, 110),
    "t1": (-200, -200), "t2": (-190, -200),
}
LINKS = [("J", "a1"), ("a1", "a2"), ("a2", "A"), ("J", "b1"), ("b1", "B"), ("J", "C"),
         ("J", "l1"), ("l1", "l2"), ("l2", "l3"), ("l3", "J"),
         ("r1", "r2"), ("r2", "r3"), ("r3", "r4"), ("r4", "r1"), ("t1", "t2")]


def write_panos(folder, positions=POSITIONS, links=LINKS, extra_links=(), node_lines=None):
    folder.mkdir(parents=True, exist_ok=True)
    if node_lines is None:
        node_lines = []
        for pid, xy in positions.items():
            lat, lon = FRAME.to_latlon(np.array(xy, dtype=float))
            node_lines.append(f"{pid},45,{lat:.9f},{lon:.9f}")
    (folder / "nodes.txt").write_text("\n".join(node_lines) + "\n")
    lines = []
    for a, b in links:  # both directions, as Touchdown lists them
        lines += [f"{a},0,{b}", f"{b},0,{a}"]
    lines += [f"{a},0,{b}" for a, b in extra_links]
    (folder / "links.txt").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture
def hand_graph(tmp_path):
    # Extra: a duplicate link (J -> a1 listed a third time) and a self-loop (B -> B).
    folder = write_panos(tmp_path / "g", extra_links=[("J", "a1"), ("B", "B")])
    return build_from_panos(folder, min_component_size=3)


def _chains(g) -> set[tuple[str, ...]]:
    return {tuple(g.node_ids[i] for i in (e.u, *e.secondary, e.v)) for e in g.edges}


def test_a_one_way_link_becomes_a_road(tmp_path):
    """Touchdown lists most steps both ways; a step listed one way only (a -> b, no b -> a) is still a road: the graph
    is the same as with both directions listed."""
    both = build_from_panos(write_panos(tmp_path / "both"), min_component_size=3)
    folder = write_panos(tmp_path / "oneway")
    a, b = LINKS[0]
    lines = [line for line in (folder / "links.txt").read_text().splitlines() if line != f"{b},0,{a}"]
    assert len(lines) == 2 * len(LINKS) - 1                      # the reverse of one step is really gone
    (folder / "links.txt").write_text("\n".join(lines) + "\n")
    one_way = build_from_panos(folder, min_component_size=3)
    assert _chains(one_way) == _chains(both) and len(one_way.edges) == len(both.edges)
    assert set(one_way.primary_indices()) == set(both.primary_indices())


def test_hand_made_graph_has_known_primaries_chains_and_counts(hand_graph):
    g = hand_graph
    primary = {g.node_ids[i] for i in g.primary_indices()}
    assert primary == {"J", "A", "B", "C", "r1"}            # r1: the ring's lowest-index node, promoted
    assert g.stats()["n_secondary"] == 9
    report = g.metadata["build"]
    assert report["self_loops_removed"] == 1 and report["duplicate_links_removed"] == 1
    assert report["components_dropped"] == 1 and report["nodes_dropped"] == 2
    assert report["cycles_without_junction"] == 1
    by_ends = {}
    for e in g.edges:
        ends = tuple(sorted((g.node_ids[e.u], g.node_ids[e.v])))
        by_ends.setdefault(ends, []).append([g.node_ids[q] for q in e.secondary])
    assert by_ends[("A", "J")] in ([["a1", "a2"]], [["a2", "a1"]])
    assert by_ends[("B", "J")] == [["b1"]] and by_ends[("C", "J")] == [[]]
    assert sorted(by_ends[("J", "J")][0]) == ["l1", "l2", "l3"]     # the chain returning to its junction
    assert sorted(by_ends[("r1", "r1")][0]) == ["r2", "r3", "r4"]


def test_hand_made_graph_geometry(hand_graph):
    g = hand_graph
    j = g.index_of("J")
    east = next(e for e in g.edges_at(j) if {g.node_ids[e.u], g.node_ids[e.v]} == {"J", "A"})
    assert east.length_m == pytest.approx(30.0, abs=1e-3)
    assert east.bearing_leaving(j) == pytest.approx(90.0, abs=0.01)
    assert east.bearing_leaving(g.index_of("A")) == pytest.approx(270.0, abs=0.01)
    offsets = np.array(east.offsets_m) if g.node_ids[east.u] == "J" else 30.0 - np.array(east.offsets_m)
    np.testing.assert_allclose(sorted(offsets), [10.0, 20.0], atol=1e-3)
    # Heading filter: facing east keeps the road leaving J eastwards and, bidirectionally, the road arriving at J
    # from the west (J-C, a camera driving towards J); facing north-east keeps none.
    west = next(e for e in g.edges_at(j) if {g.node_ids[e.u], g.node_ids[e.v]} == {"J", "C"})
    assert {e.index for e in g.edges_compatible_with_heading(j, 95.0, 10.0)} == {east.index, west.index}
    assert [e.index for e in g.edges_compatible_with_heading(j, 95.0, 10.0, bidirectional=False)] == [east.index]
    assert east not in g.edges_compatible_with_heading(j, 275.0, 10.0, bidirectional=False)
    assert g.edges_compatible_with_heading(j, 45.0, 10.0) == []
    # Neighbour bearings of J point along its five road directions.
    bearings = np.array(g.node(j).bearings_deg)
    expected = [90.0, 0.0, 270.0, math.degrees(math.atan2(-5, -10)) % 360, math.degrees(math.atan2(5, -10))]
    assert len(bearings) == 5
    for b in expected:
        assert np.min(angle_diff_deg(bearings, b)) < 0.01


def test_nearest_queries_and_along_edge_round_trip(hand_graph):
    g = hand_graph
    lat, lon = FRAME.to_latlon(np.array([14.0, 3.0]))       # 3 m north of the J-A road, 14 m east of J
    hit = g.nearest_edge(lat, lon)
    e = g.edges[hit.edge]
    assert {g.node_ids[e.u], g.node_ids[e.v]} == {"J", "A"}
    assert hit.distance_m == pytest.approx(3.0, abs=1e-3)
    from_j = hit.along_m if g.node_ids[e.u] == "J" else e.length_m - hit.along_m
    assert from_j == pytest.approx(14.0, abs=1e-3)
    plat, plon = g.edge_point(hit.edge, hit.along_m)
    assert distance_m(lat, lon, plat, plon) == pytest.approx(3.0, abs=1e-3)
    assert g.edge_along(hit.edge, plat, plon) == pytest.approx(hit.along_m, abs=1e-6)
    assert g.node_ids[g.nearest_node(lat, lon)] == "a1"
    assert g.node_ids[g.nearest_node(lat, lon, kind="primary")] == "J"


def test_graph_json_round_trip(hand_graph, tmp_path):
    path = save_graph(hand_graph, tmp_path / "graph.json")
    back = load_graph(path)
    assert back.stats() == hand_graph.stats()
    assert back.node_ids == hand_graph.node_ids
    assert [(e.u, e.v, e.secondary) for e in back.edges] == [(e.u, e.v, e.secondary) for e in hand_graph.edges]
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(schema="other"), "schema"),
    (lambda d: d.update(version=99), "version"),
    (lambda d: d["nodes"]["lat"].__setitem__(0, None), "lat"),
    (lambda d: d["nodes"].pop("yaw_deg"), "yaw_deg"),
    (lambda d: d["edges"][0].update(v=10_000), "outside"),
    (lambda d: d["edges"].append(dict(d["edges"][0])), "exactly one edge"),
])
def test_graph_json_validation(hand_graph, tmp_path, mutate, message):
    doc = json.loads(save_graph(hand_graph, tmp_path / "g.json").read_text())
    mutate(doc)
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(GraphFormatError, match=message):
        load_graph(tmp_path / "bad.json")


def test_graph_json_not_json(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(GraphFormatError, match="x.json: not valid JSON"):
        load_graph(tmp_path / "x.json")


def test_bad_inputs_give_clear_errors(tmp_path):
    with pytest.raises(GraphFormatError, match="expected 4 comma-separated columns"):
        build_from_panos(write_panos(tmp_path / "cols", node_lines=["J,45,40.75"]))
    with pytest.raises(GraphFormatError, match="invalid yaw/lat/lon"):
        build_from_panos(write_panos(tmp_path / "nan", node_lines=["J,45,nan,-73.98", "A,45,40.75,-73.98"],
                                     links=[("J", "A")]))
    with pytest.raises(GraphFormatError, match="not in nodes.txt"):
        build_from_panos(write_panos(tmp_path / "dangling", extra_links=[("J", "ghost")]))
    dropped = build_from_panos(write_panos(tmp_path / "dangling2", extra_links=[("J", "ghost")]),
                               on_dangling="drop", min_component_size=3)
    assert dropped.metadata["build"]["dangling_links_dropped"] == 1
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "nodes.txt").write_text("")
    (tmp_path / "empty" / "links.txt").write_text("")
    with pytest.raises(GraphFormatError, match="empty"):
        build_from_panos(tmp_path / "empty")
    with pytest.raises(GraphFormatError, match="file not found"):
        build_from_panos(tmp_path / "missing")
    with pytest.raises(GraphFormatError, match="duplicate pano id"):
        build_from_panos(write_panos(tmp_path / "dup", node_lines=["J,45,40.75,-73.98", "J,45,40.76,-73.98"]))
    with pytest.raises(GraphError, match="min_component_size"):
        build_from_panos(write_panos(tmp_path / "tiny"), min_component_size=1000)


def test_grid_graph_known_geometry():
    g = build_grid_graph(blocks_x=3, blocks_y=2, block_size_m=(100.0, 60.0), rotation_deg=30.0,
                         secondary_spacing_m=10.0)
    s = g.stats()
    assert s["n_primary"] == 12 and s["n_edges"] == 3 * 3 + 4 * 2
    assert s["n_secondary"] == 9 * 9 + 8 * 5            # nine 100 m blocks with 9 secondaries, eight 60 m with 5
    bearings = sorted({round(e.bearing_u_deg % 180.0, 3) for e in g.edges})
    assert bearings == pytest.approx([30.0, 120.0], abs=0.01)
    for e in g.edges:
        lat_u, lon_u, lat_v, lon_v = g.lat[e.u], g.lon[e.u], g.lat[e.v], g.lon[e.v]
        assert e.length_m == pytest.approx(distance_m(lat_u, lon_u, lat_v, lon_v), abs=0.01)


# ---------------------------------------------------------------- the real Manhattan Touchdown graph
@pytest.fixture(scope="module")
def manhattan(request):
    data_root = request.getfixturevalue("data_root")
    folder = data_root / "manhattan-touchdown"
    if not (folder / "nodes.txt").is_file():
        pytest.skip(f"{folder} is absent")
    return build_from_panos(folder)


@pytest.mark.realdata
def test_manhattan_every_secondary_on_exactly_one_edge(manhattan):
    g = manhattan
    counts = np.zeros(g.num_nodes, dtype=int)
    for e in g.edges:
        counts[list(e.secondary)] += 1
    assert np.all(counts[g.secondary_indices()] == 1)
    assert np.all(counts[g.primary_indices()] == 0)
    s = g.stats()
    assert s["n_primary"] + s["n_secondary"] == 29641 - g.metadata["build"]["nodes_dropped"]
    # Touchdown's panoramas are ~10 m apart, like StreetLearn's (the paper: 9.83 m).
    assert 8.0 < s["median_secondary_spacing_m"] < 12.0


@pytest.mark.realdata
def test_manhattan_chains_ordered_by_distance(manhattan):
    g = manhattan
    for e in g.edges:
        offsets = np.array(e.offsets_m)
        # Non-decreasing: a few Touchdown panoramas share their predecessor's coordinates (a zero step).
        assert np.all(np.diff(offsets) >= 0)
        if len(offsets):
            assert 0 <= offsets[0] and offsets[-1] <= e.length_m
        # The offsets are the path length along the chain, node by node.
        chain = [e.u, *e.secondary, e.v]
        steps = np.linalg.norm(np.diff(g.xy[chain], axis=0), axis=1)
        np.testing.assert_allclose(np.cumsum(steps)[:-1], offsets, atol=1e-6)


@pytest.mark.realdata
def test_manhattan_edge_bearings_agree_with_geodesy(manhattan):
    g = manhattan
    rng = np.random.default_rng(0)
    errors = []
    for k in rng.choice(len(g.edges), 400, replace=False):
        e = g.edges[k]
        chain = [e.u, *e.secondary, e.v]
        # Independent reference: geographiclib's azimuth from the end to the point ~10 m along (the same look-ahead
        # the edge bearing uses), computed on the ellipsoid from raw lat/lon.
        target_u = g.frame.to_latlon(_point_along(g.xy[chain], 10.0))
        target_v = g.frame.to_latlon(_point_along(g.xy[chain[::-1]], 10.0))
        if distance_m(g.lat[e.u], g.lon[e.u], *target_u) < 1.0:
            continue
        errors.append(angle_diff_deg(e.bearing_u_deg, initial_bearing_deg(g.lat[e.u], g.lon[e.u], *target_u)))
        errors.append(angle_diff_deg(e.bearing_v_deg, initial_bearing_deg(g.lat[e.v], g.lon[e.v], *target_v)))
    assert len(errors) > 700
    assert max(errors) < 2.0


def _point_along(poly, d):
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    d = min(d, cum[-1])
    return np.array([np.interp(d, cum, poly[:, 0]), np.interp(d, cum, poly[:, 1])])


@pytest.mark.realdata
def test_manhattan_stored_yaw_is_along_the_road(manhattan):
    # Touchdown's yaw is the heading of the panorama's centre column, which the capture car points along the road:
    # for most secondary nodes it should match one of the two chain directions.
    g = manhattan
    idx = g.secondary_indices()[::50]
    # (a bearing is NaN where every node that way shares the node's position: Touchdown has a few duplicates)
    diffs = [np.nanmin(angle_diff_deg(g.yaw_deg[i], np.array(g.node(i).bearings_deg))) for i in idx]
    assert np.median(diffs) < 10.0


# ---------------------------------------------------------------------------------------------------- review fixes
def _graph(xy: dict, chains: list[list[str]]):
    ids = list(xy)
    lat, lon = FRAME.to_latlon(np.array([xy[k] for k in ids], dtype=float))
    index = {k: i for i, k in enumerate(ids)}
    from peng_geo.graph import CityGraph
    return CityGraph.from_chains(node_ids=ids, lat=lat, lon=lon, chains=[[index[k] for k in c] for c in chains],
                                 frame=FRAME)


def test_from_chains_rejects_a_node_that_is_both_primary_and_secondary():
    xy = {"u": (0, 0), "q": (10, 0), "v": (20, 0), "w": (10, 10)}
    with pytest.raises(GraphError, match="'q' is an end of one chain and inside another"):
        _graph(xy, [["u", "q", "v"], ["q", "w"]])
    with pytest.raises(GraphError, match="'q' is an end of one chain and inside another"):
        _graph(xy, [["u", "q", "v"], ["w", "u"], ["q"]])        # listed as isolated too


def test_from_chains_rejects_bad_chains_with_graph_errors():
    xy = {"u": (0, 0), "v": (20, 0)}
    from peng_geo.graph import CityGraph
    lat, lon = FRAME.to_latlon(np.array(list(xy.values()), dtype=float))
    with pytest.raises(GraphError, match="outside"):
        CityGraph.from_chains(node_ids=list(xy), lat=lat, lon=lon, chains=[[0, 5]])
    with pytest.raises(GraphError, match="chain 1 is empty"):
        CityGraph.from_chains(node_ids=list(xy), lat=lat, lon=lon, chains=[[0, 1], []])
    with pytest.raises(GraphError, match="'v' is in no chain"):
        CityGraph.from_chains(node_ids=list(xy), lat=lat, lon=lon, chains=[[0]])


def test_graph_file_with_a_junction_inside_an_edge_is_rejected(tmp_path):
    g = _graph({"u": (0, 0), "q": (10, 0), "v": (20, 0)}, [["u", "q", "v"]])
    save_graph(g, tmp_path / "g.json")
    doc = json.loads((tmp_path / "g.json").read_text())
    doc["isolated"] = [doc["edges"][0]["secondary"][0]]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(GraphFormatError, match="bad.json: inconsistent graph"):
        load_graph(tmp_path / "bad.json")
    doc["isolated"], doc["edges"][0]["secondary"] = [], 1
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(GraphFormatError, match=r"edges\[0\].secondary must be a list"):
        load_graph(tmp_path / "bad.json")


def test_duplicate_coordinates_give_no_fake_north_bearing():
    # D sits exactly on J (two panoramas at one spot); the step J -> D has no direction. q2 duplicates q1.
    xy = {"J": (0, 0), "D": (0, 0), "A": (30, 0), "q1": (-10, 0), "q2": (-10, 0), "W": (-20, 0), "S": (0, -20)}
    g = _graph(xy, [["J", "D"], ["J", "A"], ["J", "q1", "q2", "W"], ["J", "S"]])
    J, D = g.index_of("J"), g.index_of("D")
    zero = next(e for e in g.edges if {e.u, e.v} == {J, D})
    assert zero.length_m == 0.0 and math.isnan(zero.bearing_u_deg) and math.isnan(zero.bearing_v_deg)
    for heading in (0.0, 90.0, 180.0, 270.0):    # the zero-length edge is never "compatible" with a compass heading
        assert zero not in g.edges_compatible_with_heading(J, heading, tolerance_deg=90.0)
    assert [round(b) for b in g.node(g.index_of("A")).bearings_deg] == [270]
    # q1's neighbour q2 shares its position: the bearing that way is to W beyond it, west, not a fake 0.
    assert sorted(round(b) for b in g.node(g.index_of("q1")).bearings_deg) == [90, 270]
    assert sorted(round(b) for b in g.node(g.index_of("q2")).bearings_deg) == [90, 270]
    assert math.isnan(g.node(D).bearings_deg[0])
