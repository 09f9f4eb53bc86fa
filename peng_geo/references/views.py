"""Reference views: which perspective images stand for each node of the graph, and their cameras and poses.

A node with an equirectangular panorama (StreetLearn layout, W == 2 H) gets one perspective crop per canonical heading:
along each road leaving it, both ways (a secondary node: its edge's direction and the reverse; a junction: every
incident edge's bearing and its reverse), merged when two are within ``merge_deg``. A node whose street image is a
perspective photo (a graph built from geotagged images) is one view: the photo itself, facing the node's yaw.

Poses come from the graph's metadata (lat/lon, yaw) and are therefore exactly as good as that metadata: world-to-camera
in the graph's local frame, the camera ``camera_height_m`` above the road.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from peng_geo.errors import PengGeoError
from peng_geo.geo import angle_diff_deg
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation
from solvers import Camera, Pose


class ReferenceError(PengGeoError, ValueError):
    """The reference store cannot be built or read: a bad option, a store made for another graph, a corrupt entry."""


@dataclass(frozen=True)
class ViewOptions:
    """How reference views are made. ``size`` is (width, height) of each crop."""

    fov_deg: float = 90.0
    size: tuple[int, int] = (640, 480)
    merge_deg: float = 20.0
    camera_height_m: float = 2.5
    photo_fov_deg: float = 90.0     # horizontal FOV assumed for perspective reference photos without intrinsics

    def __post_init__(self) -> None:
        if not 10.0 <= float(self.fov_deg) <= 170.0:
            raise ReferenceError(f"view fov_deg must be in [10, 170] degrees, got {self.fov_deg}")
        w, h = self.size
        if int(w) < 32 or int(h) < 32:
            raise ReferenceError(f"view size must be at least 32 x 32 pixels, got {self.size}")
        object.__setattr__(self, "size", (int(w), int(h)))
        if not 0.0 <= self.merge_deg < 90.0:
            raise ReferenceError(f"merge_deg must be in [0, 90), got {self.merge_deg}")
        if not math.isfinite(self.camera_height_m):
            raise ReferenceError(f"camera_height_m must be finite, got {self.camera_height_m}")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "size": list(self.size)}


@dataclass(frozen=True)
class View:
    """One reference image: a crop of node ``node``'s panorama facing ``heading_deg``, or the node's photo.

    ``name`` is ``"<node id>@h<tenths of a degree>"`` (unique in a store); ``camera`` its intrinsics; ``pose`` its
    world-to-camera pose from the graph metadata; ``is_crop`` False for a perspective photo used as it is.
    """

    name: str
    node: int
    heading_deg: float
    camera: Camera
    pose: Pose = field(repr=False)
    is_crop: bool = True


def view_name(node_id: str, heading_deg: float) -> str:
    return f"{node_id}@h{int(round(heading_deg * 10)) % 3600:04d}"


def parse_view_name(name: str) -> tuple[str, float]:
    """(node id, heading in degrees) of a name made by :func:`view_name`."""
    node_id, tenths = name.rsplit("@h", 1)
    return node_id, int(tenths) / 10.0


def canonical_headings(graph: CityGraph, node: int, merge_deg: float) -> list[float]:
    """Headings (degrees, ascending) of the views of ``node``: every road direction leaving it, both ways."""
    raw: list[float] = []
    if graph.is_primary[node]:
        for e in graph.edges_at(node):
            bearings = [e.bearing_leaving(node)] + ([e.bearing_v_deg] if e.u == e.v else [])  # a loop leaves twice
            for b in bearings:
                if math.isfinite(b):
                    raw += [b % 360.0, (b + 180.0) % 360.0]
    else:
        e = graph.edge_of_secondary(node)
        along = e.offsets_m[e.secondary.index(node)]
        d = graph.edge_direction_deg(e.index, along)
        raw += [d, (d + 180.0) % 360.0]
    if not raw:  # an isolated junction, or only zero-length edges: face its stored yaw, both ways
        raw = [float(graph.yaw_deg[node]), (float(graph.yaw_deg[node]) + 180.0) % 360.0]
    kept: list[float] = []
    for h in sorted(raw):
        if all(float(angle_diff_deg(h, k)) > merge_deg for k in kept):
            kept.append(h)
    return kept


def reference_pose(graph: CityGraph, node: int, heading_deg: float, camera_height_m: float) -> Pose:
    """World-to-camera pose of a level view of ``node`` facing ``heading_deg``, from the graph's metadata."""
    x, y = graph.xy[node]
    return Pose.from_center(camera_rotation(heading_deg), np.array([x, y, camera_height_m]))


def views_of_node(graph: CityGraph, node: int, options: ViewOptions, image_size: tuple[int, int] | None) -> list[View]:
    """The views of one node. ``image_size`` (width, height) of its street image decides crop (W == 2 H) or photo;
    None means a panorama is assumed (the size is only known once the image is read)."""
    nid = graph.node_ids[node]
    if image_size is not None and image_size[0] != 2 * image_size[1]:
        heading = float(graph.yaw_deg[node])
        camera = Camera.from_fov(options.photo_fov_deg, *image_size)
        return [View(view_name(nid, heading), node, heading, camera,
                     reference_pose(graph, node, heading, options.camera_height_m), is_crop=False)]
    camera = Camera.from_fov(options.fov_deg, *options.size)
    return [View(view_name(nid, h), node, h, camera, reference_pose(graph, node, h, options.camera_height_m))
            for h in canonical_headings(graph, node, options.merge_deg)]


def closest_view(views: list[View], heading_deg: float, max_diff_deg: float = 60.0) -> View | None:
    """The view facing closest to ``heading_deg``, or None when none is within ``max_diff_deg``."""
    best, best_diff = None, max_diff_deg
    for v in views:
        d = float(angle_diff_deg(v.heading_deg, heading_deg))
        if d <= best_diff:
            best, best_diff = v, d
    return best
