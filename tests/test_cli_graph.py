"""The ``peng-geo graph`` command line, run as a user runs it (a subprocess)."""
import json
import subprocess
import sys

import pytest

from test_graph_panos import write_panos


def run_cli(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "peng_geo", *map(str, args)], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"peng-geo {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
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


def test_graph_build_images_cli_missing_gps(tmp_path):
    from datetime import datetime, timedelta

    from test_graph_builders import ORIGIN, direct, write_geotagged

    t0 = datetime(2026, 5, 1, 12, 0, 0)
    for k in range(6):
        write_geotagged(tmp_path / "drive" / f"{k:02d}.jpg", direct(ORIGIN, 0.0, 10.0 * k), t0 + timedelta(seconds=k),
                        heading=0.0)
    write_geotagged(tmp_path / "drive" / "nogps.jpg", None, t0 + timedelta(seconds=10))
    out = tmp_path / "drive.json"
    failed = run_cli("graph", "build", "--from", "images", tmp_path / "drive", "--out", out, check=False)
    assert failed.returncode == 2 and "nogps.jpg" in failed.stderr and not out.exists()
    run_cli("graph", "build", "--from", "images", tmp_path / "drive", "--out", out, "--skip-missing-gps")
    stats = json.loads(run_cli("graph", "stats", out, "--json").stdout)
    assert stats["n_primary"] == 2 and stats["n_secondary"] == 4            # one straight drive: two dead ends
    assert stats["median_secondary_spacing_m"] == pytest.approx(10.0, abs=0.01)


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
