"""Odometry between two consecutive frames of a sequence: the value type the synthetic drives produce and the
sequential tracker (:mod:`peng_geo.sequential`) consumes."""
from dataclasses import dataclass

from peng_geo.errors import QueryError
from peng_geo.numbers import is_finite_number, is_real_number


@dataclass(frozen=True)
class Odometry:
    """The motion from the previous frame to this one: ``distance_m`` travelled (>= 0), ``yaw_change_deg`` (the
    change of heading, degrees, positive clockwise as compass headings are), and optionally their 1-sigma
    uncertainties (None: unknown, the consumer assumes its own default).

    ``distance_scale_sigma`` (optional, a fraction): how much of ``distance_sigma_m`` is a scale error common to the
    whole sequence (a wheel's radius, a speedometer's calibration) rather than noise new in every frame: the total is
    ``distance_scale_sigma x distance_m`` plus the per-frame part, as a sensor's specification gives them ("1 % of
    distance + 2 cm"). A tracker estimates such a scale online (:mod:`peng_geo.sequential.dead_reckoning`); None:
    all of ``distance_sigma_m`` is per-frame noise."""

    distance_m: float
    yaw_change_deg: float
    distance_sigma_m: float | None = None
    yaw_sigma_deg: float | None = None
    distance_scale_sigma: float | None = None

    def __post_init__(self) -> None:
        for name in ("distance_m", "yaw_change_deg", "distance_sigma_m", "yaw_sigma_deg", "distance_scale_sigma"):
            value = getattr(self, name)
            if value is None and name not in ("distance_m", "yaw_change_deg"):     # the optional ones
                continue
            if not is_real_number(value):          # a bool or a string is a mistake, not a distance
                raise QueryError(f"odometry {name} must be a number, got {value!r}")
            if not is_finite_number(value):
                raise QueryError(f"odometry {name} must be finite, got {value!r}")
            if name != "yaw_change_deg" and value < 0:
                raise QueryError(f"odometry {name} must be >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.distance_scale_sigma is not None:
            if self.distance_sigma_m is None:
                raise QueryError("odometry distance_scale_sigma is the part of distance_sigma_m that is a scale error; "
                                 "give distance_sigma_m too")
            if self.distance_scale_sigma * self.distance_m > self.distance_sigma_m * (1.0 + 1e-9) + 1e-12:
                raise QueryError(f"odometry distance_scale_sigma {self.distance_scale_sigma:g} x distance_m "
                                 f"{self.distance_m:g} exceeds distance_sigma_m {self.distance_sigma_m:g}: the scale "
                                 "error is a part of the distance's sigma, not more than all of it")

    @property
    def white_distance_sigma_m(self) -> float | None:
        """The per-frame part of ``distance_sigma_m`` (all of it when ``distance_scale_sigma`` is None)."""
        if self.distance_sigma_m is None:
            return None
        if self.distance_scale_sigma is None:
            return self.distance_sigma_m
        return max(self.distance_sigma_m - self.distance_scale_sigma * self.distance_m, 0.0)


__all__ = ["Odometry"]
