"""Closest point of approach: the one CPA computation, and a mode switch built on it.

`closest_approach` extrapolates neighbors and own vehicle at their current velocities
(straight lines) and gives the time to and the separation at the closest point of approach;
`ClosestApproach.conflict` is the CPA conflict test (inside a distance box within a time
horizon). The runtime's threat level (MAVLink COLLISION) and `CpaSwitch` both use them with
the same `[daemon] cpa_horizon_s` and `cpa_distance_factor`.

`CpaSwitch` is a mode switch in the style of ArduPilot's AP_Avoidance: a baseline for
`companion campaign`, not an alternative for flight. AP_Avoidance extrapolates each ADS-B
track at its reported velocity, predicts the closest point of approach, and when it falls
inside a distance threshold within a time horizon it takes an action (here AVD_F_ACTION =
3, "move horizontally": fly away from the threat at full speed) for the most urgent threat
only, and resumes the mission after the threat has been clear for a recovery time. Same
`step` contract and result type as `SafetyFilter`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import FilterConfig
from companion.core.barrier import NeighborEstimates, q_distance, row_dot
from companion.core.filter import Action, FilterResult
from companion.core.qp import QpStatus
from companion.core.vehicle import clip_setpoint

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class ClosestApproach:
    """Per neighbor, (N,) each: time to the CPA (≥ 0; 0 when receding or relatively
    still) and the horizontal and vertical separation there."""

    t_cpa_s: Arr
    d_hor_m: Arr
    d_alt_m: Arr

    def conflict(self, horizon_s: float, d_hor_m: float, d_alt_m: float) -> NDArray[np.bool_]:
        """The CPA falls inside the (d_hor_m, d_alt_m) box within horizon_s."""
        return (self.t_cpa_s < horizon_s) & (self.d_hor_m < d_hor_m) & (self.d_alt_m < d_alt_m)


def closest_approach_floats(d_ned_m: Arr, w_ned_mps: Arr) -> list[tuple[float, float, float]]:
    """`closest_approach` in plain floats for a few neighbors (numpy's cost is per call):
    per neighbor (t_cpa_s, d_hor_m, d_alt_m), to rounding (`tests/test_filter.py`)."""
    out = []
    for (dx, dy, dz), (wx, wy, wz) in zip(d_ned_m.tolist(), w_ned_mps.tolist(), strict=True):
        ww = wx * wx + wy * wy + wz * wz
        t = max(0.0, -(dx * wx + dy * wy + dz * wz) / ww) if ww > 1e-9 else 0.0
        out.append((t, math.hypot(dx + wx * t, dy + wy * t), abs(dz + wz * t)))
    return out


def closest_approach(d_ned_m: Arr, w_ned_mps: Arr) -> ClosestApproach:
    """d (N, 3): neighbor minus own position; w (N, 3): neighbor minus own velocity."""
    ww = row_dot(w_ned_mps, w_ned_mps)
    moving = ww > 1e-9
    t_cpa = np.where(
        moving, np.maximum(0.0, -row_dot(d_ned_m, w_ned_mps) / np.maximum(ww, 1e-9)), 0.0
    )
    cpa = d_ned_m + w_ned_mps * t_cpa[:, None]
    return ClosestApproach(t_cpa, np.hypot(cpa[:, 0], cpa[:, 1]), np.abs(cpa[:, 2]))


class CpaSwitch:
    """Hold the mission command until a CPA conflict; then flee the most urgent threat."""

    def __init__(
        self,
        cfg: FilterConfig,
        horizon_s: float,
        distance_factor: float,
        recover_s: float,
        dt_s: float,
    ) -> None:
        self.cfg = cfg
        self.horizon_s = horizon_s
        self.d_hor_m = distance_factor * cfg.barrier.r_h_m
        self.d_alt_m = distance_factor * cfg.barrier.r_v_m
        self.recover_s = recover_s
        self.dt_s = dt_s
        self._clear_for_s = math.inf
        self._away: Arr | None = None

    def step(
        self,
        p_ned_m: Arr,
        v_ned_mps: Arr,
        u_nom_ned_mps: Arr,
        neighbors: NeighborEstimates,
        goal_ned_m: Arr | None = None,
    ) -> FilterResult:
        """Own state (3,) each; the mission command (3,); N neighbors. Returns the mission
        command (PASS) or the flee command (FILTER); h is the Q-distance minus r."""
        del goal_ned_m
        p, v, u_nom, est = p_ned_m, v_ned_mps, u_nom_ned_mps, neighbors
        n = est.n
        u_clip = clip_setpoint(np.nan_to_num(u_nom), self.cfg.vehicle)
        valid = np.all(np.isfinite(est.p_ned_m), axis=1) & np.all(
            np.isfinite(est.v_ned_mps), axis=1
        )
        d = est.p_ned_m - p
        w = est.v_ned_mps - v
        h = np.full(n, np.nan)
        conflict = np.zeros(n, dtype=bool)
        if n and np.any(valid):
            dv = d[valid]
            cpa = closest_approach(dv, w[valid])
            conflict[valid] = cpa.conflict(self.horizon_s, self.d_hor_m, self.d_alt_m)
            h[valid] = q_distance(-dv, self.cfg.barrier) - self.cfg.barrier.r_h_m
        if np.any(conflict):
            k = int(np.flatnonzero(conflict)[np.argmin(np.linalg.norm(d[conflict], axis=1))])
            away = -d[k].copy()
            away[2] = 0.0
            norm = float(np.linalg.norm(away))
            self._away = away / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
            self._clear_for_s = 0.0
        else:
            self._clear_for_s += self.dt_s
        fleeing = self._away is not None and self._clear_for_s < self.recover_s
        if fleeing:
            assert self._away is not None
            u = clip_setpoint(self._away * self.cfg.vehicle.speed_hor_max_mps, self.cfg.vehicle)
        else:
            self._away = None
            u = u_clip
        return FilterResult(
            u_ned_mps=u,
            u_nom_ned_mps=u_clip,
            action=Action.FILTER if fleeing else Action.PASS,
            qp_status=QpStatus.NOT_RUN,
            soft_status=QpStatus.NOT_RUN,
            delta=0.0,
            iterations=0,
            solve_time_us=0.0,
            h=h,
            active=conflict,
            valid=valid,
            considered=valid.copy(),
            reason="cpa conflict" if fleeing else "",
        )
