"""Run every method on one data set: match once per matcher (cached), re-time the test queries' online work side
by side (``methods.retime_online``), choose each solver's threshold on the validation split, evaluate on the test
split, summarise into rows."""
from __future__ import annotations

import math
import re
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from benchmarks.rpe.datasets import Dataset, Item
from benchmarks.rpe.methods import (BASELINE, FEATURE_PATHS, MLE_SOLVERS, MLE_THRESHOLDS_PX, PNP_THRESHOLDS_PX,
                                    REFINED_PATHS, RELATIVE_THRESHOLDS_PX, Estimate, MatchProvider, MatcherSpec,
                                    applies, errors_of, needed_pairs, retime_online, solve)
from benchmarks.rpe.metrics import PoseErrors, pose_auc, robust_quantile, summarise


@dataclass
class RowResult:
    """One (data set, matcher, path, solver) row: the summary metrics and the per-item test errors."""

    row: dict
    errors: list[PoseErrors] = field(default_factory=list)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def has_position(items: list[Item]) -> bool:
    """Positions are estimated only where every item has two references."""
    return all(len(it.refs) >= 2 for it in items)


def score(errors: list[PoseErrors], position: bool) -> tuple[float, float]:
    """Lower is better: (median position error, -success) with positions, else (-AUC@10, -success)."""
    success = sum(math.isfinite(e.rotation_deg) for e in errors) / max(1, len(errors))
    if position:
        return robust_quantile([e.position_m for e in errors], 0.5), -success
    return -pose_auc([e.auc_error_deg for e in errors], (10.0,))[0], -success


def evaluate(items: list[Item], prov: MatchProvider, path: str, solver: str,
             threshold: float | None) -> tuple[list[Estimate], list[PoseErrors]]:
    """Solve every item; failures are kept (as infinite errors)."""
    ests = [solve(it, prov, path, solver, threshold) for it in items]
    return ests, [errors_of(it, e) for it, e in zip(items, ests)]


def choose_threshold(val: list[Item], prov: MatchProvider, path: str,
                     solver: str) -> tuple[float | None, tuple[float, float] | None]:
    """The grid value with the best :func:`score` on the validation items, and that score (None, None when there
    are none: the solver's default)."""
    if not val:
        return None, None
    grid = RELATIVE_THRESHOLDS_PX if path == "rel" else MLE_THRESHOLDS_PX if path in REFINED_PATHS \
        else PNP_THRESHOLDS_PX
    position = has_position(val)
    scored = [(score(evaluate(val, prov, path, solver, t)[1], position), t) for t in grid]
    best_score, best = min(scored)
    return best, best_score


def pick_query_size(val_scores: list[tuple[float, float] | None], budget: tuple[float, float] | None) -> int:
    """Which candidate of a query-size sweep to report, from validation only. ``val_scores``: each candidate's
    validation :func:`score` (at its chosen threshold), smallest query first; ``budget``: the baseline row's
    validation score. The smallest query no worse than the budget (the cheapest that keeps the plain approach's
    accuracy); when none is (or there is no budget or no validation), the most accurate one."""
    scored = [(s, k) for k, s in enumerate(val_scores) if s is not None]
    if not scored:
        return len(val_scores) - 1  # no validation items: the full-size query
    if budget is not None:
        within = [k for s, k in scored if s <= budget]
        if within:
            return within[0]
    return min(scored)[1]


def path_solvers(path: str, solvers: dict[str, list[str]]) -> list[str]:
    """The solvers a path runs with: relative ones for ``rel``, the seed solver(s) for ``mle``, else absolute."""
    if path == "rel":
        return solvers["relative"]
    if path in REFINED_PATHS:
        return [s for s in solvers["absolute"] if s in MLE_SOLVERS] or solvers["absolute"][:1]
    return solvers["absolute"]


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


def run_dataset(ds: Dataset, specs: list[MatcherSpec], solvers: dict[str, list[str]], paths: tuple[str, ...],
                cache_root: Path, log: Callable[[str], None] = print) -> list[RowResult]:
    """Every matcher (baseline first) x path x solver on ``ds``; returns its rows. A query-size sweep spec
    (``MatcherSpec.query_scales``) gives one row per (path, solver): the candidate chosen on validation
    (:func:`pick_query_size`), its ``query_px`` in the row."""
    views = {v.name: v for it in ds.items for v in (it.query, *it.refs)}
    cache_dir = cache_root / _safe(ds.notes.get("cache", ds.name))
    test_items = ds.split("test")
    # The baseline's solver follows its dispatch (solve_baseline): one reference -> relative pose, else PnP.
    one_reference = all(len(it.refs) == 1 for it in ds.items)
    position = has_position(ds.items)
    queries = {it.query.name for it in ds.items}
    references = {r.name for it in ds.items for r in it.refs}
    long_side = max(max(it.query.camera.width, it.query.camera.height) for it in ds.items)
    expanded = []
    for spec in specs:
        if (spec.query_config or spec.query_scales) and queries & references:
            # The feature store holds one version per image name: a query-only config cannot hold for an image
            # that is also some other item's reference (Strecha's triplets and pairs).
            log(f"  [{ds.name}] {spec.label}: skipped (its queries are also references here, and it extracts "
                "queries differently)")
            continue
        expanded += spec.sweep_members(long_side) if spec.query_scales else [spec]
    work = []
    for spec in [BASELINE, *expanded]:
        combos = [(("baseline", "opencv-essential") if one_reference else ("baseline", "pycolmap"))] \
            if spec is BASELINE else [(p, s) for p in paths for s in path_solvers(p, solvers)]
        combos = [(p, s) for p, s in combos if any(applies(it, p) for it in ds.items)]
        start = time.perf_counter()
        prov = MatchProvider(spec, cache_dir)
        if not prov.feature_based and any(p in FEATURE_PATHS for p, _ in combos):
            log(f"  [{ds.name}] {spec.label}: {', '.join(p for p in FEATURE_PATHS if p in paths)} not applicable "
                "(a dense matcher has no descriptors per keypoint)")
            combos = [(p, s) for p, s in combos if p not in FEATURE_PATHS]
        if not combos:
            continue
        pairs = [pr for it in ds.items for p, _ in combos if applies(it, p) for pr in needed_pairs(it, p)]
        prov.prepare(views, pairs, queries=queries)
        log(f"  [{ds.name}] {spec.label}: {len(set(pairs))} pairs ready in {time.perf_counter() - start:.1f} s")
        work.append((spec, prov, combos))
    start = time.perf_counter()
    retime_online(test_items, [(prov, sorted({p for p, _ in combos})) for _, prov, combos in work], views)
    log(f"  [{ds.name}] online work of {len(test_items)} test queries re-timed side by side in "
        f"{time.perf_counter() - start:.1f} s")
    results = []
    sweeps: dict[str, list[tuple[MatcherSpec, MatchProvider]]] = {}
    for spec, prov, combos in work:
        if spec.family:  # reported once per (path, solver) below, as the member chosen on validation
            sweeps.setdefault(spec.family, []).append((spec, prov))
            continue
        for path, solver in combos:
            val = [it for it in ds.split("val") if applies(it, path)]
            threshold = None if spec is BASELINE else choose_threshold(val, prov, path, solver)[0]
            results.append(_row(ds, spec.label, prov, path, solver, threshold, len(val), position))
    if sweeps:
        budget = _baseline_val_score(ds, next((w for w in work if w[0] is BASELINE), None), position)
        for family, members in sweeps.items():
            for path, solver in next(c for s, _, c in work if s.family == family):
                val = [it for it in ds.split("val") if applies(it, path)]
                chosen = [choose_threshold(val, prov, path, solver) for _, prov in members]
                k = pick_query_size([sc for _, sc in chosen], budget)
                spec, prov = members[k]
                log(f"  [{ds.name}] {family} / {path} / {solver}: query {spec.query_px} px (validation "
                    + ", ".join(f"{s.query_px}: {_fmt_score(sc)}" for (s, _), (_, sc) in zip(members, chosen))
                    + f"; baseline {_fmt_score(budget)})")
                results.append(_row(ds, family, prov, path, solver, chosen[k][0], len(val), position,
                                    query_px=spec.query_px))
    return results


def _row(ds: Dataset, label: str, prov: MatchProvider, path: str, solver: str, threshold: float | None,
         n_val: int, position: bool, query_px: int | None = None) -> RowResult:
    """Evaluate one (matcher, path, solver) at its threshold on the test split and summarise it."""
    test = [it for it in ds.split("test") if applies(it, path)]
    ests, errs = evaluate(test, prov, path, solver, threshold)
    row = {"dataset": ds.name, "matcher": label, "solver": solver, "path": path, **summarise(errs, position),
           "median_match_s": _median([e.match_s for e in ests]),
           "median_solve_s": _median([e.solve_s for e in ests]),
           "median_offline_s": _median([e.offline_s for e in ests]),
           "threshold_px": threshold, "n_val": n_val, "query_px": query_px}
    return RowResult(row, errs)


def _baseline_val_score(ds: Dataset, baseline_work: tuple | None, position: bool) -> tuple[float, float] | None:
    """The baseline row's validation score (the budget of query-size sweeps); None without a baseline row or
    validation items."""
    if baseline_work is None:
        return None
    _, prov, combos = baseline_work
    path, solver = combos[0]
    val = [it for it in ds.split("val") if applies(it, path)]
    return score(evaluate(val, prov, path, solver, None)[1], position) if val else None


def _fmt_score(value: tuple[float, float] | None) -> str:
    """A validation score for the log: the median position error (cm) or AUC@10, and the success rate."""
    if value is None:
        return "-"
    first, success = value
    shown = f"{first * 100:.2f} cm" if first >= 0 else f"AUC@10 {-first:.1f}"
    return f"{shown} ({-success:.0%})"
