"""A rendered drive of the tiny city localised end to end, frame by frame as single images and tracked
(peng_geo.sequential through PEnG.track), against the renderer's exact truth: bad frames bridged, nothing lost after
the first fix, the tracked error no worse than the single images', the covariances' coverage, the resumable records
and the CLI (`peng-geo evaluate CITY --drives`)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from peng_geo.evaluate import drive_frames, evaluate_drives
from peng_geo.sequential import TrackerOptions
from peng_geo.synth import load_synth_city


@pytest.fixture(scope="module")
def drive_rows(drive_dir, tiny_store, tmp_path_factory):
    """The drive of ``drive_dir`` evaluated with the gnss back end on the store of the tiny city (same graph)."""
    _, store, _ = tiny_store
    city = load_synth_city(drive_dir)
    drives = [(d, drive_frames(city, d)) for d in city.drives]
    out = tmp_path_factory.mktemp("drive-eval")
    # vision on every frame: a 60 m drive with a 6 s stop is too short to judge the policy of skipping it (the demo
    # drives measure that, README), not too short to show what fusing the fixes does
    rows, curves = evaluate_drives(drive_dir, [("gnss", "gnss", {"retrieval": "gnss"})], drives, out, store,
                                   options=TrackerOptions(localise_growth=0.0))
    return city, drives, out, store, rows, curves


@pytest.mark.slow
def test_a_tracked_drive_bridges_its_bad_frames_and_loses_nothing(drive_rows):
    city, drives, _, _, rows, curves = drive_rows
    single, tracked = (next(r for r in rows if r["mode"] == m) for m in ("single", "sequential"))
    drive = city.drives[0]
    assert {f.bad for f in drive.frames if f.bad} == {"blur", "occlusion", "corrupt"}   # the precondition
    recs = {r["query_id"]: r for r in curves["gnss sequential"]}
    first = tracked["first_fix"][0]["first_fix_frame"]
    assert first is not None and first <= 2
    assert tracked["lost_after_first_fix"] == 0
    assert all(recs[f.id]["success"] for f in drive.frames[first:])
    corrupt = next(f for f in drive.frames if f.bad == "corrupt")
    assert recs[corrupt.id]["tracking"] == "predicted"                   # bridged by the prediction ...
    single_recs = {r["query_id"]: r for r in curves["gnss single"]}
    assert not single_recs[corrupt.id]["success"]                        # ... where the single image has no fix
    assert recs[corrupt.id]["error_m"] < 3.0                              # and the bridge is where the car is
    assert tracked["bad_frames_bridged"] + tracked["bad_frames_fixed"] == tracked["bad_frames"] == 3
    assert tracked["failures"] <= single["failures"]


@pytest.mark.slow
def test_tracking_is_no_worse_than_single_images_and_its_covariance_holds(drive_rows):
    """Same frames: the tracked median error within 10 % (+2 cm) of the single images' (measured 0.79 against 0.81 m:
    a 60 m drive on metre-off references, whose shared error dominates both), and the truth inside the tracked 3-sigma regions for
    at least 80 % of the frames (the covariance adds the references' part to the filter's: without it the track
    would claim centimetres)."""
    _, _, _, _, rows, _ = drive_rows
    single, tracked = (next(r for r in rows if r["mode"] == m) for m in ("single", "sequential"))
    assert tracked["n_queries"] == single["n_queries"]
    assert tracked["median_m"] <= 1.1 * single["median_m"] + 0.02, (tracked["median_m"], single["median_m"])
    assert tracked["calibration"]["n"] >= single["calibration"]["n"]
    assert tracked["calibration"]["within_3sigma_pct"] >= 80.0
    assert tracked["calibration"]["median_sigma_m"] > 0.3       # metre-off references: not a centimetre claim


@pytest.mark.slow
def test_drive_records_resume_without_relocalising(drive_rows, monkeypatch):
    """A second evaluation into the same folder reads every record back (nothing is localised again)."""
    city, drives, out, store, rows, _ = drive_rows
    import peng_geo.pipeline as pipeline

    def refuse(*a, **k):
        raise AssertionError("localised again")
    monkeypatch.setattr(pipeline.PEnG, "localise_query", refuse)
    monkeypatch.setattr(pipeline.PEnG, "localise_on_edges", refuse)
    again, _ = evaluate_drives(city.root, [("gnss", "gnss", {"retrieval": "gnss"})], drives, out, store,
                               options=TrackerOptions(localise_growth=0.0))
    for a, b in zip(rows, again):
        assert a["median_m"] == b["median_m"] and a["mode"] == b["mode"]


@pytest.mark.slow
def test_cli_evaluate_drives(drive_dir, tiny_store, tmp_path, capsys):
    from peng_geo.cli import main
    _, store, _ = tiny_store
    out = tmp_path / "eval"
    assert main(["evaluate", str(drive_dir), "--drives", "--store", str(store), "--backends", "gnss",
                 "--limit", "8", "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    modes = {r["mode"] for r in metrics["runs"]}
    assert modes == {"single", "sequential"} and all(r["n_queries"] == 8 for r in metrics["runs"])
    assert all("median_frame_s" in r and "calibration" in r for r in metrics["runs"])
    assert (out / "calibration.png").stat().st_size > 1000
    text = capsys.readouterr().out
    assert "sequential" in text and "first fix at frame" in text


def test_cli_refuses_drives_on_a_city_without_any(tiny_dir, tmp_path, capsys):
    from peng_geo.cli import main
    assert main(["evaluate", str(tiny_dir), "--drives", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--drives" in err[0] and "no drives" in err[0]


def test_drive_frames_carry_the_drives_own_sensors(drive_dir):
    city = load_synth_city(drive_dir)
    d = city.drives[0]
    frames = drive_frames(city, d, gnss_sigma_m=30.0, seed=0)
    assert len(frames) == len(d.frames)
    for fr, f in zip(frames, d.frames):
        assert fr.query.heading_deg == pytest.approx(f.compass_deg % 360.0)
        assert fr.odometry == f.odometry and fr.time_s == f.time_s
        np.testing.assert_allclose(fr.query.truth.position, f.pose.center)
    again = drive_frames(city, d, gnss_sigma_m=30.0, seed=0)
    assert [a.query.gnss for a in again] == [b.query.gnss for b in frames]       # deterministic in the seed
