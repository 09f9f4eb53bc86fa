"""``peng-geo graph build``, ``peng-geo graph stats`` and ``peng-geo graph plot``."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from peng_geo.cliutil import float_type, input_file, input_folder, int_type, output_file
from peng_geo.errors import UsageError
from peng_geo.fileio import add_allow_outside_paths_flag, atomic_write_json
from peng_geo.graph.io import load_graph, save_graph
from peng_geo.graph.model import outlier_warning

SOURCE_KINDS = ("panos", "osm", "images")
PLOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg")
#: Options that apply to one source kind only (destination name -> kind); giving one with another kind is an error.
_KIND_OPTIONS = {"drop_dangling": "panos", "include_service": "osm", "bbox": "osm", "spacing": "osm",
                 "positions": "images", "order": "images", "strict": "images", "skip_missing_gps": "images",
                 "max_gap_s": "images", "junction_radius": "images", "declination": "images", "colmap": "images",
                 "colmap_origin": "images", "camera_height": "images"}


def register(subparsers: argparse._SubParsersAction) -> None:
    graph = subparsers.add_parser("graph", help="build city graphs and show their statistics")
    sub = graph.add_subparsers(dest="graph_command", required=True, metavar="ACTION")

    build = sub.add_parser("build", help="build a city graph from panoramas, OSM or geotagged images")
    src = build.add_mutually_exclusive_group(required=True)
    src.add_argument("--from", dest="source", nargs=2, metavar=("KIND", "PATH"),
                     help="KIND is panos (a folder with nodes.txt and links.txt), osm (an .osm or .osm.gz file) "
                          "or images (a folder of geotagged images)")
    build.add_argument("--out", required=True, type=Path, help="graph JSON to write")
    build.add_argument("--min-component-size", type=int_type(minimum=1), default=None,
                       help="drop connected components with fewer nodes (default: panos 10, osm 2, images 1)")
    build.add_argument("--spacing", type=float_type(0, exclusive=True), default=None,
                       help="osm: secondary node spacing, metres (default 10)")
    build.add_argument("--drop-dangling", action="store_true",
                       help="panos: drop links naming unknown panos instead of failing")
    build.add_argument("--include-service", action="store_true", help="osm: also keep highway=service roads")
    build.add_argument("--bbox", type=float_type(), nargs=4, metavar=("MIN_LAT", "MIN_LON", "MAX_LAT", "MAX_LON"),
                       help="osm: keep only road segments inside this box")
    build.add_argument("--positions", type=Path, default=None, metavar="FILE",
                       help="images: a CSV or GeoJSON of file name, lat, lon (optional heading, time, sequence, "
                            "pitch, roll, height_m, altitude, fx/fy/cx/cy, fov, focal_35mm, k1, k2) that overrides "
                            "the images' own metadata")
    build.add_argument("--colmap", type=Path, default=None, metavar="MODEL_DIR",
                       help="images: a georegistered COLMAP text model (cameras.txt, images.txt) giving each "
                            "image's position, orientation, height and intrinsics (needs --colmap-origin)")
    build.add_argument("--colmap-origin", type=float_type(), nargs=3, default=None, metavar=("LAT", "LON", "ALT"),
                       help="images: the origin of the --colmap model's east-north-up metre frame (x east, y north, "
                            "z up), as `colmap model_aligner --alignment_type enu` aligns it")
    build.add_argument("--camera-height", type=float_type(0, exclusive=True), default=None, metavar="M",
                       help="images: the cameras' height above the ground, metres; places the ground below images "
                            "with an altitude but no height (default 1.6, reported as assumed)")
    build.add_argument("--order", choices=["time", "name"], default=None,
                       help="images: order by capture time (default) or by file name, for folders without times")
    build.add_argument("--strict", action="store_true",
                       help="images: fail at the first unreadable image or image without usable metadata instead "
                            "of skipping it (skipped images are listed in the report next to --out)")
    build.add_argument("--skip-missing-gps", action="store_true", help=argparse.SUPPRESS)  # the default now
    build.add_argument("--max-gap-s", type=float_type(0, exclusive=True), default=None,
                       help="images: a longer pause between captures starts a new sequence (default 60)")
    build.add_argument("--junction-radius", type=float_type(0, exclusive=True), default=None,
                       help="images: link images of different sequences closer than this, metres (default 12)")
    build.add_argument("--declination", type=float_type(), default=None,
                       help="images: magnetic declination (degrees east) added to magnetic compass headings")
    build.add_argument("--heading-source", choices=("auto", "compass", "travel"), default="auto",
                       help="images: where node yaws come from. Every compass heading is checked against the images "
                            "(relative pose with the next image + GNSS bearing) and the direction of travel; "
                            "stretches more than 90 deg off are flagged in the report. auto (default): the compass "
                            "unless flagged, else the images, else the direction of travel; compass: the compass as "
                            "given; travel: the direction of travel (the camera faces forward)")
    build.add_argument("--no-progress", action="store_true", help="images: no progress bar")
    build.set_defaults(func=_build)
    add_allow_outside_paths_flag(build)   # --positions rows; after set_defaults: it wraps _build

    stats = sub.add_parser("stats", help="print a graph's counts, spacings and area")
    stats.add_argument("graph", type=Path, help="a graph JSON written by `graph build`")
    stats.add_argument("--json", action="store_true", help="print one flat JSON object")
    stats.set_defaults(func=_stats)

    plot = sub.add_parser("plot", help="draw a graph: roads, primary (orange) and secondary (blue) nodes")
    plot.add_argument("graph", type=Path, help="a graph JSON written by `graph build`")
    plot.add_argument("--out", type=Path, required=True, help="image to write (.png, .jpg, .pdf, .svg)")
    plot.add_argument("--bbox", type=float_type(), nargs=4, metavar=("MIN_X", "MIN_Y", "MAX_X", "MAX_Y"),
                      help="zoom to this box of the graph's local frame (metres east, north)")
    plot.set_defaults(func=_plot)


def report_path(out: Path) -> Path:
    """Where ``graph build`` writes its report: ``drive.json`` -> ``drive.report.json``, beside the graph."""
    return out.with_name(f"{out.stem if out.suffix else out.name}.report.json")


def _check_build_args(args: argparse.Namespace) -> tuple[str, Path]:
    """Every check that needs no reading of the input: kind, paths, options of another kind, --bbox order."""
    kind, path = args.source
    if kind not in SOURCE_KINDS:
        raise UsageError(f"{{name}}: unknown source kind {kind!r}; choose one of {', '.join(SOURCE_KINDS)}",
                         flag="--from", argument="kind")
    what = {"panos": "panorama folder", "osm": "OSM file", "images": "image folder"}[kind]
    path = (input_file if kind == "osm" else input_folder)(path, f"--from {kind}", what)
    for dest, only in _KIND_OPTIONS.items():
        if only != kind and getattr(args, dest) not in (None, False):
            raise UsageError(f"{{name}} applies to --from {only} only, not --from {kind}",
                             flag="--" + dest.replace("_", "-"), argument=dest)
    if args.bbox is not None:
        _check_bbox(args.bbox, "--bbox", "MIN_LAT MIN_LON MAX_LAT MAX_LON")
    if args.positions is not None:
        input_file(args.positions, "--positions")
    if (args.colmap is None) != (args.colmap_origin is None):
        given, needed = ("--colmap", "--colmap-origin") if args.colmap is not None else ("--colmap-origin", "--colmap")
        raise UsageError(f"{{name}} needs {needed} too", flag=given, argument=given.strip("-").replace("-", "_"))
    if args.colmap is not None:
        input_folder(args.colmap, "--colmap", "COLMAP model folder")
    output_file(args.out, "--out", example="graph.json")
    output_file(report_path(args.out), "--out (its report)", example="graph.report.json")
    return kind, path


def _check_bbox(bbox: list[float], flag: str, names: str) -> None:
    if not (bbox[0] < bbox[2] and bbox[1] < bbox[3]):
        raise UsageError(f"{{name}} {' '.join(f'{v:g}' for v in bbox)}: expected {names} with each minimum below "
                         "its maximum", flag=flag, argument="bbox")


def _build(args: argparse.Namespace) -> int:
    kind, path = _check_build_args(args)
    start = time.perf_counter()
    graph = {"panos": _build_panos, "osm": _build_osm, "images": _build_images}[kind](path, args)
    skipped = graph.metadata.pop("skipped_images", None)
    report = {"schema": "peng-geo/graph-build-report", "version": 1, "graph": str(args.out), "source": kind,
              "input": str(path), "build": graph.metadata.get("build", {})}
    if skipped is not None:
        report["skipped_images"] = skipped
    if graph.metadata.get("assumed"):
        report["assumed"] = graph.metadata["assumed"]
    report["outlier_nodes"] = graph.outlier_nodes()
    _publish(graph, args.out, report)
    s = graph.stats()
    print(f"built {args.out}: {s['n_primary']} primary, {s['n_secondary']} secondary nodes, {s['n_edges']} edges "
          f"in {time.perf_counter() - start:.2f} s (report: {report_path(args.out)})")
    build_report = graph.metadata.get("build", {})
    if build_report:
        print("cleaning: " + ", ".join(f"{k}={v}" for k, v in build_report.items()))
    if skipped:
        _warn_skipped(skipped, graph.metadata["build"].get("images_found", len(skipped)), report_path(args.out))
    for field, sentence in graph.metadata.get("assumed", {}).items():
        print(f"peng-geo: warning: {field}: {sentence}", file=sys.stderr)
    _warn_headings(build_report.get("heading_check"), report_path(args.out))
    outliers = outlier_warning(report["outlier_nodes"])
    if outliers:
        print(f"peng-geo: warning: {outliers} (listed in {report_path(args.out)})", file=sys.stderr)
    return 0


def _warn_headings(check: dict | None, report: Path) -> None:
    from peng_geo.graph.headings import warning_text

    text = warning_text(check, report)
    if text:
        print(f"peng-geo: warning: {text}", file=sys.stderr)


def _publish(graph, out: Path, report: dict) -> None:
    """Write the graph, then its report; a failure of the second removes the first (no half build is left)."""
    save_graph(graph, out)
    try:
        atomic_write_json(report_path(out), report, indent=1)
    except BaseException:
        out.unlink(missing_ok=True)
        raise


def _warn_skipped(skipped: list[dict], found: int, report: Path) -> None:
    names = ", ".join(s["path"] for s in skipped[:5]) + (f" and {len(skipped) - 5} more" if len(skipped) > 5 else "")
    reasons: dict[str, int] = {}
    for s in skipped:
        reasons[s["reason"]] = reasons.get(s["reason"], 0) + 1
    why = ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in sorted(reasons.items()))
    print(f"peng-geo: warning: skipped {len(skipped)} of {found} images ({why}): {names}; each is listed with its "
          f"reason in {report} (--strict fails instead)", file=sys.stderr)


def _min_size(args: argparse.Namespace, default: int) -> int:
    return default if args.min_component_size is None else args.min_component_size


def _or(value, default):
    return default if value is None else value


def _build_panos(path: Path, args: argparse.Namespace):
    from peng_geo.graph.panos import build_from_panos
    return build_from_panos(path, min_component_size=_min_size(args, 10),
                            on_dangling="drop" if args.drop_dangling else "error")


def _build_osm(path: Path, args: argparse.Namespace):
    from peng_geo.graph.osm import DRIVABLE, build_from_osm
    types = DRIVABLE | {"service"} if args.include_service else DRIVABLE
    return build_from_osm(path, secondary_spacing_m=_or(args.spacing, 10.0), highway_types=types,
                          min_component_size=_min_size(args, 2), bbox=tuple(args.bbox) if args.bbox else None)


def _build_images(path: Path, args: argparse.Namespace):
    from peng_geo.graph.images import build_from_images
    return build_from_images(path, min_component_size=_min_size(args, 1), max_gap_s=_or(args.max_gap_s, 60.0),
                             junction_radius_m=_or(args.junction_radius, 12.0),
                             magnetic_declination_deg=_or(args.declination, 0.0), order=_or(args.order, "time"),
                             positions=args.positions, on_bad_image="error" if args.strict else "skip",
                             colmap=args.colmap,
                             colmap_origin=tuple(args.colmap_origin) if args.colmap_origin else None,
                             camera_height_m=args.camera_height, heading_source=args.heading_source,
                             progress=not args.no_progress)


def _stats(args: argparse.Namespace) -> int:
    # stats and plot read the geometry only, never an image: the graph's image paths are not checked
    stats = load_graph(input_file(args.graph, "GRAPH", "graph file"), check_paths=False).stats()
    if args.json:
        print(json.dumps(stats))
        return 0
    width = max(len(k) for k in stats)
    for key, value in stats.items():
        shown = "-" if value is None else (f"{value:.2f}" if isinstance(value, float) else str(value))
        print(f"{key:<{width}}  {shown}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from peng_geo.plots import plot_graph

    output_file(args.out, "--out", suffixes=PLOT_SUFFIXES, example="graph.png")
    if args.bbox is not None:
        _check_bbox(args.bbox, "--bbox", "MIN_X MIN_Y MAX_X MAX_Y")
    graph = load_graph(input_file(args.graph, "GRAPH", "graph file"), check_paths=False)
    out = plot_graph(graph, args.out, bbox=tuple(args.bbox) if args.bbox else None)
    print(f"wrote {out}")
    return 0
