"""``peng-geo demo``: the main job. A synthetic city in, fixes and their errors out.

1. generate (or reuse) the ``demo`` city at the chosen difficulty;
2. precompute its reference store (resumable);
3. localise every query with each stage-1 back end that needs no weights -- ``oracle`` (true junctions), ``sameview``
   (the city's own street views), ``gnss`` (a fix with sigma 30 m) -- and with the hloc-style mode (the peer: retrieval
   over every reference view, no graph search), every query with the same simulated compass (sigma 5 deg);
4. print the table; write ``metrics.json``, ``cdf.png`` and per-run records ``results/<run>.jsonl`` (a rerun resumes).

The runs share one cache of query features and per-edge stage-2 estimates (the same query on the same edge gives the
same estimate whichever back end proposed the edge); the timings reported are those measured when each piece was
computed, so ``median_query_s`` is what one pipeline costs per query.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.evaluate import (RUN_COLUMNS, evaluate_runs, markdown_table, plot_cdf, reference_position_errors,
                               synth_queries)
from peng_geo.fileio import atomic_write_json
from peng_geo.references.store import PriorOptions, StoreConfig

#: (run name, back end label, pipeline settings) of the demo, in table order.
DEMO_RUNS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("oracle", "oracle", {"retrieval": "oracle"}),
    ("sameview", "sameview", {"retrieval": "sameview"}),
    ("gnss", "gnss", {"retrieval": "gnss"}),
    ("hloc", "hloc", {"mode": "hloc"}),
)


def demo_store_config(difficulty: str) -> StoreConfig:
    """The store configuration of the demo: defaults, with the metadata accuracy the difficulty declares (a user
    states their GNSS and compass accuracy the same way: ``peng-geo precompute --gnss-sigma --yaw-sigma``)."""
    from peng_geo.synth.queries import difficulty as spec_of

    spec = spec_of(difficulty)
    return StoreConfig(priors=PriorOptions(gnss_sigma_m=spec.gnss_sigma_m, yaw_sigma_deg=spec.yaw_sigma_deg))


def run_demo(out: str | Path, difficulty: str = "realistic", n_queries: int | None = None, seed: int = 0,
             workers: int = 2, gnss_sigma_m: float = 30.0, heading_sigma_deg: float = 5.0, progress: bool = True,
             log=print) -> dict[str, Any]:
    """Run the demo into ``out``; returns the metrics written to ``out/metrics.json``."""
    from peng_geo.references.precompute import precompute
    from peng_geo.synth import generate_city, load_synth_city

    out = Path(out)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    city_dir = out / f"city-{difficulty}"
    generate_city(city_dir, preset="demo", seed=seed, difficulty_name=difficulty, workers=workers, progress=progress)
    timings["synth_s"] = time.perf_counter() - t
    log(f"city: {city_dir} ({timings['synth_s']:.0f} s)")
    t = time.perf_counter()
    report = precompute(city_dir, config=demo_store_config(difficulty), workers=workers, progress=progress)
    timings["precompute_s"] = time.perf_counter() - t
    log(f"reference store: {report['views']} views of {report['nodes']} nodes, {report['edges']} edges "
        f"({timings['precompute_s']:.0f} s)")
    city = load_synth_city(city_dir)
    queries = synth_queries(city, heading_sigma_deg=heading_sigma_deg, gnss_sigma_m=gnss_sigma_m, seed=seed,
                            limit=n_queries)
    t = time.perf_counter()
    rows, curves = evaluate_runs(city_dir, list(DEMO_RUNS), queries, out / "results", progress=progress)
    for r in rows:
        r["metadata"] = "stored"
        r["label"] = "hloc-style (no graph)" if r["backend"] == "hloc" else "PEnG graph search"
    timings["localise_s"] = time.perf_counter() - t
    ref_err = reference_position_errors(city)
    metrics = {"difficulty": difficulty, "n_queries": len(queries),
               "reference_position_error_median_m": float(np.median(ref_err)),
               "gnss_sigma_m": gnss_sigma_m, "heading_sigma_deg": heading_sigma_deg,
               "runs": [{k: r[k] for k in ("backend", "metadata", "n_queries", "median_m", "p90_m", "top1m", "top5m",
                                           "top25m", "median_rot_deg", "median_query_s", "median_extract_s",
                                           "median_stage1_s", "median_stage2_s", "failures")} for r in rows],
               "timings": timings}
    atomic_write_json(out / "metrics.json", metrics, indent=1)
    plot_cdf(curves, out / "cdf.png", title=f"demo city, {difficulty}, {len(queries)} queries, 90 deg FOV "
             f"(references' own median error {metrics['reference_position_error_median_m']:.2f} m)")
    log(markdown_table(rows, RUN_COLUMNS))
    log(f"references' own position error: median {metrics['reference_position_error_median_m']:.2f} m; "
        f"wrote {out / 'metrics.json'} and {out / 'cdf.png'}; time: synth {timings['synth_s']:.0f} s, precompute "
        f"{timings['precompute_s']:.0f} s, localise {timings['localise_s']:.0f} s")
    return metrics
