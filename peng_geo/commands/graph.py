"""``peng-geo graph build`` and ``peng-geo graph stats``."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from peng_geo.graph.io import load_graph, save_graph


def register(subparsers: argparse._SubParsersAction) -> None:
    graph = subparsers.add_parser("graph", help="build city graphs and show their statistics")
    sub = graph.add_subparsers(dest="graph_command", required=True, metavar="ACTION")

    build = sub.add_parser("build", help="build a city graph from panoramas, OSM or geotagged images")
    src = build.add_mutually_exclusive_group(required=True)
    src.add_argument("--from", dest="source", nargs=2, metavar=("KIND", "PATH"),
                     help="KIND is panos (a folder with nodes.txt and links.txt), osm (an .osm or .osm.gz file) "
                          "or images (a folder of geotagged images)")
    build.add_argument("--out", required=True, type=Path, help="graph JSON to write")
    build.add_argument("--min-component-size", type=int, default=None,
                       help="drop connected components with fewer nodes (default: panos 10, osm 2, images 1)")
    build.add_argument("--spacing", type=float, default=10.0, help="osm: secondary node spacing, metres")
    build.add_argument("--drop-dangling", action="store_true",
                       help="panos: drop links naming unknown panos instead of failing")
    build.add_argument("--include-service", action="store_true", help="osm: also keep highway=service roads")
    build.add_argument("--bbox", type=float, nargs=4, metavar=("MIN_LAT", "MIN_LON", "MAX_LAT", "MAX_LON"),
                       help="osm: keep only road segments inside this box")
    build.add_argument("--skip-missing-gps", action="store_true",
                       help="images: skip (and count) images without EXIF GPS instead of failing")
    build.add_argument("--max-gap-s", type=float, default=60.0,
                       help="images: a longer pause between captures starts a new sequence")
    build.add_argument("--junction-radius", type=float, default=12.0,
                       help="images: link images of different sequences closer than this (metres)")
    build.add_argument("--declination", type=float, default=0.0,
                       help="images: magnetic declination (degrees east) added to magnetic compass headings")
    build.set_defaults(func=_build)

    stats = sub.add_parser("stats", help="print a graph's counts, spacings and area")
    stats.add_argument("graph", type=Path)
    stats.add_argument("--json", action="store_true", help="print one flat JSON object")
    stats.set_defaults(func=_stats)

    plot = sub.add_parser("plot", help="draw a graph: roads, primary (orange) and secondary (blue) nodes")
    plot.add_argument("graph", type=Path)
    plot.add_argument("--out", type=Path, required=True, help="image to write (.png, .jpg, .pdf, .svg)")
    plot.add_argument("--bbox", type=float, nargs=4, metavar=("MIN_X", "MIN_Y", "MAX_X", "MAX_Y"),
                      help="zoom to this box of the graph's local frame (metres east, north)")
    plot.set_defaults(func=_plot)


def _build(args: argparse.Namespace) -> int:
    kind, path = args.source
    builders = {"panos": _build_panos, "osm": _build_osm, "images": _build_images}
    if kind not in builders:
        raise SystemExit(f"peng-geo graph build: unknown source kind {kind!r}; choose one of {sorted(builders)}")
    start = time.perf_counter()
    graph = builders[kind](Path(path), args)
    save_graph(graph, args.out)
    s = graph.stats()
    print(f"built {args.out}: {s['n_primary']} primary, {s['n_secondary']} secondary nodes, {s['n_edges']} edges "
          f"in {time.perf_counter() - start:.2f} s")
    build_report = graph.metadata.get("build", {})
    if build_report:
        print("cleaning: " + ", ".join(f"{k}={v}" for k, v in build_report.items()))
    return 0


def _min_size(args: argparse.Namespace, default: int) -> int:
    return default if args.min_component_size is None else args.min_component_size


def _build_panos(path: Path, args: argparse.Namespace):
    from peng_geo.graph.panos import build_from_panos
    return build_from_panos(path, min_component_size=_min_size(args, 10),
                            on_dangling="drop" if args.drop_dangling else "error")


def _build_osm(path: Path, args: argparse.Namespace):
    from peng_geo.graph.osm import DRIVABLE, build_from_osm
    types = DRIVABLE | {"service"} if args.include_service else DRIVABLE
    return build_from_osm(path, secondary_spacing_m=args.spacing, highway_types=types,
                          min_component_size=_min_size(args, 2), bbox=tuple(args.bbox) if args.bbox else None)


def _build_images(path: Path, args: argparse.Namespace):
    from peng_geo.graph.images import build_from_images
    return build_from_images(path, min_component_size=_min_size(args, 1), max_gap_s=args.max_gap_s,
                             junction_radius_m=args.junction_radius, magnetic_declination_deg=args.declination,
                             on_missing_gps="skip" if args.skip_missing_gps else "error")


def _stats(args: argparse.Namespace) -> int:
    stats = load_graph(args.graph).stats()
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

    out = plot_graph(load_graph(args.graph), args.out, bbox=tuple(args.bbox) if args.bbox else None)
    print(f"wrote {out}")
    return 0
