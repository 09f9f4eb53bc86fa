"""Reference photos: one perspective photo per reference node instead of a level panorama, as a phone or a car
camera gives them.

Every node's photo is cropped from a panorama rendered at the node's true position (camera height
``CAMERA_HEIGHT_M``) with its own random but seeded camera (:class:`PhotoOptions` holds every range):

- heading: the street was captured by two passes, one each way (a drive or a walk there and back, as street-level
  captures usually are), each taking a photo every other node, the two staggered: along an edge the photos' travel
  direction alternates node by node (which way the first one faces is drawn per edge). With probability
  ``1 - side_fraction`` a photo faces its travel direction plus a yaw offset uniform in +-``along_offset_deg``;
  otherwise the side of the road (a pedestrian photographing facades), ``side_offset_deg`` off the travel direction,
  to the left or the right. At a junction the road is one of its edges and the way either, drawn at random. (One
  photo per node facing a random way, the first version of this mode, left most queries sharing nothing with the
  photos 10 m around them: no method can place those, so it measured the data, not the pipeline.)
  :func:`capture_passes` lists each edge's two passes in capture order (the ``phone`` difficulty's metadata errors
  follow them).
- pitch uniform in ``pitch_deg``, roll uniform in ``roll_deg``, horizontal FOV uniform in ``hfov_deg``, square pixels,
  the principal point off the image centre by up to ``principal_offset`` of the width (height) in x (y).
- the rotation is ``camera_rotation(yaw, pitch, roll)`` (world-to-camera, x right, y down, z forward); pixel (u, v)
  looks along ``R.T @ K^-1 [u, v, 1]`` exactly (``peng_geo.imagery.pano_crop_maps``).

The panorama a photo is cut from is by default rendered at the photo's own angular resolution (its focal length in
pixels per radian, at least the preset's panorama width) and only over the window the crop reads
(``match_resolution``): a 60-degree photo from the preset's 1664-pixel panorama would be a 2x upsampling, visibly
softer than a photo. The stored metadata (graph.json) carries the difficulty's GNSS and compass errors on position
and yaw, and, for pitch and roll, a per-photo attitude error of ``attitude_sigma_deg`` (default by difficulty:
easy 0, realistic 1, hard 2 degrees); the manifest keeps the truth.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from peng_geo.errors import SynthError
from peng_geo.graph.model import CityGraph
from peng_geo.imagery import camera_rotation, pano_crop_maps, perspective_crop
from peng_geo.synth.render import Render, Scene, render_panorama, render_panorama_window
from solvers import Camera

#: The stored pitch/roll error (degrees, one sigma, independent per photo) of each difficulty.
ATTITUDE_SIGMA_DEG = {"easy": 0.0, "realistic": 1.0, "hard": 2.0, "phone": 1.0}


@dataclass(frozen=True)
class PhotoOptions:
    """How reference photos are drawn (see the module doc). ``size`` None: the preset's ``photo_size``;
    ``attitude_sigma_deg`` None: :data:`ATTITUDE_SIGMA_DEG` of the difficulty."""

    size: tuple[int, int] | None = None
    along_offset_deg: float = 30.0
    side_fraction: float = 0.25
    side_offset_deg: tuple[float, float] = (60.0, 90.0)
    pitch_deg: tuple[float, float] = (-5.0, 15.0)
    roll_deg: tuple[float, float] = (-3.0, 3.0)
    hfov_deg: tuple[float, float] = (60.0, 100.0)
    principal_offset: float = 0.03
    attitude_sigma_deg: float | None = None
    match_resolution: bool = True
    keep_panoramas: bool = True

    def __post_init__(self) -> None:
        def pair(name: str, lo: float, hi: float) -> None:
            a, b = getattr(self, name)
            if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
                raise SynthError(f"photo {name} must be a range (low, high) inside [{lo}, {hi}], got {(a, b)}")
            object.__setattr__(self, name, (float(a), float(b)))

        pair("side_offset_deg", 0.0, 180.0)
        pair("pitch_deg", -60.0, 60.0)
        pair("roll_deg", -45.0, 45.0)
        pair("hfov_deg", 10.0, 150.0)
        if not 0.0 <= self.along_offset_deg <= 180.0:
            raise SynthError(f"photo along_offset_deg must be in [0, 180], got {self.along_offset_deg}")
        if not 0.0 <= self.side_fraction <= 1.0:
            raise SynthError(f"photo side_fraction must be in [0, 1], got {self.side_fraction}")
        if not 0.0 <= self.principal_offset <= 0.25:
            raise SynthError(f"photo principal_offset must be in [0, 0.25] of the size, got {self.principal_offset}")
        if self.attitude_sigma_deg is not None and not 0.0 <= self.attitude_sigma_deg <= 10.0:
            raise SynthError(f"photo attitude_sigma_deg must be in [0, 10], got {self.attitude_sigma_deg}")
        if self.size is not None:
            w, h = self.size
            if int(w) != w or int(h) != h or not (32 <= int(w) <= 8192 and 32 <= int(h) <= 8192):
                raise SynthError(f"photo size must be (width, height) in pixels, 32 to 8192, got {self.size}")
            object.__setattr__(self, "size", (int(w), int(h)))

    def resolved(self, size: tuple[int, int], difficulty_name: str) -> "PhotoOptions":
        """These options with ``size`` and ``attitude_sigma_deg`` filled in."""
        sigma = self.attitude_sigma_deg
        if sigma is None:
            if difficulty_name not in ATTITUDE_SIGMA_DEG:
                raise SynthError(f"no default attitude_sigma_deg for difficulty {difficulty_name!r}; pass one")
            sigma = ATTITUDE_SIGMA_DEG[difficulty_name]
        return PhotoOptions(**{**asdict(self), "size": tuple(self.size or size), "attitude_sigma_deg": float(sigma)})

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


@dataclass(frozen=True)
class RefPhoto:
    """One node's photo: its true heading ``yaw_deg`` [0, 360), ``pitch_deg``, ``roll_deg``, intrinsics ``camera``;
    its capture pass's travel direction (``road_deg``) and its offset from it
    (``offset_deg``, (-180, 180]), ``side`` when it faces the side of the road; the stored (noisy) attitude."""

    node: int
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    camera: Camera
    road_deg: float
    offset_deg: float
    side: bool
    stored_pitch_deg: float
    stored_roll_deg: float

    @property
    def R(self) -> np.ndarray:
        """World-to-camera rotation (3, 3)."""
        return camera_rotation(self.yaw_deg, self.pitch_deg, self.roll_deg)


def _travel_direction(graph: CityGraph, node: int, seed: int, rng: np.random.Generator) -> float:
    """The travel direction (bearing, degrees) of the capture pass that took ``node``'s photo (the module doc): on an
    edge, the road direction towards v or towards u, alternating along the edge from a per-edge seeded start; at a
    junction one incident edge's bearing, either way, drawn with ``rng``; the node's yaw when it has no road with a
    direction."""
    if graph.is_primary[node]:
        bearings = [b for e in graph.edges_at(node) for b in [e.bearing_leaving(node)] if math.isfinite(b)]
        road = float(bearings[int(rng.integers(len(bearings)))]) if bearings else float(graph.yaw_deg[node])
        return (road + (0.0 if rng.random() < 0.5 else 180.0)) % 360.0
    e = graph.edge_of_secondary(node)
    k = e.secondary.index(node)
    road = float(graph.edge_direction_deg(e.index, e.offsets_m[k]))
    return (road + 180.0 * ((k + _first_back(seed, e.index)) % 2)) % 360.0


def _first_back(seed: int, edge: int) -> int:
    """1 when the first photo along ``edge`` (from u) belongs to the pass walked towards u, else 0 (seeded)."""
    return int(np.random.default_rng(np.random.SeedSequence([int(seed), 52, edge])).integers(2))


@dataclass(frozen=True)
class CapturePass:
    """One capture pass along an edge: its photos' ``nodes`` in the order they were taken, ``along_m`` their
    distances from the edge's u end (same order), ``forward`` when it was walked u -> v."""

    edge: int
    nodes: tuple[int, ...]
    along_m: tuple[float, ...]
    forward: bool


def capture_passes(graph: CityGraph, seed: int) -> list[CapturePass]:
    """The two capture passes of every edge with secondary nodes (see the module doc: each takes every other photo,
    one walked u -> v, the other back), as :func:`plan_reference_photos` draws them with the same ``seed``. A
    junction's photo belongs to no pass (its road and way are drawn per photo)."""
    out = []
    for e in graph.edges:
        if not e.secondary:
            continue
        back = _first_back(seed, e.index)
        ks = range(len(e.secondary))
        fwd = [k for k in ks if (k + back) % 2 == 0]
        bwd = [k for k in reversed(ks) if (k + back) % 2 == 1]
        for forward, order in ((True, fwd), (False, bwd)):
            if order:
                out.append(CapturePass(e.index, tuple(e.secondary[k] for k in order),
                                       tuple(float(e.offsets_m[k]) for k in order), forward))
    return out


def plan_reference_photos(graph: CityGraph, options: PhotoOptions, seed: int) -> list[RefPhoto]:
    """One photo per node of the true ``graph``, deterministic in (``seed``, node index); ``options`` resolved
    (:meth:`PhotoOptions.resolved`)."""
    if options.size is None or options.attitude_sigma_deg is None:
        raise SynthError("plan_reference_photos needs resolved PhotoOptions (size and attitude_sigma_deg set)")
    w, h = options.size
    out = []
    for i in range(graph.num_nodes):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 50, i]))
        side = bool(rng.random() < options.side_fraction)
        road = _travel_direction(graph, i, seed, rng)
        if side:     # to the left or the right of the road
            offset = float(rng.uniform(*options.side_offset_deg)) * (1.0 if rng.random() < 0.5 else -1.0)
        else:
            offset = float(rng.uniform(-options.along_offset_deg, options.along_offset_deg))
        pitch = float(rng.uniform(*options.pitch_deg))
        roll = float(rng.uniform(*options.roll_deg))
        hfov = float(rng.uniform(*options.hfov_deg))
        dx, dy = rng.uniform(-options.principal_offset, options.principal_offset, 2)
        f = (w / 2.0) / math.tan(math.radians(hfov) / 2.0)
        camera = Camera(f, f, (w - 1) / 2.0 + dx * w, (h - 1) / 2.0 + dy * h, w, h)
        noise = np.random.default_rng(np.random.SeedSequence([int(seed), 51, i])).normal(0.0, 1.0, 2) \
            * options.attitude_sigma_deg
        out.append(RefPhoto(node=i, yaw_deg=float((road + offset) % 360.0), pitch_deg=pitch, roll_deg=roll,
                            camera=camera, road_deg=float(road), offset_deg=offset, side=side,
                            stored_pitch_deg=float(np.clip(pitch + noise[0], -90.0, 90.0)),
                            stored_roll_deg=float(roll + noise[1])))
    return out


def photo_pano_width(photo: RefPhoto, min_width: int) -> int:
    """Width of the panorama a photo is cut from at its own angular resolution: 2 pi x its focal length (pixels per
    radian), a multiple of 4 (so the height is even and no row lies on the horizon), at least ``min_width``."""
    f = max(photo.camera.fx, photo.camera.fy)
    return max(int(min_width), 4 * int(math.ceil(math.pi * f / 2.0)))


def render_reference_photo(scene: Scene, centre_xy: np.ndarray, photo: RefPhoto, pano_size: tuple[int, int],
                           pano_yaw_deg: float, match_resolution: bool = True, with_depth: bool = False) -> Render:
    """The photo (h, w, 3) uint8 cropped from the panorama at ``centre_xy`` (and with ``with_depth`` the range along
    each pixel's ray, metres, inf for sky: the nearest panorama pixel's).

    ``match_resolution``: the panorama is rendered at :func:`photo_pano_width` (at least ``pano_size``'s width) with
    its centre column facing the photo, and only the window the crop reads (bit for bit the pixels of the whole
    panorama there, :func:`render_panorama_window`). Otherwise the whole panorama of ``pano_size`` facing
    ``pano_yaw_deg`` (the node's stored panorama, before JPEG) is rendered and cropped.
    """
    if not match_resolution:
        pano = render_panorama(scene, centre_xy, pano_yaw_deg, *pano_size, with_depth=with_depth)
        crop = perspective_crop(pano.image, pano_yaw_deg, None, photo.yaw_deg, photo.pitch_deg,
                                roll_deg=photo.roll_deg, camera=photo.camera)
        depth = perspective_crop(pano.depth, pano_yaw_deg, None, photo.yaw_deg, photo.pitch_deg,
                                 interpolation=cv2.INTER_NEAREST, roll_deg=photo.roll_deg,
                                 camera=photo.camera).image if with_depth else None
        return Render(image=crop.image, depth=depth)
    pw = photo_pano_width(photo, pano_size[0])
    ph = pw // 2
    # centred on the photo's heading: its rays stay within +-(hfov/2 + a little) of the centre column, off the seam
    map_x, map_y = pano_crop_maps(photo.camera, photo.R, photo.yaw_deg, pw, ph)
    c0, c1 = int(np.floor(map_x.min())) - 1, int(np.ceil(map_x.max())) + 2
    r0, r1 = max(0, int(np.floor(map_y.min())) - 1), min(ph, int(np.ceil(map_y.max())) + 2)
    window = render_panorama_window(scene, centre_xy, photo.yaw_deg, pw, ph, (c0, c1), (r0, r1), with_depth)
    mx, my = (map_x - c0).astype(np.float32), (map_y - r0).astype(np.float32)
    image = cv2.remap(window.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    depth = cv2.remap(window.depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE) \
        if with_depth else None
    return Render(image=image, depth=depth)


__all__ = ["ATTITUDE_SIGMA_DEG", "CapturePass", "PhotoOptions", "RefPhoto", "capture_passes", "photo_pano_width",
           "plan_reference_photos", "render_reference_photo"]
