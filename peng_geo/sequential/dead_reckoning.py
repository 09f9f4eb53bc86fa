"""The metric half of the tracker: an extended Kalman filter on the camera's (x, y, yaw) and the vehicle's odometry
scale and camera mount, driven by the odometry and corrected by the fixes (the particle filter on the graph,
:mod:`peng_geo.sequential.filter`, is the other half: which edge, which branch at a junction, which edges stage 2
tries).

Why two: the particles live on the edges' centrelines with a lateral offset, which is the right state for the
topology (a junction splits them into branches the compass and the fixes prune), but a car's path is not the
centreline plus a constant: lanes curve with the road's polyline, corners are cut, lanes change. Predicted along the
centreline the demo drives drifted ~1 m in three frames on a straight block and 13 m through a corner. Dead
reckoning (the distance along the current yaw, the yaw by the odometry's yaw change) follows the path the car drives;
its error grows with the odometry's noise alone (1 % of the distance and 0.2 deg per frame on the drives), so a frame
can be reported from the prediction for several frames without losing what the last fix knew.

State x = (east m, north m, yaw deg, k, m deg); covariance P (5, 5). Yaw is the camera's heading; the car moves
along it less the camera's mounting yaw (``TrackerOptions.camera_mount_deg``: 0 for a forward camera, announced) less
m. The last two are the vehicle's, constant over a drive, and estimated online from the fixes (through their
correlation with the position the filter learns them; the odometry alone cannot):

* k, the odometry's scale: the car moves k x the distance it reports. A wheel odometry is off by a factor common to
  the whole drive (a tyre's radius: 1 % on the synthetic drives), per frame 3.6 cm of the drives' 3.6 m steps
  against 2 cm of white noise; taken as per-frame noise it makes the prediction's sigma grow 2.8x faster than the part
  that does not repeat. When the odometry says how much of its sigma is such a scale (``Odometry.distance_scale_sigma``)
  k starts at 1 with that sigma (fixes 50 m apart pin it to a tenth of a percent); else it stays exactly 1 with no
  variance.
* m, the direction of travel about the camera's yaw beyond its stated mount: a camera bolted on a degree or two off
  the car's axis (KITTI) moves the car 6-13 cm per 3.6 m step sideways of where its yaw points, the same way every
  frame. Its prior sigma is :meth:`predict`'s ``mount_offset_sigma_deg`` (0: not estimated, m stays 0); what does
  change from frame to frame (side-slip, the car's sway) is ``mount_sigma_deg``'s white noise.

:meth:`reset` after a relocalisation keeps both (the vehicle is the same), uncorrelated with the new pose.
"""
from __future__ import annotations

import math

import numpy as np

from peng_geo.geo import wrap_deg

SCALE, MOUNT = 3, 4            # indices of the vehicle's states in x


class DeadReckoning:
    """An EKF of (x, y, yaw, odometry scale, mount offset) (see the module docstring). :meth:`reset` from a fix,
    :meth:`predict` by one frame's odometry, :meth:`update` with a fix (position and optionally yaw) or
    :meth:`update_yaw` with a compass."""

    def __init__(self) -> None:
        self.x = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        self.P = np.diag([1.0, 1.0, 1.0, 0.0, 0.0])
        self._priors: set[int] = set()       # the vehicle states whose prior has been set (by the first predict)

    def reset(self, xy: np.ndarray, cov: np.ndarray, yaw_deg: float, yaw_sigma_deg: float) -> None:
        """Start at a fix: position (2,) with covariance (2, 2), yaw and its sigma (degrees); the vehicle's states
        (scale, mount offset) and their covariance are kept, uncorrelated with the new pose."""
        vehicle, vehicle_cov = self.x[SCALE:].copy(), self.P[SCALE:, SCALE:].copy()
        self.x = np.concatenate([[float(xy[0]), float(xy[1]), float(yaw_deg) % 360.0], vehicle])
        self.P = np.zeros((5, 5))
        self.P[:2, :2] = np.asarray(cov, float)
        self.P[2, 2] = float(yaw_sigma_deg) ** 2
        self.P[SCALE:, SCALE:] = vehicle_cov

    def predict(self, distance_m: float, yaw_change_deg: float, distance_sigma_m: float, yaw_sigma_deg: float,
                extra_sigma_m: float = 0.0, mount_deg: float = 0.0, mount_sigma_deg: float = 0.0,
                scale_sigma: float | None = None, mount_offset_sigma_deg: float | None = None) -> None:
        """Move by the scale x ``distance_m`` along the mean of the yaws before and after the step (an arc's chord)
        less the camera's ``mount_deg`` (its yaw from the direction of travel: 0 forward, 180 a rear camera) and the
        estimated mount offset, turn by ``yaw_change_deg`` (clockwise). ``distance_sigma_m`` and ``yaw_sigma_deg``:
        the odometry's per-frame (white) sigmas; ``mount_sigma_deg``: the per-frame noise of the direction of travel
        about the camera's yaw (side-slip, sway: not the yaw's own error, so it spreads the motion across its
        direction without turning the camera); ``scale_sigma`` (a fraction) and ``mount_offset_sigma_deg``: the prior
        sigmas of the vehicle's states, taken from the first call that gives each (see the module docstring);
        ``extra_sigma_m``: isotropic process noise (the tracker's model of the references' error changing as the
        car moves on)."""
        for index, sigma in ((SCALE, scale_sigma), (MOUNT, mount_offset_sigma_deg)):
            if sigma is not None and sigma > 0 and index not in self._priors:
                self.P[index, index] = float(sigma) ** 2
                self._priors.add(index)
        yaw0, scale, offset = self.x[2], self.x[SCALE], self.x[MOUNT]
        step = scale * distance_m
        mid = math.radians(yaw0 + 0.5 * yaw_change_deg - mount_deg - offset)
        s, c = math.sin(mid), math.cos(mid)
        self.x = np.array([self.x[0] + step * s, self.x[1] + step * c, (yaw0 + yaw_change_deg) % 360.0, scale,
                           offset])
        # Jacobian of the motion with respect to the state (angles in degrees) and to the odometry (distance, dyaw)
        k = math.radians(1.0) * step
        F = np.eye(5)
        F[:2, 2] = [k * c, -k * s]
        F[:2, SCALE] = [distance_m * s, distance_m * c]
        F[:2, MOUNT] = [-k * c, k * s]
        G = np.zeros((5, 2))
        G[:3] = [[s, 0.5 * k * c], [c, -0.5 * k * s], [0.0, 1.0]]
        Q = G @ np.diag([distance_sigma_m ** 2, yaw_sigma_deg ** 2]) @ G.T
        Q[:2, :2] += np.eye(2) * extra_sigma_m ** 2
        across = np.array([c, -s])
        Q[:2, :2] += (k * mount_sigma_deg) ** 2 * np.outer(across, across)
        self.P = F @ self.P @ F.T + Q

    def mahalanobis2(self, xy: np.ndarray, cov: np.ndarray) -> float:
        """Squared Mahalanobis distance of a fix's position (2,) from the prediction, under both covariances."""
        d = np.asarray(xy, float)[:2] - self.x[:2]
        return float(d @ np.linalg.solve(self.P[:2, :2] + np.asarray(cov, float), d))

    def update(self, xy: np.ndarray, cov: np.ndarray, yaw_deg: float | None = None,
               yaw_sigma_deg: float | None = None) -> None:
        """Fuse a fix: its position (2,) with covariance (2, 2), and its yaw when given with a finite sigma."""
        use_yaw = yaw_deg is not None and yaw_sigma_deg is not None and math.isfinite(yaw_deg) \
            and math.isfinite(yaw_sigma_deg)
        H = np.eye(5)[:3 if use_yaw else 2]
        R = np.zeros((len(H), len(H)))
        R[:2, :2] = np.asarray(cov, float)
        z = np.asarray(xy, float)[:2] - self.x[:2]
        if use_yaw:
            R[2, 2] = max(float(yaw_sigma_deg), 0.05) ** 2
            z = np.append(z, float(wrap_deg(yaw_deg - self.x[2])))
        self._correct(H, R, z)

    def update_yaw(self, yaw_deg: float, sigma_deg: float) -> None:
        """Fuse a yaw measurement (a compass) of 1-sigma ``sigma_deg``."""
        H = np.eye(5)[2:3]
        self._correct(H, np.array([[float(sigma_deg) ** 2]]), np.array([float(wrap_deg(yaw_deg - self.x[2]))]))

    def _correct(self, H: np.ndarray, R: np.ndarray, innovation: np.ndarray) -> None:
        S = H @ self.P @ H.T + R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ innovation
        self.x[2] %= 360.0
        I_KH = np.eye(5) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T            # Joseph form: stays symmetric and positive
        self.P = 0.5 * (self.P + self.P.T)

    @property
    def xy(self) -> np.ndarray:
        return self.x[:2].copy()

    @property
    def cov_xy(self) -> np.ndarray:
        return self.P[:2, :2].copy()

    @property
    def yaw_deg(self) -> float:
        return float(self.x[2])

    @property
    def yaw_sigma_deg(self) -> float:
        return float(math.sqrt(max(self.P[2, 2], 0.0)))

    @property
    def scale(self) -> float:
        """The odometry's estimated scale (the car moves this x the distance it reports; 1 when not estimated)."""
        return float(self.x[SCALE])

    @property
    def scale_sigma(self) -> float:
        return float(math.sqrt(max(self.P[SCALE, SCALE], 0.0)))

    @property
    def mount_offset_deg(self) -> float:
        """The estimated direction of travel about the camera's yaw beyond the stated mount (0 when not estimated)."""
        return float(self.x[MOUNT])

    @property
    def mount_offset_sigma_deg(self) -> float:
        return float(math.sqrt(max(self.P[MOUNT, MOUNT], 0.0)))


__all__ = ["DeadReckoning"]
