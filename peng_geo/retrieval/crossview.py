"""``crossview``: stage 1 as the paper does it -- the query's street embedding against satellite embeddings of the
junctions (two ConvNeXt encoders, 768-d, L2-normalised, cosine similarity; :mod:`peng_geo.crossview`).

Configuration (``PipelineConfig(retrieval="crossview", retrieval_config={...})``):

* ``weights`` (required): a local checkpoint, ``.safetensors`` (from ``peng-geo train-crossview`` or
  ``peng_geo.crossview.convert_backbone``) or a torch file read with ``weights_only=True``. Nothing is downloaded.
* ``device``: ``"auto"`` (CUDA when present, else CPU), ``"cpu"``, ``"cuda"``. ``batch_size``: tiles per forward pass.
* ``nodes``: ``"primary"`` (the paper: junction tiles only) or ``"all"`` (every node with a tile; an edge then scores
  the best of its nodes and a junction the best of its edges, as ``sameview`` does -- better for mid-block queries).
* ``rotations``: for heading-aligned checkpoints, how many tile headings the index holds (default 8, every 45 deg);
  a query with a compass heading uses the nearest one, a query without one the best over all.
* ``index_path``: where the satellite index lives (default ``<store>/crossview/<weights sha>-<nodes>-r<rotations>.h5``,
  beside the graph). It records the graph's and the weights' sha256 and is rebuilt when either changes; a place that
  cannot be written only loses the cache (the index is then kept in memory).
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from dataclasses import dataclass
from typing import Any

import numpy as np

from peng_geo.errors import CrossViewError, RetrievalError
from peng_geo.fileio import resolve_inside
from peng_geo.geo import angle_diff_deg
from peng_geo.localisation import Query
from peng_geo.numbers import is_integer
from peng_geo.retrieval.base import BackendConfig, NodeScores, QueryFeatures, RetrievalBackend, nodes_from_edges
from peng_geo.retrieval.registry import register_backend

INDEX_FORMAT = "peng-geo/crossview-index/1"


@dataclass(frozen=True)
class CrossViewConfig(BackendConfig):
    """``weights``: the checkpoint (required); ``device``: "auto", "cpu", "cuda"...; ``batch_size``: tiles per forward
    pass; ``nodes``: "primary" (junctions) or "all" (secondary nodes too); ``rotations``: headings tried per tile for
    a heading-aligned model (None: 8, or 1 for a model without heading); ``index_path``: where the tile index is
    cached (None: in the store)."""

    weights: str | None = None
    device: str = "auto"
    batch_size: int = 32
    nodes: str = "primary"
    rotations: int | None = None
    index_path: str | None = None

    def __post_init__(self) -> None:
        if not self.weights:
            raise RetrievalError("the crossview back end needs a checkpoint: retrieval_config={'weights': "
                                 "'model.safetensors'} (train one with `peng-geo train-crossview`)")
        if self.nodes not in ("primary", "all"):
            raise RetrievalError(f"crossview: nodes must be 'primary' or 'all', got {self.nodes!r}")
        if self.rotations is not None and (not is_integer(self.rotations) or self.rotations < 1):
            raise RetrievalError(f"crossview: rotations must be a positive integer or None, got {self.rotations!r}")
        if not is_integer(self.batch_size) or self.batch_size < 1:
            raise RetrievalError(f"crossview: batch_size must be a positive integer, got {self.batch_size!r}")


@register_backend("crossview")
class CrossViewRetrieval(RetrievalBackend):
    Config = CrossViewConfig

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        c = self.config
        from peng_geo.crossview.checkpoint import file_sha256, load_model
        from peng_geo.crossview.model import choose_device
        try:
            self.device = choose_device(c.device)
            self.model, self.load_report = load_model(c.weights, device=self.device)
        except CrossViewError as exc:
            raise RetrievalError(str(exc)) from None
        self.spec = self.model.spec
        self.weights_sha256 = file_sha256(c.weights)
        r = c.rotations if c.rotations is not None else (8 if self.spec.heading_aligned else 1)
        self.rotations = np.arange(r) * (360.0 / r) if self.spec.heading_aligned else np.zeros(1)

    # ------------------------------------------------------------------ the index
    def prepare(self, store: Any) -> None:
        super().prepare(store)
        g = store.graph
        self.index_nodes = (g.primary_indices() if self.config.nodes == "primary"
                            else np.arange(g.num_nodes))
        self.graph_sha256 = _graph_sha256(store)
        path = self._index_path()
        self.index_file = path
        emb = self._read_index(path) if path is not None else None
        self.index_reused = emb is not None
        if emb is None:
            emb, valid = self._embed_tiles()
            self._write_index(path, emb, valid)
        else:
            emb, valid = emb
        self.embeddings, self.valid = emb, valid          # (N, R, D) float32, (N,) bool
        if self.config.nodes == "all":
            self._edge_nodes = [np.array([e.u, *e.secondary, e.v]) for e in g.edges]

    def _index_path(self) -> Path | None:
        if self.config.index_path:
            return Path(self.config.index_path)
        root = getattr(self.store, "root", None)
        if root is None:
            return None
        return Path(root) / "crossview" / (f"{self.weights_sha256[:16]}-{self.config.nodes}-"
                                           f"r{len(self.rotations)}.h5")

    def _key(self) -> dict[str, Any]:
        return {"format": INDEX_FORMAT, "graph_sha256": self.graph_sha256, "weights_sha256": self.weights_sha256,
                "nodes": self.config.nodes, "rotations": len(self.rotations),
                "heading_aligned": bool(self.spec.heading_aligned)}

    def _read_index(self, path: Path):
        import h5py
        if not path.is_file():
            return None
        try:
            with h5py.File(path, "r") as f:
                key = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
                want = self._key()
                if any(_plain(key.get(k)) != _plain(v) for k, v in want.items()):
                    return None      # made for another graph, weights or setting: rebuilt (and overwritten)
                nodes, emb, valid = f["nodes"][()], f["embeddings"][()], f["valid"][()]
        except (OSError, KeyError):
            return None
        if not np.array_equal(nodes, self.index_nodes) or emb.shape[:2] != (len(nodes), len(self.rotations)):
            return None
        return emb.astype(np.float32), valid.astype(bool)

    def _write_index(self, path: Path | None, emb: np.ndarray, valid: np.ndarray) -> None:
        if path is None:
            return
        import h5py
        from peng_geo.fileio import atomic_write_bytes
        import io
        buf = io.BytesIO()
        with h5py.File(buf, "w") as f:
            for k, v in self._key().items():
                f.attrs[k] = v
            f.create_dataset("nodes", data=self.index_nodes)
            f.create_dataset("embeddings", data=emb)
            f.create_dataset("valid", data=valid)
        try:
            atomic_write_bytes(path, buf.getvalue())
        except OSError as exc:
            warnings.warn(f"crossview: could not write the satellite index {path} ({exc.strerror or exc}); it is "
                          "kept in memory only and will be recomputed next time", stacklevel=2)

    def _embed_tiles(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, R, D) embeddings of every indexed node's tile at every rotation, batched; nodes without a readable
        tile are invalid (zeros)."""
        import torch
        from peng_geo.crossview.data import satellite_view, to_tensor
        from peng_geo.errors import ImageError
        from peng_geo.imagery import load_image
        g, city = self.store.graph, Path(self.store.city)
        n, R = len(self.index_nodes), len(self.rotations)
        emb = np.zeros((n, R, self.spec.embed_dim), np.float32)
        valid = np.zeros(n, bool)
        pending: list[tuple[int, int, np.ndarray]] = []

        def flush() -> None:
            if not pending:
                return
            x = to_tensor([p[2] for p in pending], self.spec.satellite_size).to(self.device)
            with torch.no_grad():
                e = self.model.embed_satellite(x).float().cpu().numpy()
            for (row, r, _), v in zip(pending, e):
                emb[row, r] = v
            pending.clear()

        for row, node in enumerate(self.index_nodes):
            ref = g.satellite_images[node]
            if ref is None:
                continue
            p = resolve_inside(city, ref, what=f"{city / 'graph.json'}: node {g.node_ids[node]!r} satellite_image")
            try:
                tile = load_image(p)
            except ImageError as exc:
                warnings.warn(f"crossview: node {g.node_ids[node]}: {exc}; the node cannot be a candidate",
                              stacklevel=3)
                continue
            valid[row] = True
            for r, rot in enumerate(self.rotations):
                pending.append((row, r, satellite_view(tile, self.spec.satellite_size,
                                                       float(rot) if self.spec.heading_aligned else None)))
                if len(pending) >= self.config.batch_size:
                    flush()
        flush()
        return emb, valid

    # ------------------------------------------------------------------ scoring
    def embed_queries(self, images: list) -> np.ndarray:
        """(B, D) street embeddings of query images (arrays or paths), in batches of ``batch_size``."""
        import torch
        from peng_geo.crossview.data import to_tensor
        from peng_geo.imagery import load_image
        arrays = [np.asarray(im) if isinstance(im, np.ndarray) else load_image(im) for im in images]
        out = []
        for s in range(0, len(arrays), self.config.batch_size):
            x = to_tensor(arrays[s:s + self.config.batch_size], self.spec.street_size).to(self.device)
            with torch.no_grad():
                out.append(self.model.embed_street(x).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.spec.embed_dim), np.float32)

    def node_similarities(self, query: Query, embedding: np.ndarray) -> np.ndarray:
        """(N,) cosine similarity of a query embedding with every indexed node's tile (-inf where invalid): at the
        rotation nearest the query's compass heading, or the best over rotations without one."""
        sims = self.embeddings @ embedding                     # (N, R)
        if self.spec.heading_aligned and query.heading_deg is not None:
            r = int(np.argmin(angle_diff_deg(self.rotations, query.heading_deg)))
            s = sims[:, r]
        else:
            s = sims.max(axis=1)
        return np.where(self.valid, s, -np.inf)

    def _scores(self, query: Query, embedding: np.ndarray) -> NodeScores:
        s = self.node_similarities(query, embedding)
        if self.config.nodes == "primary":
            return NodeScores(self._primaries(), s.astype(float), ~np.isfinite(s))
        edge = np.array([s[nodes].max() for nodes in self._edge_nodes]) if self._edge_nodes else np.zeros(0)
        node_scores = nodes_from_edges(self.store.graph, edge)
        return NodeScores(self._primaries(), node_scores, ~np.isfinite(node_scores),
                          {int(k): float(v) for k, v in enumerate(edge) if np.isfinite(v)})

    def score(self, query: Query, features: QueryFeatures) -> NodeScores:
        return self._scores(query, self.embed_queries([query.image])[0])

    def score_batch(self, queries: list[Query]) -> list[NodeScores]:
        """Score many queries with batched street embeddings (same results as ``score`` one by one)."""
        emb = self.embed_queries([q.image for q in queries])
        return [self._scores(q, e) for q, e in zip(queries, emb)]


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


def _graph_sha256(store: Any) -> str:
    """sha256 of the store's graph.json when there is one, else of the graph's nodes and tile references."""
    path = Path(store.city) / "graph.json"
    if path.is_file():
        from peng_geo.crossview.checkpoint import file_sha256
        return file_sha256(path)
    g = store.graph
    h = hashlib.sha256()
    for i in range(g.num_nodes):
        h.update(f"{g.node_ids[i]}|{g.lat[i]:.9f}|{g.lon[i]:.9f}|{g.satellite_images[i]}\n".encode())
    return h.hexdigest()
