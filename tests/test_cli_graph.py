"""The ``peng-geo graph`` command line: in process through ``cli.main`` (what a command prints and returns is
main's), and as a user runs it (a subprocess) where the process itself is the point: no traceback, --debug."""
import contextlib
import io
import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from test_graph_panos import write_panos


def run_cli(*args, check=True, process=False):
    """``peng-geo ARGS``: its exit code, stdout and stderr; ``process``: in a subprocess of its own."""
    argv = list(map(str, args))
    if process:
        proc = subprocess.run([sys.executable, "-m", "peng_geo", *argv], capture_output=True, text=True)
    else:
        from peng_geo.cli import main
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:        # argparse's own exits (usage errors, --help)
                code = exc.code if isinstance(exc.code, int) else 2
        proc = SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
    if check and proc.returncode != 0:
        raise AssertionError(f"peng-geo {' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def test_graph_build_and_stats_json(tmp_path):
    folder = write_panos(tmp_path / "panos")
    out = tmp_path / "graph.json"
    build = run_cli("graph", "build", "--from", "panos", folder, "--out", out, "--min-component-size", "3")
    assert "5 primary, 9 secondary" in build.stdout
    stats = json.loads(run_cli("graph", "stats", out, "--json").stdout)
    assert stats["n_primary"] == 5 and stats["n_secondary"] == 9
    assert all(not isinstance(v, (dict, list)) for v in stats.values())     # a flat object
    table = run_cli("graph", "stats", out).stdout
    assert "n_primary" in table and "median_secondary_spacing_m" in table


def test_graph_cli_errors_are_clear(tmp_path):
    missing = run_cli("graph", "stats", tmp_path / "nope.json", check=False)
    assert missing.returncode == 2 and "nope.json: graph file not found" in missing.stderr
    assert "Traceback" not in missing.stderr
    folder = write_panos(tmp_path / "dangling", extra_links=[("J", "ghost")])
    bad = run_cli("graph", "build", "--from", "panos", folder, "--out", tmp_path / "g.json", check=False)
    assert bad.returncode == 2 and "ghost" in bad.stderr and "--drop-dangling" in bad.stderr
    kind = run_cli("graph", "build", "--from", "shapefile", folder, "--out", tmp_path / "g.json", check=False)
    assert kind.returncode != 0 and "unknown source kind" in kind.stderr


@pytest.mark.realdata
def test_graph_build_osm_cli(tmp_path, data_root):
    osm = data_root / "osm" / "berlin-siegessaeule.osm.gz"
    if not osm.is_file():
        pytest.skip(f"{osm} is absent")
    out = tmp_path / "berlin.json"
    run_cli("graph", "build", "--from", "osm", osm, "--out", out)
    stats = json.loads(run_cli("graph", "stats", out, "--json").stdout)
    assert stats["n_primary"] > 0 and 8.5 < stats["median_secondary_spacing_m"] < 11.5


def test_graph_build_images_cli_skips_missing_gps_or_fails_with_strict(tmp_path):
    from datetime import datetime, timedelta

    from test_graph_builders import ORIGIN, direct, write_geotagged

    t0 = datetime(2026, 5, 1, 12, 0, 0)
    for k in range(6):
        write_geotagged(tmp_path / "drive" / f"{k:02d}.jpg", direct(ORIGIN, 0.0, 10.0 * k), t0 + timedelta(seconds=k),
                        heading=0.0)
    write_geotagged(tmp_path / "drive" / "nogps.jpg", None, t0 + timedelta(seconds=10))
    out = tmp_path / "drive.json"
    failed = run_cli("graph", "build", "--from", "images", tmp_path / "drive", "--out", out, "--strict", check=False)
    assert failed.returncode == 2 and "nogps.jpg" in failed.stderr and "--positions" in failed.stderr
    assert not out.exists() and not (tmp_path / "drive.report.json").exists()
    built = run_cli("graph", "build", "--from", "images", tmp_path / "drive", "--out", out)
    assert "skipped 1 of 7 images (1 no gps): nogps.jpg" in built.stderr and "drive.report.json" in built.stderr
    stats = json.loads(run_cli("graph", "stats", out, "--json").stdout)
    assert stats["n_primary"] == 2 and stats["n_secondary"] == 4            # one straight drive: two dead ends
    assert stats["median_secondary_spacing_m"] == pytest.approx(10.0, abs=0.01)
    report = json.loads((tmp_path / "drive.report.json").read_text())
    assert [s["path"] for s in report["skipped_images"]] == ["nogps.jpg"] and report["build"]["images_used"] == 6


def test_graph_build_50_good_and_3_corrupt_images_reports_the_3(tmp_path):
    import numpy as np
    from datetime import timedelta

    from test_graph_builders import T0, _at, write_geotagged

    folder = tmp_path / "capture"
    for k in range(50):                                       # an L-shaped drive, 10 m steps, one image a second
        x, y = (0.0, 10.0 * k) if k < 25 else (10.0 * (k - 24), 240.0)
        write_geotagged(folder / f"IMG_{k:04d}.jpg", _at(x, y), T0 + timedelta(seconds=k))
    good = (folder / "IMG_0000.jpg").read_bytes()
    (folder / "IMG_9001.jpg").write_bytes(good[: len(good) // 3])                  # truncated
    (folder / "IMG_9002.jpg").write_bytes(b"")                                     # empty
    (folder / "IMG_9003.jpg").write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8)))
    out = tmp_path / "capture.json"
    built = run_cli("graph", "build", "--from", "images", folder, "--out", out)
    assert "skipped 3 of 53 images (3 unreadable): IMG_9001.jpg, IMG_9002.jpg, IMG_9003.jpg" in built.stderr
    report = json.loads((tmp_path / "capture.report.json").read_text())
    assert sorted(s["path"] for s in report["skipped_images"]) == ["IMG_9001.jpg", "IMG_9002.jpg", "IMG_9003.jpg"]
    assert {s["reason"] for s in report["skipped_images"]} == {"unreadable"}
    assert report["build"]["images_found"] == 53 and report["build"]["images_used"] == 50
    assert report["build"]["images_skipped_unreadable"] == 3
    stats = json.loads(run_cli("graph", "stats", out, "--json").stdout)
    assert stats["n_primary"] + stats["n_secondary"] == 50 and stats["n_edges"] == 1


def test_graph_build_mapillary_folder_cli(tmp_path):
    from test_image_metadata import _mapillary_drive

    names = _mapillary_drive(tmp_path / "mly")
    out = tmp_path / "mly.json"
    run_cli("graph", "build", "--from", "images", tmp_path / "mly", "--out", out)
    report = json.loads((tmp_path / "mly.report.json").read_text())
    assert report["build"]["sequences"] == 1 and report["build"]["time_from_mapillary"] == len(names)
    assert report["skipped_images"] == []


def test_raw_tracebacks_of_the_issue_are_one_line_errors(tmp_path):
    """The five cases that printed tracebacks, run as a user runs them (a subprocess)."""
    folder = write_panos(tmp_path / "panos")
    graph = tmp_path / "g.json"
    run_cli("graph", "build", "--from", "panos", folder, "--out", graph, "--min-component-size", "3")
    (tmp_path / "adir").mkdir()
    cases = [(("graph", "build", "--from", "panos", folder, "--out", tmp_path / "adir"), "--out"),
             (("graph", "build", "--from", "panos", folder, "--out", "/proc/peng-geo/g.json"), "--out"),
             (("graph", "plot", graph, "--out", tmp_path / "x.xyz"), "--out"),
             (("synth", "--seed", "-1", "--out", tmp_path / "city"), "--seed"),
             (("synth", "--out", graph), "--out")]
    for argv, flag in cases:
        proc = run_cli(*argv, check=False, process=True)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and flag in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "g.json", "g.report.json", "panos"]


def test_unexpected_errors_give_one_line_and_a_traceback_file(tmp_path, capsys, monkeypatch):
    import argparse

    from peng_geo.cli import run

    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tmp_path))

    def buggy(args: argparse.Namespace) -> int:
        return {}["missing key"]

    assert run(buggy, argparse.Namespace()) == 1
    err = capsys.readouterr().err
    [saved] = list(tmp_path.glob("peng-geo-traceback-*.txt"))
    assert err.count("\n") == 1 and "internal error: KeyError: 'missing key'" in err and str(saved) in err
    assert "Traceback" not in err and "in buggy" in saved.read_text()
    assert run(buggy, argparse.Namespace(), debug=True) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "in buggy" in err and len(list(tmp_path.iterdir())) == 1


def test_debug_flag_after_the_sub_command_shows_the_traceback(tmp_path):
    proc = run_cli("graph", "stats", tmp_path / "nope.json", "--debug", check=False, process=True)
    assert proc.returncode == 2 and "Traceback" in proc.stderr and "UsageError" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("peng-geo: error: GRAPH")


def test_api_and_cli_messages_name_the_argument_and_the_flag():
    from peng_geo.errors import PengGeoError, UsageError

    exc = UsageError("{name} must be >= 0, got -1", argument="seed", flag="--seed", hint="pass 0")
    assert str(exc) == "seed must be >= 0, got -1; pass 0"
    assert exc.cli_message() == "--seed must be >= 0, got -1; pass 0"
    assert isinstance(exc, PengGeoError) and not isinstance(exc, ValueError)


def test_graph_plot_draws_primary_and_secondary_nodes(tmp_path):
    import cv2
    import numpy as np

    folder = write_panos(tmp_path / "panos")
    graph = tmp_path / "graph.json"
    run_cli("graph", "build", "--from", "panos", folder, "--out", graph, "--min-component-size", "3")
    png = tmp_path / "graph.png"
    run_cli("graph", "plot", graph, "--out", png)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    b, g, r = (img[..., k].astype(int) for k in range(3))
    orange = (r > 200) & (g > 90) & (g < 160) & (b < 60)          # matplotlib tab:orange (255, 127, 14)
    blue = (b > 150) & (r < 60) & (g > 90) & (g < 140)            # tab:blue (31, 119, 180)
    assert orange.sum() > 20 and blue.sum() > 20


def test_a_node_far_from_the_rest_is_flagged_at_build(tmp_path):
    """One panorama's position with its latitude's sign lost (another continent) and, separately, one moved 5 km:
    the build names each (stderr and the report), while the graph's own 200 m gap between components is not."""
    from test_graph_panos import FRAME, LINKS, POSITIONS
    clean = run_cli("graph", "build", "--from", "panos", write_panos(tmp_path / "clean"), "--out",
                    tmp_path / "clean.json", "--min-component-size", "2")
    assert "far from every other node" not in clean.stderr
    assert json.loads((tmp_path / "clean.report.json").read_text())["outlier_nodes"] == []
    for name, move in (("sign", None), ("km", (0.0, 5000.0))):
        lines = []
        for pid, xy in POSITIONS.items():
            lat, lon = FRAME.to_latlon(np.array(xy, dtype=float) + (np.array(move) if pid == "A" and move else 0.0))
            lat = -lat if pid == "A" and move is None else lat
            lines.append(f"{pid},45,{lat:.9f},{lon:.9f}")
        folder = write_panos(tmp_path / name, links=LINKS, node_lines=lines)
        out = tmp_path / f"{name}.json"
        build = run_cli("graph", "build", "--from", "panos", folder, "--out", out, "--min-component-size", "2")
        warning = [line for line in build.stderr.splitlines() if "far from every other node" in line]
        assert len(warning) == 1 and "A (" in warning[0], build.stderr
        report = json.loads((tmp_path / f"{name}.report.json").read_text())
        assert [o["node"] for o in report["outlier_nodes"]] == ["A"]
        assert report["outlier_nodes"][0]["nearest_m"] > (4800 if move else 8e6)   # r4 at (100, 110) is 4.89 km away
