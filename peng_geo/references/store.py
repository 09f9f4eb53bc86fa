"""The reference store: everything stage 2 needs about the references, computed once (``peng-geo precompute``).

Layout of a store folder (default ``CITY/refstore``)::

    store.json              the configuration and the sha256 of the graph it was made for (a rerun with another
                            configuration or graph is refused, so a cache is never mixed)
    views/<node>.h5         one file per node: the local features of each of its views, in hloc's layout
                            (matchers.FeatureStore; entries named by heading, e.g. ``h0903``), each entry carrying
                            the view's camera and metadata pose as attributes
    crops/<view>.jpg        the perspective crops themselves (for dense matchers and for looking at)
    edges/e<k>.h5           per edge: the pose priors (relative poses of consecutive references, adjusted reference
                            poses, metric 3D points with the keypoint indices that see them, median rotations)
    index.h5                the visual-word vocabulary and the VLAD vector of every view (stage-1 ``sameview``,
                            the coarse step of stage 2, and the hloc-style mode)
    report.json             written last by a complete precompute: counts, failures, timings

Every file is written atomically and a task's file is its "done" marker, so a killed precompute resumes where it
stopped and never leaves a corrupt entry.
"""
from __future__ import annotations

import hashlib
import json
import re
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

import matchers
from matchers import FeatureStore, Features
from peng_geo.errors import ReferenceStoreError
from peng_geo.fileio import atomic_write_json
from peng_geo.graph.io import load_graph
from peng_geo.graph.model import CityGraph
from peng_geo.geo import angle_diff_deg
# The edge files' value types and their reading and writing live in edge_prior (priors.py, which computes them, and
# this module, which reads them, both import it); re-exported here, where they were first defined.
from peng_geo.references.edge_prior import (DIRECTIONS, EdgeCloud, EdgePrior, PairPrior,  # noqa: F401
                                            read_edge_prior)
from peng_geo.references.observations import MetadataAccuracy
from peng_geo.references.views import View, ViewOptions, parse_view_name
from solvers import Camera, Observations, Pose

FORMAT = "peng-geo/refstore"
VERSION = 4   # 2: edge files hold one consistent point cloud per direction (EdgeCloud); 3: the per-edge adjustment is
              # refine's (references.adjustment), so version-2 edge files hold other adjusted poses; 4: edge files
              # hold each node's adjusted covariance (the references' uncertainty every fix inherits)


@dataclass(frozen=True)
class PriorOptions:
    """How the pose priors of each edge are estimated offline (more RANSAC iterations than online)."""

    relative_method: str = "opencv-magsac"
    max_error_px: float = 1.0
    max_iterations: int = 50000
    min_inliers: int = 15
    triangulation_max_error_px: float = 3.0
    min_triangulation_angle_deg: float = 1.0
    triangulation_refine_iterations: int = 0   # Gauss-Newton steps on the pixel error after DLT (3 measured no better)
    adjust: bool = True              # adjust the edge's reference poses to the relative poses (priors.adjust_edge:
                                     # refine's adjustment on the edge; its relative-pose accuracy is AdjustOptions')
    gnss_sigma_m: float | None = None   # sigma of the metadata positions and yaws; None: as the graph declares, else
    yaw_sigma_deg: float | None = None  # MetadataAccuracy's defaults (MetadataAccuracy.resolve, see accuracy())
    attitude_sigma_deg: float | None = None   # photos' pitch and roll: this, else a camera's own sigma, else the
                                              # graph's, else the yaw's (priors.adjust_photos)
    adjust_min_inliers: int = 30     # relative poses with fewer inliers are not used by the adjustment
    view_heading_tolerance_deg: float = 45.0   # a crop stands for its node along a road (priors.chain_views) or
                                     # across a junction (refine.relative.crossing_pairs) when it faces within this
    cloud_max_span: int = 3          # the edge's cloud matches views up to this many apart along the chain ...
    min_covisibility: float = 0.05   # ... whose frusta overlap at least this much (peng_geo.references.covisibility)
    cloud_min_angle_deg: float = 0.5  # a track's widest ray angle; far points ahead of a forward-moving camera keep
                                     # their pixel evidence at ML depth (a 1 deg limit dropped them)
    bundle_adjust: bool = True       # photo edges: refine poses and cloud together, the metadata as priors, in up
    ba_passes: int = 4               # to this many passes (each rebuilds the cloud; stops when it grows < 10 %)
    ba_min_center_sigma_m: float = 0.002   # photo edges' bundle adjustment: floors of the metadata's sigmas (no
    ba_min_rotation_sigma_deg: float = 0.1  # metadata is exact; see priors.adjust_photos)
    image_chain: bool = True                # photo edges whose GNSS sigma is at least image_chain_min_sigma_m start
    image_chain_min_sigma_m: float = 0.5    # the adjustment from poses chained from the images, not the metadata
                                            # (priors.chain_from_images)

    def accuracy(self, graph: CityGraph) -> MetadataAccuracy:
        """The metadata accuracy of ``graph``'s references under these options."""
        return MetadataAccuracy.resolve(graph.metadata, self.gnss_sigma_m, self.yaw_sigma_deg,
                                       self.attitude_sigma_deg)


@dataclass(frozen=True)
class StoreConfig:
    """Everything that decides a store's content. Two stores with equal configs and graphs are interchangeable."""

    views: ViewOptions = field(default_factory=ViewOptions)
    matcher: str = "rootsift"
    matcher_config: dict = field(default_factory=lambda: {"max_keypoints": 4000})
    priors: PriorOptions = field(default_factory=PriorOptions)
    vocabulary_words: int = 64
    vocabulary_samples: int = 100_000

    def to_dict(self) -> dict[str, Any]:
        return {"views": self.views.to_dict(), "matcher": self.matcher, "matcher_config": dict(self.matcher_config),
                "priors": asdict(self.priors), "vocabulary_words": self.vocabulary_words,
                "vocabulary_samples": self.vocabulary_samples}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StoreConfig":
        v = dict(d["views"])
        v["size"] = tuple(v["size"])
        return cls(views=ViewOptions(**v), matcher=d["matcher"], matcher_config=dict(d["matcher_config"]),
                   priors=PriorOptions(**d["priors"]), vocabulary_words=int(d["vocabulary_words"]),
                   vocabulary_samples=int(d["vocabulary_samples"]))

    def make_matcher(self) -> matchers.FeatureMatcher:
        m = matchers.get_matcher(self.matcher, **self.matcher_config)
        if not isinstance(m, matchers.FeatureMatcher):
            raise ReferenceStoreError(f"matcher {self.matcher!r} does not separate extraction from matching; the "
                                      "reference store caches features, so it needs a feature matcher (sift, rootsift, "
                                      "orb, akaze, disk_lightglue)")
        return m


def safe_name(name: str) -> str:
    """A file name for ``name``: unsafe characters replaced, plus a short hash when anything was replaced (so two
    ids differing only in such characters never share a file)."""
    safe = re.sub(r"[^A-Za-z0-9_.@-]", "_", name)
    if safe != name:
        safe += "-" + hashlib.sha1(name.encode("utf-8")).hexdigest()[:8]
    return safe


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class ReferenceStore:
    """Read access to a precomputed store (``open``), and the paths the precompute writes (``create``)."""

    def __init__(self, root: Path, city: Path, graph: CityGraph, config: StoreConfig, meta: dict) -> None:
        self.root = Path(root)
        self.city = Path(city)
        self.graph = graph
        self.config = config
        self.meta = meta
        self._features: OrderedDict[str, Features] = OrderedDict()
        self._views: dict[int, list[View]] = {}
        self._edges: OrderedDict[int, EdgePrior | None] = OrderedDict()
        self._indices: OrderedDict[tuple[str, int], Any] = OrderedDict()
        self._photo_headings: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ opening
    @staticmethod
    def default_root(city: Path) -> Path:
        return Path(city) / "refstore"

    @classmethod
    def create(cls, city: str | Path, root: str | Path | None = None, config: StoreConfig | None = None) -> \
            "ReferenceStore":
        """Open the store for writing: make it, or check that the one there was made for the same graph and config."""
        city = _check_city(city)
        root = Path(root) if root is not None else cls.default_root(city)
        config = config or StoreConfig()
        config.make_matcher()  # fail now, with the registry's message, rather than in every worker
        graph_path = city / "graph.json"
        graph = load_graph(graph_path)
        meta = {"format": FORMAT, "version": VERSION, "city": str(city.resolve()),
                "graph_sha256": file_sha256(graph_path), "config": config.to_dict()}
        path = root / "store.json"
        if root.exists() and not root.is_dir():
            raise ReferenceStoreError(f"store path {root} exists and is not a folder")
        if path.is_file():
            old = _read_json(path)
            if old.get("graph_sha256") != meta["graph_sha256"]:
                raise ReferenceStoreError(f"{root} was precomputed for another graph.json (sha256 differs); use "
                                          "another --store folder or delete this one")
            if old.get("config") != json.loads(json.dumps(meta["config"])):
                raise ReferenceStoreError(f"{root} was precomputed with another configuration ({old.get('config')}); "
                                          "use another --store folder or delete this one")
        elif root.is_dir() and any(root.iterdir()):
            raise ReferenceStoreError(f"{root} is not empty and holds no store.json: refusing to write a store there")
        else:
            atomic_write_json(path, meta, indent=1)
        return cls(root, city, graph, config, meta)

    @classmethod
    def open(cls, city: str | Path, root: str | Path | None = None, require_complete: bool = True) -> \
            "ReferenceStore":
        """Open a precomputed store. Raises ReferenceStoreError when it is missing, stale or (by default) incomplete."""
        city = _check_city(city)
        root = Path(root) if root is not None else cls.default_root(city)
        path = root / "store.json"
        if not path.is_file():
            raise ReferenceStoreError(f"no reference store at {root}: run `peng-geo precompute {city}` first")
        meta = _read_json(path)
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise ReferenceStoreError(f"{path}: not a peng-geo reference store of version {VERSION}")
        graph_path = city / "graph.json"
        if file_sha256(graph_path) != meta.get("graph_sha256"):
            raise ReferenceStoreError(f"{root} was precomputed for another version of {graph_path}: rerun "
                                      f"`peng-geo precompute {city}` with a new --store folder")
        if require_complete and not (root / "report.json").is_file():
            raise ReferenceStoreError(f"the reference store {root} is incomplete (a precompute was interrupted?): "
                                      f"rerun `peng-geo precompute {city}` to finish it")
        store = cls(root, city, load_graph(graph_path), StoreConfig.from_dict(meta["config"]), meta)
        if require_complete:
            store._check_files(city)
        return store

    def missing_files(self) -> list[Path]:
        """The files a complete store must hold but this one lacks: the index, and the view file of every node and
        the prior of every edge whose task did not fail (report.json lists the failures; a failed task leaves no
        file, so it is not missing)."""
        failures = _read_json(self.report_file).get("failures", {})
        failed_nodes, failed_edges = set(failures.get("nodes", {})), set(failures.get("edges", {}))
        expected = [self.index_file]
        expected += [self.node_file(i) for i in range(self.graph.num_nodes) if str(i) not in failed_nodes]
        expected += [self.edge_file(k) for k in range(len(self.graph.edges)) if str(k) not in failed_edges]
        return [p for p in expected if not p.is_file()]

    def _check_files(self, city: Path) -> None:
        missing = self.missing_files()
        if missing:
            names = ", ".join(str(p.relative_to(self.root)) for p in missing[:3])
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise ReferenceStoreError(f"the reference store {self.root} is incomplete: {len(missing)} of its files are "
                                      f"missing ({names}{more}; deleted or moved?): rerun `peng-geo precompute {city}` "
                                      "to remake them")

    # ------------------------------------------------------------------ paths
    def node_file(self, node: int) -> Path:
        return self.root / "views" / f"{safe_name(self.graph.node_ids[node])}.h5"

    def crop_file(self, view_name: str) -> Path:
        return self.root / "crops" / f"{safe_name(view_name)}.jpg"

    def edge_file(self, edge: int) -> Path:
        return self.root / "edges" / f"e{int(edge)}.h5"

    @property
    def index_file(self) -> Path:
        return self.root / "index.h5"

    @property
    def report_file(self) -> Path:
        return self.root / "report.json"

    def street_image_path(self, node: int) -> Path | None:
        ref = self.graph.street_images[node]
        if ref is None:
            return None
        p = Path(ref)
        return p if p.is_absolute() else self.city / p

    @cached_property
    def camera_height_m(self) -> float:
        return float(self.graph.metadata.get("camera_height_m", self.config.views.camera_height_m))

    # ------------------------------------------------------------------ views and features
    def views_of(self, node: int) -> list[View]:
        """The views of ``node`` as precomputed (empty when the node has none: no image, or it failed)."""
        if node not in self._views:
            self._views[node] = self._read_views(node)
        return self._views[node]

    def _read_views(self, node: int) -> list[View]:
        path = self.node_file(node)
        if not path.is_file():
            return []
        store = FeatureStore(path)
        out = []
        for key, meta in store.metadata_many(store.names()).items():
            info = meta["config"]["view"]
            out.append(View(info["name"], node, float(info["heading_deg"]), Camera.from_dict(info["camera"]),
                            Pose.from_dict(info["pose"]), bool(info["is_crop"]),
                            tuple(info.get("distortion", (0.0, 0.0)))))
        return sorted(out, key=lambda v: v.heading_deg)

    @cached_property
    def has_photo_views(self) -> bool:
        """Whether any reference is a perspective photo (from report.json; True when a store predates the count)."""
        try:
            return int(_read_json(self.report_file).get("photo_views", 1)) > 0
        except ReferenceStoreError:
            return True

    def cloud_observations(self, cloud: EdgeCloud, renumber: np.ndarray | None = None) -> \
            tuple[list[str], Observations]:
        """The reference observations of an edge cloud: the cloud's view names (sorted) and Observations whose view
        indexes that list and whose pixels are the views' keypoints. ``renumber`` (T,) keeps only the points with an
        id >= 0 and renumbers them to it (e.g. the ones a query observes)."""
        names = sorted(cloud.keypoints)
        point, view, pixels = [], [], []
        for k, n in enumerate(names):
            ids, kps = cloud.tracks[n], cloud.keypoints[n]
            if renumber is not None:
                mine = renumber[ids] >= 0
                ids, kps = renumber[ids[mine]], kps[mine]
            point.append(ids)
            view.append(np.full(len(ids), k))
            pixels.append(self.features(self.view(n)).keypoints[kps].reshape(-1, 2))
        return names, Observations(np.concatenate(point), np.concatenate(view), np.concatenate(pixels))

    def photo_headings(self, edge: int) -> np.ndarray:
        """Viewing directions (degrees) of the photo references (not panorama crops) of ``edge``'s nodes."""
        hit = self._photo_headings.get(edge)
        if hit is None:
            e = self.graph.edges[edge]
            hit = np.array([v.heading_deg for n in (e.u, *e.secondary, e.v) for v in self.views_of(n)
                            if not v.is_crop], float)
            self._photo_headings[edge] = hit
        return hit

    def all_views(self) -> list[View]:
        return [v for i in range(self.graph.num_nodes) for v in self.views_of(i)]

    def view(self, name: str) -> View:
        node = self.graph.index_of(parse_view_name(name)[0])
        for v in self.views_of(node):
            if v.name == name:
                return v
        raise ReferenceStoreError(f"no view {name!r} in the reference store {self.root}")

    def features(self, view: View, cache_size: int = 256) -> Features:
        """Local features of ``view`` (cached in memory, least recently used dropped first)."""
        hit = self._features.get(view.name)
        if hit is not None:
            self._features.move_to_end(view.name)
            return hit
        feats = FeatureStore(self.node_file(view.node)).get(view_key(view))
        self._features[view.name] = feats
        if len(self._features) > cache_size:
            self._features.popitem(last=False)
        return feats

    def feature_index(self, view: View, checks: int, cache_size: int = 64):
        """A FLANN index over ``view``'s features (``matchers.FeatureIndex``), built once and kept in memory (least
        recently used dropped first): matching a query to a reference then costs one search instead of a KD-tree
        build per call."""
        from matchers import FeatureIndex

        key = (view.name, int(checks))
        hit = self._indices.get(key)
        if hit is None:
            hit = FeatureIndex([self.features(view)], checks=int(checks))
            self._indices[key] = hit
            if len(self._indices) > cache_size:
                self._indices.popitem(last=False)
        else:
            self._indices.move_to_end(key)
        return hit

    # ------------------------------------------------------------------ edge priors
    def edge_prior(self, edge: int, cache_size: int = 64) -> EdgePrior | None:
        """The pose priors of ``edge`` (None when the edge has fewer than two usable views)."""
        if edge in self._edges:
            self._edges.move_to_end(edge)
            return self._edges[edge]
        prior = read_edge_prior(self.edge_file(edge), edge)
        self._edges[edge] = prior
        if len(self._edges) > cache_size:
            self._edges.popitem(last=False)
        return prior

    # ------------------------------------------------------------------ index
    @cached_property
    def index(self):
        from peng_geo.references.vlad import VladIndex
        return VladIndex.load(self.index_file)

    @cached_property
    def index_views(self) -> tuple[np.ndarray, np.ndarray]:
        """Node index (V,) and heading in degrees (V,) of every view of the index, in its row order."""
        parsed = [parse_view_name(n) for n in self.index.names]
        return (np.array([self.graph.index_of(node_id) for node_id, _ in parsed], dtype=int),
                np.array([heading for _, heading in parsed], dtype=float))

    def similarities(self, vlad: np.ndarray, heading_deg: float | None = None, window_deg: float = 60.0) -> np.ndarray:
        """(V,) cosine similarity of a query's VLAD vector with every view of the index; -inf for views facing more
        than ``window_deg`` away from ``heading_deg`` when one is given."""
        sims = self.index.similarity(vlad)
        if heading_deg is None:
            return sims
        away = angle_diff_deg(self.index_views[1], heading_deg) > window_deg
        return np.where(away, -np.inf, sims)


def view_key(view: View) -> str:
    """The entry name of a view inside its node's feature file."""
    return view.name.rsplit("@", 1)[1]


def _check_city(city: str | Path) -> Path:
    city = Path(city)
    if not (city / "graph.json").is_file():
        raise ReferenceStoreError(f"{city} is not a city folder: it holds no graph.json (a city is a folder with "
                                  "graph.json and the images it references, e.g. one made by `peng-geo synth`)")
    return city


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReferenceStoreError(f"{path} is unreadable ({exc}); delete the store folder and precompute "
                                  "again") from None
    if not isinstance(doc, dict):
        raise ReferenceStoreError(f"{path} does not hold a JSON object; delete the store folder and precompute again")
    return doc
