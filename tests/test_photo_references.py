"""References as fully posed cameras: views from the graph's camera column, announced assumptions, covisibility,
the pose-prior bundle adjustment, the ML query refinement, and stage 2 end to end on photo references (a
synthetic city with exact truth, and KITTI with its measured poses)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from peng_geo.geo import LocalFrame
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.io import save_graph
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
from peng_geo.references.covisibility import frustum_overlap
from peng_geo.references.views import ViewOptions, view_assumptions, views_of_node
from solvers import Camera, Observations, Pose, PosePriors, bundle_adjust_with_priors, rotation_error_deg
from solvers.errors import SolverInputError
from solvers.tracks import query_only_tracks, refine_query, refine_query_pose


def _line_graph(cameras: list[NodeCamera | None], metadata: dict | None = None) -> CityGraph:
    frame = LocalFrame(48.0, 11.0)
    xy = np.array([[0.0, 10.0 * k] for k in range(len(cameras))])
    lat, lon = frame.to_latlon(xy)
    return CityGraph.from_chains(node_ids=[f"n{k}" for k in range(len(cameras))], lat=np.atleast_1d(lat),
                                 lon=np.atleast_1d(lon), chains=[list(range(len(cameras)))],
                                 yaw_deg=np.full(len(cameras), 30.0), frame=frame, cameras=cameras,
                                 metadata=metadata or {})


def test_a_photos_tilt_sigma_is_configured_else_its_cameras_else_the_graphs_else_the_yaws():
    """The bundle adjustment's pitch and roll prior (``priors.tilt_sigmas_deg``): a camera that states its own
    (refine's estimate from the photo's lines) keeps it; the others take the graph's declaration, else the yaw's;
    a configured value overrides all. The sigma travels with the tilt it is of when cameras merge, and a
    non-positive one is refused."""
    from peng_geo.errors import GraphError
    from peng_geo.references.priors import tilt_sigmas_deg
    from peng_geo.references.store import PriorOptions

    own, bare = NodeCamera(pitch_deg=3.0, roll_deg=0.5, attitude_sigma_deg=0.12), NodeCamera(pitch_deg=2.0)
    g = _line_graph([own, bare, None])
    assert tilt_sigmas_deg(g, PriorOptions(), [0, 1, 2]).tolist() == [0.12, 2.0, 2.0]      # default yaw sigma
    g = _line_graph([own, bare, None], {"yaw_sigma_deg": 5.0, "attitude_sigma_deg": 1.0})
    assert tilt_sigmas_deg(g, PriorOptions(), [2, 1, 0]).tolist() == [1.0, 1.0, 0.12]
    assert tilt_sigmas_deg(g, PriorOptions(attitude_sigma_deg=0.4), [0, 1]).tolist() == [0.4, 0.4]
    assert NodeCamera(height_m=1.6).merged(own).attitude_sigma_deg == 0.12
    assert NodeCamera(pitch_deg=1.0).merged(own).attitude_sigma_deg is None   # its own pitch, of unknown accuracy
    assert NodeCamera.from_dict(own.to_dict()) == own
    with pytest.raises(GraphError, match="attitude_sigma_deg"):
        NodeCamera(pitch_deg=1.0, attitude_sigma_deg=0.0)


def test_photo_view_is_the_metadata_camera():
    meta = NodeCamera(pitch_deg=8.0, roll_deg=-2.0, height_m=1.7, fx=800.0, fy=790.0, cx=410.0, cy=290.0,
                      width=800, height=600, k1=-0.1)
    g = _line_graph([meta, meta])
    (view,) = views_of_node(g, 0, ViewOptions(), (400, 300))        # the file is half the calibrated size
    assert view.camera.fx == pytest.approx(400.0) and view.camera.fy == pytest.approx(395.0)
    assert view.camera.cx == pytest.approx((410.0 + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(view.pose.R, camera_rotation(30.0, 8.0, -2.0), atol=1e-12)
    np.testing.assert_allclose(view.pose.center, [*g.xy[0], 1.7], atol=1e-9)
    assert view.distortion == (-0.1, 0.0) and not view.is_level
    assert np.allclose(yaw_pitch_roll_deg(view.pose.R), (30.0, 8.0, -2.0))


def test_every_assumption_is_named_and_none_when_metadata_is_complete():
    bare = _line_graph([None, None])
    said = view_assumptions(bare, 0, ViewOptions(photo_fov_deg=75.0), is_photo=True)
    assert set(said) == {"intrinsics", "orientation", "height"}
    assert "75 deg" in said["intrinsics"] and "2.5 m" in said["height"]
    full = _line_graph([NodeCamera(pitch_deg=0.0, roll_deg=0.0, height_m=1.6, hfov_deg=70.0)] * 2)
    assert view_assumptions(full, 0, ViewOptions(), is_photo=True) == {}
    # a panorama crop's intrinsics are ours and it is level by definition: only its height can be assumed
    assert set(view_assumptions(bare, 0, ViewOptions(), is_photo=False)) == {"height"}
    assert view_assumptions(_line_graph([None, None], {"camera_height_m": 2.5}), 0, ViewOptions(), False) == {}


def test_a_pitch_of_zero_survives_the_graph_file(tmp_path):
    g = _line_graph([NodeCamera(pitch_deg=0.0, roll_deg=0.0), None])
    from peng_geo.graph.io import load_graph
    back = load_graph(save_graph(g, tmp_path / "g.json")).cameras[0]
    assert back.pitch_deg == 0.0 and back.roll_deg == 0.0


def test_frustum_overlap_from_geometry():
    cam = Camera.from_fov(70.0, 640, 480)
    a = Pose.from_center(camera_rotation(0.0), np.array([0.0, 0.0, 2.0]))
    assert frustum_overlap(cam, a, cam, a) == pytest.approx(1.0)
    away = Pose.from_center(camera_rotation(180.0), np.array([0.0, 0.0, 2.0]))
    assert frustum_overlap(cam, a, cam, away) == 0.0
    # two photos of one facade from 6 m apart along the street, both facing east (across the road)
    f1 = Pose.from_center(camera_rotation(90.0, 10.0), np.array([0.0, 0.0, 1.6]))
    f2 = Pose.from_center(camera_rotation(80.0, 10.0), np.array([0.0, 6.0, 1.6]))
    assert 0.3 < frustum_overlap(cam, f1, cam, f2) < 1.0
    # a photo facing along the road and one facing across it barely share anything close
    assert frustum_overlap(cam, a, cam, f1) < frustum_overlap(cam, f1, cam, f2)


def test_frustum_overlap_is_the_smaller_of_the_two_ways():
    """A 120 deg and a 30 deg camera at one pose: everything the narrow one sees the wide one sees (1), but only the
    wide one's central rays fall in the narrow one's image. That fraction, computed here from the pinhole model
    alone (a ray at normalised (x, y) is in the narrow image when |x| and |y| are within its half extents), is the
    overlap, whichever camera comes first."""
    wide, narrow = Camera.from_fov(120.0, 640, 480), Camera.from_fov(30.0, 640, 480)
    pose = Pose.from_center(camera_rotation(0.0), np.array([0.0, 0.0, 2.0]))
    grid = np.linspace(0.05, 0.95, 7)
    x = (grid * 640 - wide.cx) / wide.fx
    y = (grid * 480 - wide.cy) / wide.fy
    half_x, half_y = (narrow.cx + 0.5) / narrow.fx, (narrow.cy + 0.5) / narrow.fy
    expected = np.mean(np.abs(x) < half_x) * np.mean(np.abs(y) < half_y)
    assert 0.0 < expected < 0.2
    assert frustum_overlap(wide, pose, narrow, pose) == pytest.approx(expected)
    assert frustum_overlap(narrow, pose, wide, pose) == pytest.approx(expected)


def _scene(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """Points on two facades either side of a street (x = +-8 m), 2-40 m ahead, 0-10 m up."""
    side = np.where(rng.random(n) < 0.5, -8.0, 8.0)
    return np.column_stack([side + rng.normal(0, 0.3, n), rng.uniform(2, 40, n), rng.uniform(0, 10, n)])


def _observe(points: np.ndarray, views: list, rng: np.random.Generator, noise_px: float) -> Observations:
    pt, vw, px = [], [], []
    for v, (cam, pose) in enumerate(views):
        uv = cam.project(points @ pose.R.T + pose.t)
        ok = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < cam.height)
        pt.append(np.flatnonzero(ok))
        vw.append(np.full(ok.sum(), v))
        px.append(uv[ok] + rng.normal(0, noise_px, (ok.sum(), 2)))
    return Observations(np.concatenate(pt), np.concatenate(vw), np.concatenate(px))


def test_bundle_adjustment_with_priors_corrects_a_wrong_rotation():
    """Metadata whose positions are right but one rotation is 0.6 deg off (as KITTI's INS for its first frames):
    the images must win over a prior of 0.1 deg, and the positions stay within their prior."""
    rng = np.random.default_rng(3)
    cam = Camera.from_fov(80.0, 1000, 400)
    truth = [Pose.from_center(camera_rotation(0.0, 0.5, 0.0), np.array([0.0, y, 1.65])) for y in (0.0, 4.0, 8.0, 12.0)]
    X = _scene(rng)
    obs = _observe(X, [(cam, p) for p in truth], rng, 0.3)
    meta = list(truth)
    meta[1] = Pose.from_center(camera_rotation(0.6, 0.5, 0.0) @ np.eye(3), truth[1].center)
    assert rotation_error_deg(meta[1].R, truth[1].R) == pytest.approx(0.6, abs=1e-6)
    # the cloud as a precompute would make it: triangulated with the wrong metadata
    from solvers import triangulate_ml
    X0, valid, kept = triangulate_ml(obs, [(cam, p) for p in meta], len(X), 8.0, 0.0)
    obs_v = obs.subset(kept)
    priors = PosePriors(np.stack([p.center for p in meta]), np.stack([p.R for p in meta]), 0.005, 0.1)
    Xr, poses, err = bundle_adjust_with_priors(np.nan_to_num(X0), obs_v, [(cam, p) for p in meta], priors)
    assert rotation_error_deg(poses[1].R, truth[1].R) < 0.1
    assert max(np.linalg.norm(p.center - t.center) for p, t in zip(poses, truth)) < 0.02
    assert np.median(err) < 0.6


def test_bundle_adjustment_priors_hold_the_tilt_and_the_heading_apart():
    """Cameras pitched 12 deg up (so no camera axis is the world's vertical), one with its heading 0.6 deg off and
    its tilt right; the pixels weighted down 30x (``scale_px``: weak image evidence, as an edge of few far points
    gives) so that the priors decide. A tight tilt prior (0.05 deg, a photo's vertical lines) with a loose heading
    prior (3 deg, a compass) lets the images correct the heading while the tilt stays put; one tight sigma on every
    axis (the single-sigma prior) holds the wrong heading instead."""
    from solvers import triangulate_ml

    rng = np.random.default_rng(5)
    cam = Camera.from_fov(80.0, 1000, 600)
    truth = [Pose.from_center(camera_rotation(0.0, 12.0, 0.0), np.array([0.0, y, 1.65])) for y in (0.0, 4.0, 8.0)]
    X = _scene(rng)
    obs = _observe(X, [(cam, p) for p in truth], rng, 0.3)
    meta = list(truth)
    meta[1] = Pose.from_center(camera_rotation(0.6, 12.0, 0.0), truth[1].center)
    X0, _, kept = triangulate_ml(obs, [(cam, p) for p in meta], len(X), 8.0, 0.0)
    views = [(cam, p) for p in meta]
    centres, rotations = np.stack([p.center for p in meta]), np.stack([p.R for p in meta])
    split = PosePriors(centres, rotations, 0.005, 3.0, sigma_tilt_deg=np.full(3, 0.05))
    _, poses, _ = bundle_adjust_with_priors(np.nan_to_num(X0), obs.subset(kept), views, split, scale_px=30.0)
    yaw, pitch, roll = yaw_pitch_roll_deg(poses[1].R)
    assert abs(yaw) < 0.2 and abs(pitch - 12.0) < 0.05 and abs(roll) < 0.05, (yaw, pitch, roll)
    single = PosePriors(centres, rotations, 0.005, 0.05)
    _, held, _ = bundle_adjust_with_priors(np.nan_to_num(X0), obs.subset(kept), views, single, scale_px=30.0)
    assert abs(yaw_pitch_roll_deg(held[1].R)[0]) > 0.4
    with pytest.raises(SolverInputError, match="3 views"):
        PosePriors(centres, rotations, 0.005, 3.0, sigma_tilt_deg=np.full(2, 0.05))
    with pytest.raises(SolverInputError, match="positive"):
        PosePriors(centres, rotations, 0.005, 3.0, sigma_tilt_deg=0.0)


def test_bundle_adjustment_from_images_removes_a_chain_drift():
    """Six cameras along a street whose poses drift as a chain of relative poses does (1 deg more yaw and 5 % more
    baseline per link): adjusted from the pixels alone, with the first two views holding the gauge, every camera
    comes back to within centimetres and a tenth of a degree of the truth, which the initial poses were not."""
    from solvers import bundle_adjust_images, triangulate_ml

    rng = np.random.default_rng(11)
    cam = Camera.from_fov(80.0, 1000, 400)
    truth = [Pose.from_center(camera_rotation(0.0, 0.5, 0.0), np.array([0.0, 4.0 * k, 1.65])) for k in range(6)]
    X = _scene(rng, 600)
    obs = _observe(X, [(cam, p) for p in truth], rng, 0.3)
    drifted = [truth[0], truth[1]]
    for k in range(2, 6):   # the gauge views are right; the rest drift further each link
        c = truth[1].center + np.array([0.05 * (k - 1) ** 2, 4.0 * (k - 1) * (1 + 0.05 * (k - 1)), 0.0])
        drifted.append(Pose.from_center(camera_rotation(1.0 * (k - 1), 0.5, 0.0), c))
    X0, _, kept = triangulate_ml(obs, [(cam, p) for p in drifted], len(X), 50.0, 0.0)
    Xr, poses, err = bundle_adjust_images(np.nan_to_num(X0), obs.subset(kept), [(cam, p) for p in drifted])
    assert max(np.linalg.norm(p.center - t.center) for p, t in zip(drifted, truth)) > 0.5
    assert max(np.linalg.norm(p.center - t.center) for p, t in zip(poses, truth)) < 0.03
    assert max(rotation_error_deg(p.R, t.R) for p, t in zip(poses, truth)) < 0.1
    assert np.median(err) < 0.5


def test_ml_query_refinement_with_query_only_tracks():
    """A query beside a reference: PnP's pose 30 cm off; the joint refinement with the points only it and the
    nearest reference see brings it back to the true pose."""
    rng = np.random.default_rng(5)
    cam = Camera.from_fov(80.0, 1000, 400)
    refs = [Pose.from_center(camera_rotation(0.0), np.array([0.0, y, 1.65])) for y in (0.0, 10.0)]
    q_true = Pose.from_center(camera_rotation(2.0), np.array([0.3, 4.0, 1.6]))
    X = _scene(rng, 300)
    views = [(cam, p) for p in refs]
    obs = _observe(X, views, rng, 0.3)
    seen_by = np.bincount(obs.point, minlength=len(X))
    tracked = np.flatnonzero(seen_by >= 2)
    q_uv = cam.project(X @ q_true.R.T + q_true.t) + rng.normal(0, 0.3, (len(X), 2))
    q_ok = np.all(np.isfinite(q_uv), axis=1) & (q_uv[:, 0] >= 0) & (q_uv[:, 0] < 1000) & (q_uv[:, 1] >= 0) & \
        (q_uv[:, 1] < 400)
    t_in = np.intersect1d(tracked, np.flatnonzero(q_ok))
    local = np.full(len(X), -1)
    local[t_in] = np.arange(len(t_in))
    sel = local[obs.point] >= 0
    track_obs = Observations(local[obs.point[sel]], obs.view[sel], obs.pixels[sel])
    pose0 = Pose.from_center(q_true.R, q_true.center + np.array([0.0, 0.3, 0.0]))
    all_views = views + [(cam, pose0)]
    only = np.intersect1d(np.flatnonzero(seen_by == 1), np.flatnonzero(q_ok))
    groups = [[(2, q_uv[i])] + [(int(v), p) for v, p in zip(obs.view[obs.point == i], obs.pixels[obs.point == i])]
              for i in only]
    X_new, obs_new = query_only_tracks(groups, all_views, 2.0)
    refined = refine_query(X[t_in] + rng.normal(0, 0.05, (len(t_in), 3)), track_obs, q_uv[t_in], all_views, 2,
                           X_new, obs_new, scale_px=1.0)
    pose = refined.pose
    assert np.linalg.norm(pose.center - q_true.center) < 0.05
    assert rotation_error_deg(pose.R, q_true.R) < 0.1
    assert refine_query_pose(X[t_in] + rng.normal(0, 0.05, (len(t_in), 3)), track_obs, q_uv[t_in], all_views, 2,
                             X_new, obs_new, scale_px=1.0) is not None
    # the structure it stands on (what a tracker's next frame follows): the given points first, then the new ones,
    # each with its query pixel; the refined pose reprojects them to within the pixel noise
    assert refined.points.shape == (len(t_in) + len(X_new), 3)
    assert np.allclose(refined.query_pixels[:len(t_in)], q_uv[t_in])
    good = np.isfinite(refined.query_errors)
    assert good.mean() > 0.95 and np.median(refined.query_errors[good]) < 0.6
    assert len(X_new) == len(only) > 20     # every query-only track kept (0.3 px noise, 2 px gate)
    new_err = np.linalg.norm(refined.points[len(t_in):] - X[only], axis=1)
    assert np.median(new_err) < 0.1        # triangulated from the query and one reference, refined with the pose


# ---------------------------------------------------------------------------------------------------- end to end
def _link_photos(out: Path, photo_dir: Path) -> None:
    """``out/photos`` -> the photo city's photos: a sub-city's graph.json names them inside its own folder (input
    paths are confined to it; a symlink placed in the folder is followed)."""
    out.mkdir()
    (out / "photos").symlink_to((photo_dir / "photos").resolve(), target_is_directory=True)


def _assumption_city(tmp_path: Path, photo_dir: Path, keep_cameras: bool) -> Path:
    """Four consecutive reference photos of the synthetic photo city as a city of their own, with or without
    their camera metadata."""
    from peng_geo.synth import load_synth_city
    city = load_synth_city(photo_dir)
    g = city.true_graph()
    e = max(g.edges, key=lambda e: len(e.secondary))
    chain = [e.u, *e.secondary, e.v][:4]
    out = tmp_path / ("with" if keep_cameras else "without")
    _link_photos(out, photo_dir)
    sub = CityGraph.from_chains(node_ids=[g.node_ids[i] for i in chain], lat=g.lat[chain], lon=g.lon[chain],
                                chains=[list(range(len(chain)))], yaw_deg=g.yaw_deg[chain],
                                street_images=[g.street_images[i] for i in chain],
                                frame=g.frame, cameras=[g.cameras[i] for i in chain] if keep_cameras else None)
    save_graph(sub, out / "graph.json")
    return out


@pytest.mark.slow
def test_precompute_announces_assumptions_once_and_records_them(tmp_path, photo_dir, capsys):
    from peng_geo.cli import main
    bare = _assumption_city(tmp_path, photo_dir, keep_cameras=False)
    assert main(["precompute", str(bare), "--workers", "1", "--quiet", "--photo-fov", "70"]) == 0
    err = capsys.readouterr().err
    report = json.loads((bare / "refstore" / "report.json").read_text())
    assert set(report["assumptions"]) == {"intrinsics", "orientation", "height"}
    assert report["assumptions"]["intrinsics"]["views"] == 4 and "70 deg" in report["assumptions"]["intrinsics"]["what"]
    assert err.count("warning") >= 3 and err.count("no intrinsics") == 1      # once per city, not per view
    known = _assumption_city(tmp_path, photo_dir, keep_cameras=True)
    assert main(["precompute", str(known), "--workers", "1", "--quiet"]) == 0
    report = json.loads((known / "refstore" / "report.json").read_text())
    assert report["assumptions"] == {}      # every photo's camera, height included, is in its metadata


@pytest.mark.slow
def test_stage2_on_photo_references_with_exact_metadata(photo_dir, tmp_path):
    """Photos facing either way along the road or its side, pitched, rolled, with varied FOV and principal point:
    with exact metadata nearly every query is fixed against the manifest's truth, to centimetres by a PnP on the
    edge's cloud; a query whose one photo facing its way shares too little with the others to carry cloud points
    is fixed by that photo's relative pose and the few points it does see (a single-view pose: within a metre);
    a query that shares too little with the photos fails with its reason instead of being placed wrongly.
    (Measured: 11 of the tiny city's 12 queries fixed, 10 by PnP (median 4 cm, max 14 cm), one single-view at
    0.70 m (its photo 3 m away: a short baseline); without single-view poses that one fails.)"""
    from peng_geo import PEnG, PipelineConfig
    from peng_geo.evaluate import exact_metadata_city, synth_queries
    from peng_geo.references.precompute import precompute
    from peng_geo.synth import load_synth_city
    exact = exact_metadata_city(photo_dir, tmp_path / "exact")
    precompute(exact, workers=2, progress=False)
    city = load_synth_city(photo_dir)
    queries = synth_queries(city, limit=30)
    assert len(queries) >= 10

    def run(**options):
        peng = PEnG(exact, PipelineConfig(retrieval="oracle", **options))
        errors, methods = [], []
        for q in queries:
            fix = peng.localise_query(q)
            errors.append(np.linalg.norm(fix.position[:2] - q.truth.position[:2]) if fix.success else math.inf)
            methods.append(fix.pose_method)
            assert fix.to_dict()["pose_method"] == (fix.pose_method or None)
        return np.array(errors), np.array(methods)

    errors, methods = run()
    pnp, single = errors[methods == "pnp"], errors[methods == "single-view"]
    assert len(pnp) + len(single) >= 10 and len(single) >= 1, (np.round(errors, 2), methods)
    assert np.all(pnp < 0.25) and np.median(pnp) < 0.08, np.round(errors, 2)    # no fix is placed wrongly
    assert np.all(single < 1.0), np.round(errors, 2)
    without, _ = run(single_view_fallback=False)
    assert np.all(np.isinf(without[methods == "single-view"]))               # only a single-view pose fixes them
    np.testing.assert_allclose(without[methods == "pnp"], pnp, atol=1e-9)     # and the PnP fixes are untouched


@pytest.mark.slow
def test_precompute_names_edges_without_usable_structure(tmp_path, photo_dir, capsys):
    """Two photos 10 m apart facing away from each other share nothing: precompute must say so, naming the edge,
    instead of printing "ready" and letting every query there fail later."""
    from peng_geo.cli import main
    from peng_geo.synth import load_synth_city
    g = load_synth_city(photo_dir).true_graph()
    e = max(g.edges, key=lambda e: len(e.secondary))
    a, b = e.u, e.secondary[0]
    out = tmp_path / "apart"
    _link_photos(out, photo_dir)
    yaw = np.array([90.0, 270.0])                 # back to back, across the road both ways
    sub = CityGraph.from_chains(node_ids=[g.node_ids[a], g.node_ids[b]], lat=g.lat[[a, b]], lon=g.lon[[a, b]],
                                chains=[[0, 1]], yaw_deg=yaw, street_images=[g.street_images[i] for i in (a, b)],
                                frame=g.frame, cameras=[g.cameras[a], g.cameras[b]])
    save_graph(sub, out / "graph.json")
    assert main(["precompute", str(out), "--workers", "1", "--quiet"]) == 0
    err = capsys.readouterr().err
    report = json.loads((out / "refstore" / "report.json").read_text())
    assert {u["edge"] for u in report["unusable_edges"]} == {0}
    assert "edge 0" in err and "no usable reference structure" in err
