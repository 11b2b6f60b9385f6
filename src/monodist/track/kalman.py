"""The two Kalman filters of a track: one on the image box, one on the metric depth.

BoxKalman (SORT / DeepSORT / ByteTrack): state (cx, cy, a, h, vcx, vcy, va, vh), box centre,
aspect ratio w / h and height in pixels with their per-frame velocities, constant velocity; the
noise scales with the box height, so a near car and a far car are smoothed alike. It works on
stacked arrays of all tracks at once (mean (N, 8), covariance (N, 8, 8)): one predict for 30
tracks costs what one costs.

DepthKalman: state (Z, dZ/dt) in metres and m/s, constant velocity with white-noise
acceleration, time steps in seconds (frames need not be evenly spaced); each frame's distance
estimate is one measurement with its own variance (the distance method's depth_std_m), so a
border-cut box with a wide std moves the estimate little.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MIN_DEPTH_M = 0.5  # the filtered depth never extrapolates nearer than this
# DeepSORT's noise weights, relative to the box height.
_STD_POSITION = 1.0 / 20
_STD_VELOCITY = 1.0 / 160


def xyxy_to_xyah(xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) corners -> (N, 4) centre x, centre y, aspect w / h, height."""
    xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    w = xyxy[:, 2] - xyxy[:, 0]
    h = np.maximum(xyxy[:, 3] - xyxy[:, 1], 1e-6)
    return np.stack([xyxy[:, 0] + w / 2, xyxy[:, 1] + h / 2, w / h, h], axis=1)


def xyah_to_xyxy(xyah: np.ndarray) -> np.ndarray:
    xyah = np.asarray(xyah, np.float64).reshape(-1, 4)
    h = xyah[:, 3]
    w = xyah[:, 2] * h
    return np.stack(
        [xyah[:, 0] - w / 2, xyah[:, 1] - h / 2, xyah[:, 0] + w / 2, xyah[:, 1] + h / 2], 1
    )


class BoxKalman:
    """Constant-velocity filter on (cx, cy, a, h), one frame per step, batched over tracks.

    velocity_noise: per-frame std of the velocity change, as a fraction of the box height.
    DeepSORT's 1/160 suits 25-30 fps pedestrian video; a dashcam at 10 Hz turning a corner
    moves every box by a box width between frames, which needs a quicker filter.
    """

    def __init__(self, velocity_noise: float = _STD_VELOCITY) -> None:
        self.velocity_noise = velocity_noise
        self.F = np.eye(8)
        self.F[:4, 4:] = np.eye(4)
        self.H = np.eye(4, 8)

    @staticmethod
    def _std(
        h: np.ndarray, position: float, velocity: float, aspect: tuple[float, float]
    ) -> np.ndarray:
        # (N, 8) standard deviations: position terms scale with h, the aspect ratio's are fixed
        n = len(h)
        return np.stack(
            [position * h, position * h, np.full(n, aspect[0]), position * h,
             velocity * h, velocity * h, np.full(n, aspect[1]), velocity * h],
            axis=1,
        )  # fmt: skip

    def initiate(self, xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean (N, 8), cov (N, 8, 8)) of new tracks from their first boxes."""
        z = xyxy_to_xyah(xyxy)
        mean = np.concatenate([z, np.zeros_like(z)], axis=1)
        std = self._std(z[:, 3], 2 * _STD_POSITION, 10 * self.velocity_noise, (1e-2, 1e-5))
        return mean, np.einsum("ni,ij->nij", std**2, np.eye(8))

    def predict(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        std = self._std(mean[:, 3], _STD_POSITION, self.velocity_noise, (1e-2, 1e-5))
        q = np.einsum("ni,ij->nij", std**2, np.eye(8))
        mean = mean @ self.F.T
        cov = self.F @ cov @ self.F.T + q
        return mean, cov

    def update(
        self, mean: np.ndarray, cov: np.ndarray, xyxy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        z = xyxy_to_xyah(xyxy)
        h = mean[:, 3]
        r_std = np.stack([_STD_POSITION * h, _STD_POSITION * h, np.full(len(h), 1e-1),
                          _STD_POSITION * h], axis=1)  # fmt: skip
        s = self.H @ cov @ self.H.T + np.einsum("ni,ij->nij", r_std**2, np.eye(4))  # (N, 4, 4)
        gain = cov @ self.H.T @ np.linalg.inv(s)  # (N, 8, 4)
        innovation = z - mean @ self.H.T
        mean = mean + np.einsum("nij,nj->ni", gain, innovation)
        cov = cov - gain @ self.H @ cov
        return mean, cov


@dataclass
class DepthKalman:
    """(Z, dZ/dt) of one track. accel_std: m/s^2 of unmodelled relative acceleration; lower
    smooths more and follows a change of speed later (TrackerConfig chooses it)."""

    accel_std: float = 0.5
    init_speed_std: float = 10.0  # m/s: nothing is known about the speed at first

    z: float = math.nan
    v: float = 0.0
    p00: float = 0.0
    p01: float = 0.0
    p11: float = 0.0
    updates: int = 0
    first_time: float = math.nan
    last_time: float = math.nan

    def predict(self, dt: float) -> None:
        if not math.isfinite(self.z) or dt <= 0:
            return
        q = self.accel_std**2
        self.z += self.v * dt
        if self.z < MIN_DEPTH_M:  # a box still in view is in front of the camera: stop there
            self.z, self.v = MIN_DEPTH_M, 0.0
        # P = F P F^T + Q, F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
        p00 = self.p00 + 2 * dt * self.p01 + dt * dt * self.p11 + q * dt**3 / 3
        p01 = self.p01 + dt * self.p11 + q * dt**2 / 2
        self.p00, self.p01, self.p11 = p00, p01, self.p11 + q * dt

    def update(self, z: float, std: float, time_s: float) -> None:
        """One measurement z (m) with standard deviation std (m), taken at time_s."""
        if not (math.isfinite(z) and z > 0 and math.isfinite(std) and std > 0):
            return
        r = std * std
        if not math.isfinite(self.z):
            self.z, self.v = z, 0.0
            self.p00, self.p01, self.p11 = r, 0.0, self.init_speed_std**2
            self.first_time = time_s
        else:
            s = self.p00 + r
            k0, k1 = self.p00 / s, self.p01 / s
            innovation = z - self.z
            self.z += k0 * innovation
            self.v += k1 * innovation
            p00, p01, p11 = self.p00, self.p01, self.p11
            self.p00, self.p01, self.p11 = (1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01
        self.updates += 1
        self.last_time = time_s

    @property
    def speed_std(self) -> float:
        return math.sqrt(max(self.p11, 0.0))
