"""City graph files: JSON with a schema name and version, validated on load. No pickle.

Layout (version 1)::

    {"schema": "peng-geo/city-graph", "version": 1,
     "frame": {"lat0": .., "lon0": ..},                 # the LocalFrame origin
     "metadata": {...},                                 # free-form: source, build counts
     "nodes": {"id": [...], "lat": [...], "lon": [...], "yaw_deg": [...],
               "street_image": [...], "satellite_image": [...],   # columns, one entry per node (null allowed)
               "camera": [{...} | null, ...]},                     # optional: pitch/roll/height/intrinsics per node
                                                                   # (peng_geo.graph.camera.NodeCamera)
     "edges": [{"u": 0, "v": 7, "secondary": [12, 13, ...], "shape_xy": [[x, y], ...] | null}, ...],
     "isolated": [3, ...]}                              # primary nodes without edges

Node kinds, edge lengths, offsets and bearings are derived on load, so a file cannot hold inconsistent copies.

Image paths (``street_image``, ``satellite_image``) are relative to the graph file's folder and must stay inside it:
:func:`load_graph` refuses an absolute path elsewhere or a ``..`` climbing out, naming the node and the path, unless
outside paths are allowed (``PENG_GEO_ALLOW_OUTSIDE_PATHS=1``, ``--allow-outside-paths``;
:func:`peng_geo.fileio.resolve_inside`), and keeps each path in its normalised form (``a/./b/../c.jpg`` ->
``a/c.jpg``), the form that was checked.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from peng_geo.errors import GraphError, GraphFormatError
from peng_geo.fileio import atomic_write_json, resolve_inside
from peng_geo.geo import LocalFrame
from peng_geo.graph.camera import NodeCamera
from peng_geo.graph.model import CityGraph

SCHEMA = "peng-geo/city-graph"
VERSION = 1


def graph_to_dict(graph: CityGraph) -> dict:
    edges = []
    for e in graph.edges:
        chain = [e.u, *e.secondary, e.v]
        own_shape = e.shape_xy.shape == (len(chain), 2) and np.allclose(e.shape_xy, graph.xy[chain], atol=1e-6)
        edges.append({"u": e.u, "v": e.v, "secondary": list(e.secondary),
                      "shape_xy": None if own_shape else np.round(e.shape_xy, 4).tolist()})
    return {"schema": SCHEMA, "version": VERSION, "frame": graph.frame.to_dict(), "metadata": graph.metadata,
            "nodes": {"id": graph.node_ids, "lat": graph.lat.tolist(), "lon": graph.lon.tolist(),
                      "yaw_deg": graph.yaw_deg.tolist(), "street_image": graph.street_images,
                      "satellite_image": graph.satellite_images,
                      **({"camera": [None if c is None or c.is_empty else c.to_dict() for c in graph.cameras]}
                         if any(c is not None and not c.is_empty for c in graph.cameras) else {})},
            "edges": edges, "isolated": graph.isolated_primaries()}


def save_graph(graph: CityGraph, path: str | Path) -> Path:
    """Write ``graph`` as JSON atomically (a temp file renamed into place: a crash never leaves a half file)."""
    return atomic_write_json(path, graph_to_dict(graph))


def load_graph(path: str | Path, *, check_paths: bool = True) -> CityGraph:
    """Read and validate a graph JSON file; every problem raises ``GraphFormatError`` naming the file and field.

    Every image path must lie inside the file's folder (module docstring) or ``OutsidePathError`` is raised before
    anything else happens, so no command starts work on a graph that names files elsewhere. ``check_paths=False``
    is for callers that never open the images (``graph stats``, ``graph plot``): they read only the geometry."""
    path = Path(path)
    if not path.is_file():
        raise GraphFormatError(f"{path}: graph file not found")
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise GraphFormatError(f"{path}: not valid JSON ({exc})") from None
    try:
        graph = graph_from_dict(doc)
    except GraphFormatError as exc:
        raise GraphFormatError(f"{path}: {exc}") from None
    except GraphError as exc:
        raise GraphFormatError(f"{path}: inconsistent graph: {exc}") from None
    return _confined(graph, path) if check_paths else graph


def _confined(graph: CityGraph, path: Path) -> CityGraph:
    """``graph`` with every image path checked against ``path``'s folder and normalised (the checked form, so that
    ``city / ref`` opens what was checked); raises OutsidePathError at the first outside path."""
    folder = path.parent
    columns = {}
    for column, refs in (("street_images", graph.street_images), ("satellite_images", graph.satellite_images)):
        field = column[:-1]
        out = []
        for i, ref in enumerate(refs):
            if ref is None:
                out.append(None)
                continue
            resolve_inside(folder, ref, what=f"{path}: node {graph.node_ids[i]!r} (index {i}) {field}")
            out.append(Path(os.path.normpath(ref)).as_posix())
        columns[column] = out
    graph.street_images, graph.satellite_images = columns["street_images"], columns["satellite_images"]
    return graph          # (assigned in place: the graph was made here, nobody else holds it yet)


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise GraphFormatError(message)


def _column(nodes: dict, name: str, n: int, kind: type, nullable: bool = False) -> list:
    _require(name in nodes, f"nodes.{name} is missing")
    col = nodes[name]
    _require(isinstance(col, list) and len(col) == n, f"nodes.{name} must be a list of {n} entries")
    for i, v in enumerate(col):
        if v is None and nullable:
            continue
        ok = isinstance(v, kind) and not isinstance(v, bool)
        if kind is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        _require(ok, f"nodes.{name}[{i}] = {v!r} is not a{' finite' if kind is float else ''} {kind.__name__}")
    return col


def graph_from_dict(doc: dict) -> CityGraph:
    _require(isinstance(doc, dict), "top level must be a JSON object")
    _require(doc.get("schema") == SCHEMA, f"schema must be {SCHEMA!r}, got {doc.get('schema')!r} "
             "(is this a peng-geo graph file?)")
    version = doc.get("version")
    _require(isinstance(version, int) and not isinstance(version, bool),
             f"version must be the integer {VERSION}, got {type(version).__name__} {version!r}")
    _require(version == VERSION, f"version {version} is not supported; this peng-geo reads version {VERSION} "
             "(rebuild the graph with this peng-geo, or update peng-geo)")
    for key in ("frame", "nodes", "edges"):
        _require(key in doc, f"field {key!r} is missing")
    frame = doc["frame"]
    _require(isinstance(frame, dict) and {"lat0", "lon0"} <= set(frame), "frame must be {lat0, lon0}")
    nodes = doc["nodes"]
    _require(isinstance(nodes, dict) and isinstance(nodes.get("id"), list), "nodes.id must be a list")
    n = len(nodes["id"])
    _require(n > 0, "the graph has no nodes")
    ids = _column(nodes, "id", n, str)
    lat = _column(nodes, "lat", n, float)
    lon = _column(nodes, "lon", n, float)
    yaw = _column(nodes, "yaw_deg", n, float)
    street = _column(nodes, "street_image", n, str, nullable=True)
    sat = _column(nodes, "satellite_image", n, str, nullable=True)
    cameras = _cameras(nodes, n)
    chains, shapes = [], []
    _require(isinstance(doc["edges"], list), "edges must be a list")
    for k, e in enumerate(doc["edges"]):
        _require(isinstance(e, dict) and {"u", "v", "secondary"} <= set(e), f"edges[{k}] needs u, v, secondary")
        _require(isinstance(e["secondary"], list), f"edges[{k}].secondary must be a list of node indices")
        chain = [e["u"], *e["secondary"], e["v"]]
        _require(all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in chain),
                 f"edges[{k}] refers to node indices outside [0, {n})")
        chains.append(chain)
        shape = e.get("shape_xy")
        if shape is not None:
            arr = np.asarray(shape, dtype=float)
            _require(arr.ndim == 2 and arr.shape[1] == 2 and len(arr) >= 2 and np.all(np.isfinite(arr)),
                     f"edges[{k}].shape_xy must be a list of >= 2 finite [x, y] pairs")
            shape = arr
        shapes.append(shape)
    isolated = doc.get("isolated", [])
    _require(isinstance(isolated, list) and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n
                                                for i in isolated),
             f"isolated must be a list of node indices in [0, {n})")
    metadata = doc.get("metadata") or {}
    _require(isinstance(metadata, dict), "metadata must be a JSON object")
    chains += [[i] for i in isolated]
    return CityGraph.from_chains(node_ids=ids, lat=np.array(lat), lon=np.array(lon), chains=chains,
                                 yaw_deg=np.array(yaw), street_images=street, satellite_images=sat,
                                 shapes_xy=shapes, frame=LocalFrame(frame["lat0"], frame["lon0"]),
                                 metadata=metadata, cameras=cameras)


def _cameras(nodes: dict, n: int) -> list[NodeCamera | None]:
    """The optional ``nodes.camera`` column (absent: nothing known about any node's camera)."""
    col = nodes.get("camera")
    if col is None:
        return [None] * n
    _require(isinstance(col, list) and len(col) == n, f"nodes.camera must be a list of {n} entries")
    out = []
    for i, d in enumerate(col):
        try:
            out.append(None if d is None else NodeCamera.from_dict(d))
        except (GraphError, TypeError) as exc:
            raise GraphFormatError(f"nodes.camera[{i}]: {exc}") from None
    return out
