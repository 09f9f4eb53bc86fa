"""The reference store: canonical views, pose priors against the synthetic city's exact truth, resumability after
SIGKILL, and the dask path giving the same store as local processes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from matchers import FeatureStore
from peng_geo.errors import ReferenceStoreError
from peng_geo.graph.io import load_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation
from peng_geo.references.precompute import precompute
from peng_geo.references.store import ReferenceStore, StoreConfig
from peng_geo.references.views import canonical_headings
from peng_geo.synth import load_synth_city
from solvers import Pose, rotation_error_deg, translation_direction_error_deg
from synth_fixtures import city_part


def _cross() -> CityGraph:
    """A junction with four roads leaving north, east, south and west, each through two secondary nodes."""
    lat0, lon0 = 40.0, -74.0
    dlat, dlon = 10.0 / 111_000.0, 10.0 / (111_000.0 * np.cos(np.radians(lat0)))
    coords = [(0, 0)] + [(k * dy, k * dx) for dy, dx in ((1, 0), (0, 1), (-1, 0), (0, -1)) for k in (1, 2, 3)]
    lat = np.array([lat0 + a * dlat for a, _ in coords])
    lon = np.array([lon0 + b * dlon for _, b in coords])
    chains = [[0, 1 + 3 * r, 2 + 3 * r, 3 + 3 * r] for r in range(4)]
    return CityGraph.from_chains(node_ids=[f"n{i}" for i in range(len(coords))], lat=lat, lon=lon, chains=chains)


def test_canonical_headings_face_along_every_road_both_ways():
    g = _cross()
    centre = int(np.flatnonzero([len(g.edges_at(i)) == 4 if g.is_primary[i] else False
                                 for i in range(g.num_nodes)])[0])
    h = np.array(canonical_headings(g, centre, merge_deg=20.0))
    assert len(h) == 4 and np.allclose(np.sort(h), [0, 90, 180, 270], atol=0.05)   # N/S and E/W merge pairwise
    secondary = int(g.secondary_indices()[0])
    hs = canonical_headings(g, secondary, merge_deg=20.0)
    assert len(hs) == 2 and abs(((hs[1] - hs[0]) % 360) - 180) < 1e-6


@pytest.mark.slow
def test_store_views_and_priors_match_the_truth(tiny_store):
    city_dir, root, report = tiny_store
    city = load_synth_city(city_dir)
    store = ReferenceStore.open(city_dir, root)
    assert report["failures"] == {"nodes": {}, "edges": {}} and report["views"] == len(store.all_views())
    true_pose = {n.index: n for n in city.nodes}
    rot_err, dir_err, yaw_before, yaw_after = [], [], [], []
    for k in range(len(store.graph.edges)):
        prior = store.edge_prior(k)
        for d in ("forward", "backward"):
            for p in prior.pairs[d]:
                va, vb = store.view(p.view_a), store.view(p.view_b)
                # the true poses of the two crops: the node's true centre, the crop heading corrected by the
                # node's true yaw error (crops are cut relative to the stored panorama yaw)
                ta, tb = (Pose.from_center(camera_rotation(v.heading_deg + true_pose[v.node].yaw_deg
                                                           - true_pose[v.node].stored_yaw_deg),
                                           true_pose[v.node].pose.center) for v in (va, vb))
                true_rel = tb @ ta.inverse()
                if p.relative is None:
                    continue
                rot_err.append(rotation_error_deg(p.relative.R, true_rel.R))
                dir_err.append(translation_direction_error_deg(p.relative.t, true_rel.t))
                # the per-edge adjustment makes the pair's relative yaw agree better with the truth
                adj = prior.poses[p.view_b] @ prior.poses[p.view_a].inverse()
                yaw_before.append(rotation_error_deg((vb.pose @ va.pose.inverse()).R, true_rel.R))
                yaw_after.append(rotation_error_deg(adj.R, true_rel.R))
                assert len(p.points3D) == len(p.index_a) == len(p.index_b)
    assert len(rot_err) >= 100
    assert np.median(rot_err) < 0.3 and np.percentile(rot_err, 90) < 1.0, np.median(rot_err)
    assert np.median(dir_err) < 3.0, np.median(dir_err)
    assert np.median(yaw_after) < 0.7 * np.median(yaw_before), (np.median(yaw_before), np.median(yaw_after))


@pytest.mark.slow
def test_precompute_resumes_after_sigkill_without_recomputing(tiny_dir, tmp_path):
    """Killed after 8 of its nodes' views, a precompute resumes where it stopped. On four edges of the tiny city
    (25 nodes, a junction among them): what a kill leaves is per file, not per city size."""
    city = city_part(tiny_dir, tmp_path / "part", edges=[0, 1, 6, 8])
    n_nodes = load_graph(city / "graph.json").num_nodes
    assert n_nodes == 25
    store = tmp_path / "store"
    code = ("from peng_geo.references.precompute import precompute; "
            f"precompute({str(city)!r}, {str(store)!r}, workers=1, progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((store / "views").glob("*.h5"))) < 8:
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p: p.stat().st_mtime_ns for p in (store / "views").glob("*.h5")}
    assert 8 <= len(done) < n_nodes and not (store / "report.json").exists()
    for p in done:                                    # whatever is there is whole
        assert FeatureStore(p).names()
    with pytest.raises(ReferenceStoreError, match="incomplete"):
        ReferenceStore.open(city, store)
    # what a kill inside a write leaves (fileio.atomic_path's private folder), whether or not this kill did
    (store / "views" / ".E9S9.h5.x1y2z3.tmp").mkdir(exist_ok=True)
    (store / "views" / ".E9S9.h5.x1y2z3.tmp" / "E9S9.h5").write_bytes(b"half")
    report = precompute(city, store, workers=1, progress=False)
    assert report["computed"]["nodes"] == n_nodes - len(done)
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())   # nothing done was redone
    assert not list((store / "views").glob(".*"))                    # no stray partial files
    assert ReferenceStore.open(city, store).index.vectors.shape[0] == report["views"]


@pytest.mark.slow
def test_dask_gives_the_same_store_as_local_processes(tiny_dir, tmp_path):
    """Two edges of the tiny city (13 nodes) precomputed with two local processes and with a local dask cluster:
    the same store, view by view and pair by pair (the scheduler only carries tasks; the city's size adds nothing)."""
    pytest.importorskip("distributed", reason="dask.distributed is the [dask] extra (in [dev])")
    city_dir = city_part(tiny_dir, tmp_path / "part", edges=[0, 6])
    local_root, dask_root = tmp_path / "local-store", tmp_path / "dask-store"
    precompute(city_dir, local_root, workers=2, progress=False)
    precompute(city_dir, dask_root, workers=2, scheduler="local", progress=False)
    a, b = ReferenceStore.open(city_dir, local_root), ReferenceStore.open(city_dir, dask_root)
    # every secondary's 2 views, the corner junction's 4 (two roads, both ways), each road end's 2
    assert len(a.all_views()) == 10 * 2 + 4 + 2 * 2 and all(a.edge_prior(k).pairs["forward"] for k in (0, 1))
    assert [v.name for v in a.all_views()] == [v.name for v in b.all_views()]
    for va in a.all_views():
        np.testing.assert_array_equal(a.features(va).keypoints, b.features(b.view(va.name)).keypoints)
    for k in range(len(a.graph.edges)):
        pa, pb = a.edge_prior(k), b.edge_prior(k)
        for d in ("forward", "backward"):
            assert [len(p.points3D) for p in pa.pairs[d]] == [len(p.points3D) for p in pb.pairs[d]]
            for p, q in zip(pa.pairs[d], pb.pairs[d]):
                np.testing.assert_allclose(p.points3D, q.points3D, atol=1e-9)
    np.testing.assert_allclose(a.index.vectors, b.index.vectors, atol=1e-6)


def test_store_refuses_another_graph_or_config(tiny_store, tmp_path):
    city_dir, root, _ = tiny_store
    with pytest.raises(ReferenceStoreError, match="another configuration"):
        ReferenceStore.create(city_dir, root, StoreConfig(vocabulary_words=32))
    with pytest.raises(ReferenceStoreError, match="precompute"):
        ReferenceStore.open(city_dir, tmp_path / "nothing-here")
    with pytest.raises(ReferenceStoreError, match="graph.json"):
        ReferenceStore.create(tmp_path, tmp_path / "s")


def test_a_store_with_files_deleted_is_refused_at_open_and_precompute_remakes_them(tiny_store, tmp_path, capsys):
    """Half the view files and one edge prior deleted: opening names the missing files and says "rerun precompute"
    (before, it opened and every query failed with "no view ... in the reference store"); the CLI says it in one
    line; precompute remakes exactly what is missing and the store opens again, the same as before."""
    import shutil

    from peng_geo.cli import main
    city_dir, root, _ = tiny_store
    store = tmp_path / "store"
    shutil.copytree(root, store)
    views = sorted((store / "views").glob("*.h5"))
    for p in views[::2]:
        p.unlink()
    (store / "edges" / "e3.h5").unlink()
    with pytest.raises(ReferenceStoreError, match=r"incomplete: 36 of its files are missing \(views/.*rerun `peng-geo "
                                             r"precompute"):
        ReferenceStore.open(city_dir, store)
    query = next((city_dir / "queries").glob("*.jpg"))
    assert main(["localise", str(city_dir), str(query), "--store", str(store), "--heading", "10"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "files are missing" in err[0] and "rerun `peng-geo precompute" in err[0]
    report = precompute(city_dir, store, workers=1, progress=False)
    assert report["computed"] == {"nodes": 35, "edges": 1}
    a, b = ReferenceStore.open(city_dir, root), ReferenceStore.open(city_dir, store)
    assert b.missing_files() == [] and [v.name for v in a.all_views()] == [v.name for v in b.all_views()]


def test_a_views_feature_index_is_built_once_and_finds_the_full_matchs_correspondences(tiny_store):
    """The cached per-view FLANN index (what the query refinement searches) is one object per view and settings,
    and its one-to-one ratio-test matches are nearly those of the matcher's full mutual match between two views of
    neighbouring nodes (measured: 138 of the 139 mutual matches found, 147 in all)."""
    from peng_geo.references.store import ReferenceStore
    city_dir, root, _ = tiny_store
    store = ReferenceStore.open(city_dir, root)
    prior = next(p for p in (store.edge_prior(e) for e in range(len(store.graph.edges))) if p is not None)
    a, b = (store.view(n) for n in prior.chain_views["forward"][:2])
    index = store.feature_index(b, 64)
    assert store.feature_index(b, 64) is index and store.feature_index(b, 32) is not index
    full = store.config.make_matcher().match_features(store.features(a), store.features(b))
    found = index.match(store.features(a), 0.8)[0][0]
    mutual = {tuple(ij) for ij in full.indices.tolist()}
    by_index = {tuple(ij) for ij in found.indices.tolist()}
    assert len(mutual) > 100
    assert len(mutual & by_index) >= 0.85 * len(mutual), (len(mutual), len(by_index), len(mutual & by_index))


def _distance_to_scene(points: np.ndarray, walls) -> np.ndarray:
    """(N,) distance of each point (N, 3) to the synthetic scene's nearest surface: the ground (z = 0) or a vertical
    wall segment (buildings and parked vehicles) below its top; a point above a wall's top is not on that wall."""
    p = points[:, None, :2]
    ab = (walls.b - walls.a)[None]
    t = np.clip(((p - walls.a[None]) * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
    to_wall = np.linalg.norm(p - (walls.a[None] + t[..., None] * ab), axis=-1)
    to_wall = np.where(points[:, 2:3] > walls.height[None] + 0.05, np.inf, to_wall)
    return np.minimum(np.abs(points[:, 2]), to_wall.min(axis=1))


def test_the_stores_triangulated_points_lie_on_the_scenes_surfaces(easy_store):
    """The points of every edge's consistent cloud against the synthetic scene itself (its walls and ground, not the
    store's own reprojection): with exact metadata the median point is 0.24 m from a surface (measured; the depth
    noise of a 10 m baseline at 20-30 m with 320 px focal length is ~0.3 m) and 77 % lie within 1 m. A sign slip in
    a pose, a wrong scale or a point triangulated from the wrong pair moves them metres off. (About 20 % are
    further: features on the sky and beyond the last facade, triangulated at small parallax.)"""
    from peng_geo.synth.dataset import build_city_for, make_plan

    city_dir, store_dir = easy_store
    scene = build_city_for(make_plan("tiny", 0, "easy")).scene_ref
    store = ReferenceStore.open(city_dir, store_dir)
    clouds = [c.points3D for k in range(len(store.graph.edges)) for c in store.edge_prior(k).clouds.values()
              if c is not None and len(c.points3D)]
    points = np.concatenate(clouds)
    assert len(points) > 5000
    distance = _distance_to_scene(points, scene.walls)
    assert np.median(distance) < 0.5 and np.mean(distance < 1.0) > 0.7, (np.median(distance), np.mean(distance < 1.0))


# ---------------------------------------------------------------------------------------------------- adjustment
def test_both_adjustments_read_one_metadata_accuracy_and_one_relative_accuracy():
    """The precompute's per-edge adjustment and refine's city-wide one resolve the metadata accuracy by the same rule
    (configured, else the graph's declaration, else the one default) and weigh relative poses with the same
    accuracy: changing either in one place changes both."""
    from peng_geo.references.adjustment import AdjustOptions
    from peng_geo.references.observations import MetadataAccuracy
    from peng_geo.references.priors import edge_adjust_options
    from peng_geo.references.store import PriorOptions

    for metadata, configured in (({}, (None, None)), ({"gnss_sigma_m": 0.3, "yaw_sigma_deg": 0.7}, (None, None)),
                                 ({"gnss_sigma_m": 0.3}, (4.0, 6.0))):
        graph = _cross()
        graph.metadata.update(metadata)
        priors = PriorOptions(gnss_sigma_m=configured[0], yaw_sigma_deg=configured[1])
        refine = AdjustOptions(gnss_sigma_m=configured[0], yaw_sigma_deg=configured[1])
        expected = MetadataAccuracy(configured[0] if configured[0] is not None else
                                    metadata.get("gnss_sigma_m", MetadataAccuracy().position_sigma_m),
                                    configured[1] if configured[1] is not None else
                                    metadata.get("yaw_sigma_deg", MetadataAccuracy().yaw_sigma_deg))
        assert priors.accuracy(graph) == refine.accuracy(graph) == expected
        edge = edge_adjust_options(priors.accuracy(graph))
        assert edge.accuracy(graph) == expected          # the edge problem is told the store's accuracy
    assert edge.relative == AdjustOptions().relative      # one relative-pose accuracy for both adjustments
    assert not hasattr(PriorOptions(), "relative_rotation_sigma_deg")
    assert MetadataAccuracy(0.0, 2.0).exact and not MetadataAccuracy(0.1, 0.1).exact


def _hand_made_edge(yaw_error_deg: np.ndarray, xy_error_m: np.ndarray, wrong_pair: int | None = None):
    """A bent road of 7 references 10 m apart (one edge: junction, 5 secondary nodes, junction; graph nodes 2-8,
    after a lead-in edge 0-1-2, so that the edge's problem is a strict subset of the graph's nodes) whose stored
    poses are the truth plus the given errors; the relative poses between consecutive references, both ways along
    the road, are the true ones (``wrong_pair``: that pair's forward rotation 15 deg off, a pose locked onto a
    repeated facade). Returns (a stand-in store, views, measurements, the edge's graph nodes (7,), true centres
    (7, 2), true yaws (7,))."""
    from types import SimpleNamespace

    from peng_geo.geo import LocalFrame
    from peng_geo.references.observations import RelativeObservation
    from peng_geo.references.priors import _Measured
    from peng_geo.references.store import PriorOptions
    from peng_geo.references.views import View
    from solvers import Camera

    bearing = np.radians([80.0, 85.0, 90.0, 95.0, 100.0, 105.0])          # the road turns 25 deg along the edge
    true_xy = np.vstack([[0.0, 0.0], np.cumsum(10.0 * np.column_stack([np.sin(bearing), np.cos(bearing)]), 0)])
    true_yaw = np.degrees(np.concatenate([bearing, bearing[-1:]]))
    frame = LocalFrame(52.52, 13.40)
    nodes = np.arange(2, 9)
    lat, lon = frame.to_latlon(np.vstack([[[-20.0, 0.0], [-10.0, 0.0]], true_xy + xy_error_m]))
    graph = CityGraph.from_chains(node_ids=[f"n{i}" for i in range(9)], lat=lat, lon=lon,
                                  chains=[[0, 1, 2], list(nodes)], yaw_deg=np.r_[90.0, 90.0, true_yaw + yaw_error_deg],
                                  frame=frame, metadata={"gnss_sigma_m": 1.0, "yaw_sigma_deg": 2.0})
    true_xy = graph.xy[nodes] - xy_error_m         # the truth in the graph's own frame (round trip through lat/lon)
    cam = Camera(320.0, 320.0, 320.0, 240.0, 640, 480)

    def pose(xy: np.ndarray, yaw: float) -> Pose:
        return Pose.from_center(camera_rotation(float(yaw)), np.array([xy[0], xy[1], 2.5]))

    views = [View(f"n{i}@h", i, float(graph.yaw_deg[i]), cam, pose(graph.xy[i], graph.yaw_deg[i])) for i in nodes]
    truth = [pose(true_xy[i], true_yaw[i]) for i in range(7)]
    measured = []
    for i in range(6):
        for a, b, direction in ((i, i + 1, "forward"), (i + 1, i, "backward")):
            rel = truth[b] @ truth[a].inverse()
            if wrong_pair is not None and (a, b) == (wrong_pair, wrong_pair + 1):
                rel = Pose(camera_rotation(15.0) @ camera_rotation(0.0).T @ rel.R, rel.t)   # 15 deg about the vertical
            obs = RelativeObservation.from_pose(views[a], views[b], rel, 200, "edge")
            measured.append(_Measured(direction, views[a], views[b], obs, np.zeros((0, 2)), np.zeros((0, 2)),
                                      np.zeros((0, 2), int)))
    store = SimpleNamespace(graph=graph, config=SimpleNamespace(priors=PriorOptions()))
    return store, views, measured, nodes, true_xy, true_yaw


def _pose_errors_deg(xy: np.ndarray, yaw: np.ndarray, true_xy: np.ndarray, true_yaw: np.ndarray) -> \
        tuple[np.ndarray, np.ndarray]:
    """(yaw errors (N,), bearing errors of the N - 1 consecutive segments (N - 1,)), degrees, each minus the mean yaw
    error: what the relative poses of consecutive pairs correct (relative yaws and the directions between cameras),
    not the turn and offset the whole edge shares nor the segments' lengths (directions carry no scale)."""
    seg, true_seg = np.diff(xy, axis=0), np.diff(true_xy, axis=0)
    bearing = np.degrees(np.arctan2(seg[:, 0], seg[:, 1]) - np.arctan2(true_seg[:, 0], true_seg[:, 1]))
    yaw_error = yaw - true_yaw
    return yaw_error - yaw_error.mean(), (bearing + 180.0) % 360.0 - 180.0 - yaw_error.mean()


@pytest.mark.parametrize("wrong_pair", [None, 2])
def test_the_edge_adjustment_recovers_a_hand_made_edges_relative_geometry(wrong_pair):
    """Stored poses ~1 m and ~2 deg off the truth (independent per node; relative yaws up to 5 deg and segment
    bearings 6 deg off), exact relative poses (and, parametrised, one of them 15 deg wrong, which the robust loss must
    overrule): the adjusted edge has the true relative yaws and the true directions between consecutive cameras, up
    to the one turn the whole edge shares (the truth: every node's yaw error equal, and every segment turned by it)."""
    from peng_geo.references.priors import adjust_edge

    rng = np.random.default_rng(3)
    store, views, measured, nodes, true_xy, true_yaw = _hand_made_edge(rng.normal(0.0, 2.0, 7),
                                                                       rng.normal(0.0, 0.8, (7, 2)), wrong_pair)
    corrections, covariances, info = adjust_edge(store, views, measured)
    assert sorted(corrections) == nodes.tolist() and info["adjusted"] and info["relative_poses"] == 12
    # each node's marginal covariance: positive definite, and tighter than its metadata prior alone along x and y
    prior = store.config.priors.accuracy(store.graph)
    for n in nodes:
        c = covariances[n]
        assert np.all(np.linalg.eigvalsh(c) > 0) and max(c[0, 0], c[1, 1]) <= prior.position_sigma_m ** 2 + 1e-9
    d = np.array([corrections[i] for i in nodes])
    xy, yaw = store.graph.xy[nodes], store.graph.yaw_deg[nodes]
    yaw_before, bearing_before = _pose_errors_deg(xy, yaw, true_xy, true_yaw)
    yaw_after, bearing_after = _pose_errors_deg(xy + d[:, :2], yaw + d[:, 2], true_xy, true_yaw)
    assert np.abs(yaw_before).max() > 4.0 and np.abs(bearing_before).max() > 5.0
    # measured: 0.03 / 0.05 deg (the priors' pull), 0.03 / 0.12 deg with the wrong pair (a quadratic loss: degrees)
    tolerance = 0.1 if wrong_pair is None else 0.3
    assert np.abs(yaw_after).max() < tolerance and np.abs(bearing_after).max() < tolerance, (yaw_after, bearing_after)


def test_the_edge_problems_graduated_passes_pull_in_a_node_metres_off_that_one_pass_leaves():
    """The edge problem follows refine's graduated floors on its relative poses (``graduate_relative``; refine's
    problem floors its satellites only). A node 3 m across the road and 2.5 deg off its true yaw, and one of its
    pair's two observations wrong (the forward pose 15 deg off, as on the demo's edge 0, whose E0S1 -> E0S2 pair lost
    one direction): solved at full strength at once, the wrong observation and the node's offset agree well enough
    that the correct backward observation is dropped as the outlier and the node stays metres off; the loose passes
    first pull the node in along its other pairs, then the wrong one alone is dropped. Measured: 0.14 m against
    1.18 m. (The band is narrow: with exact observations only, or with the node 3.25 m off, both solves end in the
    same place; loosening a sigma never adds pull on a row already far in the Cauchy tail.)"""
    from dataclasses import replace

    from peng_geo.references.adjustment import AdjustOptions, Problem
    from peng_geo.references.priors import edge_adjust_options

    xy_error, yaw_error = np.zeros((7, 2)), np.zeros(7)
    xy_error[3], yaw_error[3] = (0.0, 3.0), 2.5          # the road runs east: 3 m north is across it
    store, _, measured, nodes, true_xy, _ = _hand_made_edge(yaw_error, xy_error, wrong_pair=2)
    obs = [m.observation for m in measured]
    opts = edge_adjust_options(store.config.priors.accuracy(store.graph))
    assert opts.graduate_relative and opts.graduated_floors == AdjustOptions().graduated_floors
    assert not AdjustOptions().graduate_relative                       # refine's problem: satellites only

    def solve(o: AdjustOptions):
        sol = Problem(store.graph, None, {}, obs, np.full(7, 2.5), o, nodes=nodes).solve()
        return np.linalg.norm(store.graph.xy[nodes][3] + sol.dxy[3] - true_xy[3]), sol.relative_weight

    graduated, weight = solve(opts)
    at_once, weight_at_once = solve(replace(opts, graduate_relative=False, graduated_floors=(0.0,)))
    wrong, right = 4, 5                                   # observations (2 -> 3) forward (wrong) and (3 -> 2) backward
    assert graduated < 0.3 and weight[wrong] < 0.1 and np.delete(weight, wrong).min() > 0.8, (graduated, weight)
    assert at_once > 1.0 and weight_at_once[right] < 0.1, (at_once, weight_at_once)
    problem = Problem(store.graph, None, {}, obs, np.full(7, 2.5), opts, nodes=nodes)
    problem.set_floor(0.6)             # the first pass: rotations 1.2 deg, directions 0.6 m over the stored baseline
    a, b = np.array([[o.node_a, o.node_b] for o in obs]).T
    baseline = np.linalg.norm(store.graph.xy[b] - store.graph.xy[a], axis=1)
    assert np.allclose(problem.rot_sigma, np.hypot(problem.rot_sigma0, 1.2))
    np.testing.assert_allclose(problem.dir_sigma, np.hypot(problem.dir_sigma0, 0.6 / baseline))
    problem.set_floor(0.0)
    assert np.array_equal(problem.rot_sigma, problem.rot_sigma0) and np.array_equal(problem.dir_sigma,
                                                                                    problem.dir_sigma0)


def test_the_edge_problem_is_the_city_problem_given_only_the_edges_evidence():
    """The per-edge adjustment solves refine's problem on the edge's nodes only; refine's problem over the whole
    graph with the same evidence must give the same corrections and sigmas on those nodes (the edge's GNSS prior is
    not linked to the lead-in edge's: junction priors are independent) and leave the lead-in untouched."""
    from peng_geo.references.adjustment import Problem
    from peng_geo.references.priors import edge_adjust_options

    rng = np.random.default_rng(5)
    store, _, measured, nodes, _, _ = _hand_made_edge(rng.normal(0.0, 2.0, 7), rng.normal(0.0, 0.8, (7, 2)))
    obs = [m.observation for m in measured]
    opts = edge_adjust_options(store.config.priors.accuracy(store.graph))
    city = Problem(store.graph, None, {}, obs, 2.5, opts).solve()
    edge = Problem(store.graph, None, {}, obs, np.full(7, 2.5), opts, nodes=nodes).solve()
    assert np.abs(city.dxy[nodes]).max() > 0.3                    # the evidence does move the edge
    np.testing.assert_allclose(edge.dxy, city.dxy[nodes], atol=1e-5)
    np.testing.assert_allclose(edge.dyaw, city.dyaw[nodes], atol=1e-5)
    np.testing.assert_allclose(edge.sigma_xy, city.sigma_xy[nodes], rtol=1e-4)
    assert np.abs(city.dxy[:2]).max() < 1e-6 and np.allclose(city.sigma_xy[:2], 1.0)   # the lead-in: prior only


def test_exact_metadata_is_not_adjusted():
    from dataclasses import replace

    from peng_geo.references.priors import adjust_edge

    store, views, measured, _, _, _ = _hand_made_edge(np.ones(7), np.ones((7, 2)))
    store.graph.metadata["gnss_sigma_m"] = 0.0
    corrections, covariances, info = adjust_edge(store, views, measured)
    assert not info["adjusted"] and all(not c.any() for c in corrections.values())
    assert all(not c[:2, :2].any() for c in covariances.values())   # exact positions: none to inherit
    store.graph.metadata["gnss_sigma_m"] = 1.0
    store.config.priors = replace(store.config.priors, adjust=False)
    assert not adjust_edge(store, views, measured)[2]["adjusted"]


def test_photos_relative_poses_are_predicted_with_their_own_tilt():
    """Photos pitched 4-9 deg and rolled up to 3 deg (the references of the hand-made edge, their yaws 2 deg off):
    their true relative poses fit the problem only when each view's (pitch, roll) is given (``view_tilts_deg``):
    then every observation keeps its full weight and the yaws are recovered; taken as level cameras, the same
    observations look many sigmas off and the robust loss drops most of them (what refine did to every photo)."""
    from dataclasses import replace

    from peng_geo.references.adjustment import Problem
    from peng_geo.references.priors import edge_adjust_options

    rng = np.random.default_rng(3)
    yaw_error = rng.normal(0.0, 2.0, 7)
    store, views, measured, nodes, true_xy, true_yaw = _hand_made_edge(yaw_error, np.zeros((7, 2)))
    pitch, roll = rng.uniform(4.0, 9.0, 7), rng.uniform(-3.0, 3.0, 7)
    tilts = {v.name: (float(p), float(r)) for v, p, r in zip(views, pitch, roll)}
    truth = [Pose.from_center(camera_rotation(float(y), float(p), float(r)), np.array([x[0], x[1], 2.5]))
             for x, y, p, r in zip(true_xy, true_yaw, pitch, roll)]
    index = {v.name: k for k, v in enumerate(views)}
    obs = []
    for m in measured:
        o = m.observation
        a, b = index[o.view_a], index[o.view_b]
        rel = truth[b] @ truth[a].inverse()
        obs.append(replace(o, R=rel.R, direction=-(rel.R.T @ rel.t) / np.linalg.norm(rel.t)))
    opts = edge_adjust_options(store.config.priors.accuracy(store.graph))
    tilted = Problem(store.graph, None, {}, obs, np.full(7, 2.5), opts, nodes=nodes, view_tilts_deg=tilts).solve()
    level = Problem(store.graph, None, {}, obs, np.full(7, 2.5), opts, nodes=nodes).solve()
    assert tilted.relative_weight.min() > 0.9, tilted.relative_weight
    assert np.median(level.relative_weight) < 0.25, level.relative_weight
    yaw_after = store.graph.yaw_deg[nodes] + tilted.dyaw - true_yaw
    assert np.abs(yaw_after - yaw_after.mean()).max() < 0.1      # the relative yaws, to the priors' pull
