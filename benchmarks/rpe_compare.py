"""Matchers x solvers head to head for relative pose estimation, against a plain ``baseline`` row in the same run.

    python -m benchmarks.rpe_compare [--quick] [--out DIR] [--dataset NAME --data-root PATH] [--matchers ...]

With no data set named it runs on what is present: the synthetic city (``runs/demo``, exact and stored reference
metadata; when absent a ``tiny`` city is generated under the cache folder) always, KITTI and Strecha when the data
root (``$PENG_GEO_DATA``, default ``../shared/data``) has them. ``--dataset kitti --data-root PATH`` runs any folder
in one of these formats (PATH is the folder itself or a root holding ``kitti-seq1`` / ``strecha-fountain-p11``).

Prints one Markdown table per data set; with ``--out DIR`` writes ``results.json``, ``results.csv`` and
``cdf_<dataset>.png`` there; features and matches are cached under ``DIR/cache`` (``runs/rpe/cache`` without
``--out``), so a rerun only solves. Thresholds are chosen per row on the validation split (every 4th item) and the
test split is reported. See README, "Relative pose benchmark".
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from benchmarks.rpe.datasets import (REPO_ROOT, Dataset, DatasetUnavailable, default_data_root, load_kitti,
                                     load_strecha, load_synthetic, metadata_offset)
from benchmarks.rpe.methods import PATHS, matcher_availability, solver_availability
from benchmarks.rpe.report import highlights, markdown_table, write_outputs
from benchmarks.rpe.runner import run_dataset
from solvers import ABSOLUTE_METHODS, RELATIVE_METHODS

QUICK = {"synthetic": 8, "kitti": 8, "strecha": 4, "matchers": ("sift",),
         "absolute": ("pycolmap", "poselib"), "relative": ("poselib",)}
DEFAULT_SYNTH_QUERIES = 60
DEFAULT_SYNTH_ROOT = REPO_ROOT / "runs" / "demo"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The arguments, checked before any work: the peng-geo CLI's failure contract (one line on stderr, exit 2)."""
    from peng_geo.cli import CliParser
    from peng_geo.cliutil import int_type

    ap = CliParser(prog="python -m benchmarks.rpe_compare", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a subset in about a minute (few items, 2 matchers)")
    ap.add_argument("--out", type=Path, help="write results.json, results.csv, cdf_*.png (and the cache) here")
    ap.add_argument("--dataset", action="append", choices=["synthetic", "kitti", "strecha"],
                    help="run only these (repeatable); default: every one present")
    ap.add_argument("--data-root", type=Path, help="data root, or the folder of the single --dataset")
    ap.add_argument("--synth-root", type=Path, default=None,
                    help=f"a generated city (default {DEFAULT_SYNTH_ROOT.relative_to(REPO_ROOT)}, or a tiny city "
                         "generated under the cache when that is absent)")
    ap.add_argument("--synth-queries", type=int_type(minimum=1), default=DEFAULT_SYNTH_QUERIES,
                    help="first N synthetic queries")
    ap.add_argument("--limit", type=int_type(minimum=1), help="at most N items per real data set")
    ap.add_argument("--matchers", nargs="+", help="matcher names (default: every available one)")
    ap.add_argument("--paths", nargs="+", default=list(PATHS), choices=list(PATHS))
    ap.add_argument("--solvers", nargs="+", help="only these absolute / relative solvers (default: every one)")
    return ap.parse_args(argv)


def check_args(args: argparse.Namespace) -> None:
    """Every argument that names a place or a method, checked before any work (UsageError naming the flag): the
    output folder is writable, given folders exist, and every matcher / solver named is known and usable here."""
    from peng_geo.cliutil import input_folder, output_folder
    from peng_geo.errors import UsageError

    if args.out is not None:
        output_folder(args.out, "--out")
    if args.data_root is not None:
        input_folder(args.data_root, "--data-root", "data folder")
    if args.synth_root is not None:
        input_folder(args.synth_root, "--synth-root", "synthetic city folder")
        if not (args.synth_root / "manifest.json").is_file():
            raise UsageError(f"{{name}} {args.synth_root} holds no manifest.json: not a generated city (make one with "
                             "`peng-geo synth --preset tiny --out DIR`)", flag="--synth-root")
    specs, missing = matcher_availability()
    known = {s.label for s in specs}
    for name in args.matchers or ():
        if name in missing:
            raise UsageError(f"{{name}} {name!r} is unavailable here: {missing[name]}", flag="--matchers")
        if name not in known:
            raise UsageError(f"{{name}} {name!r} is not a matcher; known: {', '.join(sorted(known | set(missing)))}",
                             flag="--matchers")
    usable, missing_solvers = solver_availability()
    every = set(ABSOLUTE_METHODS) | set(RELATIVE_METHODS)
    for name in args.solvers or ():
        if name not in every:
            raise UsageError(f"{{name}} {name!r} is not a solver; known: {', '.join(sorted(every))}",
                             flag="--solvers")
        if not any(name in names for names in usable.values()):
            reasons = [r for k, r in missing_solvers.items() if k.endswith(f":{name}")]
            raise UsageError(f"{{name}} {name!r} is unavailable here: {'; '.join(reasons)}", flag="--solvers")


def _synth_root(args: argparse.Namespace, cache: Path) -> Path:
    """The city to use; generates a tiny one under the cache when the default demo is absent."""
    if args.synth_root is not None:
        return args.synth_root
    root = args.data_root if args.dataset == ["synthetic"] and args.data_root else DEFAULT_SYNTH_ROOT
    if (root / "manifest.json").is_file() or root != DEFAULT_SYNTH_ROOT:
        return root
    from peng_geo.synth import generate_city
    tiny = cache / "synth-tiny"
    print(f"{root} is absent (make it with `peng-geo synth --preset demo --seed 0 --out runs/demo`); "
          f"generating the tiny city under {tiny}", file=sys.stderr)
    generate_city(tiny, preset="tiny", seed=0, difficulty_name="realistic", workers=1, progress=False)
    return tiny


def load_datasets(args: argparse.Namespace, cache: Path) -> tuple[list[Dataset], dict[str, str]]:
    """The data sets to run and {name: why absent} for the ones that are not."""
    wanted = args.dataset or ["synthetic", "kitti", "strecha"]
    real_root = args.data_root if args.data_root else default_data_root()
    n_synth = QUICK["synthetic"] if args.quick else args.synth_queries
    limit = QUICK["kitti"] if args.quick and args.limit is None else args.limit
    out, missing = [], {}
    for name in wanted:
        try:
            if name == "synthetic":
                root = _synth_root(args, cache)
                out += [load_synthetic(root, "exact", n_synth), load_synthetic(root, "stored", n_synth)]
            elif name == "kitti":
                out.append(load_kitti(real_root, limit=limit))
            else:
                lim = QUICK["strecha"] if args.quick and args.limit is None else args.limit
                out += [load_strecha(real_root, "triplets", lim), load_strecha(real_root, "pairs", lim)]
        except DatasetUnavailable as exc:
            missing[name] = str(exc)
    return out, missing


def select_methods(args: argparse.Namespace) -> tuple[list, dict[str, list[str]], dict]:
    """Matcher specs, solver lists, and the unavailable listing {"matchers": {...}, "solvers": {...}}."""
    specs, missing_m = matcher_availability()
    solvers, missing_s = solver_availability()
    names = QUICK["matchers"] if args.quick and not args.matchers else args.matchers
    if names:
        unknown = set(names) - {s.label for s in specs}
        for n in unknown:
            missing_m.setdefault(n, "unknown matcher name")
        specs = [s for s in specs if s.label in names]
    if args.quick:
        solvers = {"absolute": [s for s in solvers["absolute"] if s in QUICK["absolute"]],
                   "relative": [s for s in solvers["relative"] if s in QUICK["relative"]]}
    if args.solvers:
        solvers = {kind: [s for s in names if s in args.solvers] for kind, names in solvers.items()}
    return specs, solvers, {"matchers": missing_m, "solvers": missing_s}


def main(argv: list[str] | None = None) -> int:
    """Parse, check, run: under the peng-geo CLI's failure contract (``peng_geo.cli.run``)."""
    from peng_geo.cli import run
    args = parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else list(argv)   # recorded in results.json
    return run(_run, args, debug=bool(getattr(args, "debug", False)))


def _run(args: argparse.Namespace) -> int:
    check_args(args)
    start = time.perf_counter()
    cache = (args.out / "cache") if args.out else REPO_ROOT / "runs" / "rpe" / "cache"
    specs, solvers, unavailable = select_methods(args)
    datasets, missing_d = load_datasets(args, cache)
    unavailable["datasets"] = missing_d
    results = []
    for ds in datasets:
        print(f"{ds.name}: {ds.description}; {len(ds.split('val'))} validation / {len(ds.split('test'))} test items",
              file=sys.stderr)
        results += run_dataset(ds, specs, solvers, tuple(args.paths), cache,
                               log=lambda s: print(s, file=sys.stderr))
    rows = [r.row for r in results]
    offsets = {ds.name: metadata_offset(ds) for ds in datasets}
    for ds in datasets:
        print(f"\n### {ds.name}: {ds.description}\n\n{markdown_table(rows, ds.name)}")
        offset = offsets[ds.name]
        if offset:
            print(f"\nThe references' own metadata is off by {100 * offset['median_m']:.0f} cm median, "
                  f"{100 * offset['p90_m']:.0f} cm p90 over the test items (norm of the mean of each item's "
                  "reference offsets): a method that trusts it lands near there.")
        h = highlights(rows, ds.name)
        if h:
            print("\n" + json.dumps(h))
    print("\nUnavailable:", json.dumps(unavailable, indent=1))
    runtime = time.perf_counter() - start
    print(f"\nRun time: {runtime:.0f} s")
    if args.out:
        meta = {"argv": args.argv, "runtime_s": runtime, "python": platform.python_version(),
                "datasets": {d.name: {"description": d.description, "val": len(d.split("val")),
                                      "test": len(d.split("test")), "reference_metadata_offset": offsets[d.name],
                                      **d.notes} for d in datasets}}
        write_outputs(args.out, results, unavailable, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
