"""Offline closed loop: ownship truth model + intruders + safety filter at a fixed step.

No I/O and no MAVLink: the fastest way to exercise the method, used by `companion demo`,
tests and benchmarks. The neighbor picture comes from a `NeighborSource` (perfect knowledge
here; the observer bank supplies estimates from simulated reports). True separation is
recorded every step from the intruders' ground truth.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.config import FilterConfig, VehicleConfig
from companion.core.barrier import NeighborEstimates, q_distance
from companion.core.filter import SafetyFilter
from companion.core.nominal import goal_velocity
from companion.core.vehicle import PointMassVehicle
from sim_bridge.scenario import Scenario

Arr = NDArray[np.float64]


def _nan_stat(fn: Any, values: Arr) -> float:
    """nanmin/nanmean that return NaN instead of warning on an all-NaN column."""
    return float(fn(values)) if np.isfinite(values).any() else math.nan


class NeighborSource(Protocol):
    """Turns the intruders' true states at time t into what the filter sees.

    Rows of neighbors the source does not (yet) track are NaN; they get no barrier row.
    """

    def observe(self, t_s: float, p_true_ned_m: Arr, v_true_ned_mps: Arr) -> NeighborEstimates: ...


class PerfectKnowledge:
    """The filter sees the true neighbor positions and velocities (zero error now); their
    acceleration is known only to be at most `accel_max_mps2` (b̈ = a_max)."""

    def __init__(self, accel_max_mps2: float) -> None:
        self.accel_max_mps2 = accel_max_mps2

    def observe(self, t_s: float, p_true_ned_m: Arr, v_true_ned_mps: Arr) -> NeighborEstimates:
        return NeighborEstimates.exact(p_true_ned_m, v_true_ned_mps, self.accel_max_mps2)


@dataclass
class RunRecord:
    """Per-step history of one run; arrays are indexed [step] or [step, neighbor]."""

    scenario: str
    r_min_m: float
    goal_ned_m: Arr
    intruder_ids: list[str]
    t_s: Arr = field(default_factory=lambda: np.zeros(0))
    p_own_ned_m: Arr = field(default_factory=lambda: np.zeros((0, 3)))
    v_own_ned_mps: Arr = field(default_factory=lambda: np.zeros((0, 3)))
    u_nom_ned_mps: Arr = field(default_factory=lambda: np.zeros((0, 3)))
    u_cmd_ned_mps: Arr = field(default_factory=lambda: np.zeros((0, 3)))
    p_true_ned_m: Arr = field(default_factory=lambda: np.zeros((0, 0, 3)))
    p_est_ned_m: Arr = field(default_factory=lambda: np.zeros((0, 0, 3)))
    bound_m: Arr = field(default_factory=lambda: np.zeros((0, 0)))
    h: Arr = field(default_factory=lambda: np.zeros((0, 0)))
    separation_m: Arr = field(default_factory=lambda: np.zeros((0, 0)))
    protection_m: Arr = field(default_factory=lambda: np.zeros((0, 0)))
    solve_time_us: Arr = field(default_factory=lambda: np.zeros(0))
    actions: list[str] = field(default_factory=list)
    qp_statuses: list[str] = field(default_factory=list)
    time_to_goal_s: float | None = None

    @property
    def estimation_error_m(self) -> Arr:
        """‖p̂_i − p_i‖ (steps, N); NaN where the neighbor had no track yet."""
        err: Arr = np.linalg.norm(self.p_est_ned_m - self.p_true_ned_m, axis=2)
        return err

    @property
    def min_true_separation_m(self) -> float:
        """Smallest true ellipsoidal distance ‖p − p_i‖_Q to any intruder (horizontal metres)."""
        return float(np.min(self.protection_m)) if self.protection_m.size else math.inf

    def summary(self) -> dict[str, Any]:
        viol = (
            (self.protection_m < self.r_min_m).any(axis=1)
            if self.protection_m.size
            else np.zeros(0, dtype=bool)
        )
        est_err = self.estimation_error_m
        tracked = np.isfinite(est_err)
        covered = tracked & (est_err <= self.bound_m)
        per = {
            ident: {
                "min_true_separation_m": float(np.min(self.protection_m[:, i])),
                "min_h": _nan_stat(np.nanmin, self.h[:, i]),
                "final_estimation_error_m": float(est_err[-1, i]),
                "mean_estimation_error_m": _nan_stat(np.nanmean, est_err[:, i]),
                "bound_coverage": float(covered[:, i].sum() / max(tracked[:, i].sum(), 1)),
            }
            for i, ident in enumerate(self.intruder_ids)
        }
        return {
            "scenario": self.scenario,
            "duration_s": float(self.t_s[-1]) if self.t_s.size else 0.0,
            "steps": int(self.t_s.size),
            "r_min_m": self.r_min_m,
            "min_true_separation_m": self.min_true_separation_m,
            "min_euclidean_separation_m": float(np.min(self.separation_m))
            if self.separation_m.size
            else math.inf,
            "violations": int(np.sum(viol)),
            "reached_goal": self.time_to_goal_s is not None,
            "time_to_goal_s": self.time_to_goal_s,
            "interventions_steps": int(sum(a != "pass" for a in self.actions)),
            "actions": dict(Counter(self.actions)),
            "qp_status_counts": dict(Counter(self.qp_statuses)),
            "bound_coverage": float(covered.sum() / max(tracked.sum(), 1)),
            "qp_solve_p50_us": float(np.percentile(self.solve_time_us, 50)),
            "qp_solve_p99_us": float(np.percentile(self.solve_time_us, 99)),
            "intruders": per,
        }


def run_closed_loop(
    scenario: Scenario,
    cfg: FilterConfig,
    source: NeighborSource | None = None,
    truth_vehicle: VehicleConfig | None = None,
    stop_at_goal: bool = True,
    logger: logging.Logger | None = None,
) -> RunRecord:
    """Fly `scenario` with the safety filter in the loop; returns the per-step record."""
    log = logger or logging.getLogger(__name__)
    source = source or PerfectKnowledge(cfg.barrier.neighbor_accel_max_mps2)
    filt = SafetyFilter(cfg, logger=log)
    motions = scenario.build_motions()
    n = len(motions)
    goal = np.asarray(scenario.own.goal_ned_m, dtype=float)
    vehicle = PointMassVehicle(truth_vehicle or cfg.vehicle, np.asarray(scenario.own.start_ned_m))
    dt = scenario.dt_s
    steps = round(scenario.duration_s / dt) + 1

    t_l: list[float] = []
    cols: dict[str, list[Arr]] = {
        k: [] for k in ("p", "v", "un", "uc", "pt", "pe", "b", "h", "sep", "prot")
    }
    solve_l: list[float] = []
    rec = RunRecord(scenario.name, cfg.barrier.r_h_m, goal, [s.id for s in scenario.intruders])
    for k in range(steps):
        t = k * dt
        own = vehicle.state
        p_true = np.array([m.p_ned_m for m in motions]).reshape(n, 3)
        v_true = np.array([m.v_ned_mps for m in motions]).reshape(n, 3)
        est = source.observe(t, p_true, v_true)
        tracked = np.flatnonzero(np.all(np.isfinite(est.p_ned_m), axis=1))
        u_nom = goal_velocity(own.p_ned_m, goal, cfg.goal)
        res = filt.step(own.p_ned_m, own.v_ned_mps, u_nom, est.select(tracked), goal)
        h_all = np.full(n, np.nan)
        h_all[tracked] = res.h
        d = own.p_ned_m[None, :] - p_true
        t_l.append(t)
        cols["p"].append(own.p_ned_m.copy())
        cols["v"].append(own.v_ned_mps.copy())
        cols["un"].append(res.u_nom_ned_mps)
        cols["uc"].append(res.u_ned_mps)
        cols["pt"].append(p_true)
        cols["pe"].append(est.p_ned_m.copy())
        cols["b"].append(est.bound_m.copy())
        cols["h"].append(h_all)
        cols["sep"].append(np.linalg.norm(d, axis=1))
        cols["prot"].append(q_distance(d, cfg.barrier))
        solve_l.append(res.solve_time_us)
        rec.actions.append(res.action.value)
        rec.qp_statuses.append(res.qp_status.value)
        if (
            rec.time_to_goal_s is None
            and float(np.linalg.norm(own.p_ned_m - goal)) < cfg.goal.arrive_radius_m
        ):
            rec.time_to_goal_s = t
            if stop_at_goal:
                break
        vehicle.step(res.u_ned_mps, dt)
        for m in motions:
            m.step(dt)

    rec.t_s = np.array(t_l)
    rec.p_own_ned_m = np.array(cols["p"])
    rec.v_own_ned_mps = np.array(cols["v"])
    rec.u_nom_ned_mps = np.array(cols["un"])
    rec.u_cmd_ned_mps = np.array(cols["uc"])
    rec.p_true_ned_m = np.array(cols["pt"]).reshape(len(t_l), n, 3)
    rec.p_est_ned_m = np.array(cols["pe"]).reshape(len(t_l), n, 3)
    rec.bound_m = np.array(cols["b"]).reshape(len(t_l), n)
    rec.h = np.array(cols["h"]).reshape(len(t_l), n)
    rec.separation_m = np.array(cols["sep"]).reshape(len(t_l), n)
    rec.protection_m = np.array(cols["prot"]).reshape(len(t_l), n)
    rec.solve_time_us = np.array(solve_l)
    log.info(
        "run %s: %d steps, min separation %.3f m",
        scenario.name,
        len(t_l),
        rec.min_true_separation_m,
    )
    return rec
