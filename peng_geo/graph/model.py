"""The PEnG city graph G = (N, Q, E): primary nodes N (junctions, dead ends), secondary nodes Q (ordered chains along
each edge) and edges E between primary nodes.

Nodes are stored column-wise (numpy arrays indexed by node index) because a city has tens of thousands of them;
``CityGraph.node(i)`` gives a small value view of one. Every secondary node lies on exactly one edge. Positions are
WGS84 lat/lon; ``graph.xy`` is the same in the graph's ``LocalFrame`` (x east, y north, metres). Yaws and bearings
are degrees clockwise from north.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from peng_geo.errors import GraphError
from peng_geo.graph.camera import NodeCamera
from peng_geo.geo import LocalFrame, angle_diff_deg, fast_initial_bearing_deg, validate_latlon, xy_bearing_deg

PRIMARY, SECONDARY = "primary", "secondary"
#: A node whose nearest other node is further than both of these is flagged as a probable wrong position
#: (CityGraph.outlier_nodes): 2 km, and 50 times the graph's median nearest-node distance.
OUTLIER_MIN_GAP_M, OUTLIER_GAP_FACTOR = 2000.0, 50.0


@dataclass(frozen=True)
class Node:
    """One node's attributes {I_street, I_sat, L, Psi, B} of the paper, plus its identity."""

    index: int
    id: str
    kind: str                       # "primary" or "secondary"
    lat: float
    lon: float
    yaw_deg: float                  # north-aligned heading of the panorama's centre column (or of the road)
    street_image: str | None        # a path relative to the graph file's folder, inside it (graph.io confines it)
    satellite_image: str | None
    bearings_deg: tuple[float, ...]  # bearings to the node's neighbours along the roads


@dataclass(frozen=True)
class Edge:
    """A road between primary nodes ``u`` and ``v`` (``u == v`` for a loop) through ordered secondary nodes.

    ``secondary`` are node indices ordered from u to v; ``offsets_m`` their distances along the edge from u;
    ``shape_xy`` (M, 2) the road's polyline in the local frame from u to v (through the secondaries for panorama
    graphs, the way geometry for OSM); ``bearing_u_deg`` the bearing leaving u along the edge, ``bearing_v_deg``
    the bearing leaving v back along it. Both are NaN for a zero-length edge (its two ends share a position), which
    has no direction; ``edges_compatible_with_heading`` never returns such an edge.
    """

    index: int
    u: int
    v: int
    secondary: tuple[int, ...]
    offsets_m: tuple[float, ...]
    length_m: float
    bearing_u_deg: float
    bearing_v_deg: float
    shape_xy: np.ndarray = field(repr=False, compare=False)

    def other_end(self, node: int) -> int:
        if node not in (self.u, self.v):
            raise GraphError(f"node {node} is not an end of edge {self.index} ({self.u} - {self.v})")
        return self.v if node == self.u else self.u

    def bearing_leaving(self, node: int) -> float:
        """Bearing of the road leaving primary node ``node`` along this edge."""
        if node not in (self.u, self.v):
            raise GraphError(f"node {node} is not an end of edge {self.index} ({self.u} - {self.v})")
        return self.bearing_u_deg if node == self.u else self.bearing_v_deg


@dataclass(frozen=True)
class EdgeHit:
    """Where a position projects onto the nearest edge."""

    edge: int
    distance_m: float      # from the query position to the edge polyline
    along_m: float         # metres from the edge's u end
    xy: np.ndarray         # the projected point (2,)


def polyline_lengths(shape_xy: np.ndarray) -> np.ndarray:
    """Cumulative length (M,) along a polyline (M, 2), starting at 0."""
    seg = np.linalg.norm(np.diff(shape_xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def interpolate_polyline(shape_xy: np.ndarray, along_m: np.ndarray | float) -> np.ndarray:
    """Points at the given distances along a polyline (M, 2); distances are clipped to [0, length]. -> (K, 2)/(2,)."""
    cum = polyline_lengths(shape_xy)
    s = np.clip(np.asarray(along_m, dtype=float), 0.0, cum[-1])
    return np.stack([np.interp(s, cum, shape_xy[:, 0]), np.interp(s, cum, shape_xy[:, 1])], axis=-1)


#: Steps shorter than this (metres) have no direction: duplicate coordinates, e.g. two panoramas at one spot.
_MIN_STEP_M = 1e-3


def _polyline_bearing(shape_xy: np.ndarray, from_start: bool, look_m: float = 10.0) -> float:
    """Bearing (local frame) of a polyline leaving one of its ends, measured over its first ``look_m`` metres.

    Looking a short distance along rather than at the first segment makes the bearing robust to GNSS jitter of the
    first secondary node (steps of ~10 m with ~1 m noise would otherwise swing it by ~6 degrees).
    """
    pts = shape_xy if from_start else shape_xy[::-1]
    cum = polyline_lengths(pts)
    if cum[-1] < _MIN_STEP_M:  # both ends at the same place (duplicate panoramas): no direction to report
        return float("nan")
    return xy_bearing_deg(interpolate_polyline(pts, min(look_m, cum[-1])) - pts[0])


class CityGraph:
    """Primary nodes, secondary nodes and edges of one city, with the queries both PEnG stages need.

    Build one with a builder (``build_from_panos``, ``build_from_osm``, ``build_from_images``, ``build_grid_graph``)
    or ``CityGraph.from_chains``; save and load with ``peng_geo.graph.io``.
    """

    def __init__(self, *, node_ids: list[str], lat: np.ndarray, lon: np.ndarray, yaw_deg: np.ndarray,
                 is_primary: np.ndarray, street_images: list[str | None], satellite_images: list[str | None],
                 edges: list[Edge], frame: LocalFrame, metadata: dict | None = None,
                 cameras: list[NodeCamera | None] | None = None) -> None:
        self.node_ids = list(node_ids)
        self.cameras: list[NodeCamera | None] = list(cameras) if cameras is not None else [None] * len(node_ids)
        self.lat = np.asarray(lat, dtype=float)
        self.lon = np.asarray(lon, dtype=float)
        self.yaw_deg = np.asarray(yaw_deg, dtype=float) % 360.0
        self.is_primary = np.asarray(is_primary, dtype=bool)
        self.street_images = list(street_images)
        self.satellite_images = list(satellite_images)
        self.edges = list(edges)
        self.frame = frame
        self.metadata = dict(metadata or {})
        self._check_consistency()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_chains(cls, *, node_ids: list[str], lat: np.ndarray, lon: np.ndarray, chains: list[list[int]],
                    yaw_deg: np.ndarray | None = None, street_images: list[str | None] | None = None,
                    satellite_images: list[str | None] | None = None, shapes_xy: list[np.ndarray] | None = None,
                    offsets_m: list[np.ndarray | None] | None = None, frame: LocalFrame | None = None,
                    metadata: dict | None = None, cameras: list[NodeCamera | None] | None = None) -> "CityGraph":
        """Assemble a graph from node columns and chains ``[u, q1, ..., qk, v]`` of node indices.

        Ends of chains are the primary nodes, interior indices secondary; every node must appear in a chain (an
        isolated node is a primary without edges and is allowed only as a one-node chain ``[u]``). ``shapes_xy``
        optionally gives each edge's road polyline (local frame, from u to v); an entry of None, or no list, means
        the chain's own nodes. ``offsets_m`` optionally gives, per edge, the known distances of its secondaries
        along the shape (builders that placed them there know them exactly); otherwise they are found by projecting
        each secondary onto the shape.
        ``yaw_deg`` defaults to the road direction at each node (towards the next node along its chain).
        ``cameras`` optionally gives what the input says of each node's camera (pitch, roll, height, intrinsics).
        """
        n = len(node_ids)
        lat, lon = np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
        if n == 0:
            raise GraphError("cannot build a city graph with no nodes: the input held none (or all were dropped)")
        if lat.shape != (n,) or lon.shape != (n,):
            raise GraphError(f"lat/lon must have one entry per node ({n}), got {lat.shape} and {lon.shape}")
        validate_latlon(lat, lon, "node positions")
        if len(set(node_ids)) != n:
            raise GraphError("node ids must be unique")
        frame = frame or LocalFrame.centred_on(lat, lon)
        xy = frame.to_xy(lat, lon)
        _check_chains(chains, node_ids)
        is_primary = np.zeros(n, dtype=bool)
        on_chain = np.zeros(n, dtype=int)
        edges: list[Edge] = []
        road_yaw = np.full(n, np.nan)
        for chain in chains:
            if len(chain) == 1:
                is_primary[chain[0]] = True
                on_chain[chain[0]] += 1
                continue
            is_primary[chain[0]] = is_primary[chain[-1]] = True
            for q in chain[1:-1]:
                on_chain[q] += 1
        for k, chain in enumerate(c for c in chains if len(c) > 1):
            given = shapes_xy[k] if shapes_xy is not None and k < len(shapes_xy) else None
            shape = xy[chain] if given is None else np.asarray(given, dtype=float)
            known = offsets_m[k] if offsets_m is not None and k < len(offsets_m) else None
            edges.append(cls._make_edge(len(edges), chain, shape, xy, known))
            interior = np.asarray(chain[1:-1], dtype=int)
            if interior.size:
                nxt = np.asarray(chain[2:], dtype=int)
                road_yaw[interior] = fast_initial_bearing_deg(lat[interior], lon[interior], lat[nxt], lon[nxt])
        for name, per_edge in (("shapes_xy", shapes_xy), ("offsets_m", offsets_m)):
            if per_edge is not None and len(per_edge) != len(edges):
                raise GraphError(f"{name} has {len(per_edge)} entries for {len(edges)} edges")
        secondary_count = on_chain[~is_primary]
        if np.any(secondary_count != 1):
            bad = int(np.flatnonzero(~is_primary)[np.flatnonzero(secondary_count != 1)[0]])
            if on_chain[bad] == 0:
                raise GraphError(f"node {node_ids[bad]!r} is in no chain; every node must be on an edge, or be listed "
                                 "as a one-node chain [i] if it is isolated")
            raise GraphError(f"node {node_ids[bad]!r} is a secondary node on {on_chain[bad]} chains; every secondary "
                             "node must lie on exactly one edge")
        if yaw_deg is None:
            for e in edges:  # a primary node faces along its first edge
                for end, b in ((e.u, e.bearing_u_deg), (e.v, e.bearing_v_deg)):
                    if np.isnan(road_yaw[end]):
                        road_yaw[end] = b
            yaw_deg = np.nan_to_num(road_yaw, nan=0.0)
        return cls(node_ids=node_ids, lat=lat, lon=lon, yaw_deg=np.asarray(yaw_deg, dtype=float),
                   is_primary=is_primary, street_images=street_images or [None] * n,
                   satellite_images=satellite_images or [None] * n, edges=edges, frame=frame, metadata=metadata,
                   cameras=cameras)

    @staticmethod
    def _make_edge(index: int, chain: list[int], shape: np.ndarray, xy: np.ndarray,
                   known_offsets: np.ndarray | None = None) -> Edge:
        if shape.ndim != 2 or shape.shape[1] != 2 or len(shape) < 2:
            raise GraphError(f"edge {index}: shape must be a polyline (M>=2, 2), got {shape.shape}")
        cum = polyline_lengths(shape)
        if known_offsets is not None:
            offsets = tuple(float(o) for o in known_offsets)
            if len(offsets) != len(chain) - 2:
                raise GraphError(f"edge {index}: {len(offsets)} offsets for {len(chain) - 2} secondary nodes")
        elif shape.shape == (len(chain), 2) and np.array_equal(shape, xy[chain]):
            offsets = tuple(float(c) for c in cum[1:-1])  # the chain is the polyline: offsets are exact
        else:
            offsets = tuple(float(_project_onto_polyline(shape, cum, xy[q])[1]) for q in chain[1:-1])
        return Edge(index=index, u=int(chain[0]), v=int(chain[-1]), secondary=tuple(int(q) for q in chain[1:-1]),
                    offsets_m=offsets, length_m=float(cum[-1]),
                    bearing_u_deg=_polyline_bearing(shape, True), bearing_v_deg=_polyline_bearing(shape, False),
                    shape_xy=shape)

    def replace_nodes(self, **columns) -> "CityGraph":
        """A copy with some node columns replaced: any of lat, lon, yaw_deg, street_images, satellite_images,
        cameras.

        Edges keep their topology; their shapes, lengths and bearings are recomputed when positions change.
        """
        allowed = {"lat", "lon", "yaw_deg", "street_images", "satellite_images", "cameras"}
        unknown = set(columns) - allowed
        if unknown:
            raise GraphError(f"replace_nodes: unknown columns {sorted(unknown)}; allowed: {sorted(allowed)}")
        lat, lon = columns.get("lat", self.lat), columns.get("lon", self.lon)
        chains = [[e.u, *e.secondary, e.v] for e in self.edges] + [[i] for i in self.isolated_primaries()]
        moved = "lat" in columns or "lon" in columns
        shapes = None if moved else [e.shape_xy for e in self.edges]
        return CityGraph.from_chains(node_ids=self.node_ids, lat=lat, lon=lon, chains=chains,
                                     yaw_deg=columns.get("yaw_deg", self.yaw_deg),
                                     street_images=columns.get("street_images", self.street_images),
                                     satellite_images=columns.get("satellite_images", self.satellite_images),
                                     shapes_xy=shapes, frame=self.frame, metadata=self.metadata,
                                     cameras=columns.get("cameras", self.cameras))

    def _check_consistency(self) -> None:
        n = len(self.node_ids)
        for name in ("lat", "lon", "yaw_deg", "is_primary"):
            if getattr(self, name).shape != (n,):
                raise GraphError(f"column {name} has shape {getattr(self, name).shape}, expected ({n},)")
        for name in ("street_images", "satellite_images", "cameras"):
            if len(getattr(self, name)) != n:
                raise GraphError(f"column {name} has {len(getattr(self, name))} entries, expected {n}")
        for e in self.edges:
            if not (self.is_primary[e.u] and self.is_primary[e.v]):
                raise GraphError(f"edge {e.index} must join primary nodes, got {e.u} - {e.v}")

    # ------------------------------------------------------------------ basic accessors
    @property
    def num_nodes(self) -> int:
        return len(self.node_ids)

    @cached_property
    def xy(self) -> np.ndarray:
        """Node positions in the local frame, (num_nodes, 2) metres."""
        return self.frame.to_xy(self.lat, self.lon)

    @cached_property
    def _index_of_id(self) -> dict[str, int]:
        return {nid: i for i, nid in enumerate(self.node_ids)}

    def index_of(self, node_id: str) -> int:
        try:
            return self._index_of_id[node_id]
        except KeyError:
            raise GraphError(f"no node with id {node_id!r} in this graph") from None

    def primary_indices(self) -> np.ndarray:
        return np.flatnonzero(self.is_primary)

    def secondary_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.is_primary)

    @cached_property
    def _edges_at(self) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for e in self.edges:
            out.setdefault(e.u, []).append(e.index)
            if e.v != e.u:
                out.setdefault(e.v, []).append(e.index)
        return out

    @cached_property
    def _edge_of_secondary(self) -> np.ndarray:
        out = np.full(self.num_nodes, -1, dtype=int)
        for e in self.edges:
            out[list(e.secondary)] = e.index
        return out

    def isolated_primaries(self) -> list[int]:
        """Primary nodes with no edge (single-node components kept by a builder)."""
        return [int(i) for i in self.primary_indices() if int(i) not in self._edges_at]

    def _directions(self, i: int) -> list[list[int]]:
        """The chain nodes met leaving node ``i`` along each road direction, nearest first (one list per neighbour:
        two for a secondary node, one per edge end for a primary node, so two for a loop edge)."""
        if self.is_primary[i]:
            out = []
            for k in self._edges_at.get(i, []):
                e = self.edges[k]
                chain = [e.u, *e.secondary, e.v]
                if e.u == i:
                    out.append(chain[1:])
                if e.v == i:
                    out.append(chain[-2::-1])
            return out
        e = self.edges[self._edge_of_secondary[i]]
        chain = [e.u, *e.secondary, e.v]
        pos = chain.index(i)
        return [chain[pos - 1::-1], chain[pos + 1:]]

    def node(self, i: int) -> Node:
        """The value view of node ``i`` (attributes of the paper: images, location, yaw, bearings to neighbours).

        ``bearings_deg`` has one entry per road direction leaving the node: the geodesic bearing to the neighbour
        that way, or, where that neighbour shares the node's position (duplicate coordinates), to the first node
        beyond it that does not; NaN where every node that way shares the position.
        """
        self._check_node(i)
        targets = []
        for seq in self._directions(int(i)):
            targets.append(next((j for j in seq if np.linalg.norm(self.xy[j] - self.xy[i]) >= _MIN_STEP_M), -1))
        nb = np.array([t if t >= 0 else i for t in targets], dtype=int)
        bearings = fast_initial_bearing_deg(np.full(len(nb), self.lat[i]), np.full(len(nb), self.lon[i]),
                                            self.lat[nb], self.lon[nb])
        bearings = tuple(float(b) if t >= 0 else float("nan") for b, t in zip(bearings, targets))
        return Node(index=int(i), id=self.node_ids[i], kind=PRIMARY if self.is_primary[i] else SECONDARY,
                    lat=float(self.lat[i]), lon=float(self.lon[i]), yaw_deg=float(self.yaw_deg[i]),
                    street_image=self.street_images[i], satellite_image=self.satellite_images[i],
                    bearings_deg=bearings)

    def _check_node(self, i: int) -> None:
        if not 0 <= int(i) < self.num_nodes:
            raise GraphError(f"node index {i} out of range [0, {self.num_nodes})")

    # ------------------------------------------------------------------ queries for the PEnG stages
    def edges_at(self, node: int) -> list[Edge]:
        """Edges incident to primary node ``node`` (a loop edge once)."""
        self._check_node(node)
        if not self.is_primary[node]:
            raise GraphError(f"node {self.node_ids[node]!r} is secondary; edges_at takes a primary node "
                             f"(use edge_of_secondary)")
        return [self.edges[k] for k in self._edges_at.get(int(node), [])]

    def edge_of_secondary(self, node: int) -> Edge:
        """The one edge a secondary node lies on."""
        self._check_node(node)
        k = int(self._edge_of_secondary[node])
        if k < 0:
            raise GraphError(f"node {self.node_ids[node]!r} is primary; it lies at the end of edges, not on one")
        return self.edges[k]

    def edges_compatible_with_heading(self, node: int, heading_deg: float, tolerance_deg: float,
                                      bidirectional: bool = True) -> list[Edge]:
        """Edges at primary ``node`` whose bearing leaving it is within ``tolerance_deg`` of ``heading_deg``.

        The tolerance has no default here: the pipeline's is ``PipelineConfig.heading_tolerance_deg`` (one default).

        With ``bidirectional`` (default) the reverse bearing also counts: a camera on the edge may face towards the
        junction as well as away from it, and the compass filter must not drop it. Sorted by angular difference.
        """
        if not np.isfinite(heading_deg):
            raise GraphError(f"heading must be a finite number of degrees, got {heading_deg}")
        scored = []
        for e in self.edges_at(node):
            if np.isnan(e.bearing_u_deg):
                continue  # a zero-length edge (duplicate positions) has no direction to compare
            diffs = [float(angle_diff_deg(e.bearing_leaving(node), heading_deg))]
            if e.u == e.v:  # a loop leaves its junction in two directions
                diffs.append(float(angle_diff_deg(e.bearing_v_deg, heading_deg)))
            if bidirectional:
                diffs += [180.0 - d for d in diffs]
            best = min(diffs)
            if best <= tolerance_deg:
                scored.append((best, e.index))
        return [self.edges[k] for _, k in sorted(scored)]

    def secondary_nodes(self, edge: int) -> list[int]:
        """Secondary node indices of ``edge`` ordered from its u end to its v end."""
        return list(self._edge(edge).secondary)

    def _edge(self, edge: int) -> Edge:
        if not 0 <= int(edge) < len(self.edges):
            raise GraphError(f"edge index {edge} out of range [0, {len(self.edges)})")
        return self.edges[int(edge)]

    @cached_property
    def _node_tree(self) -> cKDTree:
        return cKDTree(self.xy)

    def nearest_node(self, lat: float, lon: float, kind: str | None = None) -> int:
        """Index of the node nearest to (lat, lon); ``kind`` restricts to "primary" or "secondary"."""
        q = self.frame.to_xy(lat, lon)
        if kind is None:
            return int(self._node_tree.query(q)[1])
        if kind not in (PRIMARY, SECONDARY):
            raise GraphError(f"kind must be 'primary', 'secondary' or None, got {kind!r}")
        idx = self.primary_indices() if kind == PRIMARY else self.secondary_indices()
        if idx.size == 0:
            raise GraphError(f"the graph has no {kind} nodes")
        return int(idx[np.argmin(np.linalg.norm(self.xy[idx] - q, axis=1))])

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All edge polyline segments: starts (S, 2), ends (S, 2), edge index (S,)."""
        if not self.edges:
            raise GraphError("the graph has no edges")
        starts = np.concatenate([e.shape_xy[:-1] for e in self.edges])
        ends = np.concatenate([e.shape_xy[1:] for e in self.edges])
        owner = np.concatenate([np.full(len(e.shape_xy) - 1, e.index) for e in self.edges])
        return starts, ends, owner

    def nearest_edge(self, lat: float, lon: float) -> EdgeHit:
        """The edge whose polyline passes nearest to (lat, lon), the distance to it and the metres along it."""
        q = self.frame.to_xy(lat, lon)
        starts, ends, owner = self._segments
        points, _, _ = _project_onto_segments(starts, ends, q)
        e = self.edges[int(owner[int(np.argmin(np.linalg.norm(points - q, axis=1)))])]
        point, along = _project_onto_polyline(e.shape_xy, polyline_lengths(e.shape_xy), q)
        return EdgeHit(edge=e.index, distance_m=float(np.linalg.norm(point - q)), along_m=float(along), xy=point)

    def edge_point(self, edge: int, along_m: float) -> tuple[float, float]:
        """(lat, lon) of the point ``along_m`` metres from the edge's u end (clipped to the edge)."""
        e = self._edge(edge)
        return self.frame.to_latlon(interpolate_polyline(e.shape_xy, along_m))

    def edge_along(self, edge: int, lat: float, lon: float) -> float:
        """Metres from the edge's u end of the projection of (lat, lon) onto the edge."""
        return self.project_on_edge(edge, self.frame.to_xy(lat, lon))[1]

    def project_on_edge(self, edge: int, xy: np.ndarray) -> tuple[np.ndarray, float]:
        """The point (2,) of the edge's polyline nearest to the local-frame point ``xy`` (2,), and its metres from the
        edge's u end (both within the edge's limits)."""
        e = self._edge(edge)
        point, along = _project_onto_polyline(e.shape_xy, polyline_lengths(e.shape_xy), np.asarray(xy, dtype=float))
        return point, float(along)

    def distances_to_edges(self, xy: np.ndarray) -> np.ndarray:
        """(E,) metres from the local-frame point ``xy`` (2,) to each edge's polyline."""
        q = np.asarray(xy, dtype=float)
        starts, ends, owner = self._segments
        points, _, _ = _project_onto_segments(starts, ends, q)
        out = np.full(len(self.edges), np.inf)
        np.minimum.at(out, owner, np.linalg.norm(points - q, axis=1))
        return out

    def edge_direction_deg(self, edge: int, along_m: float) -> float:
        """Road bearing (local frame, towards v) at ``along_m`` metres along the edge."""
        e = self._edge(edge)
        cum = polyline_lengths(e.shape_xy)
        k = int(np.clip(np.searchsorted(cum, along_m, side="right") - 1, 0, len(cum) - 2))
        return xy_bearing_deg(e.shape_xy[k + 1] - e.shape_xy[k])

    # ------------------------------------------------------------------ statistics
    def outlier_nodes(self) -> list[dict]:
        """Nodes far from all others, most likely a wrong position (a swapped lat/lon, a sign lost, a fix from
        another city): each as {"node": id, "index": i, "nearest_m": distance to its nearest other node}, furthest
        first. "Far" is more than OUTLIER_MIN_GAP_M and OUTLIER_GAP_FACTOR times the graph's median nearest-node
        distance, so a rural road with long gaps between its junctions is not flagged but a node moved by a few km
        or to another continent is. Empty for graphs of fewer than 3 nodes (nothing to compare with)."""
        if self.num_nodes < 3:
            return []
        distances, _ = self._node_tree.query(self.xy, k=2)
        nearest = distances[:, 1]
        limit = max(OUTLIER_MIN_GAP_M, OUTLIER_GAP_FACTOR * float(np.median(nearest)))
        far = np.flatnonzero(nearest > limit)
        return [{"node": self.node_ids[i], "index": int(i), "nearest_m": float(nearest[i])}
                for i in far[np.argsort(-nearest[far], kind="stable")]]

    def stats(self) -> dict:
        """Counts, spacings and area. Spacings are medians in metres:

        - ``median_primary_spacing_m``: median edge length along the road between its two primary nodes (the paper's
          "median distance between the primary nodes", 116 m on Manhattan);
        - ``median_primary_distance_m``: median straight-line distance between the two ends (loops excluded);
        - ``median_secondary_spacing_m``: median step between consecutive nodes along the chains, counting only steps
          between two secondary nodes (the paper's 9.83 m "between adjacent secondary nodes").
        """
        lengths = np.array([e.length_m for e in self.edges])
        straight = np.array([np.linalg.norm(self.xy[e.u] - self.xy[e.v]) for e in self.edges if e.u != e.v])
        steps = np.concatenate([np.diff(e.offsets_m) for e in self.edges if len(e.secondary) > 1] or [np.empty(0)])
        area_km2 = ConvexHull(self.xy).volume / 1e6 if self.num_nodes >= 3 and _not_collinear(self.xy) else 0.0
        degree = np.zeros(self.num_nodes, dtype=int)
        for e in self.edges:
            degree[e.u] += 1
            degree[e.v] += 1
        prim = self.primary_indices()

        def med(a: np.ndarray) -> float | None:
            return float(np.median(a)) if a.size else None

        return {
            "n_nodes": self.num_nodes, "n_primary": int(self.is_primary.sum()),
            "n_secondary": int((~self.is_primary).sum()), "n_edges": len(self.edges),
            "n_junctions": int(np.sum(degree[prim] >= 3)), "n_dead_ends": int(np.sum(degree[prim] == 1)),
            "n_loop_edges": int(sum(e.u == e.v for e in self.edges)),
            "median_primary_spacing_m": med(lengths), "median_primary_distance_m": med(straight),
            "median_secondary_spacing_m": med(steps), "total_road_km": float(lengths.sum() / 1000.0),
            "area_km2": float(area_km2),
        }


def _check_chains(chains: list[list[int]], node_ids: list[str]) -> None:
    """Chains must be non-empty lists of node indices in range, and no node may be both an end (primary) and an
    interior (secondary) node: that would put a junction inside an edge."""
    n = len(node_ids)
    ends: set[int] = set()
    interior: set[int] = set()
    for k, chain in enumerate(chains):
        if len(chain) == 0:
            raise GraphError(f"chain {k} is empty; a chain is [u, q1, ..., qk, v] or [u] for an isolated node")
        bad = [i for i in chain if not (isinstance(i, (int, np.integer)) and 0 <= int(i) < n)]
        if bad:
            raise GraphError(f"chain {k} refers to node index {bad[0]!r}, outside [0, {n})")
        ends.update((int(chain[0]), int(chain[-1])))
        interior.update(int(i) for i in chain[1:-1])
    both = ends & interior
    if both:
        i = min(both)
        raise GraphError(f"node {node_ids[i]!r} is an end of one chain and inside another; a node is either primary "
                         "(the end of edges, or isolated) or secondary (inside exactly one edge), not both")


def _not_collinear(xy: np.ndarray) -> bool:
    centred = xy - xy.mean(axis=0)
    return np.linalg.matrix_rank(centred, tol=1e-6) >= 2


def _project_onto_polyline(shape: np.ndarray, cum: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
    """Nearest point of a polyline to q and its distance along the polyline."""
    p, t, length = _project_onto_segments(shape[:-1], shape[1:], q)
    k = int(np.argmin(np.linalg.norm(p - q, axis=1)))
    return p[k], float(cum[k] + t[k] * length[k])


def _project_onto_segments(a: np.ndarray, b: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project q (2,) onto segments a -> b (S, 2): nearest points (S, 2), their fraction t (S,) along each segment
    and the segment lengths (S,)."""
    d = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / L2, 0.0, 1.0)
    return a + t[:, None] * d, t, np.sqrt(L2)


def outlier_warning(outliers: list[dict]) -> str | None:
    """One sentence naming the nodes :meth:`CityGraph.outlier_nodes` flagged (the first five), or None."""
    if not outliers:
        return None
    shown = ", ".join(f"{o['node']} ({o['nearest_m'] / 1000:.1f} km)" for o in outliers[:5])
    more = f" and {len(outliers) - 5} more" if len(outliers) > 5 else ""
    return (f"{len(outliers)} node(s) lie far from every other node, probably at a wrong position (swapped lat/lon, "
            f"a lost sign, a fix from elsewhere): {shown}{more} to the nearest other node; check their coordinates")
