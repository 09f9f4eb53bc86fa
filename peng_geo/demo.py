"""``peng-geo demo``: the main job. A synthetic city in, fixes and their errors out.

1. generate (or reuse) the ``demo`` city at the chosen difficulty;
2. precompute its reference store (resumable);
3. localise every query with each stage-1 back end that needs no weights -- ``oracle`` (true junctions), ``sameview``
   (the city's own street views), ``gnss`` (a fix with sigma 30 m) -- and with the hloc-style mode (the peer: retrieval
   over every reference view, no graph search), every query with the same simulated compass (sigma 5 deg);
4. refine the references' metadata (``peng-geo refine``: satellite tiles and relative poses), precompute the refined
   city and run every back end again on it (rows with ``"metadata": "refined"``); ``refine=False`` skips this;
5. print the table; write ``metrics.json``, ``cdf.png`` and per-run records ``results/<run>.jsonl`` (a rerun resumes).

The runs share one cache of query features and per-edge stage-2 estimates (the same query on the same edge gives the
same estimate whichever back end proposed the edge); the timings reported are those measured when each piece was
computed, so ``median_query_s`` is what one pipeline costs per query.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.evaluate import (RUN_COLUMNS, crossview_settings, evaluate_runs, markdown_table, plot_cdf,
                               plot_reliability, reference_position_errors, synth_queries)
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
             workers: int = 2, gnss_sigma_m: float = 30.0, heading_sigma_deg: float = 5.0, refine: bool = True,
             crossview_weights: str | Path | None = None, reference_photos: bool = False, progress: bool = True,
             log=print) -> dict[str, Any]:
    """Run the demo into ``out``; returns the metrics written to ``out/metrics.json``. ``reference_photos``: the
    city's references are perspective photos (``peng_geo.synth.photos``: varied heading, pitch, roll, FOV and
    principal point, a photo every 5 m) instead of panoramas."""
    from peng_geo.references.precompute import precompute
    from peng_geo.synth import generate_city, load_synth_city
    from peng_geo.synth.queries import difficulty as spec_of

    out = Path(out)
    reference_photos = reference_photos or spec_of(difficulty).reference_photos      # phone: always photos
    timings: dict[str, float] = {}
    t = time.perf_counter()
    city_dir = out / (f"city-{difficulty}" + ("-photos" if reference_photos else ""))
    generate_city(city_dir, preset="demo", seed=seed, difficulty_name=difficulty, workers=workers, progress=progress,
                  reference_photos=reference_photos)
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
    runs = list(DEMO_RUNS)
    if crossview_weights is not None:     # the learned stage 1, when the user has a checkpoint
        runs.append(("crossview", "crossview", crossview_settings(crossview_weights)))
    rows, curves = evaluate_runs(city_dir, runs, queries, out / "results", progress=progress)
    for r in rows:
        r["metadata"] = "stored"
        r["label"] = "hloc-style (no graph)" if r["backend"] == "hloc" else "PEnG graph search"
    timings["localise_s"] = time.perf_counter() - t
    ref_err = reference_position_errors(city)
    refined_err = None
    if refine and float(np.max(ref_err)) > 0:    # exact metadata (easy) has nothing to refine
        refined_rows, refined_curves, refined_err = _refined_runs(city_dir, out, queries, runs, workers, progress,
                                                                 log, timings)
        rows += refined_rows
        curves.update(refined_curves)
    metrics = {"difficulty": difficulty, "reference_photos": bool(reference_photos), "n_queries": len(queries),
               "reference_position_error_median_m": float(np.median(ref_err)),
               "refined_reference_position_error_median_m": refined_err,
               "gnss_sigma_m": gnss_sigma_m, "heading_sigma_deg": heading_sigma_deg,
               "runs": [{k: r[k] for k in ("backend", "metadata", "n_queries", "median_m", "p90_m", "top1m", "top5m",
                                           "top25m", "median_rot_deg", "median_query_s", "median_extract_s",
                                           "median_stage1_s", "median_stage2_s", "failures", "calibration")} for r in rows],
               "timings": timings}
    atomic_write_json(out / "metrics.json", metrics, indent=1)
    kind = "reference photos" if reference_photos else "panoramas"
    plot_cdf(curves, out / "cdf.png", title=f"demo city ({kind}), {difficulty}, {len(queries)} queries, 90 deg FOV\n"
             f"references' own median error {metrics['reference_position_error_median_m']:.2f} m"
             + ("" if refined_err is None else f" (refined {refined_err:.2f} m)"))
    plot_reliability(curves, out / "calibration.png",
                     title=f"calibration of the fixes' covariances: demo city ({kind}), {difficulty}")
    log(markdown_table(rows, RUN_COLUMNS))
    refined = "" if refined_err is None else f" (refined: {refined_err:.2f} m)"
    log(f"references' own position error: median {metrics['reference_position_error_median_m']:.2f} m{refined}; "
        f"wrote {out / 'metrics.json'}, {out / 'cdf.png'} and {out / 'calibration.png'}; time: "
        + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timings.items()))
    return metrics


def _refined_runs(city_dir: Path, out: Path, queries: list, base_runs: list, workers: int, progress: bool, log,
                  timings: dict) -> tuple[list, dict, float]:
    """Refine the references (``peng-geo refine``), precompute the refined city and run every back end again on it."""
    from peng_geo.references.precompute import precompute
    from peng_geo.refine import refine_city
    from peng_geo.synth import load_synth_city

    t = time.perf_counter()
    refined_dir = out / f"{city_dir.name}-refined"
    refine_city(city_dir, refined_dir, workers=workers, progress=progress)
    timings["refine_s"] = time.perf_counter() - t
    t = time.perf_counter()
    precompute(refined_dir, workers=workers, progress=progress)   # priors' sigmas from the refined metadata
    timings["precompute_refined_s"] = time.perf_counter() - t
    refined_err = float(np.median(reference_position_errors(load_synth_city(refined_dir))))
    log(f"refined references: median position error {refined_err:.2f} m ({timings['refine_s']:.0f} s + "
        f"precompute {timings['precompute_refined_s']:.0f} s)")
    t = time.perf_counter()
    runs = [(f"{name}-refined", backend, settings) for name, backend, settings in base_runs]
    rows, curves = evaluate_runs(refined_dir, runs, queries, out / "results", progress=progress)
    for r in rows:
        r["metadata"] = "refined"
        r["label"] = ("hloc-style (no graph)" if r["backend"] == "hloc" else "PEnG graph search") + ", refined"
    timings["localise_refined_s"] = time.perf_counter() - t
    return rows, curves, refined_err
