"""Evaluation against ground truth: per-query records (JSON lines, resumable), summaries, tables and CDF plots.

A record per query: ``{"query_id", "success", "reason", "error_m", "rotation_error_deg", "yaw_error_deg",
"confidence", "edge", "true_edge", "timings": {...}}``. A failed query has ``error_m`` None and counts as an infinite
error: it is never within a Top-K and pushes the median up, as it would for a user.

Records are appended to the results file one line at a time, flushed and fsynced; a rerun reads what is there
(skipping a last line cut short by a kill) and localises only the queries not yet done.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from peng_geo.geo import angle_diff_deg
from peng_geo.localisation import GnssFix, Localisation, Query, Truth, semi_major_sigma
from peng_geo.localise.uncertainty import SIGMA_LEVELS, mahalanobis_distance, mahalanobis_radius
from solvers import rotation_error_deg

TOP_K_M = (1.0, 5.0, 25.0)


# ---------------------------------------------------------------------------------------------------- queries
def synth_queries(city: Any, heading_sigma_deg: float = 5.0, gnss_sigma_m: float = 30.0, seed: int = 0,
                  limit: int | None = None) -> list[Query]:
    """The queries of a synthetic city with a simulated compass (Gaussian, ``heading_sigma_deg``) and a degraded
    GNSS fix (Gaussian per axis, ``gnss_sigma_m``), deterministic in ``seed`` and the query's index."""
    out = []
    for k, q in enumerate(city.queries[:limit]):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 70, k]))
        heading = (q.yaw_deg + rng.normal(0.0, heading_sigma_deg)) % 360.0
        xy = q.pose.center[:2] + rng.normal(0.0, gnss_sigma_m, 2)
        lat, lon = city.graph.frame.to_latlon(xy)
        out.append(Query(image=q.image, camera=q.camera, heading_deg=float(heading),
                         heading_sigma_deg=heading_sigma_deg, gnss=GnssFix(float(lat), float(lon), gnss_sigma_m),
                         id=q.id, truth=Truth(position=q.pose.center, pose=q.pose, edge=q.edge)))
    return out


def photo_queries(city_dir: str | Path, queries_csv: str | Path, truth_csv: str | Path, limit: int | None = None,
                  default_fov_deg: float | None = None) -> list[Query]:
    """The queries of a photo city (any city with a graph.json) from a query metadata CSV, each with its ground
    truth from ``truth_csv`` in the city's local frame and the nearest edge as its true edge (formats:
    :mod:`peng_geo.query_metadata`). An image that cannot be read stays a query: localising it fails with the reason,
    which counts as a failure. The first ``limit`` rows only, when given."""
    from peng_geo.graph.io import load_graph
    from peng_geo.query_metadata import attach_truth, read_queries, read_truth

    graph = load_graph(Path(city_dir) / "graph.json")
    queries = read_queries(queries_csv, default_fov_deg=default_fov_deg, on_bad_image="keep")[:limit]
    return attach_truth(queries, read_truth(truth_csv, graph.frame), graph, source=truth_csv)


def reference_position_errors(city: Any) -> np.ndarray:
    """(N,) metres between each node's stored (graph.json) and true position."""
    g = city.graph
    true_xy = g.frame.to_xy(np.array([n.lat for n in city.nodes]), np.array([n.lon for n in city.nodes]))
    return np.linalg.norm(g.xy - true_xy, axis=1)


# ---------------------------------------------------------------------------------------------------- records
def record(result: Localisation, query: Query) -> dict[str, Any]:
    """The evaluation record of one localisation against the query's truth."""
    rec: dict[str, Any] = {"query_id": query.id, "success": result.success, "reason": result.reason,
                           "error_m": None, "rotation_error_deg": None, "yaw_error_deg": None,
                           "confidence": result.confidence, "edge": result.edge,
                           "true_edge": None if query.truth is None else query.truth.edge,
                           "lat": None if math.isnan(result.lat) else result.lat,
                           "lon": None if math.isnan(result.lon) else result.lon,
                           "yaw_deg": None if math.isnan(result.yaw_deg) else result.yaw_deg,
                           "timings": dict(result.timings)}
    if result.error_traceback:       # a bug, not a hard query: keep what is needed to find it
        rec["error_traceback"] = result.error_traceback
    rec["covariance_en"] = None if result.covariance_en is None else np.asarray(result.covariance_en).tolist()
    rec["yaw_sigma_deg"] = None if math.isnan(result.yaw_sigma_deg) else float(result.yaw_sigma_deg)
    rec["mahalanobis"] = None
    if result.tracking:
        rec["tracking"] = result.tracking
    if result.pose_method:
        rec["pose_method"] = result.pose_method
    if result.success and query.truth is not None:
        rec["error_m"] = float(np.linalg.norm(result.position[:2] - query.truth.position[:2]))
        if result.covariance_en is not None:
            rec["mahalanobis"] = mahalanobis_distance(result.position[:2] - query.truth.position[:2],
                                                      result.covariance_en)
        if result.pose is not None and query.truth.pose is not None:
            rec["rotation_error_deg"] = rotation_error_deg(result.pose.R, query.truth.pose.R)
        if not math.isnan(result.yaw_deg) and query.truth.pose is not None:
            f = query.truth.pose.R[2]
            true_yaw = math.degrees(math.atan2(f[0], f[1]))
            rec["yaw_error_deg"] = float(angle_diff_deg(result.yaw_deg, true_yaw))
    return rec


def read_records(path: Path) -> list[dict[str, Any]]:
    """Records already in a results file; a last line cut short by a kill is dropped (and truncated away)."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    good_end, out = 0, []
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
        good_end += len(line)
    if good_end != len(data):
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
    return out


def evaluate_queries(pipeline: Any, queries: list[Query], results_file: Path, progress: bool = False,
                     desc: str = "evaluate") -> list[dict[str, Any]]:
    """Localise every query not yet in ``results_file`` and append its record; returns all records in query order."""
    from tqdm import tqdm

    results_file = Path(results_file)
    results_file.parent.mkdir(parents=True, exist_ok=True)
    done = {r["query_id"]: r for r in read_records(results_file)}
    todo = [q for q in queries if q.id not in done]
    with open(results_file, "a", encoding="utf-8") as fh:
        for q in tqdm(todo, desc=desc, disable=not progress, unit="query", leave=False):
            rec = record(pipeline.localise_query(q), q)
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            done[q.id] = rec
    return [done[q.id] for q in queries if q.id in done]


# ---------------------------------------------------------------------------------------------------- summaries
def summarise(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Median / p90 / max error (m), Top-1/5/25 m (percent), median rotation error (deg), failures, per-stage median
    s. A failure counts as an infinite error (a median or max that is infinite is None)."""
    recs = list(records)
    err = np.array([r["error_m"] if r["error_m"] is not None else np.inf for r in recs], float)
    rot = np.array([r["rotation_error_deg"] for r in recs if r["rotation_error_deg"] is not None], float)
    out: dict[str, Any] = {"n_queries": len(recs)}
    finite = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
    with np.errstate(invalid="ignore"):           # inf - inf between two failures: the quantile is a failure
        out["median_m"] = finite(np.median(err)) if len(err) else None
        out["p90_m"] = finite(np.percentile(err, 90)) if len(err) else None
    out["max_m"] = finite(np.max(err)) if len(err) else None
    for k in TOP_K_M:
        out[f"top{int(k)}m"] = float(100.0 * np.mean(err <= k)) if len(err) else 0.0
    out["median_rot_deg"] = float(np.median(rot)) if len(rot) else None
    out["failures"] = int(sum(not r["success"] for r in recs))
    for stage in ("extract_s", "stage1_s", "stage2_s", "total_s"):
        vals = [r["timings"].get(stage) for r in recs if r["timings"].get(stage) is not None]
        out[f"median_{stage}"] = float(np.median(vals)) if vals else None
    out["median_query_s"] = out.pop("median_total_s")
    out["calibration"] = calibration(recs)
    return out


def calibration(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """How honest the fixes' covariances are: the percentage of truths inside each fix's 1-, 2- and 3-sigma regions
    (the 2-D regions holding 68.27 / 95.45 / 99.73 %: :data:`peng_geo.localise.uncertainty.SIGMA_LEVELS`; a
    calibrated covariance gives those figures), over the successful fixes with a covariance (``n``), and their
    median 1-sigma semi-major axis (m). Failures are not in it: they have no fix to be inside or outside of."""
    records = list(records)
    d = np.array([r["mahalanobis"] for r in records if r.get("mahalanobis") is not None], float)
    out: dict[str, Any] = {"n": int(len(d))}
    for k, p in SIGMA_LEVELS.items():
        out[f"within_{k}sigma_pct"] = float(100.0 * np.mean(d <= mahalanobis_radius(p))) if len(d) else None
    sig = [semi_major_sigma(r["covariance_en"]) for r in records if r.get("mahalanobis") is not None]
    out["median_sigma_m"] = float(np.median(sig)) if sig else None
    return out


def markdown_table(rows: list[dict[str, Any]], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table; ``columns`` are (header, key, format) with format like ``{:.2f}`` ('-' for None); a key
    with dots names a nested field."""
    def get(row: dict[str, Any], key: str) -> Any:
        for part in key.split("."):            # "calibration.within_2sigma_pct": a nested summary field
            row = row.get(part) if isinstance(row, dict) else None
        return row

    def cell(value: Any, fmt: str) -> str:
        if value is None:
            return "-"
        return fmt.format(value) if fmt else str(value)
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(cell(get(r, k), f) for _, k, f in columns) + " |")
    return "\n".join(lines)


RUN_COLUMNS = [("back end", "backend", ""), ("mode", "label", ""), ("n", "n_queries", ""),
               ("median m", "median_m", "{:.2f}"), ("p90 m", "p90_m", "{:.2f}"), ("Top-1m %", "top1m", "{:.1f}"),
               ("Top-5m %", "top5m", "{:.1f}"), ("Top-25m %", "top25m", "{:.1f}"),
               ("rot deg", "median_rot_deg", "{:.2f}"), ("fails", "failures", ""),
               ("in 2 sigma %", "calibration.within_2sigma_pct", "{:.1f}"),
               ("s/query", "median_query_s", "{:.3f}")]


def plot_cdf(curves: dict[str, list[dict[str, Any]]], out: Path, title: str = "", max_m: float = 50.0) -> Path:
    """Cumulative distribution of position error per run (log-scaled metres), written as PNG atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from peng_geo.plots import save_figure

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=120)
    for label, recs in curves.items():
        err = np.sort([r["error_m"] if r["error_m"] is not None else np.inf for r in recs])
        if not len(err):
            continue
        y = np.arange(1, len(err) + 1) / len(err) * 100.0
        ax.step(np.clip(err, 1e-3, 1e9), y, where="post", label=label)
    for k in TOP_K_M:
        ax.axvline(k, color="0.8", lw=0.8, zorder=0)
    ax.set_xscale("log")
    ax.set_xlim(0.01, max_m)
    ax.set_ylim(0, 100)
    ax.set_xlabel("position error (m, log scale)")
    ax.set_ylabel("queries within (%)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, out)


def plot_reliability(curves: dict[str, list[dict[str, Any]]], out: Path, title: str = "") -> Path:
    """Reliability diagram of the fixes' covariances, written as PNG atomically: per run, the fraction of truths
    inside the region of each stated probability (2-D Gaussian regions, 1 to 99.9 %) against that probability; a
    calibrated covariance lies on the diagonal, an over-confident one below it. The 1-, 2- and 3-sigma levels are
    marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from peng_geo.plots import save_figure

    levels = np.concatenate([np.linspace(0.01, 0.99, 99), [0.995, 0.999]])
    fig, ax = plt.subplots(figsize=(5.2, 5.0), dpi=120)
    ax.plot([0, 100], [0, 100], color="0.6", lw=1, ls="--", label="calibrated")
    for label, recs in curves.items():
        d = np.array([r["mahalanobis"] for r in recs if r.get("mahalanobis") is not None], float)
        if not len(d):
            continue
        observed = [100.0 * np.mean(d <= mahalanobis_radius(p)) for p in levels]
        ax.plot(100 * levels, observed, lw=1.4, label=f"{label} (n={len(d)})")
    for k, p in SIGMA_LEVELS.items():
        ax.axvline(100 * p, color="0.85", lw=0.8, zorder=0)
        ax.text(100 * p, 2, f"{k} sigma", fontsize=7, rotation=90, ha="right", color="0.4")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 100)
    ax.set_xlabel("stated probability of the region (%)")
    ax.set_ylabel("truths inside the region (%)")
    ax.set_title(title or "calibration of the fixes' covariances", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    return save_figure(fig, out)


# ---------------------------------------------------------------------------------------------------- runs
#: The paper's ablation, with our ``sameview`` back end standing in for its CVGL, plus the paper's RPE variant.
ABLATION_RUNS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("CVGL only", {"stage2": "none"}),
    ("1 Pose", {"stage2": "coarse"}),
    ("2 Pose", {"use_priors": False}),
    ("Pose Priors", {}),
    ("Pose Priors, paper's relative RPE", {"refine": "relative"}),
    ("Pose Priors, no single-view poses", {"single_view_fallback": False}),
)


def crossview_settings(weights: str | Path) -> dict[str, Any]:
    """Pipeline settings of a ``crossview`` stage-1 run with the checkpoint ``weights`` (every node's tile scored,
    which suits mid-block queries better than junction tiles alone; see ``peng_geo.retrieval.crossview``)."""
    return {"retrieval": "crossview", "retrieval_config": {"weights": str(weights), "nodes": "all"}}


def evaluate_runs(city_dir: Path, runs: list[tuple[str, str, dict[str, Any]]], queries: list[Query], out: Path,
                  store_dir: Path | None = None, cache: Any = None, progress: bool = False) -> tuple[list, dict]:
    """Localise ``queries`` with each (name, label, pipeline settings) run; records go to ``out/<name>.jsonl``.
    Returns (summary rows, {name: records}).

    ``out`` is locked for the call (:func:`peng_geo.locks.exclusive_lock`): a second evaluation into the same folder
    is refused at once instead of appending every query a second time to the results files."""
    from peng_geo.locks import exclusive_lock

    with exclusive_lock(out, "the evaluation results", flag="--out"):
        return _evaluate_runs(city_dir, runs, queries, out, store_dir, cache, progress)


def _evaluate_runs(city_dir: Path, runs: list[tuple[str, str, dict[str, Any]]], queries: list[Query], out: Path,
                   store_dir: Path | None, cache: Any, progress: bool) -> tuple[list, dict]:
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG, SharedCache

    cache = cache if cache is not None else SharedCache()
    rows, curves = [], {}
    for name, label, settings in runs:
        cfg = PipelineConfig(**settings)
        pipeline = PEnG(city_dir, cfg, store_dir=store_dir, cache=cache)
        records = evaluate_queries(pipeline, queries, Path(out) / f"{file_name(name)}.jsonl", progress=progress,
                                   desc=name)
        rows.append({"run": name, "label": label, "backend": "hloc" if cfg.mode == "hloc" else cfg.retrieval,
                     **summarise(records)})
        curves[name] = records
    return rows, curves


def stage1_recall(pipeline: Any, queries: list[Query], ks: tuple[int, ...] = (1, 5, 10)) -> dict[str, float]:
    """Recall@k (percent) of stage 1 alone: a query counts when an end of its true edge is among the k best-scored
    valid junctions. Also the chance level of recall@1 (2 / number of junctions)."""
    hits = {k: 0 for k in ks}
    n = 0
    for q in queries:
        if q.truth is None or q.truth.edge is None:
            continue
        scores, _ = pipeline.stage1(q)
        e = pipeline.store.graph.edges[q.truth.edge]
        valid = np.flatnonzero(~scores.invalid)
        order = scores.nodes[valid[np.argsort(-scores.scores[valid], kind="stable")]]
        for k in ks:
            hits[k] += bool(np.isin(order[:k], [e.u, e.v]).any())
        n += 1
    out = {f"recall@{k}": 100.0 * hits[k] / max(n, 1) for k in ks}
    out["n_queries"] = n
    out["chance@1"] = 100.0 * 2.0 / max(len(pipeline.store.graph.primary_indices()), 1)
    return out


def file_name(name: str) -> str:
    """``name`` as a safe file name: runs of other characters become one dash."""
    import re
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-").lower()


def exact_metadata_city(city_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """A copy of a synthetic city whose graph.json holds the exact node positions and yaws (from its manifest)
    instead of the noisy stored ones -- the "exact metadata" condition -- with every image referenced in place
    through ``OUT/source/`` links into the original folder (nothing copied; paths inside OUT, as the confinement of
    input paths requires: :func:`peng_geo.fileio.link_source_images`). Default ``out_dir``: ``<city>-exact`` beside
    it."""
    from peng_geo.fileio import atomic_write_json, link_source_images
    from peng_geo.graph.io import save_graph
    from peng_geo.synth import load_synth_city
    from peng_geo.synth.dataset import manifest_image_paths, rename_manifest_images

    src = Path(city_dir)
    out = Path(out_dir) if out_dir is not None else src.with_name(src.name + "-exact")
    city = load_synth_city(src)
    graph = city.true_graph()
    man = json.loads((src / "manifest.json").read_text(encoding="utf-8"))
    refs = [*graph.street_images, *graph.satellite_images, *manifest_image_paths(man)]
    out.mkdir(parents=True, exist_ok=True)
    linked = link_source_images(out, src, refs, what=f"{src / 'manifest.json'}: an image path")
    graph = graph.replace_nodes(street_images=[None if p is None else linked[p] for p in graph.street_images],
                                satellite_images=[None if p is None else linked[p] for p in graph.satellite_images])
    graph.metadata["exact_metadata_of"] = str(src)
    graph.metadata["gnss_sigma_m"] = graph.metadata["yaw_sigma_deg"] = 0.0    # declared exact: no adjustment
    rename_manifest_images(man, linked)
    for n in man["nodes"]:
        exact_tilt = {k: n[k] for k in ("pitch_deg", "roll_deg") if k in n}   # a photo's stored tilt: exact too
        n["stored"] = {**n.get("stored", {}), "lat": n["lat"], "lon": n["lon"], "yaw_deg": n["yaw_deg"], **exact_tilt}
    save_graph(graph, out / "graph.json")
    atomic_write_json(out / "manifest.json", man)
    return out


# ---------------------------------------------------------------------------------------------------- drives
def drive_frames(city: Any, drive: Any, gnss_sigma_m: float = 30.0, seed: int = 0) -> list[Any]:
    """The frames (:class:`peng_geo.sequential.Frame`) of one drive of a synthetic city: each frame's image, camera,
    the drive's own compass reading and odometry, and a degraded GNSS fix (Gaussian per axis, ``gnss_sigma_m``,
    deterministic in ``seed``, the drive and the frame), with its exact truth."""
    from peng_geo.sequential import Frame

    out = []
    for k, f in enumerate(drive.frames):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 71, int(drive.id.lstrip("d") or 0), k]))
        xy = f.pose.center[:2] + rng.normal(0.0, gnss_sigma_m, 2)
        lat, lon = city.graph.frame.to_latlon(xy)
        query = Query(image=f.image, camera=f.camera, heading_deg=f.compass_deg, heading_sigma_deg=f.compass_sigma_deg,
                      gnss=GnssFix(float(lat), float(lon), gnss_sigma_m), id=f.id,
                      truth=Truth(position=f.pose.center, pose=f.pose, edge=f.edge))
        out.append(Frame(query, f.odometry, f.time_s))
    return out


def evaluate_drives(city_dir: Path, runs: list[tuple[str, str, dict[str, Any]]], drives: list[tuple[Any, list]],
                    out: Path, store_dir: Path | None = None, options: Any = None, cache: Any = None,
                    progress: bool = False) -> tuple[list, dict]:
    """Every frame of ``drives`` ((DriveTruth, frames) pairs) localised twice per run: as single images
    (``mode`` "single", resumable records ``out/<run>-single.jsonl``) and tracked along each drive (``mode``
    "sequential": :meth:`peng_geo.pipeline.PEnG.track` with ``options``; ``out/<run>-sequential-<drive>.jsonl``,
    written whole once the drive is done). The hloc-style mode has no graph to track on: single rows only.

    Each row: :func:`summarise` of its frames plus ``mode``, ``median_frame_s`` and ``mean_frame_s`` (compute per
    frame: a tracked frame that needed no vision costs only the filter), ``bad_frames`` and how many of them were
    fixed / bridged; sequential rows also ``lost_after_first_fix``, ``predicted``, ``relocalisations``,
    ``followed`` (fixes by following the previous fixed frame's points: :mod:`peng_geo.localise.follow`) and per
    drive the first fix (frame index, cumulative compute seconds). Returns (rows, {run name: records})."""
    from peng_geo.locks import exclusive_lock

    with exclusive_lock(out, "the evaluation results", flag="--out"):
        return _evaluate_drives(city_dir, runs, drives, Path(out), store_dir, options, cache, progress)


def _evaluate_drives(city_dir: Path, runs: list, drives: list, out: Path, store_dir: Path | None, options: Any,
                     cache: Any, progress: bool) -> tuple[list, dict]:
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG, SharedCache

    cache = cache if cache is not None else SharedCache()
    bad = {f.id: f.bad for drive, _ in drives for f in drive.frames if f.bad}
    queries = [fr.query for _, frames in drives for fr in frames]
    rows, curves = [], {}
    for name, label, settings in runs:
        cfg = PipelineConfig(**settings)
        peng = PEnG(city_dir, cfg, store_dir=store_dir, cache=cache)
        single = evaluate_queries(peng, queries, out / f"{file_name(name)}-single.jsonl", progress=progress,
                                  desc=f"{name} single")
        backend = "hloc" if cfg.mode == "hloc" else cfg.retrieval
        rows.append({"run": name, "label": label, "backend": backend, "mode": "single",
                     **_frame_summary(single, bad)})
        curves[f"{name} single"] = single
        if cfg.mode == "hloc":
            continue
        tracked, firsts, counts = [], [], {"relocalisations": 0, "lost_after_first_fix": 0, "followed": 0}
        for drive, frames in drives:
            recs, summary = _tracked_drive(peng, drive, frames, out / f"{file_name(name)}-sequential-{drive.id}.jsonl",
                                           options)
            tracked += recs
            firsts.append({"drive": drive.id, "first_fix_frame": summary["first_fix_frame"],
                           "first_fix_s": summary["first_fix_s"]})
            counts["relocalisations"] += summary["relocalisations"]
            counts["lost_after_first_fix"] += summary["lost_after_first_fix"]
            counts["followed"] += summary.get("followed", 0)
        rows.append({"run": name, "label": label, "backend": backend, "mode": "sequential",
                     **_frame_summary(tracked, bad), **counts,
                     "predicted": sum(r.get("tracking") == "predicted" for r in tracked), "first_fix": firsts})
        curves[f"{name} sequential"] = tracked
    return rows, curves


def _tracked_drive(peng: Any, drive: Any, frames: list, path: Path, options: Any) -> tuple[list, dict]:
    """The records of one drive tracked by ``peng`` (read back when its file is complete) and its summary."""
    from peng_geo.fileio import atomic_write_bytes
    from peng_geo.sequential import Tracker

    done = read_records(path)
    summary_path = path.with_suffix(".summary.json")
    if len(done) == len(frames) and summary_path.is_file():
        return done, json.loads(summary_path.read_text(encoding="utf-8"))
    tracker = Tracker(peng, options)
    recs = [record(loc, fr.query) for loc, fr in zip(tracker.track(frames), frames)]
    first = tracker.first_fix
    summary = {**tracker.summary(), "lost_after_first_fix": 0 if first is None else
               sum(r.get("tracking") == "lost" for r in recs[first[0]:])}
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in recs).encode("utf-8"))
    atomic_write_bytes(summary_path, json.dumps(summary).encode("utf-8"))
    return recs, summary


def _frame_summary(records: list[dict[str, Any]], bad: dict[str, str]) -> dict[str, Any]:
    """:func:`summarise` plus compute per frame (median and mean total seconds) and what became of the bad frames."""
    out = summarise(records)
    total = [r["timings"].get("total_s", 0.0) for r in records]
    out["median_frame_s"] = float(np.median(total)) if total else None
    out["mean_frame_s"] = float(np.mean(total)) if total else None
    mine = [r for r in records if r["query_id"] in bad]
    out["bad_frames"] = len(mine)
    out["bad_frames_fixed"] = sum(bool(r["success"]) and r.get("tracking", "fix") == "fix" for r in mine)
    out["bad_frames_bridged"] = sum(r.get("tracking") == "predicted" for r in mine)
    return out
