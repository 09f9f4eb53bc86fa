"""``peng-geo precompute CITY``: build the reference store (views, features, pose priors, visual-word index)."""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from peng_geo.cliutil import EXIT_PARTIAL, float_type, input_folder, int_type, output_folder
from peng_geo.fileio import add_allow_outside_paths_flag

#: Kept in step with peng_geo.references.precompute.MAX_CROP_SIDE (not imported: that module pulls in the matchers,
#: and building the parser must stay cheap); test_bad_inputs_cli checks that the two agree.
MAX_CROP_SIDE = 4096


def _side_type(text: str) -> int:
    """``--size`` W and H: integers from 32 to :data:`MAX_CROP_SIDE` (a bigger crop exhausts the workers' memory)."""
    value = int_type(minimum=32)(text)
    if value > MAX_CROP_SIDE:
        raise argparse.ArgumentTypeError(f"must be an integer from 32 to {MAX_CROP_SIDE}, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("precompute", help="precompute the reference store of a city (stage 2's priors)",
                              description="Crop every node's panorama at its canonical headings, extract local "
                              "features, estimate each edge's pose priors (relative poses, adjusted reference poses, "
                              "metric 3D points, median rotation) and train the visual-word index. Resumable: rerun "
                              "the same command after an interruption.")
    p.add_argument("city", type=Path, help="city folder holding graph.json and the images it references")
    p.add_argument("--store", type=Path, default=None, help="store folder (default CITY/refstore)")
    p.add_argument("--workers", type=int_type(minimum=1), default=os.cpu_count() or 1,
                   help="local processes (default: all cores)")
    p.add_argument("--scheduler", default=None,
                   help="run the tasks on dask.distributed: 'local' (a LocalCluster of --workers processes) or a "
                        "scheduler address such as tcp://10.0.0.5:8786 (the store must be on a shared file system); "
                        "checked before any work, each connection step gives up after 5 s "
                        "($PENG_GEO_SCHEDULER_TIMEOUT)")
    p.add_argument("--matcher", default="rootsift", help="feature matcher of the registry (default rootsift)")
    p.add_argument("--max-keypoints", type=int_type(minimum=16), default=4000, help="features per view")
    p.add_argument("--fov", type=float_type(10.0), default=90.0, help="horizontal FOV of the crops, degrees")
    p.add_argument("--size", type=_side_type, nargs=2, default=[640, 480], metavar=("W", "H"),
                   help=f"crop size in pixels (32 to {MAX_CROP_SIDE} each)")
    p.add_argument("--photo-fov", type=float_type(10.0), default=None,
                   help="horizontal FOV (deg) assumed for perspective reference photos whose metadata gives no "
                        "intrinsics (default 90; every such assumption is printed as a warning and recorded in "
                        "report.json)")
    p.add_argument("--camera-height", type=float_type(), default=None,
                   help="camera height above the ground (m) assumed for references whose metadata gives none "
                        "(default: the graph metadata's camera_height_m, else 2.5)")
    p.add_argument("--gnss-sigma", type=float_type(0.0), default=None,
                   help="accuracy (1 sigma, m) of the graph's positions for the pose-prior adjustment (default: the "
                        "graph metadata's gnss_sigma_m, else 1.5); 0 means exact: no adjustment")
    p.add_argument("--yaw-sigma", type=float_type(0.0), default=None,
                   help="accuracy (1 sigma, deg) of the graph's yaws (default: metadata yaw_sigma_deg, else 2)")
    p.add_argument("--no-image-chain", action="store_true",
                   help="photo references with metres-off GNSS: start their bundle adjustment from the metadata "
                        "poses instead of poses chained from the images' relative poses (the behaviour before; for "
                        "comparison)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    add_allow_outside_paths_flag(p)   # after set_defaults: it wraps _run


def _run(args: argparse.Namespace) -> int:
    from peng_geo.scheduler import check_scheduler

    input_folder(args.city, "CITY", "city folder")
    if args.store is not None:
        output_folder(args.store, "--store")
    # Before the pipeline's (slow) imports, so that a bad --scheduler answers in seconds; precompute() checks again.
    check_scheduler(args.scheduler)
    from peng_geo.references.precompute import precompute
    from peng_geo.references.store import PriorOptions, StoreConfig
    from peng_geo.references.views import ViewOptions

    priors = {k: v for k, v in (("gnss_sigma_m", args.gnss_sigma), ("yaw_sigma_deg", args.yaw_sigma)) if v is not None}
    if args.no_image_chain:
        priors["image_chain"] = False
    view_opts = {k: v for k, v in (("photo_fov_deg", args.photo_fov), ("camera_height_m", args.camera_height))
                 if v is not None}
    config = StoreConfig(views=ViewOptions(fov_deg=args.fov, size=tuple(args.size), **view_opts), matcher=args.matcher,
                         matcher_config={"max_keypoints": args.max_keypoints}, priors=PriorOptions(**priors))
    report = precompute(args.city, args.store, config, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.quiet)
    t = report["timings"]
    failures = {k: len(v) for k, v in report["failures"].items() if v}
    print(f"reference store ready: {report['views']} views of {report['nodes']} nodes, {report['edges']} edge "
          f"priors; computed now {report['computed']['nodes']} nodes and {report['computed']['edges']} edges in "
          f"{t['total_s']:.1f} s (views {t['views_s']:.1f} s, edges {t['edge_priors_s']:.1f} s, index "
          f"{t['index_s']:.1f} s)" + (f"; failed: {json.dumps(failures)} (see report.json; rerun to retry)"
                                      if failures else ""))
    print_store_warnings(report)
    if failures:
        return EXIT_PARTIAL      # the store holds everything that succeeded; scripts must still see the failures
    return 0


def print_store_warnings(report: dict) -> None:
    """Each assumption the store rests on, once per city, the edges stage 2 cannot use and the nodes at a probable
    wrong position (on stderr)."""
    import sys

    from peng_geo.graph.model import outlier_warning
    outliers = outlier_warning(report.get("outlier_nodes", []))
    if outliers:
        print(f"peng-geo: warning: {outliers}", file=sys.stderr)
    for kind, entry in sorted(report.get("assumptions", {}).items()):
        print(f"peng-geo: warning: {entry['views']} reference view(s) (e.g. nodes {', '.join(entry['nodes'])}): "
              f"{entry['what']}", file=sys.stderr)
    unusable = report.get("unusable_edges", [])
    if unusable:
        shown = "; ".join(f"edge {u['edge']}" + (f" ({u['direction']})" if u.get("direction") else "") +
                          f": {u['reason']}" for u in unusable[:8])
        more = f"; and {len(unusable) - 8} more (see report.json)" if len(unusable) > 8 else ""
        print(f"peng-geo: warning: {len(unusable)} edge direction(s) have no usable reference structure, queries "
              f"there will fail: {shown}{more}", file=sys.stderr)
