"""The synthetic phone-like city end to end: references consistent from their images, a checked compass, the
orthophoto for the absolute offset, each measured beside the behaviour before.

    python -m benchmarks.phone_city --out DIR [--preset tiny|demo] [--seed 0] [--workers 2]

One run:

1. ``peng_geo.synth.generate_city(difficulty_name="phone")``: reference photos, GNSS 5 m per axis correlated along
   each capture pass, 10 % of the stored headings flipped by 180 deg (``heading_flipped`` in the manifest), the whole
   orthophoto as ``orthophoto.tif``;
2. two stores of the stored metadata: ``before`` (``PriorOptions(image_chain=False)``: the bundle adjustment starts
   from the metadata, as before issue 19) and ``images`` (the default: photos chained from their images and placed
   on the GNSS by a similarity);
3. ``refine_city(..., orthophoto=city/orthophoto.tif)`` (the heading check first, then the satellite registration
   on tiles cut from the GeoTIFF) and a store of the refined city;
4. per store: the points each query's best reference pair holds (the issue's "stage-2 points": the most among the
   store pairs of its true edge whose views are within PAIR_RADIUS_M of its true position), the references' placement error (the store's
   adjusted poses against the truth, and its spread after a similarity fit); per heading check: flips found,
   missed, false alarms and flipped headings still in the refined graph; per city: localisation with the
   ``oracle`` and ``gnss`` back ends (Top-1m, median).

Writes ``DIR/results.json`` and prints Markdown tables.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.real_city import placement_error, store_centres
from peng_geo.evaluate import evaluate_runs, markdown_table, reference_position_errors, synth_queries
from peng_geo.fileio import atomic_write_json
from peng_geo.geo import angle_diff_deg
from peng_geo.references.precompute import precompute
from peng_geo.references.store import DIRECTIONS, PriorOptions, ReferenceStore, StoreConfig
from peng_geo.refine import refine_city
from peng_geo.references.adjustment import AdjustOptions
from peng_geo.refine.core import RefineOptions
from peng_geo.synth import generate_city, load_synth_city
from peng_geo.synth.queries import difficulty as difficulty_spec

RUNS = (("oracle", "oracle", {"retrieval": "oracle"}), ("gnss", "gnss", {"retrieval": "gnss"}))
MIN_PAIR_POINTS = 100   # the floor per query pair


#: A query's reference pairs: the store pairs of its true edge whose two views' nodes have their midpoint this close.
PAIR_RADIUS_M = 10.0


def pair_points_per_query(city, store: ReferenceStore) -> np.ndarray:
    """(Q,) points of each query's best reference pair: the most points among the store pairs of its true edge
    whose views' nodes have their midpoint within PAIR_RADIUS_M of the query's true position (0 when none)."""
    xy = store.graph.xy
    out = []
    for q in city.queries:
        prior = store.edge_prior(q.edge)
        best = 0
        for d in DIRECTIONS if prior is not None else ():
            for p in prior.pairs[d]:
                mid = (xy[store.view(p.view_a).node] + xy[store.view(p.view_b).node]) / 2.0
                if np.linalg.norm(mid - q.pose.center[:2]) <= PAIR_RADIUS_M:
                    best = max(best, len(p.points3D))
        out.append(best)
    return np.array(out, int)


def store_placement(city, store: ReferenceStore) -> dict[str, float | None]:
    """The store's adjusted reference centres against the truth (same local frame): median error and spreads."""
    truth = {n.index: n.pose.center[:2] for n in city.nodes}
    placed = store_centres(store)
    return placement_error(np.array([c for _, c in placed]), np.array([truth[node] for node, _ in placed]))


def heading_score(city_dir: Path, refined_dir: Path) -> dict:
    """The refine heading check against the manifest's flips."""
    manifest = json.loads((city_dir / "manifest.json").read_text(encoding="utf-8"))
    flipped = {n["id"] for n in manifest["nodes"] if n.get("heading_flipped")}
    report = json.loads((refined_dir / "refine_report.json").read_text(encoding="utf-8"))["heading_check"]
    flagged = {name for s in report["flagged_stretches"] for name in s["images"]}
    refined = load_synth_city(refined_dir)
    still = [n.id for n in refined.nodes if n.id in flipped and angle_diff_deg(n.stored_yaw_deg, n.yaw_deg) > 90]
    return {"flipped": len(flipped), "flagged": len(flagged), "found": len(flipped & flagged),
            "missed": sorted(flipped - flagged), "false_alarms": sorted(flagged - flipped),
            "unchecked": report["unchecked"], "flipped_still_in_refined_graph": still}


def _store_row(label: str, city, store: ReferenceStore) -> dict:
    pts = pair_points_per_query(city, store)
    return {"store": label, "queries": len(pts), "pair_points_min": int(pts.min()),
            "pair_points_median": float(np.median(pts)), f"pairs_ge_{MIN_PAIR_POINTS}": int((pts >= MIN_PAIR_POINTS).sum()),
            **{f"refs_{k}": v for k, v in store_placement(city, store).items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", choices=("tiny", "demo"), default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    spec = difficulty_spec("phone")
    city_dir, refined_dir = args.out / "city", args.out / "refined"
    generate_city(city_dir, preset=args.preset, seed=args.seed, difficulty_name="phone", workers=args.workers,
                  progress=False)
    city = load_synth_city(city_dir)
    log(f"city: {city_dir} ({len(city.nodes)} photos, {len(city.queries)} queries)")
    stores, rows = {}, []
    for label, chain in (("before (metadata start)", False), ("images", True)):
        root = city_dir / ("refstore" if chain else "refstore-before")
        config = StoreConfig(priors=PriorOptions(gnss_sigma_m=spec.gnss_sigma_m, yaw_sigma_deg=spec.yaw_sigma_deg,
                                                 image_chain=chain))
        precompute(city_dir, root, config, workers=args.workers, progress=False)
        stores[label] = ReferenceStore.open(city_dir, root)
        rows.append(_store_row(label, city, stores[label]))
        log(f"store {label}: {rows[-1]}")
    opts = RefineOptions(adjust=AdjustOptions(gnss_sigma_m=spec.gnss_sigma_m, yaw_sigma_deg=spec.yaw_sigma_deg))
    refine_city(city_dir, refined_dir, opts, workers=args.workers, progress=False,
                orthophoto=city_dir / "orthophoto.tif")
    precompute(refined_dir, workers=args.workers, progress=False)
    refined = load_synth_city(refined_dir)
    rows.append(_store_row("refined (orthophoto)", refined, ReferenceStore.open(refined_dir)))
    headings = heading_score(city_dir, refined_dir)
    log(f"headings: {headings}")
    queries = synth_queries(city, seed=args.seed)
    fixes = []
    for tag, folder, store_dir in (("stored, before", city_dir, city_dir / "refstore-before"),
                                   ("stored, images", city_dir, city_dir / "refstore"),
                                   ("refined (orthophoto)", refined_dir, None)):
        runs = [(f"{name}-{tag.split(',')[-1].strip().split(' ')[0]}", backend, settings)
                for name, backend, settings in RUNS]
        summary, _ = evaluate_runs(folder, runs, queries, args.out / "results", store_dir=store_dir)
        for r in summary:
            fixes.append({"metadata": tag, "backend": r["backend"], "n_queries": r["n_queries"],
                          "top1m": r["top1m"], "median_m": r["median_m"], "failures": r["failures"]})
    result = {"preset": args.preset, "seed": args.seed, "stores": rows, "headings": headings, "fixes": fixes,
              "reference_error_median_m": {"stored": float(np.median(reference_position_errors(city))),
                                           "refined": float(np.median(reference_position_errors(refined)))},
              "runtime_s": time.perf_counter() - t0}
    atomic_write_json(args.out / "results.json", result, indent=1)
    print(markdown_table(rows, [("store", "store", ""), ("queries", "queries", ""),
                                ("pair points min", "pair_points_min", ""),
                                ("median", "pair_points_median", "{:.0f}"),
                                (f">= {MIN_PAIR_POINTS}", f"pairs_ge_{MIN_PAIR_POINTS}", ""),
                                ("refs median m", "refs_median_m", "{:.2f}"),
                                ("refs sim. spread m", "refs_spread_similarity_m", "{:.3f}")]))
    print()
    print(markdown_table(fixes, [("metadata", "metadata", ""), ("back end", "backend", ""),
                                 ("Top-1m %", "top1m", "{:.1f}"), ("median m", "median_m", "{:.2f}"),
                                 ("failures", "failures", "")]))
    print(f"\nheadings: {headings['found']}/{headings['flipped']} flips found, {len(headings['false_alarms'])} false "
          f"alarms, {headings['unchecked']} unchecked, {len(headings['flipped_still_in_refined_graph'])} flipped "
          f"in the refined graph; references' median error {result['reference_error_median_m']['stored']:.2f} m "
          f"stored -> {result['reference_error_median_m']['refined']:.2f} m refined; {result['runtime_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
