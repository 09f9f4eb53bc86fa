"""Per-query latency of PEnG, split by stage, with precomputed references; accuracy beside it; and the FOV sweep.

    python -m benchmarks.city                                   # runs/demo (and runs/manhattan when present)
    python -m benchmarks.city --cities runs/demo runs/manhattan --queries 60
    python -m benchmarks.city --fov-cities runs/demo-fov70 runs/demo-fov120 --fov-store runs/demo/refstore

Each city must be a synthetic city with its reference store (``peng-geo synth ...`` then ``peng-geo precompute``);
the FOV cities are made from the demo's seed with ``peng-geo synth --preset demo --fov 70 --out runs/demo-fov70``
(their graph.json is the demo's, so they share its store). Queries are localised one at a time in this process
(the first one, which loads the store, is not timed), with the ``sameview`` back end, the simulated compass
(sigma 5 deg) and the default pipeline settings. Prints Markdown tables.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from peng_geo.evaluate import markdown_table, record, reference_position_errors, summarise, synth_queries
from peng_geo.localise.config import PipelineConfig
from peng_geo.pipeline import PEnG
from peng_geo.synth import load_synth_city


def measure(city_dir: Path, n: int, store: Path | None = None, backend: str = "sameview") -> dict:
    city = load_synth_city(city_dir)
    queries = synth_queries(city, limit=n + 1)
    peng = PEnG(city_dir, PipelineConfig(retrieval=backend), store_dir=store)
    peng.localise_query(queries[0])                     # warm-up: opens the store, the index, the caches
    recs = []
    for q in queries[1:]:
        recs.append(record(peng.localise_query(q), q))
    s = summarise(recs)
    total = [r["timings"].get("total_s", np.nan) for r in recs]
    return {"city": str(city_dir), "fov_deg": float(city.config.get("fov_deg", 90)),
            "views": len(peng.store.index.names), "nodes": peng.store.graph.num_nodes,
            "ref_err_m": float(np.median(reference_position_errors(city))), "p90_query_s": float(np.percentile(total, 90)),
            **s}


COLUMNS = [("city", "city", ""), ("FOV", "fov_deg", "{:g}"), ("nodes", "nodes", ""), ("views", "views", ""),
           ("n", "n_queries", ""), ("extract s", "median_extract_s", "{:.3f}"),
           ("stage 1 s", "median_stage1_s", "{:.3f}"), ("stage 2 s", "median_stage2_s", "{:.3f}"),
           ("total s", "median_query_s", "{:.3f}"), ("p90 total s", "p90_query_s", "{:.3f}"),
           ("median m", "median_m", "{:.2f}"), ("ref. err m", "ref_err_m", "{:.2f}"), ("Top-5m %", "top5m", "{:.1f}"),
           ("fails", "failures", "")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cities", type=Path, nargs="+", default=None)
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--fov-cities", type=Path, nargs="*", default=[])
    ap.add_argument("--fov-store", type=Path, default=Path("runs/demo/refstore"))
    args = ap.parse_args(argv)
    cities = args.cities or [p for p in (Path("runs/demo"), Path("runs/manhattan")) if (p / "refstore").is_dir()]
    if not cities:
        print("no precomputed city: run `peng-geo synth --preset demo --out runs/demo && peng-geo precompute "
              "runs/demo` first")
        return 1
    print(f"# benchmarks.city on {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M')}\n")
    rows = [measure(c, args.queries) for c in cities]
    print(markdown_table(rows, COLUMNS))
    if len(rows) > 1:
        print(f"\nper-query time, {rows[1]['city']} / {rows[0]['city']}: "
              f"{rows[1]['median_query_s'] / rows[0]['median_query_s']:.2f}x")
    if args.fov_cities:
        sweep = [measure(c, args.queries, store=args.fov_store) for c in args.fov_cities]
        print("\n## FOV sweep (sameview, shared store)\n")
        print(markdown_table(sorted(rows[:1] + sweep, key=lambda r: r["fov_deg"]), COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
