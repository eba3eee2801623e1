"""The CLF-CBF safety filter (docs/design.md §4.7, paper (25)).

    min over (u, δ):  ½‖u − ū‖² + p δ²
    s.t.  coef_i · u ≥ rhs_i          one AI-CBF row per neighbor
          ê·u − δ ≤ −min(c‖e‖/2, v_cruise)   CLF (goal mode), e = p − p_d, ê = e/‖e‖
          speed limits, and with the lag model the acceleration the vehicle can deliver

Limits are inscribed octagons (horizontal) and boxes (vertical), so a solved u is always
inside the vehicle's norm limits and its response is exactly the unsaturated lag the rows
assume. Above the speed limit (wind, gusts) the speed rows are widened to what one lag can
shed, so the limit set is never empty (docs/design.md §4.7).

`step` returns the nominal command (clipped to the speed limits) when every neighbor
estimate is finite, every h ≥ 0 and its true response satisfies every row (PASS);
otherwise the QP (FILTER); if that is not solved or its command fails verification, a
softened problem that minimises barrier violation (SOFTENED); if that fails too, a
zero-velocity (braking) setpoint (BRAKE). Every command that leaves, whichever path made
it, is checked against every row at the vehicle's saturated response, with tolerance
1e-6·(1 + |rhs|) m/s; the worst violation is in the result.

With `barrier.floor_alt_m` the floor is one more row (`floor_row`): escaping a neighbor
never drives the vehicle into the ground. A non-finite neighbor estimate gets no row (its
position is unknown): the nominal is replaced by a stop, filtered against the other rows.
Symmetric conflicts (a neighbor on the path, a zero-offset head-on, a symmetric pinch) are
equilibria of the CLF-CBF QP: when the neighbors whose rows the nominal violates, or whose
estimates it would meet within r_h in the next 6 s, lie ahead within ±15°, the QP's
target is the nominal turned 35° to the right (pass to the right, as the rules of the
air). Only the objective changes, never a row, so the certificate is untouched.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from companion.config import FilterConfig
from companion.core.barrier import NeighborEstimates, barrier_rows, floor_row, lag_part_rows
from companion.core.qp import QpBackend, QpProblem, QpSolution, QpStatus, make_backend
from companion.core.vehicle import clip_setpoint, effective_setpoint
from companion.errors import SolverError

Arr = NDArray[np.float64]

_OCT_ANGLES = np.array([0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4])
_OCT_DIRS = np.stack([np.cos(_OCT_ANGLES), np.sin(_OCT_ANGLES)], axis=1)  # (4, 2)
_OCT_DIRS_LIST = [(float(cx), float(cy)) for cx, cy in _OCT_DIRS]
_OCT_APOTHEM = math.cos(math.pi / 8)
_MINUS_INF_1 = np.array((-np.inf,))
_ROW_TOL = 1e-7  # pass-through check (relative to 1 + |rhs|)
VERIFY_TOL = 1e-6  # verification of the command that leaves (relative to 1 + |rhs|), m/s
_TIE_CONE_COS = math.cos(math.radians(15.0))
_TIE_TURN_RAD = math.radians(35.0)
# A neighbor whose estimate the nominal meets within r_h this soon is a symmetric conflict
# whether or not its row binds yet: at α = 1 the rows bound about 5 s ahead of a symmetric
# pinch and the turn cleared it; at α = 3 they bound 2 s ahead, too late to turn.
_TIE_LOOKAHEAD_S = 6.0
FLOATS_MAX_N = 4  # up to this many neighbors, small checks compute with plain floats


class Action(enum.Enum):
    """What the filter did this tick."""

    PASS = "pass"  # nominal command was safe and is returned (clipped to speed limits)
    FILTER = "filter"  # QP solved and verified: closest safe command
    SOFTENED = "softened"  # QP not solved or not verified: command minimising violation
    BRAKE = "brake"  # nothing solvable or own state invalid: zero-velocity setpoint


@dataclass(frozen=True, kw_only=True)
class FilterResult:
    """One tick's outcome. Arrays are per input neighbor (N,) in input order.

    `violation_mps` is the worst row violation max_i(rhs_i − coef_i·u_eff)₊ of the command
    at the vehicle's saturated response u_eff (0 when every row holds; NaN when an input
    was non-finite and the stop went out unchecked). `delta` is the CLF slack for FILTER
    and the softened problem's barrier slack for SOFTENED.
    """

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
    violation_mps: float = 0.0
    u_target_ned_mps: Arr | None = None  # (3,) what the QP aimed at; None when it did not run

    @property
    def intervened(self) -> bool:
        return self.action is not Action.PASS

    @property
    def min_h(self) -> float:
        used = self.h[self.valid & self.considered]
        return float(np.min(used)) if used.size else math.inf


def _join(*parts: str) -> str:
    return "; ".join(p for p in parts if p)


class Avoidance(Protocol):
    """What the runtime commands through: the AI-CBF filter (`SafetyFilter`) or a baseline
    (`companion.core.cpa.CpaSwitch`), one tick at a time."""

    def step(
        self,
        p_ned_m: Arr,
        v_ned_mps: Arr,
        u_nom_ned_mps: Arr,
        neighbors: NeighborEstimates,
        goal_ned_m: Arr | None = None,
    ) -> FilterResult: ...


class SafetyFilter:
    """Stateful only in its solver workspaces; `step` is the one entry point."""

    def __init__(
        self,
        cfg: FilterConfig,
        backend: QpBackend | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.cfg = cfg
        # The vehicle as the rows' lag takes it: the slowest time constant they plan for
        # (`VehicleConfig.tau_slow_s`: the interval's, stretched by the command's hold),
        # for the limit rows and every check of a command's response; the rows themselves
        # plan their standoff with `tau_s`.
        self._slow = cfg.vehicle.at_slowest()
        self._log = logger or logging.getLogger(__name__)
        self._qp = backend or make_backend(cfg.qp.backend, cfg.qp.max_iter)
        self._soft = make_backend(self._qp.name, cfg.qp.max_iter)
        # Constant parts of the two problems, built once (x = [u (3), δ]).
        self._P_main = np.diag([1.0, 1.0, 1.0, 2.0 * cfg.qp.slack_weight])
        self._P_soft = np.diag([1.0, 1.0, 1.0, cfg.qp.soft_violation_weight])
        octagon = np.zeros((4, 4))
        octagon[:, :2] = _OCT_DIRS
        self._G_lim = np.vstack([octagon, octagon]) if cfg.barrier.lag_model else octagon

    # -- limit rows -----------------------------------------------------------------------
    def limit_rows(self, v: Arr) -> tuple[Arr, Arr, Arr, Arr, Arr]:
        """Speed/acceleration rows (G, h_l, h_u) over x = [u, δ] and bounds on u (x_l, x_u).

        With the lag model the speed octagon is widened to max(v_max, ‖v‖_oct − τA)·cos 22.5°
        and the vertical speed box to what one lag can shed, so that speed and acceleration
        sets always intersect (u = v shrunk by τA towards zero lies in both).
        """
        veh = self._slow
        r_speed = veh.speed_hor_max_mps * _OCT_APOTHEM
        vh, vv = veh.speed_hor_max_mps, veh.speed_vert_max_mps
        if not self.cfg.barrier.lag_model:
            lim = np.full(4, r_speed)
            return self._G_lim, -lim, lim, np.array((-vh, -vh, -vv)), np.array((vh, vh, vv))
        vx, vy, vz = v.tolist()
        r_acc = veh.tau_s * veh.accel_hor_max_mps2 * _OCT_APOTHEM
        mid = [cx * vx + cy * vy for cx, cy in _OCT_DIRS_LIST]
        r_speed = max(r_speed, max(abs(m) for m in mid) - r_acc)
        circ = r_speed / _OCT_APOTHEM  # the octagon's circumradius: the box is implied
        lo = np.array([-r_speed] * 4 + [m - r_acc for m in mid])
        hi = np.array([r_speed] * 4 + [m + r_acc for m in mid])
        dv = veh.tau_s * veh.accel_vert_max_mps2
        vz_max = max(vv, abs(vz) - dv)
        u_lo = np.array((-circ, -circ, max(-vz_max, vz - dv)))
        u_hi = np.array((circ, circ, min(vz_max, vz + dv)))
        return self._G_lim, lo, hi, u_lo, u_hi

    # -- verification ---------------------------------------------------------------------
    def violation(self, u_ned_mps: Arr, v_ned_mps: Arr, coef: Arr, rhs: Arr) -> tuple[float, bool]:
        """(worst violation in m/s, within tolerance) of command u against rows coef·u ≥ rhs,
        evaluated at the vehicle's saturated response to u (the command PX4 would follow)."""
        if not all(map(math.isfinite, u_ned_mps.tolist())):
            return math.inf, False
        if coef.shape[0] == 0:
            return 0.0, True
        u_eff = (
            effective_setpoint(u_ned_mps, v_ned_mps, self._slow)
            if self.cfg.barrier.lag_model
            else clip_setpoint(u_ned_mps, self.cfg.vehicle)
        )
        gap = rhs - coef @ u_eff
        worst = max(float(gap.max()), 0.0)
        return worst, bool((gap <= VERIFY_TOL * (1.0 + np.abs(rhs))).all())

    # -- tie-break ------------------------------------------------------------------------
    def _on_our_path(self, u: Arr, v_hat: Arr, toward_ned_m: Arr) -> NDArray[np.bool_]:
        """`on_our_path` with this filter's protection radii, in plain floats for a few
        neighbors (numpy's cost is per call) and in numpy for more."""
        bar = self.cfg.barrier
        on_path = on_our_path_floats if v_hat.shape[0] <= FLOATS_MAX_N else on_our_path
        return on_path(u, v_hat, toward_ned_m, bar.r_h_m, bar.r_v_m)

    def _pass_right(self, u: Arr, toward_ned_m: Arr, violated: NDArray[np.bool_]) -> Arr:
        """The nominal turned right by 35° when the neighbors marked (rows the nominal
        violates; `toward_ned_m` from us to each) lie ahead within ±15° (each, or their mean
        bearing); otherwise u."""
        ux, uy, _ = u.tolist()
        hor = math.hypot(ux, uy)
        if hor < 1e-3 or not violated.any():
            return u
        toward = toward_ned_m[violated, :2]
        norms = np.hypot(toward[:, 0], toward[:, 1])
        unit = norms > 1e-9
        if not unit.any():
            return u
        toward = toward[unit] / norms[unit, None]
        tx, ty = ux / hor, uy / hor
        mx, my = toward.sum(axis=0).tolist()
        m_norm = math.hypot(mx, my)
        ahead = float((toward @ np.array((tx, ty))).max()) >= _TIE_CONE_COS or (
            m_norm > 1e-9 and (mx * tx + my * ty) / m_norm >= _TIE_CONE_COS
        )
        if not ahead:
            return u
        # NED: right of north is east, (−t_y, t_x).
        c, s = math.cos(_TIE_TURN_RAD), math.sin(_TIE_TURN_RAD)
        return np.array((hor * (c * tx - s * ty), hor * (c * ty + s * tx), u[2]))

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
        p = np.asarray(p_ned_m, dtype=float)
        v = np.asarray(v_ned_mps, dtype=float)
        u_in = np.asarray(u_nom_ned_mps, dtype=float)
        own_ok = all(map(math.isfinite, p.tolist() + v.tolist()))
        nom_ok = all(map(math.isfinite, u_in.tolist()))
        goal_ok = goal_ned_m is None or all(map(math.isfinite, np.ravel(goal_ned_m).tolist()))
        if not (own_ok and nom_ok and goal_ok):
            what = "own state" if not own_ok else ("nominal command" if not nom_ok else "goal")
            self._log.warning("safety filter braking: non-finite %s", what)
            zero = np.zeros(3)
            empty_b = np.zeros(n_all, dtype=bool)
            return FilterResult(
                u_ned_mps=zero,
                u_nom_ned_mps=zero.copy(),
                action=Action.BRAKE,
                qp_status=QpStatus.NOT_RUN,
                soft_status=QpStatus.NOT_RUN,
                delta=0.0,
                iterations=0,
                solve_time_us=0.0,
                h=np.full(n_all, np.nan),
                active=empty_b,
                valid=empty_b.copy(),
                considered=empty_b.copy(),
                reason=f"non-finite {what}",
                violation_mps=math.nan,
            )

        veh, bar = self.cfg.vehicle, self.cfg.barrier
        u_nom = clip_setpoint(u_in, veh)
        # With sideways escape, rows chosen for the nominal: of the candidates that certify,
        # the least intrusive; without it, the largest h's (as before the half-planes).
        u_ref = None
        if bar.escape_directions:
            u_ref = effective_setpoint(u_nom, v, self._slow) if bar.lag_model else u_nom
        rows_all = barrier_rows(p, v, neighbors, bar, veh, u_ref)
        n_valid = int(np.count_nonzero(rows_all.valid))
        considered = rows_all.valid
        coef, rhs, h_c = rows_all.coef, rows_all.rhs, rows_all.h
        if n_valid > bar.max_neighbors:
            h_key = np.where(considered, rows_all.h, np.inf)
            keep = np.argsort(h_key, kind="stable")[: bar.max_neighbors]
            considered = np.zeros(n_all, dtype=bool)
            considered[keep] = True
        n_used = min(n_valid, bar.max_neighbors)
        idx: NDArray[np.intp] | slice = slice(None)  # every row: the common case
        if n_used < n_all:
            idx = np.flatnonzero(considered)
            coef, rhs, h_c = coef[idx], rhs[idx], h_c[idx]
        inside = bool((h_c < 0.0).any())
        if bar.floor_alt_m is not None:
            f_coef, f_rhs, f_h = floor_row(p, v, bar, veh)
            coef, rhs = np.concatenate((coef, f_coef[None])), np.concatenate((rhs, (f_rhs,)))
            inside = inside or f_h < 0.0
        if bar.lag_model:  # a 3-D row's parts for a vehicle saturating in one (after the others)
            parts = lag_part_rows(coef, rhs, v, veh)
            if parts.n:
                coef, rhs = np.concatenate((coef, parts.coef)), np.concatenate((rhs, parts.rhs))
        n_invalid = n_all - n_valid
        target = u_nom
        reason = ""
        if n_invalid:
            target = np.zeros(3)
            reason = f"{n_invalid} neighbor estimate(s) non-finite: stopping"

        if u_ref is not None and target is u_nom:
            u_eff = u_ref  # the target as the rows see it
        else:
            u_eff = effective_setpoint(target, v, self._slow) if bar.lag_model else target
        violated = coef @ u_eff < rhs - _ROW_TOL * (1 + np.abs(rhs))
        toward = neighbors.p_ned_m[idx] - p  # the bearings, whatever candidate each row is
        ahead = violated[:n_used] | self._on_our_path(target, neighbors.v_ned_mps[idx], toward)
        turned = self._pass_right(target, toward, ahead) if ahead.any() else target
        if not (n_invalid or inside or violated.any()) and turned is target:
            return FilterResult(
                u_ned_mps=u_nom,
                u_nom_ned_mps=u_nom,
                action=Action.PASS,
                qp_status=QpStatus.NOT_RUN,
                soft_status=QpStatus.NOT_RUN,
                delta=0.0,
                iterations=0,
                solve_time_us=0.0,
                h=rows_all.h,
                active=np.zeros(n_all, dtype=bool),
                valid=rows_all.valid,
                considered=considered,
                reason=reason,
            )
        if turned is not target and not violated.any():
            reason = _join(reason, "passing right of a neighbor ahead on our path")
        target = turned
        # Empty rows (0·u ≥ 0: opening neighbors far from h = 0) stay out of the solver: an
        # interior-point method reads a zero row with a tight bound as infeasible (piqp did).
        live = np.any(coef != 0.0, axis=1) | (rhs > 0.0)
        coef_live, rhs_live = (coef, rhs) if live.all() else (coef[live], rhs[live])

        try:
            sol = self._solve_main(p, v, target, coef_live, rhs_live, goal_ned_m)
        except SolverError as exc:
            self._log.error("QP backend error: %s", exc)
            sol = QpSolution(np.zeros(4), QpStatus.NUMERICS, 0, 0.0)
        active = np.zeros(n_all, dtype=bool)

        def result(
            u: Arr, worst: float, action: Action, soft_status: QpStatus, delta: float, note: str
        ) -> FilterResult:
            """The outcome of a QP tick; `worst` is u's verified violation."""
            if action is not Action.BRAKE:
                active[idx] = _binding(coef, rhs, u)[:n_used]
            return FilterResult(
                u_ned_mps=u,
                u_nom_ned_mps=u_nom,
                action=action,
                qp_status=sol.status,
                soft_status=soft_status,
                delta=delta,
                iterations=sol.iterations + soft.iterations,
                solve_time_us=sol.solve_time_us + soft.solve_time_us,
                h=rows_all.h,
                active=active,
                valid=rows_all.valid,
                considered=considered,
                reason=note,
                violation_mps=worst,
                u_target_ned_mps=target,
            )

        soft = QpSolution(np.zeros(4), QpStatus.NOT_RUN, 0, 0.0)
        main_note = f"QP {sol.status.value}"
        if sol.status is QpStatus.SOLVED:
            u = clip_setpoint(sol.x[:3], veh)
            worst, ok = self.violation(u, v, coef, rhs)
            if ok:
                return result(u, worst, Action.FILTER, QpStatus.NOT_RUN, float(sol.x[3]), reason)
            main_note = f"QP solved but its command violates a row by {worst:.3g} m/s"

        try:
            soft = self._solve_soft(v, target, coef_live, rhs_live)
        except SolverError as exc:
            self._log.error("softened QP backend error: %s", exc)
            soft = QpSolution(np.zeros(4), QpStatus.NUMERICS, 0, 0.0)
        if soft.status is QpStatus.SOLVED:
            u = clip_setpoint(soft.x[:3], veh)
            worst, _ = self.violation(u, v, coef, rhs)
            note = _join(reason, main_note, f"softened, worst violation {worst:.3g} m/s")
            return result(u, worst, Action.SOFTENED, soft.status, float(soft.x[3]), note)
        note = _join(reason, main_note, f"softened QP {soft.status.value}")
        self._log.warning("safety filter braking: %s", note)
        stop = np.zeros(3)
        worst, _ = self.violation(stop, v, coef, rhs)
        return result(stop, worst, Action.BRAKE, soft.status, 0.0, note)

    def _solve_main(
        self, p: Arr, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr, goal: Arr | None
    ) -> QpSolution:
        return self._qp.solve(self.main_problem(p, v, u_nom, coef, rhs, goal))

    def main_problem(
        self, p: Arr, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr, goal: Arr | None
    ) -> QpProblem:
        """The QP of one tick over x = [u (3), δ], for rows coef·u ≥ rhs (M, 3), (M,)."""
        m = coef.shape[0]
        c = np.append(-u_nom, 0.0)
        G_lim, lo_lim, hi_lim, u_lo, u_hi = self.limit_rows(v)
        G_bar = np.zeros((m, 4))
        G_bar[:, :3] = -coef
        blocks_G = [G_bar, G_lim]
        blocks_lo = [np.full(m, -np.inf), lo_lim]
        blocks_hi = [-rhs, hi_lim]
        if goal is not None:
            ex, ey, ez = (p - np.asarray(goal, dtype=float)).tolist()
            dist = math.sqrt(ex * ex + ey * ey + ez * ez)
            if dist > 1e-9:
                # V̇_e ≤ −c V_e with V_e = ½‖e‖², divided by ‖e‖ and capped at the cruise
                # speed: ê·u ≤ −min(c‖e‖/2, v_cruise) + δ. Unscaled, δ grows with ‖e‖² and
                # overpowers the minimal-deviation objective far from the goal.
                rate = min(0.5 * self.cfg.qp.clf_rate_per_s * dist, self.cfg.goal.cruise_mps)
                blocks_G.append(np.array(((ex / dist, ey / dist, ez / dist, -1.0),)))
                blocks_lo.append(_MINUS_INF_1)
                blocks_hi.append(np.array((-rate,)))
        return QpProblem(
            self._P_main,
            c,
            np.vstack(blocks_G),
            np.concatenate(blocks_lo),
            np.concatenate(blocks_hi),
            np.append(u_lo, -np.inf),
            np.append(u_hi, np.inf),
        )

    def _solve_soft(self, v: Arr, u_nom: Arr, coef: Arr, rhs: Arr) -> QpSolution:
        """min ½‖u − ū‖² + ½W s²  s.t. coef·u + s ≥ rhs, s ≥ 0, limits: minimises the worst
        barrier violation s; feasible whenever the limit rows are."""
        m = coef.shape[0]
        G_lim, lo_lim, hi_lim, u_lo, u_hi = self.limit_rows(v)
        G_bar = np.hstack([-coef, -np.ones((m, 1))])
        problem = QpProblem(
            self._P_soft,
            np.append(-u_nom, 0.0),
            np.vstack([G_bar, G_lim]),
            np.concatenate([np.full(m, -np.inf), lo_lim]),
            np.concatenate([-rhs, hi_lim]),
            np.append(u_lo, 0.0),
            np.append(u_hi, np.inf),
        )
        return self._soft.solve(problem)


def on_our_path(
    u: Arr, v_hat: Arr, toward_ned_m: Arr, r_h_m: float, r_v_m: float
) -> NDArray[np.bool_]:
    """Per neighbor (estimated velocity `v_hat`, `toward_ned_m` from us to it, (N, 3)):
    whether flying u at constant velocity would bring us within r_h horizontally (and r_v
    vertically) of its estimate within `_TIE_LOOKAHEAD_S`."""
    w = u[None, :] - v_hat  # our velocity relative to each neighbor
    ww = np.einsum("ij,ij->i", w[:, :2], w[:, :2])
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.einsum("ij,ij->i", toward_ned_m[:, :2], w[:, :2]) / ww
        gap = toward_ned_m - w * t[:, None]  # at the closest horizontal approach
        out: NDArray[np.bool_] = (
            (ww > 1e-12)
            & (t > 0.0)
            & (t <= _TIE_LOOKAHEAD_S)
            & (np.hypot(gap[:, 0], gap[:, 1]) < r_h_m)
            & (np.abs(gap[:, 2]) < r_v_m)
        )
    return out


def on_our_path_floats(
    u: Arr, v_hat: Arr, toward_ned_m: Arr, r_h_m: float, r_v_m: float
) -> NDArray[np.bool_]:
    """`on_our_path` in plain floats, the same arithmetic (`tests/test_filter.py`)."""
    ux, uy, uz = u.tolist()
    near: list[bool] = []
    for (vx, vy, vz), (dx, dy, dz) in zip(v_hat.tolist(), toward_ned_m.tolist(), strict=True):
        wx, wy, wz = ux - vx, uy - vy, uz - vz
        ww = wx * wx + wy * wy
        t = (dx * wx + dy * wy) / ww if ww > 1e-12 else 0.0
        near.append(
            0.0 < t <= _TIE_LOOKAHEAD_S
            and math.hypot(dx - wx * t, dy - wy * t) < r_h_m
            and abs(dz - wz * t) < r_v_m
        )
    return np.array(near, dtype=bool)


def _binding(coef: Arr, rhs: Arr, u: Arr) -> NDArray[np.bool_]:
    """Rows coef·u ≥ rhs (M, 3), (M,) that hold with equality at u (to solver tolerance);
    an empty row (0·u ≥ 0) never binds."""
    out: NDArray[np.bool_] = (coef @ u <= rhs + 1e-6 * (1 + np.abs(rhs))) & np.any(
        coef != 0.0, axis=1
    )
    return out
