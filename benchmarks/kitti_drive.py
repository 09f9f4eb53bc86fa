"""The KITTI snippet as a drive: every frame localised as a single image and tracked (issue 21), same frames.

    python -m benchmarks.kitti_drive [--data-root PATH] --out DIR [--localise-growth G]

The 51 frames of ``kitti-seq1`` in order; the references are every 8th frame (``benchmarks.real.datasets``: 9.6 m
apart, exact metadata, the photo city of ``benchmarks.real_city`` built through the CLI: ``graph build --from
images`` and ``precompute``); every frame is a query with the real_city's sensors (GNSS truth + 20 m, sigma 20 m;
compass truth + 5 deg, sigma 5 deg; the true intrinsics). The snippet has no wheel odometry, so it is simulated from
the ground-truth poses the way the synthetic drives make theirs: the distance travelled since the previous frame with
a 1 % scale error (one draw per drive) and 2 cm noise per frame, the yaw change with 0.2 deg noise, their sigmas
stated to the tracker. Both runs use the ``gnss`` back end.

Prints, per run (single / sequential) and over all 51 frames and over the 42 that are not references: median /
p90 / max horizontal error (cm), mean and median compute seconds per frame, the calibration of the covariances, the
first fix and how many tracked frames were fixed by following the previous fixed frame's points
(:mod:`peng_geo.localise.follow`); writes ``DIR/results.json``. ``DIR`` must be new (see :func:`build_city`).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.real.datasets import LOADERS, write_city
from benchmarks.real_city import PRECOMPUTE_SIGMAS, peng_geo_cli
from benchmarks.rpe.datasets import DatasetUnavailable, default_data_root
from peng_geo.evaluate import calibration, record, summarise
from peng_geo.geo import wrap_deg
from peng_geo.localisation import GnssFix, Query, Truth
from peng_geo.odometry import Odometry
from solvers import Pose

SCALE_SIGMA, DISTANCE_SIGMA_M, YAW_SIGMA_DEG = 0.01, 0.02, 0.2
GNSS_OFFSET_M, GNSS_SIGMA_M, HEADING_OFFSET_DEG, HEADING_SIGMA_DEG = 20.0, 20.0, 5.0, 5.0


def yaw_of(pose) -> float:
    """The optical axis' heading (degrees clockwise from north) of a world-to-camera ENU pose."""
    f = pose.R[2]
    return math.degrees(math.atan2(f[0], f[1])) % 360.0


def drive(ds, city_frame, seed: int = 0) -> list:
    """Every view of ``ds`` in order as a :class:`peng_geo.sequential.Frame` (sensors: the module docstring), its
    truth in ``city_frame`` (the city graph's local frame, which ``graph build`` centres on its own origin)."""
    from peng_geo.sequential import Frame

    rng = np.random.default_rng(np.random.SeedSequence([seed, 21]))
    scale = 1.0 + rng.normal(0.0, SCALE_SIGMA)
    frames, prev = [], None
    for k, v in enumerate(ds.views):
        pose = v.true_pose
        a = rng.uniform(0.0, 2.0 * math.pi)
        lat, lon = ds.frame.to_latlon(pose.center[:2] + GNSS_OFFSET_M * np.array([math.sin(a), math.cos(a)]))
        tlat, tlon = ds.frame.to_latlon(pose.center[:2])
        xy = np.asarray(city_frame.to_xy(tlat, tlon), float).ravel()[:2]
        centre = np.array([xy[0], xy[1], pose.center[2]])     # the frames share the up axis and north
        query = Query(image=v.image, camera=v.camera, heading_deg=(yaw_of(pose) + HEADING_OFFSET_DEG) % 360.0,
                      heading_sigma_deg=HEADING_SIGMA_DEG, gnss=GnssFix(float(lat), float(lon), GNSS_SIGMA_M),
                      id=f"f{k:04d}", truth=Truth(position=centre, pose=Pose.from_center(pose.R, centre)))
        odo = None
        if prev is not None:
            d = float(np.linalg.norm((pose.center - prev.center)[:2]))
            odo = Odometry(distance_m=max(d * scale + rng.normal(0.0, DISTANCE_SIGMA_M), 0.0),
                           yaw_change_deg=float(wrap_deg(yaw_of(pose) - yaw_of(prev))) + rng.normal(0, YAW_SIGMA_DEG),
                           distance_sigma_m=SCALE_SIGMA * d + DISTANCE_SIGMA_M, yaw_sigma_deg=YAW_SIGMA_DEG,
                           distance_scale_sigma=SCALE_SIGMA)
        frames.append(Frame(query, odo, float(k) / 10.0))        # KITTI odometry runs at 10 Hz
        prev = pose
    return frames


def build_city(ds, out: Path, log=print) -> Path | None:
    """The photo city of ``ds``'s references with exact metadata in ``out/city`` (its queries in ``out/queries``),
    built and precomputed through the CLI as ``benchmarks.real_city`` does; None (after logging the failed step)
    when a step fails. ``out`` must be a new folder: ``graph build`` scans every image below the city folder, the
    store's crops included, so a second build there writes another graph.json (and the store refuses it)."""
    files = write_city(ds, "exact", out / "city", out / "queries")
    gnss_sigma, yaw_sigma = PRECOMPUTE_SIGMAS["exact"]
    for step, cli in (("graph build", ["graph", "build", "--from", "images", files.references, "--positions",
                                       files.positions, "--order", "name", "--out", files.city / "graph.json"]),
                      ("precompute", ["precompute", files.city, "--gnss-sigma", gnss_sigma, "--yaw-sigma", yaw_sigma,
                                      "--quiet"])):
        ok, error, seconds = peng_geo_cli(cli, 1800.0)
        log(f"{step}: {'ok' if ok else error} ({seconds:.1f} s)")
        if not ok:
            return None
    return Path(files.city)


def _row(name: str, recs: list[dict], keep: set[str] | None = None) -> dict:
    recs = [r for r in recs if keep is None or r["query_id"] in keep]
    s = summarise(recs)
    total = [r["timings"].get("total_s", 0.0) for r in recs]
    cm = lambda v: None if v is None else 100.0 * v  # noqa: E731
    return {"run": name, "frames": len(recs), "success": sum(r["success"] for r in recs),
            "median_cm": cm(s["median_m"]), "p90_cm": cm(s["p90_m"]), "max_cm": cm(s["max_m"]),
            "mean_frame_s": float(np.mean(total)), "median_frame_s": float(np.median(total)),
            "calibration": calibration(recs), "tracking": {t: sum(r.get("tracking") == t for r in recs)
                                                        for t in ("fix", "predicted", "lost")}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-root", type=Path, default=None, help="folder holding kitti-seq1 (default ../shared/data)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--localise-growth", type=float, default=None,
                   help="TrackerOptions.localise_growth (default: the tracker's)")
    args = p.parse_args(argv)
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG, SharedCache
    from peng_geo.sequential import TrackerOptions

    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    try:
        ds = LOADERS["kitti"](args.data_root if args.data_root is not None else default_data_root())
    except DatasetUnavailable as exc:
        print(f"kitti: unavailable: {exc}")
        return 0
    out = args.out
    if (out / "city").exists():
        print(f"{out / 'city'} exists: give a new --out folder (a second graph build there would scan the store's "
              "crops too)", file=sys.stderr)
        return 2
    city = build_city(ds, out, log)
    if city is None:
        return 1
    from peng_geo.graph.io import load_graph
    frames = drive(ds, load_graph(city / "graph.json").frame)
    refs = {f"f{i:04d}" for i in ds.refs}
    peng = PEnG(city, PipelineConfig(retrieval="gnss"), cache=SharedCache())
    t = time.perf_counter()
    single = [record(peng.localise_query(fr.query), fr.query) for fr in frames]
    log(f"single images: {time.perf_counter() - t:.1f} s")
    opts = TrackerOptions() if args.localise_growth is None else TrackerOptions(localise_growth=args.localise_growth)
    peng_tracked = PEnG(city, PipelineConfig(retrieval="gnss"), cache=SharedCache())   # nothing shared
    t = time.perf_counter()
    from peng_geo.sequential import Tracker
    tracker = Tracker(peng_tracked, opts)
    tracked = [record(loc, fr.query) for loc, fr in zip(tracker.track(frames), frames)]
    log(f"tracked: {time.perf_counter() - t:.1f} s")
    between = {fr.query.id for fr in frames} - refs
    rows = [_row("single", single), _row("sequential", tracked), _row("single (between references)", single, between),
            _row("sequential (between references)", tracked, between)]
    summary = tracker.summary()
    for r in rows:
        cal = r["calibration"]
        print(f"| {r['run']} | {r['frames']} | {r['success']} | {r['median_cm']:.2f} | {r['p90_cm']:.2f} | "
              f"{r['max_cm']:.2f} | {r['mean_frame_s']:.3f} | {r['median_frame_s']:.3f} | "
              f"{cal['within_1sigma_pct']:.0f} / {cal['within_2sigma_pct']:.0f} / {cal['within_3sigma_pct']:.0f} | "
              f"{r['tracking']} |")
    print(f"first fix: frame {summary['first_fix_frame']} after {summary['first_fix_s']:.2f} s; "
          f"compute per frame, tracked / single: {rows[1]['mean_frame_s'] / rows[0]['mean_frame_s']:.2f} (mean); "
          f"{summary['followed']} of {summary['fixes']} tracked fixes by following the previous fixed frame's points")
    from peng_geo.fileio import atomic_write_json
    atomic_write_json(out / "results.json", {"rows": rows, "tracker": summary, "options": opts.__dict__,
                                             "records": {"single": single, "sequential": tracked}}, indent=1)
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
