"""PEnG on real photographs with metric ground truth, through its command line, against a 30-line plain script.

    python -m benchmarks.real_city --dataset kitti|strecha|all [--data-root PATH] --out DIR

For each data set (KITTI ``kitti-seq1``; Strecha ``strecha-castle-p19``, or any folder in those formats given as
``--data-root``) and each metadata variant (``exact``: the true reference poses; ``noisy``: GNSS-like, 1.5 m
correlated along the capture and 2 deg yaw; see :mod:`benchmarks.real.datasets`) it

1. writes a photo city under ``DIR/cities/<dataset>-<variant>/`` as a user would: reference images (symlinks into
   the data) and a positions sidecar (name, lat, lon, heading, pitch, roll, height_m, fx, fy, cx, cy); and under
   ``DIR/queries/<dataset>-<variant>/`` the query images, the query metadata CSV (GNSS fix truth + 20 m, heading
   truth + 5 deg, the true intrinsics) and the ground-truth CSV;
2. runs the product's CLI on it: ``peng-geo graph build --from images``, ``peng-geo precompute`` (``--gnss-sigma``
   / ``--yaw-sigma`` 0 for exact metadata, 1.5 / 2 for noisy) and ``peng-geo evaluate --queries --truth`` with each
   back end; a failing step becomes a failed row with its error text, never a crash of the benchmark;
3. runs :func:`plain_script` on the same queries with the same two neighbouring references (SIFT, brute-force
   kNN with the 0.8 ratio test, ``cv2.triangulatePoints`` from the references' metadata poses, a 4 px reprojection
   check, pycolmap absolute pose), timed per query (everything: it caches nothing);
4. writes ``DIR/results.json`` (``{"rows": [...], "meta": {...}}``) and prints a Markdown table in which every row
   also reads as a ratio of its median error to the ``baseline`` (plain script) row of the same data set and variant.

Errors are horizontal (the evaluation's one summary code, :func:`peng_geo.evaluate.summarise`, for every row); a
failed query counts as an infinite error. Reference yardsticks, measured by hand: KITTI exact, plain script 0.9 /
4.0 / 4.7 cm median / p90 / max; Strecha castle exact ~1 cm.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.real.datasets import (LOADERS, NOISE, VARIANTS, CityFiles, PhotoSet, reference_metadata_error,
                                      write_city)
from benchmarks.rpe.datasets import DatasetUnavailable, View, default_data_root
from peng_geo.evaluate import markdown_table, record, summarise
from peng_geo.geo import LocalFrame, horizontal_similarity
from peng_geo.localisation import Localisation, Query, Truth
from solvers import Pose, estimate_absolute_pose

DEFAULT_BACKENDS = ("oracle", "sameview", "gnss", "hloc")
PRECOMPUTE_SIGMAS = {"exact": ("0", "0"), "noisy": (str(NOISE["sigma_m"]), str(NOISE["yaw_sigma_deg"]))}
ROW_KEYS = ("dataset", "variant", "method", "backend", "n", "success", "median_m", "p90_m", "max_m",
            "median_rot_deg", "median_query_s")


# ---------------------------------------------------------------------------------------------------- plain script
def plain_script(query: View, ref_a: View, ref_b: View) -> tuple[Pose | None, str, float]:
    """What a user would write in 30 lines: SIFT (OpenCV defaults) in the three images, brute-force kNN matches
    with the 0.8 ratio test between the references and from the query to each, ``cv2.triangulatePoints`` from the
    references' (metadata) poses, points kept in front of both with <= 4 px reprojection error in both, then
    pycolmap absolute pose (``solvers.estimate_absolute_pose(method="pycolmap")``) on the query's matches to them.
    Returns (world-to-camera pose or None, the reason it failed or '', seconds for the whole script)."""
    import cv2

    start = time.perf_counter()
    sift, bf = cv2.SIFT_create(), cv2.BFMatcher(cv2.NORM_L2)

    def features(view: View):
        return sift.detectAndCompute(cv2.imread(str(view.image), cv2.IMREAD_GRAYSCALE), None)

    def matches(d0, d1) -> np.ndarray:
        pairs = [(m[0].queryIdx, m[0].trainIdx) for m in bf.knnMatch(d0, d1, k=2)
                 if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        return np.array(pairs, dtype=int).reshape(-1, 2)

    def xy(kps, idx) -> np.ndarray:
        return np.array([kps[i].pt for i in idx], dtype=float).reshape(-1, 2)

    (ka, da), (kb, db), (kq, dq) = features(ref_a), features(ref_b), features(query)
    if da is None or db is None or dq is None:
        return None, "an image has no SIFT features", time.perf_counter() - start
    ab = matches(da, db)
    pa, pb = xy(ka, ab[:, 0]), xy(kb, ab[:, 1])
    P = [v.camera.K @ np.hstack([v.pose.R, v.pose.t[:, None]]) for v in (ref_a, ref_b)]
    X = cv2.triangulatePoints(P[0], P[1], pa.T, pb.T) if len(ab) else np.zeros((4, 0))
    X = (X[:3] / X[3]).T
    ok = np.ones(len(X), dtype=bool)
    for v, p in ((ref_a, pa), (ref_b, pb)):
        Xc = v.pose.transform(X)
        with np.errstate(invalid="ignore"):
            ok &= (Xc[:, 2] > 0) & (np.linalg.norm(v.camera.project(Xc) - p, axis=1) <= 4.0)
    point_of = [dict(zip(ab[ok, 0].tolist(), X[ok])), dict(zip(ab[ok, 1].tolist(), X[ok]))]
    p2d, p3d, used = [], [], set()
    for side, d in enumerate((da, db)):
        for iq, ir in matches(dq, d).tolist():
            if ir in point_of[side] and iq not in used:
                used.add(iq)
                p2d.append(kq[iq].pt)
                p3d.append(point_of[side][ir])
    result = estimate_absolute_pose(np.array(p2d, float).reshape(-1, 2), np.array(p3d, float).reshape(-1, 3),
                                    query.camera, method="pycolmap")
    return result.pose, result.reason, time.perf_counter() - start


def _localisation(query_id: str, pose: Pose | None, reason: str, seconds: float) -> Localisation:
    from peng_geo.imagery import yaw_pitch_roll_deg
    if pose is None:
        return Localisation(query_id, False, reason or "no pose", timings={"total_s": seconds})
    return Localisation(query_id, True, position=pose.center, pose=pose, yaw_deg=yaw_pitch_roll_deg(pose.R)[0],
                        timings={"total_s": seconds})


def run_baseline(ds: PhotoSet, variant: str, seed: int = 0, limit: int | None = None,
                 log=lambda s: None) -> list[dict]:
    """:func:`plain_script` on every query of ``ds`` with its two neighbouring references (metadata of
    ``variant``); the evaluation records (:func:`peng_geo.evaluate.record`) against the truth."""
    refs = ds.reference_views(variant, seed)
    recs = []
    for q, a, b in ds.queries[:limit]:
        v = ds.views[q]
        query = Query(image=str(v.image), camera=v.camera, id=f"queries/{Path(v.image).name}",
                      truth=Truth(position=v.true_pose.center, pose=v.true_pose))
        try:
            pose, reason, seconds = plain_script(v, refs[a], refs[b])
        except Exception as exc:  # noqa: BLE001 -- a crash of the script on one query is a failed query
            pose, reason, seconds = None, f"plain script raised {type(exc).__name__}: {exc}", math.nan
        rec = record(_localisation(query.id, pose, reason, seconds), query)
        recs.append(rec)
        err = "failed: " + rec["reason"] if rec["error_m"] is None else f"{100 * rec['error_m']:.2f} cm"
        log(f"  baseline {ds.name}-{variant} {query.id}: {err}")
    return recs


# ---------------------------------------------------------------------------------------------------- the CLI
def peng_geo_cli(args: list[str], timeout_s: float) -> tuple[bool, str, float]:
    """Run ``peng-geo ARGS`` in a subprocess (this interpreter's install): (ok, error text or '', seconds)."""
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "peng_geo", *[str(a) for a in args]]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    except subprocess.TimeoutExpired:
        return False, f"`peng-geo {args[0]}` ran past {timeout_s:.0f} s", time.perf_counter() - start
    except OSError as exc:
        return False, f"`peng-geo {args[0]}` could not start: {exc}", time.perf_counter() - start
    if proc.returncode != 0:
        tail = (proc.stderr.strip() or proc.stdout.strip()).splitlines()[-3:]
        return False, f"`peng-geo {' '.join(map(str, args[:2]))}` exit {proc.returncode}: " + " / ".join(tail), \
            time.perf_counter() - start
    return True, "", time.perf_counter() - start


def run_pipeline(files: CityFiles, variant: str, out: Path, backends: tuple[str, ...], limit: int | None,
                 timeout_s: float, log=lambda s: None, precompute_args: tuple[str, ...] = ()) -> tuple[list[dict], dict]:
    """graph build, precompute (with ``precompute_args`` too) and evaluate through the CLI; (summary rows of
    evaluate's metrics.json, or one failed row per back end naming the failing step; {step: seconds or error})."""
    city = files.city
    gnss_sigma, yaw_sigma = PRECOMPUTE_SIGMAS[variant]
    steps = [("graph build", ["graph", "build", "--from", "images", files.references, "--positions", files.positions,
                              "--order", "name", "--out", city / "graph.json"]),
             ("precompute", ["precompute", city, "--gnss-sigma", gnss_sigma, "--yaw-sigma", yaw_sigma, "--quiet",
                             *precompute_args]),
             ("evaluate", ["evaluate", city, "--queries", files.queries, "--truth", files.truth, "--out", out,
                           "--backends", *backends, "--quiet", *(["--limit", str(limit)] if limit else [])])]
    info: dict = {"commands": []}
    for step, args in steps:
        info["commands"].append("peng-geo " + " ".join(map(str, args)))
        ok, error, seconds = peng_geo_cli(args, timeout_s)
        info[f"{step}_s"] = seconds
        log(f"  {step}: {'ok' if ok else error} ({seconds:.1f} s)")
        if not ok:
            info["failed_step"], info["error"] = step, error
            return [{"backend": b, "error": error} for b in backends], info
    try:
        metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        return metrics["runs"], info
    except (OSError, ValueError, KeyError) as exc:
        info["failed_step"], info["error"] = "evaluate", f"cannot read {out / 'metrics.json'}: {exc}"
        return [{"backend": b, "error": info["error"]} for b in backends], info


# ---------------------------------------------------------------------------------------------------- consistency
def spread_after_fit_m(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """How consistent (N, 2) estimated positions are with their (N, 2) truths, beyond a shared error: the RMS of
    (estimate - truth) after removing its mean (``offset``), the best rigid motion (``rigid``: offset and a turn)
    and the best similarity (``similarity``: also a scale). Metres; None with fewer than 3 points.

    GNSS noise correlated along a drive leaves each of these in the references: a shared offset, a turn and a
    scale, which relative geometry cannot see. What images buy is the last number: the cameras' placement relative
    to each other."""
    e, t = np.asarray(estimate, float).reshape(-1, 2), np.asarray(truth, float).reshape(-1, 2)
    if len(e) < 3:
        return {"offset": None, "rigid": None, "similarity": None}
    scale, R, _ = horizontal_similarity(t, e)
    a, b = t - t.mean(0), e - e.mean(0)

    def rms(residual: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))
    return {"offset": rms(b - a), "rigid": rms(b - a @ R.T), "similarity": rms(b - scale * a @ R.T)}


def ideal_fix_spread(ds: PhotoSet, seed: int) -> dict[str, float | None]:
    """What perfectly consistent references would leave of the noisy GNSS: the true reference positions placed on
    their noisy metadata by a similarity fit (all the GNSS can tell), applied to the queries' true positions;
    :func:`spread_after_fit_m` of the result. The floor any image-based method meets on this noise."""
    refs = list(ds.reference_views("noisy", seed).values())
    true_c = np.array([v.true_pose.center[:2] for v in refs])
    scale, R, shift = horizontal_similarity(true_c, np.array([v.pose.center[:2] for v in refs]))
    q = np.array([ds.views[i].true_pose.center[:2] for i, _, _ in ds.queries])
    return spread_after_fit_m(scale * q @ R.T + shift, q)


def fix_spread(records: Path, truth_csv: Path) -> dict[str, float | None]:
    """:func:`spread_after_fit_m` of the successful fixes of one evaluation's records (a .jsonl) against the truth."""
    import csv

    with open(truth_csv, newline="", encoding="utf-8") as f:
        truth = {r["image"]: (float(r["lat"]), float(r["lon"])) for r in csv.DictReader(f)}
    rows = [json.loads(line) for line in records.read_text(encoding="utf-8").splitlines() if line.strip()]
    ok = [r for r in rows if r.get("success") and r["query_id"] in truth]
    if not ok:
        return spread_after_fit_m(np.empty((0, 2)), np.empty((0, 2)))
    frame = LocalFrame(*truth[ok[0]["query_id"]])
    est = np.array([np.ravel(frame.to_xy(r["lat"], r["lon"])) for r in ok])
    tru = np.array([np.ravel(frame.to_xy(*truth[r["query_id"]])) for r in ok])
    return spread_after_fit_m(est, tru)


def store_centres(store) -> list[tuple[int, np.ndarray]]:
    """(node, adjusted centre (2,) in the store graph's frame) of every reference view of every edge prior (a
    reference in several edges once per edge)."""
    out = []
    for e in range(len(store.graph.edges)):
        prior = store.edge_prior(e)
        for name, pose in ({} if prior is None else prior.poses).items():
            out.append((store.view(name).node, pose.center[:2]))
    return out


def placement_error(est: np.ndarray, tru: np.ndarray) -> dict[str, float | None]:
    """(N, 2) placed reference centres against their truths: the median error (m) and :func:`spread_after_fit_m`."""
    est, tru = np.asarray(est, float).reshape(-1, 2), np.asarray(tru, float).reshape(-1, 2)
    median = float(np.median(np.linalg.norm(est - tru, axis=1))) if len(est) else None
    return {"median_m": median, **{f"spread_{k}_m": v for k, v in spread_after_fit_m(est, tru).items()}}


def store_reference_error(city: Path, ds: PhotoSet) -> dict[str, float | None]:
    """The references as the store placed them (each edge's adjusted poses) against the truth: the median
    horizontal error (m) and :func:`spread_after_fit_m`. A reference in several edges counts once per edge."""
    from peng_geo.references.store import ReferenceStore

    try:
        store = ReferenceStore.open(city)
    except Exception as exc:   # a failed precompute is reported by its own row
        return {"error": f"{type(exc).__name__}: {exc}"}
    truth = {Path(ds.views[i].image).name: ds.views[i].true_pose.center[:2] for i in ds.refs}
    est, tru = [], []
    for node, centre in store_centres(store):
        lat, lon = store.graph.frame.to_latlon(centre)
        est.append(np.ravel(ds.frame.to_xy(lat, lon)))
        tru.append(truth[Path(store.graph.street_images[node]).name])
    return placement_error(np.array(est), np.array(tru))


# ---------------------------------------------------------------------------------------------------- rows
def summary_row(dataset: str, variant: str, method: str, backend: str | None, s: dict) -> dict:
    """A results.json row from a :func:`peng_geo.evaluate.summarise` summary (or a failed one with ``error``)."""
    row = {"dataset": dataset, "variant": variant, "method": method, "backend": backend}
    if "error" in s:
        return {**row, "n": s.get("n"), "success": 0, **{k: None for k in ROW_KEYS[6:]}, "error": s["error"]}
    n = s["n_queries"]
    return {**row, "n": n, "success": n - s["failures"], "median_m": s["median_m"], "p90_m": s["p90_m"],
            "max_m": s.get("max_m"), "median_rot_deg": s["median_rot_deg"], "median_query_s": s["median_query_s"]}


def add_ratios(rows: list[dict]) -> None:
    """``median_ratio``: each row's median error over its data set + variant's baseline median (None where either is
    a failure)."""
    base = {(r["dataset"], r["variant"]): r["median_m"] for r in rows if r["method"] == "baseline"}
    for r in rows:
        b = base.get((r["dataset"], r["variant"]))
        r["median_ratio"] = r["median_m"] / b if r["median_m"] is not None and b else None


def table(rows: list[dict]) -> str:
    def cm(key):
        return lambda r: None if r.get(key) is None else 100.0 * r[key]
    shown = [{**r, "median_cm": cm("median_m")(r), "p90_cm": cm("p90_m")(r), "max_cm": cm("max_m")(r),
              "fixes": None if r.get("n") is None else f"{r['success']}/{r['n']}",
              "spread_cm": cm("fix_spread_offset_m")(r), "sim_spread_cm": cm("fix_spread_similarity_m")(r),
              "note": (r.get("error") or "")[:90]} for r in rows]
    return markdown_table(shown, [("data set", "dataset", ""), ("metadata", "variant", ""), ("method", "method", ""),
                                  ("back end", "backend", ""), ("fixes", "fixes", ""),
                                  ("median cm", "median_cm", "{:.2f}"), ("p90 cm", "p90_cm", "{:.2f}"),
                                  ("max cm", "max_cm", "{:.2f}"), ("rot deg", "median_rot_deg", "{:.2f}"),
                                  ("s/query", "median_query_s", "{:.3f}"), ("x baseline", "median_ratio", "{:.2f}"),
                                  ("spread cm", "spread_cm", "{:.1f}"), ("sim. spread cm", "sim_spread_cm", "{:.1f}"),
                                  ("refs m", "refs_median_m", "{:.2f}"),
                                  ("note", "note", "")])


# ---------------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", choices=["kitti", "strecha", "all"], default="all")
    ap.add_argument("--data-root", type=Path, default=None,
                    help="data root holding kitti-seq1 / strecha-castle-p19, or the folder of the single --dataset "
                         "(default $PENG_GEO_DATA, else ../shared/data)")
    ap.add_argument("--out", type=Path, required=True, help="output folder (cities, evaluations, results.json)")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--backends", nargs="+", default=list(DEFAULT_BACKENDS),
                    help="peng-geo evaluate back ends ('hloc' is the hloc-style mode)")
    ap.add_argument("--limit", type=int, default=None, help="first N queries per data set")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noisy metadata and the query GNSS directions")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per CLI step")
    ap.add_argument("--no-pipeline", action="store_true", help="only the plain script")
    ap.add_argument("--no-baseline", action="store_true", help="only the pipeline")
    return ap.parse_args(argv)


def _fresh(path: Path, out: Path) -> Path:
    """``path`` (inside ``out``) emptied: the benchmark's own cities and records, rebuilt every run."""
    path = Path(path)
    if path.exists():
        if Path(out).resolve() not in path.resolve().parents:
            raise RuntimeError(f"refusing to remove {path}: not inside {out}")
        shutil.rmtree(path)
    return path


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    root = args.data_root if args.data_root is not None else default_data_root()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    names = ["kitti", "strecha"] if args.dataset == "all" else [args.dataset]
    rows, meta = [], {"argv": sys.argv[1:] if argv is None else argv, "data_root": str(root), "seed": args.seed,
                      "python": platform.python_version(), "noise": NOISE, "datasets": {}, "unavailable": {},
                      "pipeline": {}, "errors": "horizontal (peng_geo.evaluate.summarise); a failure is infinite",
                      "baseline_timing": "the whole plain script per query: SIFT in 3 images, matching, "
                                         "triangulation, PnP; nothing cached (the pipeline's references are "
                                         "precomputed)"}
    for name in names:
        try:
            ds = LOADERS[name](root)
        except DatasetUnavailable as exc:
            meta["unavailable"][name] = str(exc)
            log(f"{name}: unavailable: {exc}")
            continue
        n = len(ds.queries[:args.limit])
        log(f"{name}: {ds.description}")
        meta["datasets"][name] = {"source": str(ds.source), "description": ds.description, "n_refs": len(ds.refs),
                                  "n_queries": n, **ds.notes,
                                  "reference_metadata_error": {v: reference_metadata_error(ds, v, args.seed)
                                                               for v in args.variants},
                                  "ideal_fix_spread_noisy_m": ideal_fix_spread(ds, args.seed)}
        for variant in args.variants:
            tag = f"{name}-{variant}"
            files = write_city(ds, variant, _fresh(out / "cities" / tag, out), _fresh(out / "queries" / tag, out),
                               args.seed)
            if not args.no_baseline:
                recs = run_baseline(ds, variant, args.seed, args.limit, log)
                rows.append(summary_row(name, variant, "baseline", None, summarise(recs)))
                _write_records(out / "baseline" / f"{tag}.jsonl", recs)
            if not args.no_pipeline:
                rows += _pipeline_rows(name, ds, variant, files, out, n, args, meta, log)
    add_ratios(rows)
    meta["runtime_s"] = time.perf_counter() - start
    from peng_geo.fileio import atomic_write_json
    atomic_write_json(out / "results.json", {"rows": rows, "meta": meta}, indent=1)
    print(table(rows))
    for name, why in meta["unavailable"].items():
        print(f"\n{name}: unavailable: {why}")
    print(f"\nRun time: {meta['runtime_s']:.0f} s; wrote {out / 'results.json'}")
    return 0


#: Noisy metadata runs twice: references consistent from their images (the default) and, for contrast, the bundle
#: adjustment started from the metadata poses (``--no-image-chain``, the behaviour before).
CONSISTENCY = {"exact": (("", ()),), "noisy": (("", ()), ("-no-image-chain", ("--no-image-chain",)))}


def _pipeline_rows(name: str, ds: PhotoSet, variant: str, files: CityFiles, out: Path, n: int,
                   args: argparse.Namespace, meta: dict, log) -> list[dict]:
    """The pipeline's rows of one data set and variant, each with the fixes' spread and the store's reference
    error (``refs_*``)."""
    rows, tag = [], f"{name}-{variant}"
    for suffix, extra in CONSISTENCY[variant]:
        city = files
        if suffix:   # a second city folder, so the first run's store is kept for inspection
            city = write_city(ds, variant, _fresh(out / "cities" / (tag + suffix), out),
                              _fresh(out / "queries" / (tag + suffix), out), args.seed)
        eval_dir = _fresh(out / "eval" / (tag + suffix), out)
        runs, info = run_pipeline(city, variant, eval_dir, tuple(args.backends), args.limit, args.timeout, log, extra)
        meta["pipeline"][tag + suffix] = info
        refs = store_reference_error(city.city, ds)
        for r in runs:
            method = ("peng-hloc" if r.get("backend") == "hloc" else "peng-graph") + suffix
            s = {"error": r["error"], "n": n} if "error" in r else r
            row = summary_row(name, variant, method, r.get("backend"), s)
            records = next(eval_dir.glob(f"*/{r.get('backend')}.jsonl"), None)
            if records is not None:
                row.update({f"fix_spread_{k}_m": v for k, v in fix_spread(records, city.truth).items()})
            row.update({f"refs_{k}": v for k, v in refs.items()})
            rows.append(row)
    return rows


def _write_records(path: Path, recs: list[dict]) -> None:
    from peng_geo.fileio import atomic_write_bytes
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in recs).encode())


if __name__ == "__main__":
    sys.exit(main())
