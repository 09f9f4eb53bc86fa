"""PEnG end to end on the tiny synthetic city, against its exact ground truth; and every way a query can fail
giving a failed result with its reason while the rest of the batch completes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from peng_geo.evaluate import evaluate_queries, reference_position_errors, summarise, synth_queries
from peng_geo.localisation import GnssFix, Query
from peng_geo.localise.config import ConfigError, PipelineConfig
from peng_geo.pipeline import PEnG, SharedCache
from peng_geo.synth import load_synth_city


def _errors(peng: PEnG, queries: list[Query]) -> np.ndarray:
    out = []
    for q in queries:
        fix = peng.localise_query(q)
        out.append(np.linalg.norm(fix.position[:2] - q.truth.position[:2]) if fix.success else np.inf)
    return np.array(out)


@pytest.mark.slow
def test_exact_metadata_gives_centimetre_fixes(easy_store):
    """With exact reference metadata the geometry alone decides: every query of the easy city within a few cm."""
    city_dir, store = easy_store
    city = load_synth_city(city_dir)
    assert np.max(reference_position_errors(city)) < 1e-6      # the precondition: exact metadata
    queries = synth_queries(city)
    for backend in ("oracle", "sameview"):
        err = _errors(PEnG(city_dir, PipelineConfig(retrieval=backend), store_dir=store), queries)
        assert np.median(err) < 0.05, (backend, err)
        assert np.mean(err < 0.25) >= 0.9, (backend, err)


@pytest.mark.slow
def test_stored_metadata_fixes_are_as_good_as_the_references(tiny_store):
    """With noisy stored metadata the references' own error is the floor: the fixes stay within 1.2x of it."""
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    floor = float(np.median(reference_position_errors(city)))
    queries = synth_queries(city)
    cache = SharedCache()
    for settings in ({"retrieval": "oracle"}, {"retrieval": "sameview"}, {"retrieval": "gnss"}, {"mode": "hloc"}):
        err = _errors(PEnG(city_dir, PipelineConfig(**settings), store_dir=store, cache=cache), queries)
        assert np.median(err) <= 1.2 * floor + 0.1, (settings, np.median(err), floor)
        assert np.mean(err < 5.0) >= 0.9, (settings, err)


@pytest.mark.slow
def test_ablation_improves_in_the_papers_order(tiny_store):
    """CVGL only (the retrieved junction) >> 1 Pose (the best reference) > 2 Pose (online geometry) >= Pose Priors."""
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    queries = synth_queries(city)
    cache = SharedCache()
    med = {}
    for name, settings in (("cvgl", {"stage2": "none"}), ("1pose", {"stage2": "coarse"}),
                           ("2pose", {"use_priors": False}), ("priors", {})):
        med[name] = float(np.median(_errors(PEnG(city_dir, PipelineConfig(**settings), store_dir=store,
                                                 cache=cache), queries)))
    assert med["cvgl"] > 10.0 > med["1pose"] > med["2pose"] * 1.05, med
    assert med["priors"] <= med["2pose"] * 1.02, med


def test_a_bad_query_fails_with_its_reason_and_the_batch_goes_on(tiny_store, tmp_path):
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    good = synth_queries(city, limit=2)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(good[0].image.read_bytes()[:300])          # a JPEG cut short
    blank = np.full((480, 640, 3), 128, np.uint8)                  # nothing to match
    q0 = good[0]
    far = GnssFix(*[float(v) for v in city.graph.frame.to_latlon(np.array([5000.0, 5000.0]))], 20.0)
    batch = [Query(corrupt, camera=q0.camera, heading_deg=q0.heading_deg, id="corrupt"),
             Query(blank, camera=q0.camera, heading_deg=q0.heading_deg, id="blank"),
             good[0],
             Query(q0.image, camera=q0.camera, heading_deg=q0.heading_deg, gnss=far, id="far-gnss"),
             good[1]]
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    fixes = {f.query_id: f for f in peng.localise_batch(batch)}
    assert set(fixes) == {"corrupt", "blank", q0.id, "far-gnss", good[1].id}
    assert not fixes["corrupt"].success and "corrupt" in fixes["corrupt"].reason
    assert not fixes["blank"].success and fixes["blank"].reason
    assert fixes[q0.id].success and fixes[good[1].id].success
    # the far fix only matters to the gnss back end: no junction within 5 sigma is an empty candidate set
    gnss = PEnG(city_dir, PipelineConfig(retrieval="gnss"), store_dir=store)
    far_fix = gnss.localise_query(batch[3])
    assert not far_fix.success and "no candidate" in far_fix.reason
    no_fix = gnss.localise_query(Query(good[1].image, camera=q0.camera, heading_deg=10.0, id="nofix"))
    assert not no_fix.success and "GNSS fix" in no_fix.reason


def test_a_heading_that_matches_no_edge_is_a_failed_result(tiny_store):
    """The tiny grid's roads run at 29 / 119 deg: a heading of 74 deg with a 20 deg compass tolerance matches none."""
    city_dir, store, _ = tiny_store
    q = synth_queries(load_synth_city(city_dir), limit=1)[0]
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle", heading_tolerance_deg=20.0), store_dir=store)
    fix = peng.localise_query(Query(q.image, camera=q.camera, heading_deg=74.0, id="diag", truth=q.truth))
    assert not fix.success and "agrees with the heading" in fix.reason and fix.candidates


def test_camera_size_must_match_the_image(tiny_store):
    city_dir, store, _ = tiny_store
    q = synth_queries(load_synth_city(city_dir), limit=1)[0]
    from solvers import Camera
    fix = PEnG(city_dir, store_dir=store).localise(q.image, heading=q.heading_deg, camera=Camera.from_fov(90, 320, 240))
    assert not fix.success and "320x240" in fix.reason


def test_config_is_validated():
    with pytest.raises(ConfigError, match="stage2"):
        PipelineConfig(stage2="everything")
    with pytest.raises(ConfigError, match="top_k"):
        PipelineConfig(top_k=0)
    with pytest.raises(ConfigError, match="unknown"):
        PipelineConfig().replace(nonsense=1)


def test_evaluation_resumes_after_a_kill(tiny_store, tmp_path):
    """Records are appended line by line; a line cut short by a kill is dropped and only missing queries rerun."""
    city_dir, store, _ = tiny_store
    queries = synth_queries(load_synth_city(city_dir), limit=3)
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store)
    out = tmp_path / "oracle.jsonl"
    first = evaluate_queries(peng, queries[:2], out)
    text = out.read_text()
    out.write_text(text + text.splitlines()[0][:25])               # a half-written third line
    again = evaluate_queries(peng, queries, out)
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and [json.loads(x)["query_id"] for x in lines] == [q.id for q in queries]
    assert again[:2] == first
    s = summarise(again)
    assert s["n_queries"] == 3 and s["failures"] == 0


def test_localise_command_writes_geojson_and_maps(tiny_store, tmp_path, capsys):
    """Two images, one corrupt: exit 0, one fix near the truth, one failed feature with its reason, one PNG each."""
    from peng_geo.cli import main
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    q = synth_queries(city, limit=1)[0]
    corrupt = tmp_path / "broken.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 not a jpeg" * 10)
    out = tmp_path / "fixes.geojson"
    code = main(["localise", str(city_dir), str(q.image), str(corrupt), "--store", str(store), "--heading",
                 f"{q.heading_deg:.2f}", "--out", str(out), "--plots", str(tmp_path / "maps")])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 2
    ok, bad = doc["features"]
    assert ok["properties"]["success"] and ok["properties"]["error_m"] < 5.0
    assert ok["properties"]["pose_method"] == "pnp" and bad["properties"]["pose_method"] is None
    lon, lat = ok["geometry"]["coordinates"]
    assert np.linalg.norm(city.graph.frame.to_xy(lat, lon) - q.truth.position[:2]) < 5.0
    assert not bad["properties"]["success"] and bad["geometry"] is None and "broken.jpg" in bad["properties"]["reason"]
    assert sorted(p.name for p in (tmp_path / "maps").iterdir()) == ["broken.png", f"{q.image.stem}.png"]
    assert "1 fixes, 1 failed" in capsys.readouterr().out


def test_fusion_is_the_product_of_both_stages(tiny_store):
    """The fix's confidence: stage 2's n / (n + 30) * exp(-score^2 / (2 theta^2)) times the edge's stage-1 confidence
    (the best min-max confidence of its candidate junctions)."""
    import math

    from peng_geo.localise.edge import stop_threshold_deg
    city_dir, store, _ = tiny_store
    q = synth_queries(load_synth_city(city_dir), limit=3)[2]
    cfg = PipelineConfig(retrieval="gnss")
    peng = PEnG(city_dir, cfg, store_dir=store)
    fix = peng.localise_query(q)
    assert fix.success
    chosen = [e for e in fix.estimates if e.success and e.edge == fix.edge][-1]
    theta = stop_threshold_deg(cfg, q)
    stage2 = chosen.num_inliers / (chosen.num_inliers + cfg.accept_inliers) * \
        math.exp(-0.5 * (chosen.rotation_error_deg / theta) ** 2)
    e = peng.store.graph.edges[fix.edge]
    stage1 = max(c.confidence for c in fix.candidates if c.node in (e.u, e.v))
    assert abs(chosen.confidence - stage2) < 1e-12
    assert abs(fix.confidence - stage1 * stage2) < 1e-12 and 0.0 < fix.confidence <= 1.0


def test_gnss_of_any_precision_localises_and_precise_is_no_worse(tiny_store):
    """A fix at the camera's true position with sigma 0.01, 0.5, 2 and 30 m: every query of the tiny city gets a
    fix at each sigma (before, 0.5 and 0.01 m gave "no candidate junction": the camera is metres beside the road's
    centre line, beyond 5 sigma of it), and the precise fixes are at least as accurate as the coarse one."""
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    queries = synth_queries(city, limit=3)
    peng = PEnG(city_dir, PipelineConfig(retrieval="gnss"), store_dir=store, cache=SharedCache())
    errors = {}
    for sigma in (0.01, 0.5, 2.0, 30.0):
        errors[sigma] = []
        for q in queries:
            lat, lon = peng.store.graph.frame.to_latlon(q.truth.position[:2])
            fix = peng.localise(q.image, heading=q.heading_deg, camera=q.camera, query_id=q.id,
                                gnss=GnssFix(float(lat), float(lon), sigma))
            assert fix.success, f"sigma {sigma} m, {q.id}: {fix.reason}"
            assert any("of a road's centre line" in a for a in fix.assumed)
            errors[sigma].append(float(np.linalg.norm(fix.position - q.truth.position)))
    for sigma in (0.01, 0.5, 2.0):
        assert np.median(errors[sigma]) <= np.median(errors[30.0]) + 1e-6, errors


def test_a_query_larger_than_the_extraction_cap_is_extracted_downscaled_and_says_so(tiny_store):
    """query_max_side_px bounds one query's memory: a query above it has its features extracted downscaled, with the
    keypoints in its own pixels (so its camera is unchanged and the fix is right) and the result saying so."""
    city_dir, store, _ = tiny_store
    q = synth_queries(load_synth_city(city_dir), limit=2)[1]
    full = PEnG(city_dir, PipelineConfig(retrieval="oracle", query_max_side_px=None), store_dir=store)
    capped = PEnG(city_dir, PipelineConfig(retrieval="oracle", query_max_side_px=320), store_dir=store)
    a, b = (p.localise(q.image, heading=q.heading_deg, camera=q.camera, truth=q.truth) for p in (full, capped))
    assert a.success and b.success
    assert not any("query features" in s for s in a.assumed)
    assert any("downscaled to 320 px" in s for s in b.assumed)
    ctx, _ = capped._context(Query(q.image, camera=q.camera, heading_deg=q.heading_deg, id=q.id))
    keypoints = ctx.features.features.keypoints
    assert keypoints[:, 0].max() > 400 and keypoints[:, 1].max() > 300          # in the 640x480 image's pixels
    assert np.linalg.norm(b.position - q.truth.position) < 3.0 * max(0.5, np.linalg.norm(a.position - q.truth.position))
    with pytest.raises(ConfigError, match="query_max_side_px"):
        PipelineConfig(query_max_side_px=100)


def test_a_fixs_lat_lon_is_its_position_on_the_ellipsoid(easy_store):
    """The fix's WGS84 lat/lon against geographiclib, independently of the graph's local frame: the geodesic from the
    fix's lat/lon to the truth's (the truth's own lat/lon as the synthetic city's manifest stores them) is the
    horizontal distance between the local-frame positions, to the millimetre; and the geodesic azimuth is the
    bearing of the error vector."""
    from geographiclib.geodesic import Geodesic

    city_dir, store = easy_store
    city = load_synth_city(city_dir)
    manifest = json.loads((city_dir / "manifest.json").read_text())
    truth_latlon = {q["id"]: (q["lat"], q["lon"]) for q in manifest["queries"]}
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store)
    checked = 0
    for q in synth_queries(city, limit=4):
        fix = peng.localise_query(q)
        assert fix.success, fix.reason
        frame = peng.store.graph.frame        # the fix against the frame's origin: tens of metres, so a scale or
        origin = Geodesic.WGS84.Inverse(frame.lat0, frame.lon0, fix.lat, fix.lon)    # rotation slip shows
        assert abs(origin["s12"] - np.hypot(*fix.position[:2])) < 2e-3
        assert abs(((origin["azi1"] - np.degrees(np.arctan2(*fix.position[:2]))) + 180) % 360 - 180) < 1e-3
        g = Geodesic.WGS84.Inverse(*truth_latlon[q.id], fix.lat, fix.lon)
        dx, dy = fix.position[:2] - q.truth.position[:2]
        assert abs(g["s12"] - np.hypot(dx, dy)) < 1e-3, (g["s12"], np.hypot(dx, dy))
        if np.hypot(dx, dy) > 0.01:     # a bearing only means something for an error of a centimetre or more
            assert abs(((g["azi1"] - np.degrees(np.arctan2(dx, dy))) + 180) % 360 - 180) < 1.0
            checked += 1
    assert checked >= 1


def test_the_rotational_score_is_the_weighted_error_of_the_true_rotation_against_the_compass(easy_store):
    """Stage 2's score, checked against a value computed from the truth and not from the estimate: each query's
    compass is set 4 deg off its true heading, so the PEnG-weighted angle between its TRUE rotation and a level camera
    facing that compass heading is ~4 deg; the chosen estimate's score differs from it by at most the estimate's own
    rotation error (the triangle inequality; a few tenths of a degree with exact references)."""
    import dataclasses

    from peng_geo.imagery import camera_rotation, yaw_pitch_roll_deg
    from solvers import weighted_rotation_error_deg

    city_dir, store = easy_store
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store)
    for q in synth_queries(load_synth_city(city_dir), limit=4):
        compass = (yaw_pitch_roll_deg(q.truth.pose.R)[0] + 4.0) % 360.0
        fix = peng.localise_query(dataclasses.replace(q, heading_deg=compass))
        assert fix.success, fix.reason
        chosen = [e for e in fix.estimates if e.success and e.edge == fix.edge][-1]
        expected = weighted_rotation_error_deg(q.truth.pose.R, camera_rotation(compass))
        own_error = weighted_rotation_error_deg(chosen.pose.R, q.truth.pose.R)
        assert 3.5 < expected < 4.5
        assert abs(chosen.rotation_error_deg - expected) <= own_error + 0.02, \
            (chosen.rotation_error_deg, expected, own_error)


def test_every_selectable_stage2_path_runs_and_lands_where_measured(easy_store):
    """The paths no other test runs, on the exact-metadata city (first 8 queries, oracle retrieval; medians measured
    2026-12-18, bounds ~3x): PnP 0.033 m; the paper's relative-pose RPE 2.49 m (its rays nearly parallel along a
    straight road: metres, as in README's ablation; 0.44 m with the rays alone, relative_prior_weight 1e-9); without
    a compass (the edge's median rotation scores the estimate, the heading comes from the pose) the same fixes as with
    one; the joint refinement on every query ("always", by default photo references only) 0.024 m."""
    import dataclasses

    city_dir, store = easy_store
    queries = synth_queries(load_synth_city(city_dir), limit=8)
    cache = SharedCache()

    def errors(settings: dict, compass: bool = True) -> np.ndarray:
        peng = PEnG(city_dir, PipelineConfig(retrieval="oracle", **settings), store_dir=store, cache=cache)
        fixes = [peng.localise_query(q if compass else dataclasses.replace(q, heading_deg=None)) for q in queries]
        assert all(f.success for f in fixes), [f.reason for f in fixes if not f.success]
        return np.array([np.linalg.norm(f.position - q.truth.position) for f, q in zip(fixes, queries)])

    pnp, relative = errors({}), errors({"refine": "relative"})
    assert np.median(pnp) < 0.1 and 0.83 < np.median(relative) < 7.5, (pnp, relative)
    assert np.median(relative) > 5 * np.median(pnp)
    # The pull towards the coarse position is the relative path's own knob: the rays alone land at 0.44 m here.
    rays_only = errors({"refine": "relative", "relative_prior_weight": 1e-9})
    assert 0.15 < np.median(rays_only) < 1.3 and np.median(rays_only) < 0.5 * np.median(relative), rays_only
    np.testing.assert_allclose(errors({}, compass=False), pnp, atol=1e-6)
    assert np.median(errors({"joint_refinement": "always"})) < 0.075


def test_sameview_scores_a_references_own_view_first_at_every_heading_within_its_window(easy_store):
    """Values at several headings: a reference view used as the query scores cosine 1 against itself, so with its own
    heading (or up to 59 deg off: the window is 60) its edges score 1; 61 deg or more off, or facing the other way,
    its own view is outside the window (-inf) and its edges score what the remaining views give, less than 1."""
    from peng_geo.references.store import ReferenceStore
    from peng_geo.retrieval import QueryFeatures, get_backend

    city_dir, store_dir = easy_store
    store = ReferenceStore.open(city_dir, store_dir)
    backend = get_backend("sameview")
    backend.prepare(store)
    names = list(store.index.names)
    checked = 0
    for view in store.all_views()[::23][:6]:
        row = names.index(view.name)
        features = QueryFeatures(store.features(view), store.index.vectors[row])
        for offset in (0.0, 59.0, -59.0, 61.0, 180.0):
            q = Query(np.zeros((8, 8, 3), np.uint8), heading_deg=view.heading_deg + offset, id="ref-as-query")
            sims = backend.view_similarities(q, features)
            inside = abs(offset) < 60.0
            assert (sims[row] == pytest.approx(1.0, abs=1e-5)) if inside else sims[row] == -np.inf, (view.name, offset)
            edges = {e.index for e in store.graph.edges if view.node in (e.u, *e.secondary, e.v)}
            edge_scores = backend.score(q, features).edge_scores
            best = max(edge_scores.get(k, -np.inf) for k in edges)
            assert (best == pytest.approx(1.0, abs=1e-5)) if inside else best < 0.999, (view.name, offset, best)
            checked += 1
    assert checked == 30
