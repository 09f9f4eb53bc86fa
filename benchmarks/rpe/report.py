"""Outputs of the relative pose benchmark: Markdown tables, results.json / results.csv, CDF plots."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from benchmarks.rpe.runner import RowResult

JSON_FIELDS = ("dataset", "matcher", "solver", "path", "n", "success_rate", "median_pos_err_m",
               "median_rot_err_deg", "auc5", "auc10", "auc20", "median_match_s", "median_solve_s")
CSV_FIELDS = JSON_FIELDS[:6] + ("p90_pos_err_m", "top_025m", "top_1m", "top_5m") + JSON_FIELDS[6:] + \
    ("median_offline_s", "threshold_px", "n_val", "query_px")


def _clean(value: object) -> object:
    """JSON-safe: inf / NaN -> None (more than half failed, or not estimated)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def method_label(row: dict) -> str:
    """``matcher / path / solver`` (a query-size sweep's matcher with the query size chosen: ``sift-qval@400``)."""
    if row["matcher"] == "baseline":
        return "baseline"
    matcher = f"{row['matcher']}@{row['query_px']}" if row.get("query_px") else row["matcher"]
    return f"{matcher} / {row['path']} / {row['solver']}"


def baseline_of(rows: list[dict], dataset: str) -> dict | None:
    return next((r for r in rows if r["dataset"] == dataset and r["matcher"] == "baseline"), None)


def total_s(row: dict) -> float:
    return row["median_match_s"] + row["median_solve_s"]


def _fmt_m(v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if math.isinf(v):
        return "inf"
    return f"{v * 100:.2f} cm" if v < 1.0 else f"{v:.2f} m"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}"


def markdown_table(rows: list[dict], dataset: str) -> str:
    """The rows of one data set, most accurate first (median position error, else AUC@10), with ratios to the
    baseline row of the same run (error / baseline error; baseline time / time)."""
    mine = [r for r in rows if r["dataset"] == dataset]
    base = baseline_of(rows, dataset)
    positional = any(r["median_pos_err_m"] is not None for r in mine)
    key = (lambda r: (r["median_pos_err_m"] if r["median_pos_err_m"] is not None else math.inf, -r["auc10"])) \
        if positional else (lambda r: -r["auc10"])
    head = ("| method | n | success | median pos | p90 pos | Top-0.25m/1m/5m % | median rot | AUC@5/10/20 | "
            "match s | solve s | offline s | err / baseline | speed-up |")
    lines = [head, "|" + "---|" * 13]
    for r in sorted(mine, key=key):
        ratio = speed = "-"
        if base is not None and r["median_pos_err_m"] is not None and base["median_pos_err_m"] not in (None, 0.0):
            ratio = f"{r['median_pos_err_m'] / base['median_pos_err_m']:.2f}" if \
                math.isfinite(r["median_pos_err_m"]) and math.isfinite(base["median_pos_err_m"]) else "-"
        if base is not None and total_s(r) > 0:
            speed = f"{total_s(base) / total_s(r):.2f}x"
        tops = "/".join(_pct(r[k]) for k in ("top_025m", "top_1m", "top_5m"))
        lines.append(f"| {method_label(r)} | {r['n']} | {100 * r['success_rate']:.0f} % | "
                     f"{_fmt_m(r['median_pos_err_m'])} | {_fmt_m(r['p90_pos_err_m'])} | {tops} | "
                     f"{r['median_rot_err_deg']:.3f} | {r['auc5']:.1f}/{r['auc10']:.1f}/{r['auc20']:.1f} | "
                     f"{r['median_match_s']:.3f} | {r['median_solve_s']:.3f} | "
                     f"{r.get('median_offline_s', 0.0):.3f} | {ratio} | {speed} |")
    return "\n".join(lines)


def highlights(rows: list[dict], dataset: str) -> dict:
    """Most accurate row, and the fastest row whose median error is at or below the baseline's."""
    mine = [r for r in rows if r["dataset"] == dataset and r["median_pos_err_m"] is not None
            and math.isfinite(r["median_pos_err_m"])]
    base = baseline_of(rows, dataset)
    if not mine or base is None:
        return {}
    best = min(mine, key=lambda r: r["median_pos_err_m"])
    ok = [r for r in mine if r["matcher"] != "baseline" and base["median_pos_err_m"] is not None
          and r["median_pos_err_m"] <= base["median_pos_err_m"]]
    fastest = min(ok, key=total_s) if ok else None
    out = {"most_accurate": method_label(best), "most_accurate_err_m": best["median_pos_err_m"],
           "baseline_err_m": base["median_pos_err_m"], "baseline_total_s": total_s(base),
           "accuracy_gain": (base["median_pos_err_m"] / best["median_pos_err_m"]) if best["median_pos_err_m"]
           and base["median_pos_err_m"] is not None else None}
    if fastest is not None:
        out.update(fastest_at_baseline_error=method_label(fastest), fastest_err_m=fastest["median_pos_err_m"],
                   fastest_total_s=total_s(fastest), speed_up=total_s(base) / total_s(fastest))
    return out


def write_outputs(out: Path, results: list[RowResult], unavailable: dict, meta: dict) -> None:
    """results.json (the issue's schema + extra fields), results.csv, cdf_<dataset>.png."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row for r in results]
    json_rows = [{k: _clean(r.get(k)) for k in JSON_FIELDS} | {k: _clean(r.get(k)) for k in CSV_FIELDS
                                                                 if k not in JSON_FIELDS} for r in rows]
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    doc = {"rows": json_rows, "unavailable": unavailable, "meta": meta,
           "highlights": {d: {k: _clean(v) for k, v in highlights(rows, d).items()} for d in datasets}}
    from peng_geo.fileio import atomic_write_json
    atomic_write_json(out / "results.json", doc, indent=1)
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _clean(r.get(k)) for k in CSV_FIELDS})
    for d in datasets:
        plot_cdf(out / f"cdf_{d}.png", [r for r in results if r.row["dataset"] == d], d)


def plot_cdf(path: Path, results: list[RowResult], dataset: str, max_lines: int = 8) -> None:
    """Position-error CDF (log x) of the baseline and the best row of each matcher / path (no-op without
    positions)."""
    rows = [r for r in results if r.row["median_pos_err_m"] is not None]
    if not rows:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    pick: dict[tuple, RowResult] = {}
    for r in rows:
        key = (r.row["matcher"], r.row["path"])
        if key not in pick or (r.row["median_pos_err_m"] or math.inf) < (pick[key].row["median_pos_err_m"] or math.inf):
            pick[key] = r
    chosen = sorted(pick.values(), key=lambda r: (r.row["matcher"] != "baseline", r.row["median_pos_err_m"]))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in chosen[:max_lines]:
        e = np.sort([x.position_m for x in r.errors])
        y = np.arange(1, len(e) + 1) / len(e)
        ax.step(np.clip(e, 1e-4, 1e4), y, where="post", label=method_label(r.row),
                lw=2.2 if r.row["matcher"] == "baseline" else 1.2, color="k" if r.row["matcher"] == "baseline"
                else None)
    ax.set_xscale("log")
    ax.set_xlabel("position error (m), failures at the right edge")
    ax.set_ylabel("fraction of test queries")
    ax.set_ylim(0, 1)
    ax.set_title(f"{dataset}: position error CDF")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    import io
    from peng_geo.fileio import atomic_write_bytes
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
