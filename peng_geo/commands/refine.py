"""``peng-geo refine CITY``: correct the references' stored positions and yaws (satellite tiles, relative poses, one
robust adjustment over the city) into a refined city folder, with a report and a COLMAP model."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from peng_geo.cliutil import float_type, input_folder, int_type, output_folder
from peng_geo.errors import UsageError
from peng_geo.fileio import add_allow_outside_paths_flag
from peng_geo.graph.headings import warning_text


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("refine", help="refine reference positions and yaws (satellite + relative poses)",
                              description="Register every panorama's ground plane to its satellite tile, gather "
                              "relative poses along edges (from the precompute store) and across junctions, and "
                              "adjust all reference positions and yaws jointly. Writes a refined city folder "
                              "(graph.json, refine_report.json, colmap/). Rerunning resumes.")
    p.add_argument("city", type=Path, help="city folder (graph.json and its images; precomputed store)")
    p.add_argument("--out", type=Path, default=None, help="output city folder (default CITY/refined)")
    p.add_argument("--store", type=Path, default=None, help="precompute store folder (default CITY/refstore)")
    p.add_argument("--workers", type=int_type(minimum=1), default=os.cpu_count() or 1,
                   help="processes for the per-node and per-junction tasks (default: all cores)")
    p.add_argument("--scheduler", default=None,
                   help="run the tasks on dask.distributed: 'local' or a scheduler address such as "
                        "tcp://10.0.0.5:8786 (checked before any work; each connection step gives up after 5 s, "
                        "$PENG_GEO_SCHEDULER_TIMEOUT)")
    p.add_argument("--camera-height", type=float_type(minimum=0, exclusive=True), default=None,
                   help="camera height above the road, metres (default: graph metadata, else 2.5)")
    p.add_argument("--gnss-sigma", type=float_type(minimum=0, exclusive=True), default=None,
                   help="prior sigma of the stored positions, metres (default: graph metadata, else 1.5)")
    p.add_argument("--yaw-sigma", type=float_type(minimum=0, exclusive=True), default=None,
                   help="prior sigma of the stored yaws, degrees (default: graph metadata, else 2)")
    p.add_argument("--tilt-sigma", type=float_type(minimum=0, maximum=20, exclusive=True), default=None,
                   help="prior sigma of the photos' stored pitch and roll, degrees, where neither their camera nor the "
                        "graph states one (default 2, announced when used)")
    p.add_argument("--photo-fov", type=float_type(minimum=10, maximum=170), default=None,
                   help="perspective reference photos without intrinsics in graph.json: horizontal field of view, "
                   "degrees (default: the store's photo FOV, else 90); photos with intrinsics use their own")
    p.add_argument("--photo-pitch", type=float_type(minimum=-80, maximum=30), default=0.0,
                   help="perspective reference photos without a pitch in graph.json: tilt up, degrees (negative "
                   "looks down; default 0); photos with pitch/roll/height use their own")
    p.add_argument("--no-line-attitude", action="store_true",
                   help="perspective photos: keep the metadata's pitch and roll (the registration then searches "
                        "around them) instead of estimating them from each photo's vertical lines, which the refined "
                        "graph would carry")
    p.add_argument("--orthophoto", type=Path, default=None, metavar="FILE_OR_DIR",
                   help="cut every node's satellite tile from this orthophoto instead of graph.json's tiles: a "
                   "GeoTIFF in any CRS, or a folder of XYZ (Web Mercator) tiles {z}/{x}/{y}.png|jpg; nodes outside "
                   "its coverage are rejected registrations (tiles cached in OUT/cache/orthophoto-*)")
    p.add_argument("--heading-source", choices=("auto", "compass"), default="auto",
                   help="photos: every stored yaw is first checked against the images (relative pose with the next "
                        "photos + the bearing between them); auto (default) replaces the headings the images "
                        "contradict by more than 90 deg (a reversed compass where it is a flip), compass keeps them "
                        "(they are flagged in the report either way)")
    p.add_argument("--no-heading-check", action="store_true",
                   help="skip that check: the stored yaws are used as they are")
    p.add_argument("--no-scale", action="store_true",
                   help="leave out the spacing ratios along edges (the metric link along a road)")
    p.add_argument("--no-junctions", action="store_true", help="skip the relative poses across junctions")
    p.add_argument("--no-relative", action="store_true",
                   help="no relative poses at all (satellite and priors only; no store needed with --no-colmap)")
    p.add_argument("--no-colmap", action="store_true", help="do not write the COLMAP model")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    add_allow_outside_paths_flag(p)   # after set_defaults: it wraps _run


def _run(args: argparse.Namespace) -> int:
    city = input_folder(args.city, "CITY", "city folder")
    if not (city / "graph.json").is_file():
        raise UsageError(f"{{name}} {city} holds no graph.json: give a city folder (e.g. one made by "
                         "`peng-geo synth`)", flag="CITY", argument="city")
    out = output_folder(args.out if args.out is not None else city / "refined", "--out")
    if out.resolve() == city.resolve():
        raise UsageError(f"{{name}} {out} is the city folder itself; give another folder", flag="--out",
                         argument="out_dir")
    if args.store is not None:
        input_folder(args.store, "--store", "store folder")
    if args.orthophoto is not None and not args.orthophoto.exists():
        raise UsageError(f"{{name}} {args.orthophoto}: orthophoto not found (give a GeoTIFF file or a folder of XYZ "
                         "tiles)", flag="--orthophoto", argument="orthophoto")
    from peng_geo.scheduler import check_scheduler
    scheduler = check_scheduler(args.scheduler)     # a bad or silent address fails now, not after phase 0
    from peng_geo.refine import AdjustOptions, RefineOptions, SatelliteOptions, refine_city   # slow: after the checks
    opts = RefineOptions(satellite=SatelliteOptions(photo_hfov_deg=args.photo_fov, photo_pitch_deg=args.photo_pitch),
                         adjust=AdjustOptions(gnss_sigma_m=args.gnss_sigma, yaw_sigma_deg=args.yaw_sigma,
                                              use_relative=not args.no_relative, use_scale=not args.no_scale),
                         camera_height_m=args.camera_height, junctions=not args.no_junctions,
                         colmap=not args.no_colmap, heading_source=args.heading_source,
                         heading_check=not args.no_heading_check, attitude_from_lines=not args.no_line_attitude,
                         attitude_prior_sigma_deg=args.tilt_sigma)
    from peng_geo.locks import exclusive_lock
    with exclusive_lock(out, "the refined city", flag="--out"):    # one writer per refined city
        r = refine_city(city, out, opts, store_dir=args.store, workers=args.workers, scheduler=scheduler,
                        progress=not args.quiet, orthophoto=args.orthophoto)
    s, src = r["satellite"], r["satellite_source"]
    tiles = "graph.json's tiles" if src["kind"] == "tiles" else f"tiles cut from {src['kind']} {src['path']}"
    att = r["attitude"]
    tilt = "" if att.get("skipped") or not att["photos"] else \
        f"tilt from the lines at {att['from_lines']} of {att['photos']} photos; "
    print(f"wrote {out}: {r['nodes_total']} nodes refined in {r['timings']['total_s']:.1f} s; {tiles}; {tilt}"
          f"satellite used {s['used']}, rejected {s['rejected']}, outliers {s['outlier']}, missing {s['missing']}; "
          f"relative poses {r['relative']['edge']} along edges + {r['relative']['junction']} across junctions, "
          f"{r['relative']['scale_ratios']} spacing ratios; shift median "
          f"{r['shift_m']['median']:.2f} m; sigma median {r['sigma_xy_m']['median']:.3f} m / "
          f"{r['sigma_yaw_deg']['median']:.3f} deg")
    from peng_geo.refine.attitude import assumed_prior_warning
    assumed = assumed_prior_warning(att)
    if assumed:
        print(f"peng-geo: warning: {assumed}", file=sys.stderr)
    text = warning_text(r.get("heading_check"), out / "refine_report.json")
    if text:
        print(f"peng-geo: warning: {text}", file=sys.stderr)
    return 0
