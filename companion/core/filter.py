"""The CLF-CBF safety filter (DESIGN 3.4, paper (25)).

    min over (u, δ):  ½‖u − ū‖² + p δ²
    s.t.  coef_i · u ≥ rhs_i          one AI-CBF row per neighbor
          ê·u − δ ≤ −min(c‖e‖/2, v_cruise)   CLF (goal mode), e = p − p_d, ê = e/‖e‖
          speed limits, and with the lag model the acceleration the vehicle can deliver

Limits are inscribed octagons (horizontal) and boxes (vertical), so a solved u is always
inside the vehicle's norm limits and its response is exactly the unsaturated lag the rows
assume. `step` returns the nominal command (clipped to the speed limits) whenever its true
response satisfies every row; otherwise the QP; if that is not solved, a softened problem
that minimises barrier violation; if that fails too, a zero-velocity (braking) setpoint.
Whatever goes in, the command that comes out is finite and within the speed limits.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import FilterConfig
from companion.core.barrier import NeighborEstimates, barrier_rows
from companion.core.qp import QpBackend, QpProblem, QpSolution, QpStatus, make_backend
from companion.core.vehicle import clip_setpoint, effective_setpoint
from companion.errors import SolverError

Arr = NDArray[np.float64]

_OCT_ANGLES = np.array([0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4])
_OCT_DIRS = np.stack([np.cos(_OCT_ANGLES), np.sin(_OCT_ANGLES)], axis=1)  # (4, 2)
_OCT_APOTHEM = math.cos(math.pi / 8)
_ROW_TOL = 1e-7


class Action(enum.Enum):
    """What the filter did this tick."""

    PASS = "pass"  # nominal command was safe and is returned (clipped to speed limits)
    FILTER = "filter"  # QP solved: closest safe command
    SOFTENED = "softened"  # QP not solved: command minimising barrier violation
    BRAKE = "brake"  # nothing solvable or own state invalid: zero-velocity setpoint


@dataclass(frozen=True)
class FilterResult:
    """One tick's outcome. Arrays are per input neighbor (N,) in input order."""

    u_ned_mps: Arr  # (3,) command to send; always finite
    u_nom_ned_mps: Arr  # (3,) nominal command, clipped to the speed limits (zeros if invalid)
    action: Action
    qp_status: QpStatus
    soft_status: QpStatus
    delta: float
    iterations: int
    solve_time_us: float
    h: Arr  # barrier values; NaN where the estimate was invalid
    active: NDArray[np.bool_]  # row binding at the solution
    valid: NDArray[np.bool_]  # estimate finite and used
    considered: NDArray[np.bool_]  # within max_neighbors most urgent
    reason: str = ""

    @property
    def intervened(self) -> bool:
        return self.action is not Action.PASS

    @property
    def min_h(self) -> float:
        used = self.h[self.valid & self.considered]
        return float(np.min(used)) if used.size else math.inf


class SafetyFilter:
    """Stateful only in its solver workspaces; `step` is the one entry point."""

    def __init__(
        self,
        cfg: FilterConfig,
        backend: QpBackend | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.cfg = cfg
        self._log = logger or logging.getLogger(__name__)
        self._qp = backend or make_backend(cfg.qp.backend, cfg.qp.max_iter)
        self._soft = make_backend(self._qp.name, cfg.qp.max_iter)

    @property
    def backend_name(self) -> str:
        return self._qp.name

    # -- limit rows -----------------------------------------------------------------------
    def _limit_rows(self, v: Arr, n_var: int) -> tuple[Arr, Arr, Arr, Arr, Arr]:
        """Speed/acceleration rows (G, h_l, h_u) and bounds on u (x_l, x_u), 3 columns used."""
        veh = self.cfg.vehicle
        r_speed = veh.speed_hor_max_mps * _OCT_APOTHEM
        G = np.zeros((4, n_var))
        G[:, :2] = _OCT_DIRS
        lo = np.full(4, -r_speed)
        hi = np.full(4, r_speed)
        u_lo = np.array([-veh.speed_hor_max_mps, -veh.speed_hor_max_mps, -veh.speed_vert_max_mps])
        u_hi = -u_lo
        if self.cfg.barrier.lag_model:
            r_acc = veh.tau_s * veh.accel_hor_max_mps2 * _OCT_APOTHEM
            mid = _OCT_DIRS @ v[:2]
            G = np.vstack([G, G])
            lo = np.concatenate([lo, mid - r_acc])
            hi = np.concatenate([hi, mid + r_acc])
            dv = veh.tau_s * veh.accel_vert_max_mps2
            u_lo[2] = max(u_lo[2], v[2] - dv)
            u_hi[2] = min(u_hi[2], v[2] + dv)
            if u_lo[2] > u_hi[2]:
                u_lo[2] = u_hi[2] = float(
                    np.clip(v[2], -veh.speed_vert_max_mps, veh.speed_vert_max_mps)
                )
        return G, lo, hi, u_lo, u_hi

    # -- main entry -----------------------------------------------------------------------
    def step(
        self,
        p_ned_m: Arr,
        v_ned_mps: Arr,
        u_nom_ned_mps: Arr,
        neighbors: NeighborEstimates,
        goal_ned_m: Arr | None = None,
    ) -> FilterResult:
        """Filter nominal command ū for own state (p, v) against all neighbors."""
        n_all = neighbors.n
        empty_b = np.zeros(n_all, dtype=bool)
        nan_h = np.full(n_all, np.nan)
        own_ok = bool(np.all(np.isfinite(p_ned_m)) and np.all(np.isfinite(v_ned_mps)))
        nom_ok = bool(np.all(np.isfinite(u_nom_ned_mps)))
        goal_ok = goal_ned_m is None or bool(np.all(np.isfinite(goal_ned_m)))
        if not (own_ok and nom_ok and goal_ok):
            what = "own state" if not own_ok else ("nominal command" if not nom_ok else "goal")
            return self._brake(n_all, nan_h, empty_b, empty_b, empty_b, f"non-finite {what}")

        p = np.asarray(p_ned_m, dtype=float)
        v = np.asarray(v_ned_mps, dtype=float)
        u_nom = clip_setpoint(np.asarray(u_nom_ned_mps, dtype=float), self.cfg.vehicle)
        rows_all = barrier_rows(p, v, neighbors, self.cfg.barrier, self.cfg.vehicle)
        considered = rows_all.valid.copy()
        if int(considered.sum()) > self.cfg.barrier.max_neighbors:
            h_key = np.where(considered, rows_all.h, np.inf)
            keep = np.argsort(h_key, kind="stable")[: self.cfg.barrier.max_neighbors]
            considered = np.zeros(n_all, dtype=bool)
            considered[keep] = True
        idx = np.flatnonzero(considered)
        coef, rhs = rows_all.coef[idx], rows_all.rhs[idx]
        reason = ""
        if n_all and not rows_all.valid.all():
            reason = f"{int((~rows_all.valid).sum())} neighbor estimate(s) non-finite, ignored"

        u_eff = (
            effective_setpoint(u_nom, v, self.cfg.vehicle) if self.cfg.barrier.lag_model else u_nom
        )
        if coef.shape[0] == 0 or bool(np.all(coef @ u_eff >= rhs - _ROW_TOL * (1 + np.abs(rhs)))):
            return FilterResult(
                u_nom,
                u_nom,
                Action.PASS,
                QpStatus.NOT_RUN,
                QpStatus.NOT_RUN,
                0.0,
                0,
                0.0,
                rows_all.h,
                empty_b.copy(),
                rows_all.valid,
                considered,
                reason,
            )

        try:
            sol = self._solve_main(p, v, u_nom, coef, rhs, goal_ned_m)
        except SolverError as exc:
            self._log.error("QP backend error: %s", exc)
            sol = QpSolution(np.zeros(4), QpStatus.NUMERICS, 0, 0.0)
        active = np.zeros(n_all, dtype=bool)
        if sol.status is QpStatus.SOLVED:
            u = sol.x[:3]
            active[idx] = _binding(coef, rhs, u)
            return FilterResult(
                clip_setpoint(u, self.cfg.vehicle),
                u_nom,
                Action.FILTER,
                sol.status,
                QpStatus.NOT_RUN,
                float(sol.x[3]),
                sol.iterations,
                sol.solve_time_us,
                rows_all.h,
                active,
                rows_all.valid,
                considered,
                reason,
            )

        try:
            soft = self._solve_soft(v, u_nom, coef, rhs)
        except SolverError as exc:
            self._log.error("softened QP backend error: %s", exc)
            soft = QpSolution(np.zeros(4), QpStatus.NUMERICS, 0, 0.0)
        total_us = sol.solve_time_us + soft.solve_time_us
        if soft.status is QpStatus.SOLVED:
            u = soft.x[:3]
            active[idx] = _binding(coef, rhs, u)
            return FilterResult(
                clip_setpoint(u, self.cfg.vehicle),
                u_nom,
                Action.SOFTENED,
                sol.status,
                soft.status,
                0.0,
                sol.iterations + soft.iterations,
                total_us,
                rows_all.h,
                active,
                rows_all.valid,
                considered,
                (reason + "; " if reason else "") + f"QP {sol.status.value}, softened",
            )
        res = self._brake(
            n_all,
            rows_all.h,
            active,
            rows_all.valid,
            considered,
            f"QP {sol.status.value}, softened QP {soft.status.value}",
        )
        return FilterResult(
            res.u_ned_mps,
            u_nom,
            res.action,
            sol.status,
            soft.status,
            0.0,
            sol.iterations + soft.iterations,
            total_us,
            res.h,
            res.active,
            res.valid,
            res.considered,
            res.reason,
        )

    def _brake(
        self,
        n_all: int,
        h: Arr,
        active: NDArray[np.bool_],
        valid: NDArray[np.bool_],
        considered: NDArray[np.bool_],
        reason: str,
    ) -> FilterResult:
        self._log.warning("safety filter braking: %s", reason)
        zero = np.zeros(3)
        return FilterResult(
            zero,
            zero.copy(),
            Action.BRAKE,
            QpStatus.NOT_RUN,
            QpStatus.NOT_RUN,
            0.0,
            0,
            0.0,
            h,
            active,
            valid,
            considered,
            reason,
        )

    def _solve_main(
        self, p: Arr, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr, goal: Arr | None
    ) -> QpSolution:
        return self._qp.solve(self.main_problem(p, v, u_nom, coef, rhs, goal))

    def main_problem(
        self, p: Arr, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr, goal: Arr | None
    ) -> QpProblem:
        """The QP of one tick over x = [u (3), δ], for rows coef·u ≥ rhs (M, 3), (M,)."""
        n_var = 4
        P = np.diag([1.0, 1.0, 1.0, 2.0 * self.cfg.qp.slack_weight])
        c = np.concatenate([-u_nom, [0.0]])
        G_lim, lo_lim, hi_lim, u_lo, u_hi = self._limit_rows(v, n_var)
        G_bar = np.zeros((coef.shape[0], n_var))
        G_bar[:, :3] = -coef
        blocks_G = [G_bar, G_lim]
        blocks_lo = [np.full(coef.shape[0], -np.inf), lo_lim]
        blocks_hi = [-rhs, hi_lim]
        if goal is not None:
            e = p - np.asarray(goal, dtype=float)
            dist = float(np.linalg.norm(e))
            if dist > 1e-9:
                # V̇_e ≤ −c V_e with V_e = ½‖e‖², divided by ‖e‖ and capped at the cruise
                # speed: ê·u ≤ −min(c‖e‖/2, v_cruise) + δ. Unscaled, δ grows with ‖e‖² and
                # overpowers the minimal-deviation objective far from the goal.
                rate = min(0.5 * self.cfg.qp.clf_rate_per_s * dist, self.cfg.goal.cruise_mps)
                blocks_G.append(np.concatenate([e / dist, [-1.0]])[None, :])
                blocks_lo.append(np.array([-np.inf]))
                blocks_hi.append(np.array([-rate]))
        x_l = np.concatenate([u_lo, [-np.inf]])
        x_u = np.concatenate([u_hi, [np.inf]])
        return QpProblem(
            P,
            c,
            np.vstack(blocks_G),
            np.concatenate(blocks_lo),
            np.concatenate(blocks_hi),
            x_l,
            x_u,
        )

    def _solve_soft(self, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr) -> QpSolution:
        """min ½‖u − ū‖² + ½W s²  s.t. coef·u + s ≥ rhs, s ≥ 0, limits: minimises the worst
        barrier violation s; feasible whenever the limit rows are."""
        m = coef.shape[0]
        n_var = 4
        P = np.diag([1.0, 1.0, 1.0, self.cfg.qp.soft_violation_weight])
        c = np.concatenate([-u_nom, [0.0]])
        G_lim, lo_lim, hi_lim, u_lo, u_hi = self._limit_rows(v, n_var)
        G_bar = np.hstack([-coef, -np.ones((m, 1))])
        G = np.vstack([G_bar, G_lim])
        lo = np.concatenate([np.full(m, -np.inf), lo_lim])
        hi = np.concatenate([-rhs, hi_lim])
        x_l = np.concatenate([u_lo, [0.0]])
        x_u = np.concatenate([u_hi, [np.inf]])
        return self._soft.solve(QpProblem(P, c, G, lo, hi, x_l, x_u))


def _binding(coef: Arr, rhs: Arr, u: Arr) -> NDArray[np.bool_]:
    """Rows coef·u ≥ rhs (M, 3), (M,) that hold with equality at u (to solver tolerance)."""
    out: NDArray[np.bool_] = coef @ u <= rhs + 1e-6 * (1 + np.abs(rhs))
    return out
