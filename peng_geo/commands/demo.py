"""``peng-geo demo``: the main job -- a synthetic city in, fixes and their errors out."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from peng_geo.cliutil import float_type, input_file, int_type, output_folder


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="the main job: generate the demo city, precompute, localise every query "
                              "with each back end, print the table", description="Generate (or reuse) the demo city, "
                              "precompute its reference store, localise every query with the oracle, sameview and "
                              "gnss back ends and the hloc-style mode, print the table and write DIR/metrics.json, "
                              "DIR/cdf.png and per-run records (a rerun resumes).")
    p.add_argument("--out", type=Path, default=Path("runs/peng-demo"), help="output folder (default runs/peng-demo)")
    p.add_argument("--difficulty", choices=["easy", "realistic", "hard", "phone"], default="realistic",
                   help="the city's difficulty (phone implies --reference-photos)")
    p.add_argument("--queries", type=int_type(minimum=1), default=None,
                   help="localise only the first N queries (default: all 200)")
    p.add_argument("--seed", type=int_type(minimum=0), default=0, help="city and simulated-sensor seed")
    p.add_argument("--gnss-sigma", type=float_type(0.0, exclusive=True), default=30.0,
                   help="sigma (m) of the degraded GNSS fix given to the gnss back end")
    p.add_argument("--heading-sigma", type=float_type(0.0), default=5.0, help="compass sigma (deg)")
    p.add_argument("--workers", type=int_type(minimum=1), default=os.cpu_count() or 1, help="processes")
    p.add_argument("--crossview-weights", type=Path, default=None,
                   help="a crossview checkpoint (peng-geo train-crossview): adds the learned stage 1 as a row")
    p.add_argument("--no-refine", action="store_true",
                   help="skip the refined rows (peng-geo refine, a second precompute and a second localisation)")
    p.add_argument("--reference-photos", action="store_true",
                   help="references are perspective photos (varied heading, pitch, roll, FOV, principal point; one "
                   "every 5 m) instead of panoramas; the city goes to DIR/city-<difficulty>-photos")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from peng_geo.demo import run_demo

    output_folder(args.out, "--out")
    if args.crossview_weights is not None:
        input_file(args.crossview_weights, "--crossview-weights", "checkpoint file")
    run_demo(args.out, difficulty=args.difficulty, n_queries=args.queries, seed=args.seed, workers=args.workers,
             gnss_sigma_m=args.gnss_sigma, heading_sigma_deg=args.heading_sigma, refine=not args.no_refine,
             crossview_weights=args.crossview_weights, reference_photos=args.reference_photos,
             progress=not args.quiet)
    return 0
