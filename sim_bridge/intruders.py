"""Intruder motion models, unknown to the companion; deterministic under a seed.

Every model has the same `step(dt_s)` contract and exposes its true state `p_ned_m` (3,)
and `v_ned_mps` (3,) in local NED. `head_on` and `crossing` place a straight-line intruder
so that it meets a straight own path at a chosen time.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


class IntruderMotion(Protocol):
    p_ned_m: Vec
    v_ned_mps: Vec

    def step(self, dt_s: float) -> None: ...


class Straight:
    """Constant velocity."""

    def __init__(self, p0_ned_m: Vec, v_ned_mps: Vec) -> None:
        self.p_ned_m = np.asarray(p0_ned_m, dtype=float).copy()
        self.v_ned_mps = np.asarray(v_ned_mps, dtype=float).copy()

    def step(self, dt_s: float) -> None:
        self.p_ned_m = self.p_ned_m + dt_s * self.v_ned_mps


class Turning:
    """Loiter: constant-speed circle of `radius_m` about `center_ned_m` in the horizontal plane.

    `phase_deg` is the start angle from north (clockwise seen from above when `clockwise`).
    """

    def __init__(
        self,
        center_ned_m: Vec,
        radius_m: float,
        speed_mps: float,
        phase_deg: float = 0.0,
        clockwise: bool = True,
    ) -> None:
        self._c = np.asarray(center_ned_m, dtype=float).copy()
        self._r = float(radius_m)
        self._omega = (1.0 if clockwise else -1.0) * speed_mps / radius_m
        self._theta = math.radians(phase_deg)
        self._update()

    def _update(self) -> None:
        th, r, w = self._theta, self._r, self._omega
        self.p_ned_m = self._c + np.array([r * math.cos(th), r * math.sin(th), 0.0])
        self.v_ned_mps = np.array([-r * w * math.sin(th), r * w * math.cos(th), 0.0])

    def step(self, dt_s: float) -> None:
        self._theta += self._omega * dt_s
        self._update()


class Lissajous:
    """p(t) = center + amplitude ⊙ sin(ω t + φ) per axis (a figure-eight for ω_n = 2 ω_e)."""

    def __init__(
        self, center_ned_m: Vec, amplitude_m: Vec, omega_rad_s: Vec, phase_rad: Vec
    ) -> None:
        self._c = np.asarray(center_ned_m, dtype=float).copy()
        self._a = np.asarray(amplitude_m, dtype=float).copy()
        self._w = np.asarray(omega_rad_s, dtype=float).copy()
        self._phi = np.asarray(phase_rad, dtype=float).copy()
        self._t = 0.0
        self._update()

    def _update(self) -> None:
        arg = self._w * self._t + self._phi
        self.p_ned_m = self._c + self._a * np.sin(arg)
        self.v_ned_mps = self._a * self._w * np.cos(arg)

    def step(self, dt_s: float) -> None:
        self._t += dt_s
        self._update()


class Waypoints:
    """Flies a polyline at `speed_mps`, turning with at most `accel_max_mps2`; loops if asked."""

    def __init__(
        self, points_ned_m: Vec, speed_mps: float, accel_max_mps2: float = 2.0, loop: bool = True
    ) -> None:
        self._pts = np.asarray(points_ned_m, dtype=float)
        if self._pts.ndim != 2 or self._pts.shape[0] < 2 or self._pts.shape[1] != 3:
            raise ValueError("waypoints need at least two (north, east, down) points")
        self._speed = float(speed_mps)
        self._a_max = float(accel_max_mps2)
        self._loop = loop
        self._k = 1
        self.p_ned_m = self._pts[0].copy()
        self.v_ned_mps = self._desired()

    def _desired(self) -> Vec:
        d = self._pts[self._k] - self.p_ned_m
        dist = float(np.linalg.norm(d))
        if dist < 1e-9:
            return np.zeros(3)
        speed = self._speed
        if not self._loop and self._k == len(self._pts) - 1:
            speed = min(speed, 0.9 * np.sqrt(2.0 * self._a_max * dist))  # stop at the end
        out: Vec = d * (speed / dist)
        return out

    def step(self, dt_s: float) -> None:
        last = self._k == len(self._pts) - 1
        if float(np.linalg.norm(self._pts[self._k] - self.p_ned_m)) < max(self._speed * dt_s, 0.5):
            if last and not self._loop:
                self.v_ned_mps = np.zeros(3)
                return
            if not last:
                self._k += 1
            elif self._loop:
                self._k = 0
        dv = self._desired() - self.v_ned_mps
        norm = float(np.linalg.norm(dv))
        if norm > self._a_max * dt_s:
            dv *= self._a_max * dt_s / norm
        self.v_ned_mps = self.v_ned_mps + dv
        self.p_ned_m = self.p_ned_m + dt_s * self.v_ned_mps


class RandomAccel:
    """Horizontal random acceleration (Ornstein-Uhlenbeck), bounded accel and speed, seeded."""

    def __init__(
        self,
        p0_ned_m: Vec,
        v0_ned_mps: Vec,
        accel_std_mps2: float,
        accel_max_mps2: float,
        speed_max_mps: float,
        seed: int,
        corr_time_s: float = 2.0,
    ) -> None:
        self.p_ned_m = np.asarray(p0_ned_m, dtype=float).copy()
        self.v_ned_mps = np.asarray(v0_ned_mps, dtype=float).copy()
        self._std = float(accel_std_mps2)
        self._a_max = float(accel_max_mps2)
        self._v_max = float(speed_max_mps)
        self._tc = float(corr_time_s)
        self._rng = np.random.default_rng(seed)
        self._a = np.zeros(3)

    def step(self, dt_s: float) -> None:
        decay = math.exp(-dt_s / self._tc)
        noise = self._rng.standard_normal(2) * self._std * math.sqrt(1.0 - decay**2)
        self._a[:2] = decay * self._a[:2] + noise
        norm = float(np.linalg.norm(self._a))
        if norm > self._a_max:
            self._a *= self._a_max / norm
        v = self.v_ned_mps + dt_s * self._a
        speed = float(np.linalg.norm(v))
        if speed > self._v_max:
            v *= self._v_max / speed
        self.p_ned_m = self.p_ned_m + 0.5 * dt_s * (self.v_ned_mps + v)
        self.v_ned_mps = v


def _unit(v: Vec) -> Vec:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError("own path has zero length")
    out: Vec = np.asarray(v, dtype=float) / n
    return out


def head_on(
    own_start_ned_m: Vec,
    own_velocity_ned_mps: Vec,
    speed_mps: float,
    meet_time_s: float,
    lateral_offset_m: float = 0.0,
) -> Straight:
    """Straight intruder flying against the own path, meeting it at `meet_time_s`."""
    return crossing(
        own_start_ned_m, own_velocity_ned_mps, speed_mps, meet_time_s, 180.0, lateral_offset_m
    )


def crossing(
    own_start_ned_m: Vec,
    own_velocity_ned_mps: Vec,
    speed_mps: float,
    meet_time_s: float,
    angle_deg: float,
    lateral_offset_m: float = 0.0,
) -> Straight:
    """Straight intruder whose track makes `angle_deg` with the own track (180 = head-on).

    Both would be at the same point (plus `lateral_offset_m` to the right of the own track)
    at `meet_time_s` if neither changed course.
    """
    own_v = np.asarray(own_velocity_ned_mps, dtype=float)
    fwd = _unit(own_v)
    right = np.array([-fwd[1], fwd[0], 0.0])
    meet = np.asarray(own_start_ned_m, dtype=float) + own_v * meet_time_s + right * lateral_offset_m
    a = math.radians(angle_deg)
    heading = fwd * math.cos(a) + right * math.sin(a)
    v = heading * speed_mps
    return Straight(meet - v * meet_time_s, v)
