"""The pipeline's configuration: plain data, every knob of both stages in one place (JSON round trip)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from peng_geo.errors import ConfigError
from peng_geo.numbers import is_finite_number, is_integer


MODES = ("graph", "hloc")
STAGE2 = ("none", "coarse", "refine")
REFINE = ("pnp", "relative")
#: Where stage 2 ends with the ML query refinement. "photos": on edges of photo references only (measured: KITTI
#: 1.94 -> 1.42 cm median; on the panorama demo no gain, 1.53 vs 1.54 m stored / 0.056 m refined, for +0.14 s/query).
JOINT_REFINEMENT = ("photos", "always", "never")


#: Field metadata marking an option that only stage 1 reads (which junctions and edges are tried). Everything else
#: can change a stage-2 estimate, so the pipeline's estimate cache is keyed by every unmarked field
#: (:meth:`PipelineConfig.stage2_key`): a new option is in the key unless it is marked here, never forgotten.
STAGE1_ONLY = {"stage": 1}


def _stage1(**default: Any) -> Any:
    """A dataclass field (``default=`` or ``default_factory=``) marked :data:`STAGE1_ONLY`."""
    return field(metadata=STAGE1_ONLY, **default)


#: The smallest extraction cap accepted (a query downscaled below it keeps too few keypoints to localise).
MIN_QUERY_MAX_SIDE_PX = 256


@dataclass(frozen=True)
class PipelineConfig:
    """How PEnG localises a query.

    Stage 1: ``retrieval`` back end (+ ``retrieval_config``), the top ``top_k`` junctions with min-max confidence above
    ``min_confidence`` (the paper's k and theta_c). Compass: edges within ``heading_tolerance_deg`` (theta_psi) of the
    heading, either way; at most ``max_edges`` edges tried. Stage 2: ``stage2`` = "refine" (default), "coarse" (the
    best reference's position: the paper's "1 Pose") or "none" (the top junction: "CVGL only"); ``refine`` = "pnp"
    (2D-3D against the metric points of the two references around the best, ``absolute_method`` from the solver
    registry) or "relative" (the paper's variant: relative pose to each, position between them, clamped to the edge);
    ``use_priors`` False triangulates online from the raw metadata poses instead of the precomputed pose priors
    ("2 Pose"). The estimate of an edge is accepted (and the search stops) when its weighted rotational error is at
    most ``max_rotation_error_deg`` (theta, 3 degrees) plus twice the compass sigma, and it has ``accept_inliers``.
    ``mode`` = "hloc" skips the graph: retrieval over every view, top ``hloc_top_k`` verified, PnP.
    """

    mode: str = _stage1(default="graph")
    retrieval: str = _stage1(default="sameview")
    retrieval_config: dict = _stage1(default_factory=dict)
    top_k: int = _stage1(default=5)
    min_confidence: float = _stage1(default=0.5)
    heading_tolerance_deg: float = 45.0
    max_edges: int = _stage1(default=6)
    stage2: str = "refine"
    refine: str = "pnp"
    use_priors: bool = True
    coarse_verify: int = 2
    verify_max_error_px: float = 2.0
    verify_iterations: int = 2000
    min_verified_inliers: int = 15
    absolute_method: str = "pycolmap"
    relative_method: str = "opencv-magsac"
    pnp_max_error_px: float = 4.0
    # Online triangulation between two reference views ("2 Pose" and the hloc-style mode): a point is kept when both
    # reprojections are within this many pixels, its rays meet at this angle at least, and it lies this far in front.
    triangulation_max_error_px: float = 4.0
    triangulation_min_angle_deg: float = 1.0
    triangulation_min_depth_m: float = 0.5
    # The relative pose of the query to a reference (refine="relative"): RANSAC threshold in pixels.
    relative_max_error_px: float = 1.0
    # refine="relative": the pull of the rays' meeting point towards the coarse position (the best reference's
    # centre), horizontal: on a straight road both rays run along it and only the pull fixes the position there (weight
    # per m^2 of squared distance, against 1 per ray). Measured 2026-12-18: the rays alone (1e-9) give 0.44 m median on
    # the exact-metadata tiny city (8 queries, the stage-2 test) against 2.49 m with this pull, but on KITTI they are
    # worse (sift, 31 queries: 7.1-10.5 m median with 1e-9 against 4.78 m with 1e-2), so the paper-like pull stays.
    relative_prior_weight: float = 1e-2
    pnp_window: int = 1
    refine_nearest: int = 2
    joint_refinement: str = "photos"   # the ML query refinement: "photos" (photo references only), "always", "never"
    joint_scale_px: float = 1.0
    joint_max_shift_m: float = 2.0
    min_inliers: int = 12
    # When the cloud links are too few for a PnP: the pose from the best-verified reference's relative pose (five
    # degrees of freedom from its many 2D-2D matches), placed along it by at least this many cloud points
    # (``solvers.scale_along_ray``). For photo references that share little with each other (a photo facing the
    # query's way whose neighbours face elsewhere carries few cloud points).
    single_view_fallback: bool = True
    single_view_min_points: int = 4
    # ... and only from a reference whose relative pose has this many inliers: measured on the exact-metadata tiny
    # photo city, every single-view pose from fewer (18-26) was on the wrong references, 8-40 m off.
    single_view_min_matches: int = 30
    # ... the points being the cloud links and, for the reference's matches below its horizon, where their rays meet
    # the ground (the store frame's z = 0, the references standing at their height above it) within this distance:
    # the ground is taken as flat that far.
    single_view_ground_m: float = 30.0
    # Following a tracked frame's points into the next frame (``peng_geo.localise.follow``): the Lucas-Kanade window
    # (px, odd), its pyramid levels above full resolution, and the largest forward-backward round-trip error (px) of
    # a point kept.
    follow_window_px: int = 21
    follow_levels: int = 3
    follow_max_fb_px: float = 0.5
    follow_max_error_px: float = 1.0
    max_rotation_error_deg: float = 3.0
    no_compass_yaw_allowance_deg: float = 20.0
    accept_inliers: int = 30
    max_height_diff_m: float = 3.0
    max_edge_distance_m: float = 25.0
    default_hfov_deg: float = 90.0
    # Longest side (px) at which query features are extracted; a larger query is downscaled for extraction only
    # (keypoints are mapped back to its own pixels, so its camera is unchanged) and the result says so. It bounds the
    # memory of one query: SIFT's scale space peaks near 230 bytes per pixel (2.8 GB at 4000x3000, 1.5 GB at
    # 3072x2048, measured); 3072 keeps every query of the project's data sets at full resolution. None: no cap.
    query_max_side_px: int | None = 3072
    hloc_top_k: int = 5
    hloc_use_heading: bool = False
    hloc_neighbour_m: float = 25.0
    # hloc mode: the partner view of the best retrieved one must face within this of its heading (a pair to
    # triangulate from needs overlapping views).
    hloc_partner_heading_deg: float = 30.0

    def __post_init__(self) -> None:
        for name, allowed in (("mode", MODES), ("stage2", STAGE2), ("refine", REFINE),
                              ("joint_refinement", JOINT_REFINEMENT)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("top_k", "max_edges", "coarse_verify", "verify_iterations", "min_verified_inliers",
                     "min_inliers", "accept_inliers", "hloc_top_k", "follow_window_px", "single_view_min_points",
                     "single_view_min_matches"):
            value = getattr(self, name)
            if not is_integer(value) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.query_max_side_px is not None:
            if not is_integer(self.query_max_side_px) or self.query_max_side_px < MIN_QUERY_MAX_SIDE_PX:
                raise ConfigError(f"query_max_side_px must be None or an integer >= {MIN_QUERY_MAX_SIDE_PX}, got "
                                  f"{self.query_max_side_px!r}")
            object.__setattr__(self, "query_max_side_px", int(self.query_max_side_px))
        if self.follow_window_px < 3 or self.follow_window_px % 2 == 0:
            raise ConfigError(f"follow_window_px must be an odd integer >= 3, got {self.follow_window_px!r}")
        for name in ("pnp_window", "refine_nearest", "follow_levels"):
            value = getattr(self, name)
            if not is_integer(value) or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("heading_tolerance_deg", "verify_max_error_px", "pnp_max_error_px", "max_rotation_error_deg",
                     "max_height_diff_m", "max_edge_distance_m", "default_hfov_deg", "hloc_neighbour_m",
                     "joint_scale_px", "joint_max_shift_m", "triangulation_max_error_px",
                     "triangulation_min_angle_deg", "triangulation_min_depth_m", "relative_max_error_px",
                     "relative_prior_weight", "follow_max_fb_px", "follow_max_error_px",
                     "hloc_partner_heading_deg", "single_view_ground_m"):
            value = getattr(self, name)
            if not is_finite_number(value) or not value > 0:
                raise ConfigError(f"{name} must be a positive number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not is_finite_number(self.min_confidence) or not 0.0 <= self.min_confidence <= 1.0:
            raise ConfigError(f"min_confidence must be a number in [0, 1], got {self.min_confidence!r}")
        object.__setattr__(self, "min_confidence", float(self.min_confidence))

    def replace(self, **changes: Any) -> "PipelineConfig":
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise ConfigError(f"unknown pipeline option(s) {unknown}")
        return PipelineConfig(**{**asdict(self), **changes})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def stage2_key(self) -> tuple[tuple[str, str], ...]:
        """The options an edge's stage-2 estimate depends on, as a hashable key: every field not marked
        :data:`STAGE1_ONLY` (two pipelines that differ only in retrieval share their estimates)."""
        return tuple((f.name, repr(getattr(self, f.name))) for f in fields(self) if f.metadata != STAGE1_ONLY)
