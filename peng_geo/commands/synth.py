"""``peng-geo synth``: generate a synthetic city (panoramas, satellite tiles, queries, exact ground truth)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from peng_geo.cliutil import float_type, input_folder, int_type, output_folder


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("synth", help="generate a synthetic city with exact ground truth",
                              description="Render a synthetic city: equirectangular panoramas and satellite tiles at "
                              "every node, perspective queries between nodes (with --drives also query sequences "
                              "along routes), a graph JSON and a ground-truth manifest (with --reference-photos the "
                              "nodes' street images are perspective photos instead of panoramas). Rerunning the same "
                              "command resumes an interrupted run.")
    p.add_argument("--preset", choices=["tiny", "demo", "manhattan"], default="tiny",
                   help="tiny: 69 nodes (tests); demo: 473 nodes, 200 queries; manhattan: a box of the real "
                        "Touchdown graph (needs --data-root)")
    p.add_argument("--seed", type=int_type(minimum=0), default=0, help="the same seed gives byte-identical images")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--difficulty", choices=["easy", "realistic", "hard", "phone"], default="realistic",
                   help="query appearance change and reference metadata error (see the README's Difficulty table); "
                   "phone: phone-quality reference metadata (5 m GNSS correlated along each capture pass, 10 %% of "
                   "headings flipped by 180 deg), implies --reference-photos")
    p.add_argument("--fov", type=float, choices=[70.0, 90.0, 120.0], default=90.0,
                   help="horizontal field of view of the queries, degrees")
    p.add_argument("--queries", type=int_type(minimum=0), default=None,
                   help="number of queries (default: the preset's)")
    p.add_argument("--reference-photos", action="store_true",
                   help="every reference node's street image is one perspective photo (random but seeded heading "
                        "along or across the road, pitch, roll, FOV 60-100 deg, off-centre principal point, the "
                        "preset's photo size, 640x480 by default) cropped from its panorama; graph.json's cameras "
                        "column holds its intrinsics and (noisy) pitch/roll, manifest.json its true pose")
    p.add_argument("--drives", type=int_type(minimum=0), default=0,
                   help="also render this many drives: query sequences along routes through the graph (turns, "
                        "lane changes, a stop; a frame every 1-5 m at 2 Hz) with per-frame truth, noisy wheel "
                        "odometry and compass, and about 6 %% deliberately bad frames (blur, a truck, a corrupt file), "
                        "under drives/ (default 0)")
    p.add_argument("--drive-length-m", type=float_type(minimum=20.0, maximum=20000.0), default=250.0,
                   help="length of each drive in metres (default 250)")
    p.add_argument("--workers", type=int_type(minimum=1), default=os.cpu_count() or 1,
                   help="processes (default: all cores)")
    p.add_argument("--data-root", type=Path, default=None,
                   help="folder holding manhattan-touchdown/ (default $PENG_GEO_DATA or ../shared/data)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from peng_geo.synth.dataset import generate_city
    output_folder(args.out, "--out")
    if args.data_root is not None:
        input_folder(args.data_root, "--data-root", "data folder")
    s = generate_city(args.out, preset=args.preset, seed=args.seed, difficulty_name=args.difficulty,
                      fov_deg=args.fov, workers=args.workers, data_root=args.data_root,
                      progress=not args.quiet, n_queries=args.queries, reference_photos=args.reference_photos,
                      n_drives=args.drives, drive_length_m=args.drive_length_m)
    means = ", ".join(f"{k} {v:.2f} s" for k, v in s["mean_s"].items())
    print(f"wrote {s['out']}: {s['images']} images ({s['skipped']} already there) in {s['total_s']:.1f} s"
          + (f"; city build {s['build_s']:.1f} s; per image {means}" if "build_s" in s else ""))
    return 0
