"""Reference views: which perspective images stand for each node of the graph, and their cameras and poses.

A node with an equirectangular panorama (StreetLearn layout, W == 2 H) gets one perspective crop per canonical heading:
along each road leaving it, both ways (a secondary node: its edge's direction and the reverse; a junction: every
incident edge's bearing and its reverse), merged when two are within ``merge_deg``. A node whose street image is a
perspective photo (a graph built from geotagged images) is one view: the photo itself, a fully posed camera.

Poses come from the graph's metadata and are therefore exactly as good as that metadata: world-to-camera in the
graph's local frame. A photo's camera is read from the graph's ``cameras`` column (``peng_geo.graph.camera``): yaw
(the node's), pitch, roll, height and intrinsics (fx, fy, cx, cy, radial distortion). Whatever a node's metadata does
not give is assumed - a level camera, ``camera_height_m`` above the ground (the graph metadata's, else the option),
a horizontal FOV of ``photo_fov_deg`` with the principal point at the centre - and *said*:
:func:`view_assumptions` names each assumption, the precompute prints each once per city and records it in the
store's report. A panorama is gravity-aligned by the equirectangular format's definition, so its crops are level
cameras whose intrinsics we choose; only their height can be an assumption.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from peng_geo.errors import ReferenceStoreError
from peng_geo.geo import angle_diff_deg
from peng_geo.graph.camera import NodeCamera, photo_camera
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation
from solvers import Camera, Pose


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
            raise ReferenceStoreError(f"view fov_deg must be in [10, 170] degrees, got {self.fov_deg}")
        w, h = self.size
        if int(w) < 32 or int(h) < 32:
            raise ReferenceStoreError(f"view size must be at least 32 x 32 pixels, got {self.size}")
        object.__setattr__(self, "size", (int(w), int(h)))
        if not 0.0 <= self.merge_deg < 90.0:
            raise ReferenceStoreError(f"merge_deg must be in [0, 90), got {self.merge_deg}")
        if not math.isfinite(self.camera_height_m):
            raise ReferenceStoreError(f"camera_height_m must be finite, got {self.camera_height_m}")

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
    distortion: tuple[float, float] = (0.0, 0.0)   # OpenCV k1, k2 of the photo file; the features are undistorted

    @property
    def is_level(self) -> bool:
        """True when the camera's x axis is horizontal and it looks horizontally (a panorama crop)."""
        return abs(float(self.pose.R[2, 2])) < 1e-6 and abs(float(self.pose.R[0, 2])) < 1e-6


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


def reference_pose(graph: CityGraph, node: int, heading_deg: float, camera_height_m: float,
                   pitch_deg: float = 0.0, roll_deg: float = 0.0) -> Pose:
    """World-to-camera pose of a view of ``node`` facing ``heading_deg`` (level unless pitch/roll are given), centred
    ``camera_height_m`` above the ground at the node's metadata position."""
    x, y = graph.xy[node]
    return Pose.from_center(camera_rotation(heading_deg, pitch_deg, roll_deg), np.array([x, y, camera_height_m]))


def default_height_m(graph: CityGraph, options: ViewOptions) -> tuple[float, bool]:
    """(the references' height when a node's camera does not say, whether the graph's metadata gave it)."""
    if "camera_height_m" in graph.metadata:
        return float(graph.metadata["camera_height_m"]), True
    return float(options.camera_height_m), False


#: The assumptions a view can rest on, and how to replace each by a measurement.
ASSUMPTIONS = {
    "intrinsics": "no intrinsics: a horizontal FOV of {fov:g} deg with the principal point at the centre is assumed "
                  "(give fx, fy, cx, cy or fov per image in the positions sidecar, EXIF focal length, or set "
                  "--photo-fov)",
    "orientation": "no pitch/roll: a level camera is assumed (give pitch and roll columns, XMP GPano/DJI gimbal "
                   "angles or a COLMAP model)",
    "height": "no camera height: {height:g} m above the ground is assumed (give height_m or altitude per image, "
              "camera_height_m in the graph metadata, or set --camera-height)",
}


def view_assumptions(graph: CityGraph, node: int, options: ViewOptions, is_photo: bool) -> dict[str, str]:
    """What a view of ``node`` assumes that its metadata does not say: {key of ASSUMPTIONS: sentence}."""
    meta = graph.cameras[node]
    height, from_graph = default_height_m(graph, options)
    out = {}
    if not from_graph and (meta is None or meta.height_m is None):
        out["height"] = ASSUMPTIONS["height"].format(height=height)
    if is_photo:
        if meta is None or (not meta.has_intrinsics and meta.hfov_deg is None):
            out["intrinsics"] = ASSUMPTIONS["intrinsics"].format(fov=options.photo_fov_deg)
        if meta is None or meta.pitch_deg is None or meta.roll_deg is None:
            out["orientation"] = ASSUMPTIONS["orientation"]
    return out


def views_of_node(graph: CityGraph, node: int, options: ViewOptions, image_size: tuple[int, int] | None) -> list[View]:
    """The views of one node. ``image_size`` (width, height) of its street image decides crop (W == 2 H) or photo;
    None means a panorama is assumed (the size is only known once the image is read)."""
    nid = graph.node_ids[node]
    meta = graph.cameras[node]
    height, _ = default_height_m(graph, options)
    if meta is not None and meta.height_m is not None:
        height = meta.height_m
    if image_size is not None and image_size[0] != 2 * image_size[1]:
        heading = float(graph.yaw_deg[node])
        camera = photo_camera(meta, image_size, options.photo_fov_deg)
        pitch = meta.pitch_deg if meta is not None and meta.pitch_deg is not None else 0.0
        roll = meta.roll_deg if meta is not None and meta.roll_deg is not None else 0.0
        distortion = (meta.k1, meta.k2) if meta is not None else (0.0, 0.0)
        return [View(view_name(nid, heading), node, heading, camera,
                     reference_pose(graph, node, heading, height, pitch, roll), is_crop=False,
                     distortion=distortion)]
    camera = Camera.from_fov(options.fov_deg, *options.size)
    return [View(view_name(nid, h), node, h, camera, reference_pose(graph, node, h, height))
            for h in canonical_headings(graph, node, options.merge_deg)]


def closest_view(views: list[View], heading_deg: float, max_diff_deg: float = 60.0) -> View | None:
    """The view facing closest to ``heading_deg``, or None when none is within ``max_diff_deg``."""
    best, best_diff = None, max_diff_deg
    for v in views:
        d = float(angle_diff_deg(v.heading_deg, heading_deg))
        if d <= best_diff:
            best, best_diff = v, d
    return best
