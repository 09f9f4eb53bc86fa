"""``peng-geo localise CITY IMAGE...`` (or ``--queries FILE.csv``): fixes for street-level images, as GeoJSON (and a
PNG map per fix)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from peng_geo.cliutil import float_type, input_folder, output_file, output_folder
from peng_geo.errors import UsageError
from peng_geo.fileio import add_allow_outside_paths_flag


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("localise", help="localise street-level images in a precomputed city",
                              description="Localise each IMAGE against CITY's reference store (run `peng-geo "
                              "precompute CITY` first) and write a GeoJSON FeatureCollection of fixes. A bad image is "
                              "a failed fix with its reason; the others go on. With --queries FILE.csv the images and "
                              "their per-image GNSS fix, heading and intrinsics come from the CSV (columns image, lat, "
                              "lon, gnss_sigma_m, heading, heading_sigma_deg, fx, fy, cx, cy or fov; README, 'Query "
                              "metadata and ground-truth files').")
    p.add_argument("city", type=Path, help="city folder (graph.json + images + refstore)")
    p.add_argument("images", type=Path, nargs="*", help="query images (or give --queries FILE)")
    p.add_argument("--queries", type=Path, default=None, metavar="FILE",
                   help="a query metadata CSV: the images (relative to its folder) with per-image GNSS, heading and "
                        "intrinsics; --fov fills rows without intrinsics, --heading-sigma rows without a sigma")
    p.add_argument("--store", type=Path, default=None, help="reference store (default CITY/refstore)")
    p.add_argument("--heading", type=float_type(), nargs="+", default=None,
                   help="compass heading(s) in degrees clockwise from north: one for all images, or one per image")
    p.add_argument("--heading-sigma", type=float_type(0.0), default=None, help="compass sigma (deg, default 5)")
    p.add_argument("--fov", type=float_type(10.0), default=None,
                   help="horizontal FOV of the images in degrees (default: the pipeline's 90)")
    p.add_argument("--gnss", type=float_type(), nargs=3, default=None, metavar=("LAT", "LON", "SIGMA_M"),
                   help="a degraded GNSS fix for the gnss back end")
    p.add_argument("--backend", default="sameview", help="stage-1 back end (sameview, gnss, oracle, plug-ins)")
    p.add_argument("--mode", choices=["graph", "hloc"], default="graph",
                   help="graph: PEnG (stage 1, compass, stage 2); hloc: retrieval over every view, no graph search")
    p.add_argument("--out", type=Path, default=Path("fixes.geojson"), help="GeoJSON output (default fixes.geojson)")
    p.add_argument("--plots", type=Path, default=None, help="folder for one PNG map per fix")
    p.add_argument("--sequence", type=Path, default=None, metavar="DIR",
                   help="track a sequence: the images of DIR (ordered by EXIF capture time, else by name) localised "
                        "frame by frame with a filter on the graph (peng_geo.sequential); writes a GeoJSON track "
                        "(LineString, per-frame points and 2-sigma ellipses) and, with --plots, track.png")
    p.add_argument("--odometry", type=Path, default=None, metavar="FILE.csv",
                   help="with --sequence: per-frame odometry (columns image, time_s, distance_m, yaw_change_deg; "
                        "optional distance_sigma_m, yaw_sigma_deg, heading, heading_sigma_deg, lat, lon, "
                        "gnss_sigma_m, fov); frames are then ordered by time_s")
    p.set_defaults(func=_run)
    add_allow_outside_paths_flag(p)   # after set_defaults: it wraps _run


def _run(args: argparse.Namespace) -> int:
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG

    if args.sequence is not None or args.odometry is not None:
        return _run_sequence(args)
    input_folder(args.city, "CITY", "city folder")
    output_file(args.out, "--out", suffixes={".geojson", ".json"}, example="fixes.geojson")
    if args.plots is not None:
        output_folder(args.plots, "--plots")
    queries = _csv_queries(args) if args.queries is not None else _flag_queries(args)
    peng = PEnG(args.city, PipelineConfig(retrieval=args.backend, mode=args.mode), store_dir=args.store)
    truth = _synth_truth(args.city)
    features, failures, warned = [], 0, set()
    for query in queries:
        image = query.image
        fix = peng.localise_query(query)
        failures += not fix.success
        for note in set(fix.assumed) - warned:     # each assumption once per run, not once per image
            print(f"peng-geo: warning: assumed {note}", file=sys.stderr)
            warned.add(note)
        t = truth.get(Path(image).resolve())
        features.append(_feature(fix, image, t))
        if args.plots is not None:
            from peng_geo.plots import plot_fix
            plot_fix(peng.store.graph, fix, args.plots / f"{Path(image).stem}.png", truth_xy=t)
        print(_line(fix, image))
    from peng_geo.fileio import atomic_write_json
    atomic_write_json(args.out, {"type": "FeatureCollection", "features": features}, indent=1)
    print(f"wrote {args.out}: {len(features) - failures} fixes, {failures} failed")
    return 0


def _flag_queries(args: argparse.Namespace) -> list:
    """The queries of the positional IMAGEs, with the --heading, --fov and --gnss flags."""
    from peng_geo.errors import QueryError
    from peng_geo.localisation import GnssFix, Query
    from solvers import Camera

    if not args.images:
        raise UsageError("{name}: give query IMAGEs or --queries FILE.csv", flag="IMAGE", argument="images")
    from peng_geo.cliutil import input_file
    for image in args.images:    # every path first: a typo in the last one must not wait for the others' fixes
        input_file(image, "IMAGE", "query image")      # (an unreadable image that exists stays a failed fix)
    headings = args.heading or [None]
    if len(headings) not in (1, len(args.images)):
        raise UsageError(f"{{name}} takes one heading or one per image ({len(args.images)}), got {len(headings)}",
                         flag="--heading", argument="heading")
    if len(headings) == 1:
        headings = headings * len(args.images)
    gnss = None
    if args.gnss is not None:
        try:
            gnss = GnssFix(*args.gnss)
        except QueryError as exc:
            raise UsageError(f"{{name}}: {exc}", flag="--gnss", argument="gnss") from None
    sigma = 5.0 if args.heading_sigma is None else args.heading_sigma
    out = []
    for image, heading in zip(args.images, headings):
        camera = _camera_for(image, args.fov, Camera) if args.fov is not None else None
        try:
            out.append(Query(image=image, camera=camera, heading_deg=heading, heading_sigma_deg=sigma, gnss=gnss,
                             id=str(image)))
        except QueryError as exc:   # cannot happen with validated flags; kept as a failed fix, like a bad image
            raise UsageError(f"{{name}} {image}: {exc}", flag="IMAGE", argument="images") from None
    return out


def _csv_queries(args: argparse.Namespace) -> list:
    """The queries of a query metadata CSV; --fov and --heading-sigma fill what a row leaves empty."""
    from peng_geo.cliutil import input_file
    from peng_geo.query_metadata import DEFAULT_HEADING_SIGMA_DEG, read_queries

    if args.images:
        raise UsageError("{name}: give query IMAGEs or --queries FILE.csv, not both", flag="--queries",
                         argument="queries")
    for dest, flag in (("heading", "--heading"), ("gnss", "--gnss")):
        if getattr(args, dest) is not None:
            raise UsageError(f"{{name}} cannot be combined with --queries: give it per image in the CSV's columns",
                             flag=flag, argument=dest)
    input_file(args.queries, "--queries", "query metadata CSV")
    sigma = DEFAULT_HEADING_SIGMA_DEG if args.heading_sigma is None else args.heading_sigma
    return read_queries(args.queries, default_fov_deg=args.fov, default_heading_sigma_deg=sigma, on_bad_image="keep")


def _camera_for(image: Path, fov: float, Camera):
    """The pinhole camera of ``image`` at ``fov``; None for an unreadable image (its fix then fails with the reason)."""
    from peng_geo.errors import ImageError
    from peng_geo.imagery import load_image
    try:
        h, w = load_image(image).shape[:2]
    except ImageError:
        return None
    return Camera.from_fov(fov, w, h)


def _synth_truth(city: Path) -> dict:
    """Query image path -> true local position, when CITY is a synthetic city (for the plots and error column)."""
    manifest = city / "manifest.json"
    if not manifest.is_file():
        return {}
    try:
        import numpy as np
        doc = json.loads(manifest.read_text(encoding="utf-8"))
        return {(city / q["image"]).resolve(): np.array(q["xyz"]) for q in doc.get("queries", [])}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _feature(fix, image: Path, truth_xyz) -> dict:
    props = {"image": str(image), "success": fix.success, "reason": fix.reason, "confidence": fix.confidence,
             "yaw_deg": None if math.isnan(fix.yaw_deg) else fix.yaw_deg, "edge": fix.edge,
             "pose_method": fix.pose_method or None, "assumed": list(fix.assumed),
             "sigma_m": None if fix.covariance_en is None else fix.horizontal_sigma_m,
             "covariance_en": None if fix.covariance_en is None else [[float(v) for v in r] for r in fix.covariance_en],
             "yaw_sigma_deg": None if math.isnan(fix.yaw_sigma_deg) else fix.yaw_sigma_deg,
             "timings": fix.timings}
    if fix.error_traceback:          # a bug, not a hard query: what is needed to find it
        props["error_traceback"] = fix.error_traceback
    if fix.success and truth_xyz is not None:
        import numpy as np
        props["error_m"] = float(np.linalg.norm(fix.position[:2] - truth_xyz[:2]))
    geometry = {"type": "Point", "coordinates": [fix.lon, fix.lat]} if fix.success else None
    return {"type": "Feature", "geometry": geometry, "properties": props}


def _line(fix, image: Path) -> str:
    if not fix.success:
        return f"{image}: failed: {fix.reason}"
    sigma = "" if fix.covariance_en is None else f" +- {fix.horizontal_sigma_m:.2f} m (1 sigma)"
    return (f"{image}: {fix.lat:.7f}, {fix.lon:.7f}{sigma}, yaw {fix.yaw_deg:.1f} deg, confidence "
            f"{fix.confidence:.2f}, {fix.timings.get('total_s', 0.0):.2f} s")


def _run_sequence(args: argparse.Namespace) -> int:
    """``--sequence DIR``: track the frames of DIR (peng_geo.sequential); one line per frame, a summary line with
    the time to first fix, the GeoJSON track and, with --plots, track.png."""
    from tqdm import tqdm

    from peng_geo.cliutil import input_file
    from peng_geo.errors import QueryError
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.sequential import Tracker, TrackerOptions, read_sequence
    from peng_geo.sequential.geojson import track_geojson

    if args.sequence is None:
        raise UsageError("{name} needs --sequence DIR", flag="--odometry", argument="odometry")
    if args.images or args.queries is not None:
        raise UsageError("{name} takes no IMAGE arguments or --queries: the frames are the images of DIR",
                         flag="--sequence", argument="sequence")
    if args.gnss is not None:
        raise UsageError("{name} cannot be combined with --gnss: give per-frame lat, lon, gnss_sigma_m in the "
                         "--odometry CSV", flag="--sequence", argument="sequence")
    if args.heading is not None and len(args.heading) != 1:
        raise UsageError("{name} with --sequence takes one heading for every frame (per-frame headings go in the "
                         "--odometry CSV)", flag="--heading", argument="heading")
    input_folder(args.city, "CITY", "city folder")
    input_folder(args.sequence, "--sequence", "sequence folder")
    if args.odometry is not None:
        input_file(args.odometry, "--odometry", "odometry CSV")
    out = args.out if args.out != Path("fixes.geojson") else Path("track.geojson")
    output_file(out, "--out", suffixes={".geojson", ".json"}, example="track.geojson")
    if args.plots is not None:
        output_folder(args.plots, "--plots")
    try:
        seq = read_sequence(args.sequence, args.odometry, heading=None if args.heading is None else args.heading[0],
                            heading_sigma_deg=5.0 if args.heading_sigma is None else args.heading_sigma,
                            fov_deg=args.fov)
    except QueryError as exc:
        raise UsageError(f"{{name}}: {exc}", flag="--odometry" if args.odometry is not None else "--sequence",
                         argument="sequence") from None
    peng = PEnG(args.city, PipelineConfig(retrieval=args.backend, mode=args.mode), store_dir=args.store)
    tracker = Tracker(peng, TrackerOptions())
    print(f"{len(seq.frames)} frames of {args.sequence}, ordered by {seq.order}")
    fixes, warned = [], set()
    frames = tqdm(seq.frames, desc="track", unit="frame", file=sys.stderr, disable=not sys.stderr.isatty())
    for k, fix in enumerate(tracker.track(frames)):
        fixes.append(fix)
        for note in set(fix.assumed) - warned:
            print(f"peng-geo: warning: assumed {note}", file=sys.stderr)
            warned.add(note)
        print(_sequence_line(k, seq.frames[k].query.id, fix))
    summary = tracker.summary()
    images = [f.query.id for f in seq.frames]
    from peng_geo.fileio import atomic_write_json
    atomic_write_json(out, track_geojson(fixes, peng.store.graph.frame, images=images, summary=summary), indent=1)
    if args.plots is not None:
        from peng_geo.plots import plot_track
        truth = _synth_truth(args.city)
        t = [truth.get(Path(f.query.image).resolve()) for f in seq.frames]
        truth_xy = None
        if t and all(v is not None for v in t):
            import numpy as np
            truth_xy = np.array(t)
        plot_track(peng.store.graph, fixes, args.plots / "track.png", truth_xy=truth_xy)
    first = "never" if summary["first_fix_frame"] is None else \
        f"frame {summary['first_fix_frame']} after {summary['first_fix_s']:.2f} s"
    median = summary["median_frame_s"] or 0.0
    print(f"wrote {out}: {summary['frames']} frames, {summary['fixes']} fixed ({summary['followed']} by following "
          f"the previous fixed frame's points), {summary['predicted']} predicted, "
          f"{summary['lost']} lost, {summary['relocalisations']} relocalisations; first fix: {first}; "
          f"median {median:.2f} s per frame")
    return 0


def _sequence_line(k: int, name: str, fix) -> str:
    state = fix.tracking or ("fix" if fix.success else "lost")
    if not fix.success:
        return f"{k} {name}: {state}: {fix.reason}"
    why = f" ({fix.reason})" if fix.reason else ""
    return (f"{k} {name}: {state}: {fix.lat:.7f}, {fix.lon:.7f} +- {fix.horizontal_sigma_m:.2f} m (1 sigma){why}")
