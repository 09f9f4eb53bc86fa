"""Sequential localisation (peng_geo.sequential): the particle filter on a hand-made plus junction against an
independently simulated drive (truth, odometry, compass and fixes drawn here, not by the filter), the sequence
reader, the CLI's refusals, and one real tracked sequence on the tiny synthetic city (its precomputed store)."""
from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from peng_geo.errors import ConfigError, QueryError
from peng_geo.geo import LocalFrame
from peng_geo.graph.model import CityGraph
from peng_geo.odometry import Odometry
from peng_geo.sequential import Frame, GraphParticleFilter, TrackerOptions, chi2_2_quantile, read_sequence
from peng_geo.sequential.frames import natural_key
from peng_geo.sequential.geojson import ellipse_xy

TWO_SIGMA2 = chi2_2_quantile(0.9545)      # 6.18: squared Mahalanobis radius of the 2-sigma region


# ---------------------------------------------------------------------------------------------------- the drive
def plus_graph() -> CityGraph:
    """A plus junction C at the origin with 200 m arms: edges W->C (0), C->E (1), C->N (2), C->S (3)."""
    frame = LocalFrame(48.0, 11.0)
    xy = np.array([[0, 0], [-200, 0], [200, 0], [0, 200], [0, -200.0]])
    lat, lon = frame.to_latlon(xy)
    return CityGraph.from_chains(node_ids=["C", "W", "E", "N", "S"], lat=lat, lon=lon,
                                 chains=[[1, 0], [0, 2], [0, 3], [0, 4]], frame=frame)


def truth_at(u: float, d: float) -> tuple[np.ndarray, float]:
    """The simulated car ``u`` metres along the route W -> C -> N (east, then a left turn north), ``d`` metres left of
    its travel direction: its position and travel bearing."""
    if u <= 200.0:
        return np.array([-200.0 + u, d]), 90.0
    return np.array([-d, u - 200.0]), 0.0


def drive(seed: int, n: int = 45, fix_every: int = 1, fix_sigma: float = 0.2, odo_sigma: float = 0.1,
          yaw_sigma: float = 1.0, compass_sigma: float = 3.0, u0: float = 100.0, lateral_walk: float = 0.05):
    """Frames of a drive: true position (steps of 5 +- 0.5 m, the lateral offset a random walk of ``lateral_walk``
    per sqrt(m) around -1.5 m, the right lane), odometry (true step and bearing change + Gaussian noise of the stated
    sigmas), compass and, every ``fix_every`` frames, a fix (truth + N(0, fix_sigma^2 I))."""
    rng = np.random.default_rng(seed)
    us, ds = [u0], [-1.5]
    for _ in range(n - 1):
        step = 5.0 + rng.normal(0.0, 0.5)
        us.append(us[-1] + step)
        ds.append(ds[-1] + rng.normal(0.0, lateral_walk * math.sqrt(step)))
    frames = []
    for k, (u, d) in enumerate(zip(us, ds)):
        xy, bearing = truth_at(u, d)
        prev = truth_at(us[k - 1], ds[k - 1])[1] if k else bearing
        step = us[k] - us[k - 1] if k else 0.0
        frames.append(SimpleNamespace(
            xy=xy, bearing=bearing, edge=0 if u <= 200.0 else 2,
            distance=step + rng.normal(0.0, odo_sigma),
            yaw=(bearing - prev + 180) % 360 - 180 + rng.normal(0.0, yaw_sigma),
            compass=(bearing + rng.normal(0.0, compass_sigma)) % 360.0,
            fix=xy + rng.normal(0.0, fix_sigma, 2) if k % fix_every == 0 else None))
    return frames


def run(graph, frames, options=None, fix_sigma=0.2, odo_sigma=0.1, yaw_sigma=1.0, compass_sigma=3.0, hook=None):
    """Filter the drive; per frame (error m, squared Mahalanobis distance of the truth, sigma m, edge, update)."""
    f = GraphParticleFilter(graph, options or TrackerOptions())
    R = np.eye(2) * fix_sigma ** 2
    out = []
    for k, fr in enumerate(frames):
        update = None
        if k == 0:
            f.initialise(fr.fix, R, fr.compass, compass_sigma)
        else:
            f.predict(fr.distance, fr.yaw, distance_sigma_m=odo_sigma, yaw_sigma_deg=yaw_sigma,
                      compass_deg=fr.compass, compass_sigma_deg=compass_sigma)
            if fr.fix is not None:
                update = f.update_fix(fr.fix, R)
        if hook is not None:
            hook(k, f)
        e = f.estimate()
        diff = fr.xy - e.xy
        out.append(SimpleNamespace(err=float(np.linalg.norm(diff)), m2=float(diff @ np.linalg.solve(e.cov, diff)),
                                   sigma=e.sigma_m, edge=e.edge, mass=e.edge_mass, update=update))
    return out


# ---------------------------------------------------------------------------------------------------- the filter
def test_exact_fixes_every_frame_keep_the_estimate_within_the_fix_sigma_through_the_turn():
    """5 cm fixes every frame (10 drives): every estimate within 4 fix sigmas, the edge always the car's, and the
    median error no worse than the fixes' own, within 5 % (the odometry, 10 cm per frame, adds little to 5 cm fixes,
    and the filter's 1 cm model noise on each fix costs a little)."""
    g = plus_graph()
    errors, raw, rejected, updates = [], [], 0, 0
    for seed in range(10):
        frames = drive(seed, fix_sigma=0.05)
        res = run(g, frames, fix_sigma=0.05)
        # the gate (chi2 0.999) rejects ~0.1 % of right fixes by chance: at most 1 of the ~400 here
        updates += sum(r.update is not None for r in res)
        rejected += sum(r.update is not None and not r.update.accepted for r in res)
        accepted = [r for r in res if r.update is None or r.update.accepted]
        assert max(r.err for r in accepted) < 4 * 0.05, [round(r.err, 3) for r in res]
        assert [r.edge for r in res] == [fr.edge for fr in frames]
        errors += [r.err for r in res]
        raw += [float(np.linalg.norm(fr.fix - fr.xy)) for fr in frames]
    assert np.median(errors) <= 1.05 * np.median(raw), (np.median(errors), np.median(raw))
    assert rejected <= 1 and updates > 300, (rejected, updates)


def test_fixes_every_fifth_frame_bounded_prediction_and_the_turn_is_followed():
    """Between fixes the error grows with the odometry's noise only: after k predicted frames its 1-sigma is at most
    sqrt(fix^2 + k (odometry^2 + lateral walk^2 x 5 m)); every frame within 4 such sigmas (+ the junction's corner
    cut, 1.5 m at most for one frame), and the mass ends on the road north (edge 2), where the car went."""
    g = plus_graph()
    for seed in range(4):
        frames = drive(seed, fix_every=5)
        res = run(g, frames)
        for k, r in enumerate(res):
            since = k % 5
            bound = 4 * math.sqrt(0.2 ** 2 + since * (0.1 ** 2 + 0.05 ** 2 * 5.5)) + 0.3
            near_junction = abs(frames[k].xy[0]) < 6 and abs(frames[k].xy[1]) < 6
            assert r.err < bound + (1.5 if near_junction else 0.0), (seed, k, r.err, bound)
        assert frames[-1].edge == 2 and res[-1].mass.get(2, 0.0) > 0.99, res[-1].mass


def test_a_fix_30_m_off_is_rejected_by_the_gate_and_changes_nothing():
    g = plus_graph()
    frames = drive(0, n=8)
    f = GraphParticleFilter(g)
    f.initialise(frames[0].fix, np.eye(2) * 0.04, frames[0].compass, 3.0)
    for fr in frames[1:]:
        f.predict(fr.distance, fr.yaw, distance_sigma_m=0.1, yaw_sigma_deg=1.0, compass_deg=fr.compass)
        f.update_fix(fr.fix, np.eye(2) * 0.04)
    before = f.estimate()
    wrong = frames[-1].xy + np.array([0.0, 30.0])          # 30 m north: a parallel street's facade
    update = f.update_fix(wrong, np.eye(2) * 0.04)
    assert not update.accepted and update.mahalanobis2 > update.gate == pytest.approx(13.8155, abs=1e-3)
    after = f.estimate()
    assert np.allclose(before.xy, after.xy) and np.allclose(before.cov, after.cov)


def test_without_fixes_the_covariance_grows_and_contains_the_truth():
    g = plus_graph()
    inside, sigmas_all = 0, []
    for seed in range(10):
        frames = drive(seed, n=11, odo_sigma=0.3, u0=20.0)
        for fr in frames[1:]:
            fr.fix = None
        res = run(g, frames, odo_sigma=0.3)
        sigmas = [r.sigma for r in res]
        assert all(b >= 0.97 * a for a, b in zip(sigmas, sigmas[1:])), sigmas      # monotone within 3 %
        assert sigmas[-1] > 2.5 * sigmas[0]
        inside += res[-1].m2 <= TWO_SIGMA2
        sigmas_all.append(sigmas[-1])
    assert inside >= 8, inside     # ~95 % expected: 8 of 10 has probability 0.99 for a calibrated filter


def test_two_sigma_coverage_over_many_simulated_frames():
    """Monte Carlo, fixed seeds: 30 drives of 45 frames through the junction, 15 with a fix every frame and 15 every
    fifth frame. The truth lies inside the reported 2-sigma (95.45 %) ellipse in 90-98 % of the frames (measured:
    see the report in the test's output on failure)."""
    g = plus_graph()
    m2 = {1: [], 5: []}
    for every in (1, 5):
        for seed in range(15):
            m2[every] += [r.m2 for r in run(g, drive(100 + seed, fix_every=every))[1:]]
    cover = {k: float(np.mean(np.array(v) <= TWO_SIGMA2)) for k, v in m2.items()}
    allm = float(np.mean(np.array(m2[1] + m2[5]) <= TWO_SIGMA2))
    assert 0.90 <= allm <= 0.98, (allm, cover)
    assert all(0.88 <= c <= 0.99 for c in cover.values()), cover


def test_lost_when_the_predicted_sigma_exceeds_lost_sigma():
    g = plus_graph()
    options = TrackerOptions(lost_sigma_m=20.0)
    f = GraphParticleFilter(g, options)
    f.initialise(np.array([-100.0, -1.5]), np.eye(2) * 0.04, 90.0, 3.0)
    sigmas = []
    for _ in range(12):                                   # frames without odometry: zero motion, 10 m sigma each
        f.predict(0.0, None, motion_sigma_m=options.no_odometry_sigma_m, compass_deg=90.0)
        sigmas.append(f.estimate().sigma_m)
    lost = [s > options.lost_sigma_m for s in sigmas]
    assert not lost[0] and lost[-1] and lost == sorted(lost), sigmas


def test_deterministic_with_the_seed():
    g = plus_graph()
    frames = drive(3, n=30, fix_every=3)
    a = run(g, frames, TrackerOptions(seed=5))
    b = run(g, frames, TrackerOptions(seed=5))
    c = run(g, frames, TrackerOptions(seed=6))
    assert [r.err for r in a] == [r.err for r in b]
    assert [r.err for r in a] != [r.err for r in c]


def test_stage1_scores_reweight_towards_the_junctions_that_scored():
    g = plus_graph()
    f = GraphParticleFilter(g)
    f.initialise(np.array([0.0, 0.0]), np.eye(2) * 100.0, None)      # a vague start around the junction
    before = f.estimate().edge_mass
    f.update_stage1({3: 1.0})                                          # node N (index 3) scored
    after = f.estimate().edge_mass
    assert after[2] > before[2] + 0.2


def test_options_are_validated():
    for bad in ({"particles": 3}, {"fix_gate_probability": 1.0}, {"lost_sigma_m": 0.0}, {"seed": 1.5},
                {"lateral_sigma_m": float("nan")}, {"near_mass": 0.0}):
        with pytest.raises(ConfigError):
            TrackerOptions(**bad)


def test_the_ellipse_is_the_two_sigma_region():
    cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    ring = ellipse_xy(np.zeros(2), cov)
    m2 = np.einsum("ni,ij,nj->n", ring, np.linalg.inv(cov), ring)
    assert np.allclose(m2, 2.486 ** 2, rtol=1e-3) and np.allclose(ring[0], ring[-1])


# ---------------------------------------------------------------------------------------------------- sequences
def _png(path: Path, time: str | None = None) -> Path:
    from PIL import Image
    img = Image.new("RGB", (64, 48), (120, 130, 140))
    if time is None:
        img.save(path)
    else:
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0x9003] = time
        img.save(path, exif=exif)
    return path


def test_a_sequence_is_in_natural_name_order_without_exif_times(tmp_path):
    for name in ("f10.png", "f2.png", "F1.PNG", "notes.txt"):
        (_png(tmp_path / name) if name.lower().endswith(".png") else (tmp_path / name).write_text("x"))
    seq = read_sequence(tmp_path)
    assert seq.order == "file name" and [f.query.id for f in seq.frames] == ["F1.PNG", "f2.png", "f10.png"]
    assert sorted(["a10", "a9", "a1"], key=natural_key) == ["a1", "a9", "a10"]


def test_a_sequence_is_in_exif_time_order_when_every_image_has_one(tmp_path):
    from PIL import Image
    for name, stamp in (("a.jpg", "2024:05:01 10:00:03"), ("b.jpg", "2024:05:01 10:00:01"),
                        ("c.jpg", "2024:05:01 10:00:02")):
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0x9003] = stamp
        Image.new("RGB", (64, 48)).save(tmp_path / name, exif=exif)
    seq = read_sequence(tmp_path)
    assert seq.order == "exif time" and [f.query.id for f in seq.frames] == ["b.jpg", "c.jpg", "a.jpg"]
    assert [f.time_s - seq.frames[0].time_s for f in seq.frames] == [0.0, 1.0, 2.0]


def test_odometry_csv_gives_the_frames_and_bad_rows_name_file_and_line(tmp_path):
    for name in ("f1.png", "f2.png"):
        _png(tmp_path / name)
    csv = tmp_path / "odo.csv"
    csv.write_text("image,time_s,distance_m,yaw_change_deg,heading\nf2.png,1.0,5.0,-2.0,91\nf1.png,0.0,0,0,90\n")
    seq = read_sequence(tmp_path, csv)
    assert seq.order == "odometry time_s" and [f.query.id for f in seq.frames] == ["f1.png", "f2.png"]
    assert seq.frames[1].odometry == Odometry(5.0, -2.0) and seq.frames[1].query.heading_deg == 91.0
    for text, needle in (("image,time_s,distance_m,yaw_change_deg\nf1.png,0,0,0\nnope.png,1,5,0\n", "line 3"),
                         ("image,time_s,distance_m\nf1.png,0,0\nf2.png,1,5\n", "yaw_change_deg"),
                         ("image,time_s,distance_m,yaw_change_deg\nf1.png,0,0,0\nf2.png,1,nan,0\n", "line 3"),
                         ("image,time_s,distance_m,yaw_change_deg\nf1.png,0,0,0\n", "no row for 1 image"),
                         ("image,time_s,distance_m,yaw_change_deg\nf1.png,0,0,0\nf2.png,1,-5,0\n", ">= 0")):
        csv.write_text(text)
        with pytest.raises(QueryError, match=needle) as info:
            read_sequence(tmp_path, csv)
        assert str(csv) in str(info.value)


def test_odometry_csv_gives_the_scale_part_of_the_distance_sigma(tmp_path):
    for name in ("f1.png", "f2.png"):
        _png(tmp_path / name)
    csv = tmp_path / "odo.csv"
    csv.write_text("image,time_s,distance_m,yaw_change_deg,distance_sigma_m,distance_scale_sigma\n"
                   "f1.png,0,0,0,0.02,0.01\nf2.png,1,4.0,0,0.06,0.01\n")
    odo = read_sequence(tmp_path, csv).frames[1].odometry
    assert odo.distance_scale_sigma == 0.01 and odo.white_distance_sigma_m == pytest.approx(0.02)
    csv.write_text("image,time_s,distance_m,yaw_change_deg,distance_sigma_m,distance_scale_sigma\n"
                   "f1.png,0,0,0,0.02,0.01\nf2.png,1,4.0,0,0.03,0.01\n")
    with pytest.raises(QueryError, match="line 3.*exceeds distance_sigma_m"):
        read_sequence(tmp_path, csv)


def test_odometry_is_validated():
    with pytest.raises(QueryError, match="give distance_sigma_m too"):
        Odometry(1.0, 0.0, distance_scale_sigma=0.01)
    assert Odometry(1.0, 0.0, 0.2).white_distance_sigma_m == 0.2
    with pytest.raises(QueryError):
        Odometry(-1.0, 0.0)
    with pytest.raises(QueryError):
        Odometry(1.0, float("nan"))
    with pytest.raises(QueryError):
        Odometry(1.0, 0.0, distance_sigma_m=-0.1)


# ---------------------------------------------------------------------------------------------------- the CLI
def _cli(*args):
    from peng_geo.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def test_sequence_refuses_images_and_queries(tmp_path):
    img = _png(tmp_path / "a.png")
    for extra in ([img], ["--queries", tmp_path / "q.csv"]):
        r = _cli("localise", tmp_path, *extra, "--sequence", tmp_path)
        assert r.returncode == 2 and "--sequence takes no IMAGE arguments or --queries" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    r = _cli("localise", tmp_path, img, "--odometry", tmp_path / "o.csv")
    assert r.returncode == 2 and "--odometry needs --sequence" in r.stderr


# ---------------------------------------------------------------------------------------------------- real pipeline
@pytest.fixture(scope="module")
def edge_sequence(tiny_store, tmp_path_factory):
    """The tiny city's queries on its busiest edge, in order along it, as a sequence folder (f1, f2, ...) with an
    odometry CSV from their true positions and headings, and one corrupt frame (garbage bytes) in the middle."""
    from peng_geo.evaluate import synth_queries
    from peng_geo.synth import load_synth_city
    city_dir, store, _ = tiny_store
    city = load_synth_city(city_dir)
    queries = synth_queries(city)
    g = city.graph

    def forward(q, edge):
        bearing = g.edge_direction_deg(edge, g.project_on_edge(edge, q.truth.position[:2])[1])
        return abs((q.heading_deg - bearing + 180) % 360 - 180) < 90

    # the tiny city has two queries on an edge at most: an edge whose first query (in the order travelled) faces
    # the way of travel, each query twice (the car stands for a frame), the corrupt frame between them
    on = []
    for edge in sorted({q.truth.edge for q in queries}):
        here = sorted((q for q in queries if q.truth.edge == edge),
                      key=lambda q: g.project_on_edge(edge, q.truth.position[:2])[1])
        if len(here) >= 2 and forward(here[0], edge):
            on = here
        elif len(here) >= 2 and not forward(here[-1], edge):
            on = here[::-1]
        if on:
            break
    assert len(on) >= 2
    on = [q for q in on for _ in range(2)]
    folder = tmp_path_factory.mktemp("sequence")
    rows = ["image,time_s,distance_m,yaw_change_deg,heading,heading_sigma_deg,fov"]
    frames, names = [], []
    prev = None
    corrupt_at = len(on) // 2
    items = on[:corrupt_at] + [None] + on[corrupt_at:]
    for k, q in enumerate(items):
        name = f"f{k + 1}.jpg"
        if q is None:        # a corrupt frame: garbage bytes, standing half-way between its neighbours
            (folder / name).write_bytes(b"\x00garbage" * 64)
            a, b = on[corrupt_at - 1], on[corrupt_at]
            xy, heading, camera = (a.truth.position + b.truth.position) / 2, a.heading_deg, a.camera
            truth = None
        else:
            (folder / name).symlink_to(Path(q.image).resolve())
            xy, heading, camera, truth = q.truth.position, q.heading_deg, q.camera, q.truth
        dist = 0.0 if prev is None else float(np.linalg.norm(xy[:2] - prev[0][:2]))
        yaw = 0.0 if prev is None else (heading - prev[1] + 180) % 360 - 180
        from peng_geo.localisation import Query
        query = Query(str(folder / name), camera=camera, heading_deg=heading, id=name, truth=truth)
        frames.append(Frame(query, None if prev is None else Odometry(dist, yaw, 0.3, 3.0), float(k)))
        hfov = math.degrees(2 * math.atan(camera.width / (2 * camera.fx)))
        rows.append(f"{name},{k},{dist},{yaw},{heading},5,{hfov}")
        names.append((name, None if q is None else q.truth.position))
        prev = (xy, heading)
    (folder / "odometry.csv").write_text("\n".join(rows) + "\n")
    return city_dir, store, folder, frames, names, corrupt_at


@pytest.mark.slow
def test_a_real_tracked_sequence_bridges_a_corrupt_frame_and_keeps_the_track(edge_sequence):
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    city_dir, store, folder, frames, names, corrupt_at = edge_sequence
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    from peng_geo.sequential import Tracker
    t = Tracker(peng, TrackerOptions(localise_growth=0.0))     # vision on every frame: the corrupt one is read
    fixes = list(t.track(frames))
    assert len(fixes) == len(frames) >= 5
    assert fixes[0].tracking == "fix"
    bad = fixes[corrupt_at]
    assert bad.tracking == "predicted" and bad.success and "bridged by the prediction" in bad.reason
    assert "image" in bad.reason and bad.covariance_en is not None
    assert all(f.success and f.tracking in ("fix", "predicted") for f in fixes)
    for f, (_, truth) in zip(fixes, names):
        if truth is not None and f.tracking == "fix":
            assert np.linalg.norm(f.position[:2] - truth[:2]) < 5.0
    s = t.summary()
    assert s["frames"] == len(frames) and s["first_fix_frame"] == 0 and s["lost"] == 0 and s["predicted"] >= 1
    public = list(peng.track(frames, TrackerOptions(localise_growth=0.0)))   # PEnG.track: the same tracker and track
    assert [f.tracking for f in public] == [f.tracking for f in fixes]
    assert np.allclose([f.position for f in public], [f.position for f in fixes])


@pytest.mark.slow
def test_cli_sequence_writes_a_geojson_track_with_ellipses_and_a_png(edge_sequence, tmp_path):
    city_dir, store, folder, frames, names, corrupt_at = edge_sequence
    out = tmp_path / "track.geojson"
    r = _cli("localise", city_dir, "--store", store, "--sequence", folder, "--odometry", folder / "odometry.csv",
             "--backend", "sameview", "--out", out, "--plots", tmp_path / "plots")
    assert r.returncode == 0, r.stderr
    assert "ordered by odometry time_s" in r.stdout and "first fix: frame 0" in r.stdout
    assert f"{corrupt_at} f{corrupt_at + 1}.jpg: predicted" in r.stdout
    doc = json.loads(out.read_text())
    kinds = [f["properties"]["kind"] for f in doc["features"]]
    assert kinds[0] == "track" and doc["features"][0]["geometry"]["type"] == "LineString"
    assert len(doc["features"][0]["geometry"]["coordinates"]) == len(frames)
    assert kinds.count("frame") == len(frames) and kinds.count("ellipse") == len(frames)
    ring = next(f for f in doc["features"] if f["properties"]["kind"] == "ellipse")["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and -180 <= ring[0][0] <= 180
    assert (tmp_path / "plots" / "track.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_real_tracker_skips_vision_within_localise_growth_and_relocalises_when_lost(edge_sequence):
    """``localise_growth``: a tracked frame whose predicted sigma has grown by at most that fraction since the last
    fix is reported from the prediction with no vision (no stage-2 time). ``lost_sigma_m``: a frame without odometry (zero motion, 10 m sigma) is beyond a
    5 m lost sigma: the same frame is relocalised from scratch by the full pipeline (stage 1 ran)."""
    import dataclasses

    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.sequential import Tracker
    city_dir, store, folder, frames, names, corrupt_at = edge_sequence
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    lazy = Tracker(peng, TrackerOptions(localise_growth=1000.0))
    out = list(lazy.track(frames))
    assert out[0].tracking == "fix"
    assert all(f.tracking == "predicted" and f.timings.get("stage2_s", 0.0) == 0.0 and "no vision" in f.reason
               for f in out[1:])
    blind = [frames[0], dataclasses.replace(frames[1], odometry=None), *frames[2:]]
    strict = Tracker(peng, TrackerOptions(lost_sigma_m=5.0))
    out = list(strict.track(blind))
    assert out[1].tracking == "fix" and out[1].reason.startswith("relocalised") and out[1].timings["stage1_s"] > 0
    assert any("odometry: none for a tracked frame" in a for a in out[1].assumed)
    assert strict.summary()["relocalisations"] == 1 and strict.summary()["lost"] == 0


@pytest.mark.slow
def test_a_real_fix_far_from_a_wrong_prediction_is_gated_out_then_relocalised(edge_sequence):
    """Odometry that claims 40 m instead of ~4 m puts the prediction far from the frame's (right) fix: the gate
    rejects the fix and the frame is bridged by the prediction; with ``max_rejections=1`` that one rejection sends
    the same frame to the full pipeline instead, which relocalises it."""
    import dataclasses

    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.sequential import Tracker
    city_dir, store, folder, frames, names, corrupt_at = edge_sequence
    k = corrupt_at + 1                                       # the first frame after the corrupt one: a good image
    wrong = [*frames[:k], dataclasses.replace(frames[k], odometry=Odometry(40.0, 0.0, 0.3, 1.0)), *frames[k + 1:]]
    peng = PEnG(city_dir, PipelineConfig(retrieval="sameview"), store_dir=store)
    out = list(Tracker(peng, TrackerOptions()).track(wrong[:k + 1]))
    assert out[k].tracking == "predicted" and "rejected by the gate" in out[k].reason, out[k].reason
    tracker = Tracker(peng, TrackerOptions(max_rejections=1))
    out = list(tracker.track(wrong[:k + 1]))
    assert out[k].tracking == "fix" and out[k].reason.startswith("relocalised") and "gate" in out[k].reason
    assert tracker.summary()["relocalisations"] == 1
    truth = names[k][1]
    assert np.linalg.norm(out[k].position[:2] - truth[:2]) < 5.0
