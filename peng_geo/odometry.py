"""Odometry between two consecutive frames of a sequence: the value type the synthetic drives produce and the
sequential tracker (:mod:`peng_geo.sequential`) consumes."""
from dataclasses import dataclass

from peng_geo.errors import QueryError
from peng_geo.numbers import is_finite_number, is_real_number


@dataclass(frozen=True)
class Odometry:
    """The motion from the previous frame to this one: ``distance_m`` travelled (>= 0), ``yaw_change_deg`` (the
    change of heading, degrees, positive clockwise as compass headings are), and optionally their 1-sigma
    uncertainties (None: unknown, the consumer assumes its own default)."""

    distance_m: float
    yaw_change_deg: float
    distance_sigma_m: float | None = None
    yaw_sigma_deg: float | None = None

    def __post_init__(self) -> None:
        for name in ("distance_m", "yaw_change_deg", "distance_sigma_m", "yaw_sigma_deg"):
            value = getattr(self, name)
            if value is None and name in ("distance_sigma_m", "yaw_sigma_deg"):
                continue
            if not is_real_number(value):          # a bool or a string is a mistake, not a distance
                raise QueryError(f"odometry {name} must be a number, got {value!r}")
            if not is_finite_number(value):
                raise QueryError(f"odometry {name} must be finite, got {value!r}")
            if name != "yaw_change_deg" and value < 0:
                raise QueryError(f"odometry {name} must be >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))


__all__ = ["Odometry"]
