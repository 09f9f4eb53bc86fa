"""``peng-geo precompute CITY``: build the reference store (see :mod:`peng_geo.references.store`).

Three phases, each a set of independent tasks whose output file is its "done" marker (so a rerun after a kill redoes
only what is missing, and a half-written file is never trusted: every file is renamed into place once complete):

1. per node: perspective crops at the canonical headings (or the photo itself), local features -> ``views/<node>.h5``
2. per edge: pose priors (relative poses, adjustment, metric points, median rotation) -> ``edges/e<k>.h5``
3. once: the visual-word vocabulary and every view's VLAD vector -> ``index.h5``; then ``report.json``.

Phases 1 and 2 run on ``workers`` local processes, or on a ``dask.distributed`` cluster (``scheduler="local"`` starts a
LocalCluster, any other string is a scheduler address; the store folder must then be on a file system every worker
sees). A task that fails (a corrupt panorama, say) is reported in ``report.json`` and retried by the next run; it does
not stop the others.
"""
from __future__ import annotations

import time
import traceback
from contextlib import ExitStack
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np

from matchers import FeatureStore
from peng_geo.errors import EXPECTED_ERRORS, ReferenceStoreError, SchedulerError, UsageError, strict_from_env
from peng_geo.fileio import atomic_path, atomic_write_json, remove_stale_temporaries
from peng_geo.imagery import load_image, perspective_crop, save_image
from peng_geo.numbers import is_integer
from peng_geo.references.store import ReferenceStore, StoreConfig, view_key
from peng_geo.references.views import ViewOptions, views_of_node
# The dask scheduler checks live in a light module (the CLI runs them before importing this one); re-exported here.
from peng_geo.scheduler import check_scheduler, connect_scheduler, parse_scheduler, scheduler_session  # noqa: F401
# The task runner, shared with refine; re-exported here under its old name.
from peng_geo.tasks import run_tasks  # noqa: F401


# ---------------------------------------------------------------------------------------------------- tasks
@lru_cache(maxsize=4)
def _worker_store(city: str, root: str) -> tuple[ReferenceStore, Any]:
    """One store handle and matcher per worker process (tasks only carry paths and indices)."""
    store = ReferenceStore.open(city, root, require_complete=False)
    return store, store.config.make_matcher()


def node_task(city: str, root: str, node: int) -> tuple[str, int, float, str]:
    """Crops and features of one node. Returns ("node", node, seconds, error message or '')."""
    start = time.perf_counter()
    try:
        store, matcher = _worker_store(city, root)
        compute_node(store, matcher, node)
        return "node", node, time.perf_counter() - start, ""
    except Exception as exc:  # one bad image must not stop the city; a bug is a failure too, named as one
        return "node", node, time.perf_counter() - start, task_failure(exc)


def edge_task(city: str, root: str, edge: int) -> tuple[str, int, float, str]:
    """Pose priors of one edge. Returns ("edge", edge, seconds, error message or '')."""
    from peng_geo.references.edge_prior import write_edge_prior
    from peng_geo.references.priors import compute_edge_prior

    start = time.perf_counter()
    try:
        store, matcher = _worker_store(city, root)
        write_edge_prior(store.edge_file(edge), compute_edge_prior(store, matcher, edge))
        return "edge", edge, time.perf_counter() - start, ""
    except Exception as exc:
        return "edge", edge, time.perf_counter() - start, task_failure(exc)


def task_failure(exc: Exception) -> str:
    """The failure message of a precompute task: an expected error (a bad image, a degenerate edge) as its type and
    message; anything else as ``internal error: ...`` with where it was raised, so that a bug is not read as bad
    input. Under :data:`~peng_geo.errors.STRICT_ENV` a bug is raised instead (the test suite)."""
    if isinstance(exc, EXPECTED_ERRORS):
        return f"{type(exc).__name__}: {exc}"
    if strict_from_env():
        raise exc
    where = traceback.extract_tb(exc.__traceback__)[-1]
    return f"internal error: {type(exc).__name__}: {exc} (at {Path(where.filename).name}:{where.lineno})"


def compute_node(store: ReferenceStore, matcher: Any, node: int) -> None:
    """Write ``views/<node>.h5`` (and the crops) for one node."""
    path = store.street_image_path(node)
    if path is None:
        raise ReferenceStoreError(f"node {store.graph.node_ids[node]!r} has no street image")
    image = load_image(path)
    h, w = image.shape[:2]
    opts: ViewOptions = store.config.views
    entries, metas = {}, {}
    for view in views_of_node(store.graph, node, opts, (w, h)):
        if view.is_crop:
            crop = perspective_crop(image, float(store.graph.yaw_deg[node]), opts.fov_deg, view.heading_deg,
                                    size=opts.size).image
        else:
            crop = undistorted(image, view)
        save_image(store.crop_file(view.name), crop, jpeg_quality=90)
        entries[view_key(view)] = matcher.extract(crop)
        metas[view_key(view)] = {"name": view.name, "heading_deg": view.heading_deg, "is_crop": view.is_crop,
                                 "camera": view.camera.to_dict(), "pose": view.pose.to_dict(),
                                 "distortion": list(view.distortion)}
    # One file per node, written in one atomic replace: present means complete.
    with atomic_path(store.node_file(node)) as tmp:
        fs = FeatureStore(tmp)
        for key, feats in entries.items():
            fs.put(key, feats, meta={"matcher": matcher.name, "config": {"matcher": matcher.config.to_dict(),
                                                                         "view": metas[key]}})


def undistorted(image: np.ndarray, view: Any) -> np.ndarray:
    """The photo with its radial distortion (OpenCV k1, k2) removed, keeping the view's pinhole K: the features and
    every later step then see an ideal pinhole camera. The photo itself when it has no distortion."""
    from peng_geo.imagery import undistort_photo
    return undistort_photo(image, view.camera, *view.distortion)


# ---------------------------------------------------------------------------------------------------- the job
#: The largest crop side accepted (pixels): 4096 x 4096 crops already hold ~16 M pixels per view; beyond that the
#: crops no longer fit the workers' memory (a 100000 x 100000 crop asks for 30 GB) and features get no better.
MAX_CROP_SIDE = 4096


def check_view_size(size: Any) -> tuple[int, int]:
    """``size`` (W, H) of the crops as two integers in [32, :data:`MAX_CROP_SIDE`], else UsageError naming --size."""
    try:
        w, h = size
        ok = all(is_integer(v) and 32 <= v <= MAX_CROP_SIDE for v in (w, h))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UsageError(f"{{name}} must be two integers (W, H) from 32 to {MAX_CROP_SIDE} pixels, got {size!r}",
                         argument="config.views.size", flag="--size")
    return int(w), int(h)


def precompute(city: str | Path, store_dir: str | Path | None = None, config: StoreConfig | None = None,
               workers: int = 1, scheduler: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Build (or finish) the reference store of ``city``; returns the report also written to ``report.json``.

    Everything that can be checked is checked before anything is written: ``workers``, the crop size, and the
    ``scheduler`` (reached and handshaken with a timeout, :func:`check_scheduler`). The store is then locked for this
    process (:func:`peng_geo.locks.exclusive_lock`): a second precompute of the same store is refused at once."""
    from peng_geo.locks import exclusive_lock

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ReferenceStoreError(f"workers must be a positive integer, got {workers!r}")
    if config is not None:
        check_view_size(config.views.size)
    scheduler = check_scheduler(scheduler)
    t0 = time.perf_counter()
    store = ReferenceStore.create(city, store_dir, config)
    with ExitStack() as stack:
        stack.enter_context(exclusive_lock(store.root, "the reference store", flag="--store"))
        client = stack.enter_context(scheduler_session(scheduler, workers)) if scheduler is not None else None
        return _precompute_locked(store, city, workers, client, progress, t0)


def _precompute_locked(store: ReferenceStore, city: str | Path, workers: int, scheduler: Any, progress: bool,
                       t0: float) -> dict[str, Any]:
    store.report_file.unlink(missing_ok=True)
    # A run killed inside a write leaves its temporary behind (the lock says no live writer owns one now).
    for folder in (store.root, store.root / "views", store.root / "edges", store.root / "crops"):
        remove_stale_temporaries(folder)
    city_s, root_s = str(store.city), str(store.root)
    g = store.graph
    report: dict[str, Any] = {"nodes": g.num_nodes, "edges": len(g.edges), "failures": {}, "timings": {}}

    todo_nodes = [(city_s, root_s, i) for i in range(g.num_nodes) if not store.node_file(i).is_file()]
    report["failures"]["nodes"] = _phase(node_task, todo_nodes, workers, scheduler, progress, "views", report)
    todo_edges = [(city_s, root_s, k) for k in range(len(g.edges)) if not store.edge_file(k).is_file()]
    report["failures"]["edges"] = _phase(edge_task, todo_edges, workers, scheduler, progress, "edge priors", report)

    t = time.perf_counter()
    store = ReferenceStore.open(city, store.root, require_complete=False)
    views = store.all_views()
    if not store.index_file.is_file():
        build_index(store, views)
    report["timings"]["index_s"] = time.perf_counter() - t
    report["views"] = len(views)
    report["photo_views"] = sum(not v.is_crop for v in views)
    report["computed"] = {"nodes": len(todo_nodes), "edges": len(todo_edges)}
    report["assumptions"] = city_assumptions(store)
    report["unusable_edges"] = unusable_edges(store)
    report["outlier_nodes"] = g.outlier_nodes()   # probable wrong positions: said now, not after every query fails
    report["timings"]["total_s"] = time.perf_counter() - t0
    if not views:
        raise ReferenceStoreError(f"no reference view could be made for {city}: {report['failures']}")
    atomic_write_json(store.report_file, report, indent=1)
    return report


def city_assumptions(store: ReferenceStore) -> dict[str, dict[str, Any]]:
    """Every assumption the store's views rest on, once per kind: {kind: {"views": how many, "what": sentence,
    "nodes": up to 5 example node ids}} (``peng_geo.references.views.view_assumptions``)."""
    from peng_geo.references.views import view_assumptions
    out: dict[str, dict[str, Any]] = {}
    for node in range(store.graph.num_nodes):
        views = store.views_of(node)
        if not views:
            continue
        for kind, text in view_assumptions(store.graph, node, store.config.views, not views[0].is_crop).items():
            entry = out.setdefault(kind, {"views": 0, "what": text, "nodes": []})
            entry["views"] += len(views)
            if len(entry["nodes"]) < 5:
                entry["nodes"].append(store.graph.node_ids[node])
    return out


def unusable_edges(store: ReferenceStore) -> list[dict[str, Any]]:
    """The edges (and directions) stage 2 cannot use: fewer than two reference views, or no consistent structure,
    each with the reason, so that precompute can say so instead of every query failing later."""
    from peng_geo.references.store import DIRECTIONS
    out = []
    for k in range(len(store.graph.edges)):
        try:
            prior = store.edge_prior(k)
        except ReferenceStoreError as exc:
            out.append({"edge": k, "direction": None, "reason": str(exc)})
            continue
        if prior is None:
            out.append({"edge": k, "direction": None, "reason": "edge prior missing (its task failed)"})
            continue
        for d in DIRECTIONS:
            n_views = len(prior.chain_views[d])
            cloud = prior.clouds.get(d)
            n_points = 0 if cloud is None else len(cloud.points3D)
            if n_views < 2 or n_points < 12:
                out.append({"edge": k, "direction": d, "views": n_views, "points": n_points,
                            "reason": f"{n_views} usable reference view(s) and {n_points} triangulated points "
                                      "(2 views and 12 points are needed)"})
    return out


def _phase(fn: Callable[..., tuple], args: list[tuple], workers: int, scheduler: Any, progress: bool,
           desc: str, report: dict) -> dict[str, str]:
    t = time.perf_counter()
    failures, seconds = {}, []
    for _, index, secs, error in run_tasks(fn, args, workers, scheduler, progress, desc):
        seconds.append(secs)
        if error:
            failures[str(index)] = error
    report["timings"][f"{desc.replace(' ', '_')}_s"] = time.perf_counter() - t
    report["timings"][f"{desc.replace(' ', '_')}_per_task_s"] = float(np.median(seconds)) if seconds else 0.0
    return failures


def build_index(store: ReferenceStore, views: list) -> None:
    """Train the vocabulary on a sample of every view's descriptors and write every view's VLAD vector."""
    from peng_geo.references.vlad import VladIndex, train_vocabulary, vlad

    cfg = store.config
    rng = np.random.default_rng(0)
    per_view = max(1, cfg.vocabulary_samples // max(1, len(views)))
    sample = []
    for v in views:
        d = store.features(v).descriptors
        if len(d):
            sample.append(d[rng.choice(len(d), size=min(per_view, len(d)), replace=False)])
    if not sample:
        raise ReferenceStoreError("the reference views have no features: cannot train a vocabulary")
    vocabulary = train_vocabulary(np.concatenate(sample).astype(np.float32), cfg.vocabulary_words)
    vectors = np.stack([vlad(store.features(v).descriptors.astype(np.float32), vocabulary) for v in views])
    VladIndex(vocabulary, [v.name for v in views], vectors).save(store.index_file)
