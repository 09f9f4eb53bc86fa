"""What the input says about a node's camera beyond lat/lon/yaw: its full orientation, height and intrinsics.

A reference image is a camera, not an assumption: wherever a source gives the camera's pitch, roll, height or
intrinsics (a sidecar column, EXIF focal length, XMP gimbal angles, a COLMAP model), the graph carries it per node in
one optional column (``nodes.camera`` of graph.json: an object per node, or null). A field left ``None`` is *not
known*; whoever needs it assumes a default and says so (``peng_geo.references.views.view_assumptions``), never
silently.

Conventions: angles in degrees; ``pitch_deg`` positive looking up, ``roll_deg`` positive clockwise as the camera
sees it (``peng_geo.imagery.camera_rotation``); ``height_m`` the camera centre's z in the graph's local frame (metres
above the frame's ground, as the references' ``camera_height_m``); intrinsics in OpenCV pixels of an image of
``width`` x ``height`` (rescaled to the actual image size when it differs); ``k1``, ``k2`` OpenCV radial distortion
(the image is undistorted to a pinhole before features are extracted).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from peng_geo.errors import GraphError
from peng_geo.numbers import is_finite_number
from solvers.camera import Camera

#: Where each field came from, when a builder knows (e.g. {"intrinsics": "exif", "pitch_deg": "xmp"}).
SourceMap = dict


@dataclass(frozen=True)
class NodeCamera:
    """A node's camera as the input describes it; ``None`` where it says nothing.

    Intrinsics are either (``fx``, ``fy``, ``cx``, ``cy`` with the ``width`` x ``height`` they refer to) or only
    ``hfov_deg`` (principal point then at the image centre, square pixels).
    """

    pitch_deg: float | None = None
    roll_deg: float | None = None
    attitude_sigma_deg: float | None = None   # 1-sigma of pitch_deg and roll_deg, when the source states it
    height_m: float | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    width: int | None = None
    height: int | None = None
    hfov_deg: float | None = None
    k1: float = 0.0
    k2: float = 0.0
    sources: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for f in ("pitch_deg", "roll_deg", "attitude_sigma_deg", "height_m", "fx", "fy", "cx", "cy", "hfov_deg",
                  "k1", "k2"):
            v = getattr(self, f)
            if v is not None and not is_finite_number(v):
                raise GraphError(f"camera {f} must be a finite number or None, got {v!r}")
            if v is not None:
                object.__setattr__(self, f, float(v))
        if self.pitch_deg is not None and not -90.0 <= self.pitch_deg <= 90.0:
            raise GraphError(f"camera pitch_deg must be in [-90, 90], got {self.pitch_deg}")
        if self.attitude_sigma_deg is not None and self.attitude_sigma_deg <= 0:
            raise GraphError(f"camera attitude_sigma_deg must be positive, got {self.attitude_sigma_deg}")
        if self.hfov_deg is not None and not 1.0 <= self.hfov_deg < 180.0:
            raise GraphError(f"camera hfov_deg must be in [1, 180), got {self.hfov_deg}")
        given = [getattr(self, f) is not None for f in ("fx", "fy", "cx", "cy")]
        if any(given) and not all(given):
            raise GraphError("camera intrinsics need all of fx, fy, cx, cy (or only hfov_deg), got "
                             f"fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}")
        if all(given):
            if self.fx <= 0 or self.fy <= 0:
                raise GraphError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
            if self.width is None or self.height is None:
                raise GraphError("camera fx/fy/cx/cy need the width and height (pixels) they refer to")
        for f in ("width", "height"):
            v = getattr(self, f)
            if v is not None:
                if isinstance(v, bool) or int(v) != v or int(v) <= 0:
                    raise GraphError(f"camera {f} must be a positive integer, got {v!r}")
                object.__setattr__(self, f, int(v))

    @property
    def has_intrinsics(self) -> bool:
        return self.fx is not None

    @property
    def is_empty(self) -> bool:
        return self == NodeCamera()

    def merged(self, other: "NodeCamera | None") -> "NodeCamera":
        """This camera with ``other``'s fields filling what this one leaves ``None`` (intrinsics as one unit)."""
        if other is None:
            return self
        changes: dict[str, Any] = {}
        for f in ("pitch_deg", "roll_deg", "height_m"):
            if getattr(self, f) is None and getattr(other, f) is not None:
                changes[f] = getattr(other, f)
        if self.pitch_deg is None and self.roll_deg is None and self.attitude_sigma_deg is None:
            changes["attitude_sigma_deg"] = other.attitude_sigma_deg     # the sigma travels with the tilt it is of
        if not self.has_intrinsics and self.hfov_deg is None and (other.has_intrinsics or other.hfov_deg is not None):
            for f in ("fx", "fy", "cx", "cy", "width", "height", "hfov_deg", "k1", "k2"):
                changes[f] = getattr(other, f)
        sources = {**other.sources, **self.sources}
        return replace(self, **changes, sources=sources)

    def to_dict(self) -> dict[str, Any]:
        """The non-default fields only (compact graph.json)."""
        d = {k: v for k, v in asdict(self).items()
             if k != "sources" and v is not None and not (k in ("k1", "k2") and v == 0.0)}
        if self.sources:
            d["sources"] = dict(self.sources)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NodeCamera":
        if not isinstance(d, dict):
            raise GraphError(f"a node camera must be a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise GraphError(f"unknown node camera field(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


__all__ = ["NodeCamera"]


def photo_camera(meta: NodeCamera | None, image_size: tuple[int, int], photo_fov_deg: float) -> Camera:
    """The pinhole camera of a photo of ``image_size`` (width, height): its metadata's intrinsics (rescaled when they
    were given for another size), else its FOV, else ``photo_fov_deg`` with the principal point at the centre."""
    w, h = image_size
    if meta is not None and meta.has_intrinsics:
        cam = Camera(meta.fx, meta.fy, meta.cx, meta.cy, meta.width, meta.height)
        return cam if cam.size == (w, h) else cam.scaled(w, h)
    fov = meta.hfov_deg if meta is not None and meta.hfov_deg is not None else photo_fov_deg
    return Camera.from_fov(fov, w, h)
