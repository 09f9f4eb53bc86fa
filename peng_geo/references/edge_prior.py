"""An edge's pose priors (``edges/e<k>.h5`` of the reference store): the value types and the file's reading and
writing. Computed by :mod:`peng_geo.references.priors`, read through
:meth:`peng_geo.references.store.ReferenceStore.edge_prior`; both import this module (neither imports the other's
work through it)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from peng_geo.errors import ReferenceStoreError, SolverInputError
from peng_geo.fileio import atomic_path
from solvers import Pose

DIRECTIONS = ("forward", "backward")   # facing u -> v along an edge, and v -> u


@dataclass(frozen=True)
class PairPrior:
    """Geometry between two consecutive references of an edge, facing one way.

    ``relative``: cam_b-from-cam_a (unit translation) from RANSAC, None when it failed; ``num_inliers`` its support.
    ``points3D`` (M, 3): metric points (local frame) triangulated with the adjusted poses; ``index_a``/``index_b``
    (M,): the keypoint index of each point in view a's and view b's features.
    """

    view_a: str
    view_b: str
    relative: Pose | None
    num_inliers: int
    points3D: np.ndarray
    index_a: np.ndarray
    index_b: np.ndarray


@dataclass(frozen=True)
class EdgeCloud:
    """One consistent structure of an edge's references (facing one way): maximum-likelihood points of multi-view
    tracks over every covisible pair of views, triangulated with the adjusted poses (``solvers.tracks``).

    ``points3D`` (T, 3) metric points (local frame); ``keypoints[view]`` (K,) the keypoint indices of that view that
    observe a point and ``tracks[view]`` (K,) which point each observes; ``pairs`` the (view a, view b) pairs whose
    matches built the tracks."""

    points3D: np.ndarray
    keypoints: dict[str, np.ndarray]
    tracks: dict[str, np.ndarray]
    pairs: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class EdgePrior:
    """The pose priors of one edge: per direction, the views along it in chain order (u to v), their adjusted poses,
    the pairs of consecutive views (relative poses, for refinement), the edge's consistent point cloud (what stage 2
    localises against), the median rotation (the paper's zeta_r^E) and, per node of the edge, the covariance (3, 3)
    of its adjusted (x, y metres, yaw degrees): how far the references a fix stands on may be off
    (:mod:`peng_geo.localise.uncertainty`)."""

    edge: int
    chain_views: dict[str, list[str]]
    poses: dict[str, Pose]
    pairs: dict[str, list[PairPrior]]
    median_rotation: dict[str, np.ndarray | None]
    adjustment: dict[str, Any]
    clouds: dict[str, EdgeCloud | None] = field(default_factory=dict)
    node_covariance: dict[int, np.ndarray] = field(default_factory=dict)


def write_edge_prior(path: Path, prior: EdgePrior) -> None:
    """Write atomically (:func:`peng_geo.fileio.atomic_path`)."""
    import h5py

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h:
            h.attrs["edge"] = prior.edge
            h.attrs["adjustment"] = json.dumps(prior.adjustment)
            names = sorted(prior.poses)
            g = h.create_group("poses")
            g.create_dataset("names", data=np.array(names, dtype=object), dtype=h5py.string_dtype())
            g.create_dataset("R", data=np.array([prior.poses[n].R for n in names]).reshape(-1, 3, 3))
            g.create_dataset("t", data=np.array([prior.poses[n].t for n in names]).reshape(-1, 3))
            for d in DIRECTIONS:
                gd = h.create_group(d)
                gd.attrs["views"] = json.dumps(prior.chain_views[d])
                if prior.median_rotation[d] is not None:
                    gd.create_dataset("median_R", data=prior.median_rotation[d])
                for k, p in enumerate(prior.pairs[d]):
                    gp = gd.create_group(f"pair{k:03d}")
                    gp.attrs["view_a"], gp.attrs["view_b"], gp.attrs["num_inliers"] = p.view_a, p.view_b, p.num_inliers
                    if p.relative is not None:
                        gp.create_dataset("R", data=p.relative.R)
                        gp.create_dataset("t", data=p.relative.t)
                    gp.create_dataset("points3D", data=p.points3D)
                    gp.create_dataset("index_a", data=p.index_a.astype(np.int64))
                    gp.create_dataset("index_b", data=p.index_b.astype(np.int64))
                cloud = prior.clouds.get(d)
                if cloud is not None:
                    _write_cloud(gd.create_group("cloud"), cloud)
            nodes = sorted(prior.node_covariance)
            gu = h.create_group("uncertainty")
            gu.create_dataset("nodes", data=np.array(nodes, dtype=np.int64))
            gu.create_dataset("covariance", data=np.array([prior.node_covariance[n] for n in nodes],
                                                          float).reshape(-1, 3, 3))


def read_edge_prior(path: Path, edge: int) -> EdgePrior | None:
    """Read an edge file; None when absent. A corrupt file raises ReferenceStoreError naming it."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as h:
            g = h["poses"]
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in g["names"][()]]
            poses = {n: Pose(R, t) for n, R, t in zip(names, g["R"][()], g["t"][()])}
            chain, pairs, median, clouds = {}, {}, {}, {}
            for d in DIRECTIONS:
                gd = h[d]
                chain[d] = json.loads(gd.attrs["views"])
                median[d] = np.asarray(gd["median_R"][()]) if "median_R" in gd else None
                pairs[d] = []
                for key in sorted(k for k in gd.keys() if k.startswith("pair")):
                    gp = gd[key]
                    rel = Pose(gp["R"][()], gp["t"][()]) if "R" in gp else None
                    pairs[d].append(PairPrior(str(gp.attrs["view_a"]), str(gp.attrs["view_b"]), rel,
                                              int(gp.attrs["num_inliers"]), np.asarray(gp["points3D"][()]),
                                              np.asarray(gp["index_a"][()]), np.asarray(gp["index_b"][()])))
                clouds[d] = _read_cloud(gd["cloud"]) if "cloud" in gd else None
            adjustment = json.loads(h.attrs["adjustment"])
            gu = h["uncertainty"]
            node_cov = {int(n): np.asarray(c, float) for n, c in zip(gu["nodes"][()], gu["covariance"][()])}
    except (OSError, KeyError, ValueError, SolverInputError) as exc:   # h5py's, json's; a pose of the wrong shape
        raise ReferenceStoreError(f"edge prior file {path} is unreadable ({type(exc).__name__}: {exc}); delete it and "
                                  "rerun the precompute to rebuild it") from None
    return EdgePrior(edge, chain, poses, pairs, median, adjustment, clouds, node_cov)


def _write_cloud(g: Any, cloud: EdgeCloud) -> None:
    names = sorted(cloud.keypoints)
    g.attrs["views"] = json.dumps(names)
    g.attrs["pairs"] = json.dumps([list(p) for p in cloud.pairs])
    g.create_dataset("points3D", data=np.asarray(cloud.points3D, float).reshape(-1, 3))
    for k, n in enumerate(names):
        g.create_dataset(f"keypoints{k:03d}", data=cloud.keypoints[n].astype(np.int64))
        g.create_dataset(f"tracks{k:03d}", data=cloud.tracks[n].astype(np.int64))


def _read_cloud(g: Any) -> EdgeCloud:
    names = json.loads(g.attrs["views"])
    points = np.asarray(g["points3D"][()], float).reshape(-1, 3)
    keypoints = {n: np.asarray(g[f"keypoints{k:03d}"][()]) for k, n in enumerate(names)}
    tracks = {n: np.asarray(g[f"tracks{k:03d}"][()]) for k, n in enumerate(names)}
    if any(len(t) and (t.min() < 0 or t.max() >= len(points)) for t in tracks.values()):
        raise ValueError("a cloud track index is out of range")
    return EdgeCloud(points, keypoints, tracks, tuple(tuple(p) for p in json.loads(g.attrs["pairs"])))
