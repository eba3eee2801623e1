"""AI-CBF rows, one per neighbor, vectorised (docs/design.md §4.4-4.5, paper (22)-(24)).

Each neighbor i gives one linear constraint on the velocity setpoint u (NED, m/s):

    coef_i · u ≥ rhs_i

Inputs: own p, v (3,); per neighbor the *estimate's* position p̂, velocity v̂ = dp̂/dt and
acceleration â = dv̂/dt between reports (N, 3), and the bound b on the Euclidean position
error of the estimate with its time derivatives ḃ, b̈ (N,). Sign convention: d = p − p̂
points from the neighbor to us, w = v − v̂.

Distance form (default). Q = diag(1, 1, q), q = (r_h/r_v)², ρ = ‖d‖_Q, n = Q d / ρ, so that
ρ̇ = n·w and nᵀQ⁻¹n = 1. A Euclidean error ‖e‖ ≤ b is at most s·b in Q-distance with
s = max(1, √q), so the uncertainty ellipsoid has Q-radius b_Q = s b (ḃ_Q, b̈_Q likewise).

* kinematic (lag_model = false, ṗ = u):  h = ρ − r_h − b_Q
* lagged vehicle (v̇ = (u − v)/τ):        h = ρ − r_h − b_Q − β(c),  β(c) = τ c₊ + c₊²/(2 a_b)

c = −n·w + ḃ_Q is the speed at which we close on the *surface* of the uncertainty
ellipsoid (the neighbor's velocity error and acceleration make it grow: that is ḃ), β the
distance the lagged vehicle needs to null it at the planned deceleration a_b. The row is
ḣ + γ(h) ≥ 0, γ(h) = α h at h ≥ 0 and `recovery_per_s`·h below (`class_k`; written α h
below), with ḣ exact along the modelled motion (nothing added for robustness: each
uncertainty is counted once, in b, ḃ, b̈ as the estimator reports them):

    ḣ = −c − β'(c) ċ,   ċ = −ṅ·w − n·(v̇ − â) + b̈_Q,   ṅ·w = (wᵀQw − (n·w)²)/ρ ≥ 0
    c > 0:  n·u ≥ n·v + (τ/β')(c − α h) − τ ṅ·w + τ (n·â + b̈_Q),   β' = τ + c/a_b
    c ≤ 0:  β' = 0 and ḣ = −c ≥ 0: h cannot decrease now; the row is empty in continuous
            time, and under a held command it keeps c ≤ 0 where h is near 0 (`_opening_rows`).

Near coincidence ṅ·w ∝ 1/ρ would make the row vacuous; the turn term uses max(ρ, r_h)
in its denominator (it only relieves the row, so a smaller value is conservative).

Validity (the certificate). Assume between reports
  (A1) the true neighbor lies within b of p̂ (the estimator's bound is honest);
  (A2) n·â + b̈_Q ≤ s·a_max (true for the constant-velocity estimate: â = 0, b̈ = a_max);
  (A3) the vehicle follows v̇ = (u − v)/τ for u in the filter's admissible set U(v): the
       speed octagon (apothem v_max cos 22.5°) ∩ the acceleration octagon about v (apothem
       τ A_h cos 22.5°), vertical boxes alike;
  (A4) the own speed leaves room along n: some u ∈ U(v) has n·(u − v) ≥ τ(a_b + s a_max)
       (a neighbor that outruns us at our speed limit cannot be certified against);
  (A5) a_b + s·a_max ≤ A_min = min(A_h cos 22.5°, A_v √q) (`FilterConfig` refuses others),
       so that the acceleration part of (A4) always holds: the acceleration octagon and
       box deliver ‖n_h‖ A_h cos 22.5° + |n_z| A_v ≥ A_min along any n with nᵀQ⁻¹n = 1.
Then at h = 0 some u ∈ U(v) satisfies the row. Sketch: for c > 0, (τ/β')c < τ a_b and
ṅ·w ≥ 0, so the row asks at most n·(u − v) ≥ τ(a_b + s a_max), which (A4) provides. For
c ≤ 0 the row is empty (continuous time). So h ≥ 0 is forward invariant
between reports, and h ≥ 0 ⇒ ‖p − p_true‖_Q ≥ ρ − b_Q ≥ r_h + β(c) ≥ r_h: the true
separation of the lagged vehicle holds. At a report p̂ and b jump; (A1) still gives the
true separation wherever h ≥ 0, and a jump below 0 is recovered at `recovery_per_s` (the filter
never passes the nominal command while any h < 0). The horizontal-separation candidate
(`barrier_rows`) is the case Q = diag(1, 1, 0), s = 1 of the same argument, braking at
a_b,h with (A5) as a_b,h + a_max ≤ A_h cos 22.5° (a horizontal n needs no vertical
acceleration). The sideways-escape candidates (`_half_plane_rows`) are the same argument
along a fixed horizontal m (ṁ = 0, s = 1, a_b,h). Sampled data (docs/design.md §4.5): a
command held for a tick T is answered, by the hold's end, no worse than by a lag of
τ_slow = τ_hi·e^(T/τ_hi) at once (`VehicleConfig.tau_slow_s`, which the rows and the limit
rows plan for), and a row with c ≤ 0 keeps c ≤ 0 where h is near zero (`_opening_rows`);
then a fixed-normal row met at a tick with h ≥ 0 keeps h ≥ (1 − κ) h until the next, κ =
`FilterConfig.hold_loss_share` ≤ 1 (A6). The turn of a rotating normal (the 3-D ball's,
the horizontal candidate's) during the hold is not covered (a second-order term,
measured below 1 mm per tick). Paper form: h = ρ² − b − r_h (as
printed, no lag model, kept as a baseline).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.config import BarrierConfig, VehicleConfig

Arr = NDArray[np.float64]

_EPS_DIST_M = 1e-6


@dataclass(frozen=True)
class NeighborEstimates:
    """Estimated neighbor states and position-error bounds, N rows (local NED)."""

    p_ned_m: Arr  # (N, 3)
    v_ned_mps: Arr  # (N, 3)  dp̂/dt
    bound_m: Arr  # (N,)  b_i, bound on the Euclidean position error of the estimate
    bound_rate_mps: Arr  # (N,)  ḃ_i
    bound_accel_mps2: Arr  # (N,)  b̈_i
    a_ned_mps2: Arr  # (N, 3)  dv̂/dt, the estimate's own acceleration between reports
    # (N,) the part of bound_m that is an error of the altitude alone (a pressure altitude's
    # offset from the geometric height), constant between reports; None: none. The barrier
    # then also certifies by horizontal separation, against the bound without it.
    vertical_m: Arr | None = None
    # (N, 3) the part of bound_m that is a report's hidden latency along the neighbor's
    # velocity, L = δt v̂: that error lies on the segment ±L (its ‖L‖ is inside bound_m), so
    # along a fixed direction m it is |m·L|, not ‖L‖; None: all of bound_m is isotropic.
    latency_ned_m: Arr | None = None
    # The same neighbors as estimated before their last report (NaN rows: none): the row
    # uses whichever of the uncertainty balls gives the larger h.
    previous: NeighborEstimates | None = None
    # The same neighbors' reachable balls (NaN rows: no speed bound): where each was at its
    # last report, still (v̂ = â = 0), the bound then plus the neighbor's speed bound times
    # the age (ḃ = that speed, b̈ = 0): a bound that stops accelerating (companion.core.bound).
    reach: NeighborEstimates | None = None
    # All balls' rows [current; previous; reach] when the producer has them in one piece
    # (`stacked`): the barrier then assembles them without copying them together again.
    balls: NeighborEstimates | None = field(default=None, repr=False, compare=False)

    @staticmethod
    def stacked(whole: NeighborEstimates, parts: int) -> NeighborEstimates:
        """Current estimates (rows [0, N)) with `previous` (rows [N, 2N)) and, with
        `parts` = 3, `reach` (rows [2N, 3N)) of `whole`, as views."""
        n = whole.n // parts
        vert, lat = whole.vertical_m, whole.latency_ned_m

        def part(
            k: int,
            previous: NeighborEstimates | None = None,
            reach: NeighborEstimates | None = None,
            balls: NeighborEstimates | None = None,
        ) -> NeighborEstimates:
            rows = slice(k * n, (k + 1) * n)
            return NeighborEstimates(
                whole.p_ned_m[rows],
                whole.v_ned_mps[rows],
                whole.bound_m[rows],
                whole.bound_rate_mps[rows],
                whole.bound_accel_mps2[rows],
                whole.a_ned_mps2[rows],
                None if vert is None else vert[rows],
                None if lat is None else lat[rows],
                previous,
                reach,
                balls,
            )

        return part(0, part(1), part(2) if parts == 3 else None, whole)

    @staticmethod
    def concat(*parts: NeighborEstimates) -> NeighborEstimates:
        """The rows of `parts` one after another (an optional part zero where one lacks it)."""

        def opt(got: list[Arr | None], shape: tuple[int, ...]) -> Arr | None:
            if all(g is None for g in got):
                return None
            return np.concatenate(
                [
                    np.zeros((e.n, *shape)) if g is None else g
                    for e, g in zip(parts, got, strict=True)
                ]
            )

        return NeighborEstimates(
            np.concatenate([e.p_ned_m for e in parts]),
            np.concatenate([e.v_ned_mps for e in parts]),
            np.concatenate([e.bound_m for e in parts]),
            np.concatenate([e.bound_rate_mps for e in parts]),
            np.concatenate([e.bound_accel_mps2 for e in parts]),
            np.concatenate([e.a_ned_mps2 for e in parts]),
            opt([e.vertical_m for e in parts], ()),
            opt([e.latency_ned_m for e in parts], (3,)),
        )

    def others(self) -> list[NeighborEstimates]:
        """The alternative balls of the same neighbors: `previous`, `reach` (where given)."""
        return [e for e in (self.previous, self.reach) if e is not None]

    @property
    def n(self) -> int:
        return int(self.p_ned_m.shape[0])

    @staticmethod
    def empty() -> NeighborEstimates:
        return NeighborEstimates(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0),
            np.zeros((0, 3)),
        )  # fmt: skip

    @staticmethod
    def exact(p_ned_m: Arr, v_ned_mps: Arr, accel_max_mps2: float = 0.0) -> NeighborEstimates:
        """Position and velocity known now, acceleration unknown within `accel_max_mps2`.

        The error is zero now and can grow as ½ a_max t²: b = ḃ = 0, b̈ = a_max.
        """
        p = np.atleast_2d(np.asarray(p_ned_m, dtype=float))
        v = np.atleast_2d(np.asarray(v_ned_mps, dtype=float))
        z = np.zeros(len(p))
        return NeighborEstimates(
            p, v, z, z.copy(), np.full(len(p), float(accel_max_mps2)), np.zeros_like(p)
        )

    @staticmethod
    def constant_velocity(
        p_ned_m: ArrayLike,
        v_ned_mps: ArrayLike,
        bound_m: ArrayLike,
        bound_rate_mps: ArrayLike,
        bound_accel_mps2: ArrayLike,
    ) -> NeighborEstimates:
        """Estimates that move at constant velocity between reports (â = 0)."""
        p = np.atleast_2d(np.asarray(p_ned_m, dtype=float))
        return NeighborEstimates(
            p,
            np.atleast_2d(np.asarray(v_ned_mps, dtype=float)),
            np.asarray(bound_m, dtype=float),
            np.asarray(bound_rate_mps, dtype=float),
            np.asarray(bound_accel_mps2, dtype=float),
            np.zeros_like(p),
        )

    def select(self, idx: NDArray[np.intp]) -> NeighborEstimates:
        """Rows `idx` in that order; an index of −1 gives a NaN row (no estimate)."""
        idx = np.asarray(idx, dtype=np.intp)
        missing = idx < 0

        def pick(a: Arr) -> Arr:
            out = a[np.where(missing, 0, idx)] if a.shape[0] else np.zeros((idx.size, *a.shape[1:]))
            out = np.array(out, dtype=float)
            out[missing] = np.nan
            return out

        return NeighborEstimates(
            pick(self.p_ned_m),
            pick(self.v_ned_mps),
            pick(self.bound_m),
            pick(self.bound_rate_mps),
            pick(self.bound_accel_mps2),
            pick(self.a_ned_mps2),
            None if self.vertical_m is None else pick(self.vertical_m),
            None if self.latency_ned_m is None else pick(self.latency_ned_m),
            None if self.previous is None else self.previous.select(idx),
            None if self.reach is None else self.reach.select(idx),
        )


@dataclass(frozen=True)
class BarrierRows:
    """coef (N, 3) · u ≥ rhs (N,); h (N,) barrier values; valid (N,) finite inputs."""

    coef: Arr
    rhs: Arr
    h: Arr
    valid: NDArray[np.bool_]

    @property
    def n(self) -> int:
        return int(self.h.shape[0])


@functools.lru_cache(maxsize=64)
def q_weights(cfg: BarrierConfig) -> Arr:
    """Diagonal of Q (3,): ellipsoid with horizontal radius r_h and vertical radius r_v
    (read-only: shared between calls)."""
    qw = np.array([1.0, 1.0, (cfg.r_h_m / cfg.r_v_m) ** 2])
    qw.flags.writeable = False
    return qw


def q_distance(d_ned_m: Arr, cfg: BarrierConfig) -> Arr:
    """ρ = ‖d‖_Q for d (..., 3); ρ ≥ r_h means outside the protection ellipsoid."""
    out: Arr = np.sqrt(np.sum(q_weights(cfg) * np.asarray(d_ned_m) ** 2, axis=-1))
    return out


def barrier_rows(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    est: NeighborEstimates,
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
    u_ref_ned_mps: Arr | None = None,
) -> BarrierRows:
    """One AI-CBF row per neighbor (`candidate_rows`), with the crowd rule: where two or
    more neighbors have h < `cfg.crowded_h_m`, each row is its candidates' at the smaller
    planned deceleration `cfg.brake_accel_hor_crowded_mps2` wherever one of those has h ≥ 0,
    and wherever none of either has (the recovery then plans the smaller one); in a crowd the held
    choice counts the reachable ball's growth (`candidate_rows`' `crowd`). The h returned
    (and recorded) stays the larger a_b's, the certificate's value. Any a_b inside (A5)
    certifies, and a candidate at the smaller a_b has the smaller h, so holding it ≥ 0
    holds the returned h (the larger a_b's) ≥ 0; a row whose smaller-a_b candidates are all
    below zero keeps the larger a_b's certificate. One neighbor may take the whole planned
    deceleration and be escaped late; several compete for one acceleration, and rows that
    act earlier kept them jointly feasible (envelope encounter 880, eight converging
    intruders, lost separation at 3.0 m/s² for every row). The candidates' geometry is
    computed once (`_Lagged`), each planned deceleration costs one tail, and the choice is
    made as often as the rule asks."""
    if est.n == 0:
        return _no_rows()
    cands = _candidates(p_ned_m, v_ned_mps, est, cfg, vehicle)
    crowded = _crowded(cfg)
    if crowded is None or est.n < 2 or np.count_nonzero(cands.h_top < cfg.crowded_h_m) < 2:
        return _choose(cands, est, vehicle, u_ref_ned_mps)
    rows = _choose(cands, est, vehicle, u_ref_ned_mps, crowd=True)
    tight_cands = (
        _candidates(p_ned_m, v_ned_mps, est, crowded, vehicle)
        if cands.parts is None
        else _planned_again(cands, crowded, vehicle)
    )
    tight = _choose(tight_cands, est, vehicle, u_ref_ned_mps, crowd=True)
    use = (tight.h >= 0.0) | (rows.h < 0.0)
    if not use.any():
        return rows
    return BarrierRows(
        np.where(use[:, None], tight.coef, rows.coef),
        np.where(use, tight.rhs, rows.rhs),
        rows.h,
        rows.valid,
    )


def _no_rows() -> BarrierRows:
    return BarrierRows(np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))


@functools.lru_cache(maxsize=8)
def _crowded(cfg: BarrierConfig) -> BarrierConfig | None:
    """`cfg` planning the crowded deceleration (no crowd rule of its own); None: no rule."""
    a_b = cfg.brake_accel_hor_crowded_mps2
    if a_b is None or a_b >= cfg.brake_hor_mps2:
        return None
    return dataclasses.replace(cfg, brake_accel_hor_mps2=a_b, brake_accel_hor_crowded_mps2=None)


def candidate_rows(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    est: NeighborEstimates,
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
    u_ref_ned_mps: Arr | None = None,
    crowd: bool = False,
) -> BarrierRows:
    """One AI-CBF row per neighbor for own position p, velocity v (both (3,)). Each
    candidate barrier certifies on its own, so their maximum h (returned) does, and so does
    the row of any candidate whose h ≥ 0: holding that h ≥ 0 holds the maximum ≥ 0. The row
    is that of the largest h, or with `u_ref_ned_mps` (the command the filter would send
    unchanged, as the rows see it: u_eff under the lag model) that of the candidate, among
    the largest and those with h ≥ r_h, whose row it violates least: the least intrusive
    escape that still certifies. With the half-planes on, only candidates the vehicle can
    open along faster than the estimate moves along them (`_Opening` with the speed limits;
    empty rows) are chosen wherever one of them has h ≥ 0: one that fails (A4) cannot be
    held for long. Where every
    candidate of a neighbor has h < 0 (no certificate, only a violation to shrink) the row
    is the largest ball candidate's, away along the line of sight, wherever the vehicle can
    open the distance along it (`_Opening`); a half-plane through or beyond the neighbor
    (σ ≤ 0) is never a candidate.

    * With `est.previous`, the ball before the last report is a candidate too: the neighbor
      lies in both, and h no longer drops at a report whose correction moves the estimate
      towards us (h after ≥ h of the ball before). With `est.reach`, so is the reachable
      ball (still, growing at the neighbor's speed bound: v̂ = â = 0, b̈ = 0, so (A2)
      holds for it whatever a_max), which stops the bound's growth from accelerating.
    * Distance form: each ball has a horizontal-separation candidate, the same barrier with
      Q = diag(1, 1, 0) and s = 1 against the bound less its vertical-only part
      (`est.vertical_m`, a pressure altitude's offset) and braking at
      `cfg.brake_hor_mps2`. The error lies in the cylinder ‖e_h‖ ≤ b − b_v, |e_z| ≤ b; a
      horizontal separation of r_h is outside the protection ellipsoid; and along a
      horizontal normal the vehicle delivers A_h cos 22.5° whatever its vertical limit
      (A5 for this candidate: a_b,h + a_max ≤ A_h cos 22.5°, `FilterConfig` refuses others).
    * With `cfg.escape_directions` = K > 0 (distance form), each ball also has K half-plane
      candidates, one per fixed horizontal direction (`_half_plane_rows`): they credit an
      escape sideways, and a neighbor that will pass clear to the side.

    All candidates are assembled in one pass (numpy's cost is per call, not per row).
    With `crowd` (`barrier_rows` in a crowd) the held choice counts the reachable ball's
    growth V; without it the ball's rows are judged by the estimate's velocity.
    """
    if est.n == 0:
        return _no_rows()
    cands = _candidates(p_ned_m, v_ned_mps, est, cfg, vehicle)
    return _choose(cands, est, vehicle, u_ref_ned_mps, crowd)


@dataclass(frozen=True)
class _Candidates:
    """Every candidate row of n neighbors (k per neighbor, k·n rows in the order
    [candidate][neighbor]: the balls' 3-D rows, their horizontal rows, then the half-planes
    [direction][ball]), and what the choice between them reads."""

    rows: BarrierRows
    n: int
    k_ball: int  # candidates per neighbor before the half-planes
    balls: NeighborEstimates  # the M = k_ball·n / (2 in the distance form) balls behind them
    scale: float | Arr  # the Q-scale s of each ball row (k_ball·n,), or one for all
    cfg: BarrierConfig
    h: Arr  # (k, n) the candidates' h, −inf where invalid
    best: NDArray[np.intp]  # (n,) the largest h's candidate
    h_top: Arr  # (n,) that h (NaN where every candidate is invalid): the certificate's
    parts: _Lagged | None = None  # the lagged rows' geometry (another a_b costs only a tail)

    @property
    def k(self) -> int:
        return int(self.h.shape[0])

    def per_row(self, x: Arr) -> Arr:
        """Per ball (M, ...) to per candidate row (k·n, ...)."""
        return x[_tile_index(self.balls.n, self.rows.n // self.balls.n)]

    def rep(self, x: Arr) -> Arr:
        """Per ball (M, ...) to per ball row (k_ball·n, ...)."""
        return x[_tile_index(self.balls.n, self.k_ball * self.n // self.balls.n)]


@functools.lru_cache(maxsize=64)
def _tile_index(m: int, times: int) -> NDArray[np.intp]:
    """[0, m) repeated `times` times (read-only: shared between calls)."""
    idx = np.tile(np.arange(m, dtype=np.intp), times)
    idx.flags.writeable = False
    return idx


def _candidates(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    est: NeighborEstimates,
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
) -> _Candidates:
    """Every candidate row of `est` (n ≥ 1 neighbors), see `candidate_rows`."""
    n = est.n
    others = est.others()
    balls = est if not others else est.balls
    if balls is None:
        balls = NeighborEstimates.concat(est, *others)
    m = balls.n
    qw: Arr = q_weights(cfg)
    s: float | Arr = cfg.bound_scale
    a_b: float | Arr = cfg.brake_accel_mps2
    b = balls.bound_m
    twice = cfg.form == "distance"
    if twice:  # [the balls in 3-D; the same balls' horizontal candidates]
        vert = balls.vertical_m
        b = np.concatenate((b, b if vert is None else b - vert))
        qw, s, a_b = _candidate_constants(cfg, m)
        idx = _tile_index(m, 2)
        p_hat, v_hat, a_hat = balls.p_ned_m[idx], balls.v_ned_mps[idx], balls.a_ned_mps2[idx]
        b_dot, b_ddot = balls.bound_rate_mps[idx], balls.bound_accel_mps2[idx]
    else:
        p_hat, v_hat, a_hat = balls.p_ned_m, balls.v_ned_mps, balls.a_ned_mps2
        b_dot, b_ddot = balls.bound_rate_mps, balls.bound_accel_mps2
    parts = None
    if twice and cfg.lag_model:  # one lagged tail for every candidate (`_Lagged`)
        parts = _ball_parts(p_ned_m, v_ned_mps, p_hat, v_hat, a_hat, b, b_dot, b_ddot, cfg, qw, s)
        k_ball = 2 * m // n
        if cfg.escape_directions:
            dirs = _escape_directions(cfg.escape_directions)
            hp = _half_plane_parts(p_ned_m, v_ned_mps, balls, b[m:], parts.valid[:m], dirs)
            parts = _Lagged.concat(parts, hp)
        rows = _lagged_rows(parts, _inverse_decelerations(cfg, m), cfg, vehicle)
        return _with_choice_inputs(rows, n, k_ball, balls, s, cfg, parts)
    rows = _rows(
        p_ned_m, v_ned_mps, p_hat, v_hat, a_hat, b, b_dot, b_ddot, cfg, vehicle, qw, s, a_b
    )
    k_ball = rows.n // n
    if twice and cfg.escape_directions:
        hp_rows = _half_plane_rows(
            p_ned_m, v_ned_mps, balls, b[m:], rows.valid[:m], cfg, vehicle,
            _escape_directions(cfg.escape_directions),
        )  # fmt: skip
        rows = BarrierRows(
            np.concatenate((rows.coef, hp_rows.coef)),
            np.concatenate((rows.rhs, hp_rows.rhs)),
            np.concatenate((rows.h, hp_rows.h)),
            np.concatenate((rows.valid, hp_rows.valid)),
        )
    return _with_choice_inputs(rows, n, k_ball, balls, s, cfg, None)


def _with_choice_inputs(
    rows: BarrierRows,
    n: int,
    k_ball: int,
    balls: NeighborEstimates,
    s: float | Arr,
    cfg: BarrierConfig,
    parts: _Lagged | None,
) -> _Candidates:
    """The candidates of `rows` with what the choice reads (the largest h's)."""
    k = rows.n // n
    h = rows.h.reshape(k, n)
    if k > 1 and not rows.valid.all():  # NaN rows are never picked; all NaN: the first
        h = np.where(rows.valid.reshape(k, n), h, -np.inf)
    best = h.argmax(axis=0)
    h_top = rows.h[best * n + np.arange(n)] if k > 1 else rows.h
    return _Candidates(rows, n, k_ball, balls, s, cfg, h, best, h_top, parts)


def _planned_again(cands: _Candidates, cfg: BarrierConfig, vehicle: VehicleConfig) -> _Candidates:
    """The candidates of `cands` at `cfg`'s planned decelerations (the same geometry)."""
    assert cands.parts is not None
    rows = _lagged_rows(cands.parts, _inverse_decelerations(cfg, cands.balls.n), cfg, vehicle)
    c = cands
    return _with_choice_inputs(rows, c.n, c.k_ball, c.balls, c.scale, cfg, c.parts)


@functools.lru_cache(maxsize=64)
def _inverse_decelerations(cfg: BarrierConfig, m: int) -> Arr:
    """1/a_b per candidate row of m balls: the 3-D rows', then the horizontal and the
    half-plane rows' (read-only: shared between ticks)."""
    hor = 1.0 / cfg.brake_hor_mps2
    k_dirs = cfg.escape_directions
    out = np.array([1.0 / cfg.brake_accel_mps2] * m + [hor] * m + [hor] * (k_dirs * m))
    out.flags.writeable = False
    return out


def _choose(
    cands: _Candidates,
    est: NeighborEstimates,
    vehicle: VehicleConfig,
    u_ref_ned_mps: Arr | None = None,
    crowd: bool = False,
) -> BarrierRows:
    """Each neighbor's row among its candidates (`candidate_rows`)."""
    rows, n, k, k_ball, h, best = cands.rows, cands.n, cands.k, cands.k_ball, cands.h, cands.best
    if k == 1:
        return rows
    balls, s, rep = cands.balls, cands.scale, cands.rep
    cols = np.arange(n)
    pick = best
    holdable = None
    opening = None
    if k > k_ball:
        # A candidate whose normal the vehicle cannot open along faster than the neighbor's
        # estimate moves along it fails (A4) before long (overtaken from behind by a
        # neighbor faster than us: the line of sight): hold one that can, where one has h ≥ 0.
        # The kinematic balls' growth is left out: it restarts at every report from e_v,
        # and with it a slow neighbor's line of sight was refused and the vehicle flew
        # beside it for 40 s. So is the reachable ball's, which restarts too, outside a
        # crowd (`crowd`): over many reports it moves as the neighbor does, and its rows
        # are judged by the current estimate's velocity (with V counted, a crossing 40 m
        # clear was slowed for 1.5 s at a_b,h = 3). In a crowd its growth V counts: there
        # holding it as it runs down left three converging intruders 10.3 m away (656).
        opening = _Opening(rows.coef, vehicle)
        empty = opening.empty  # opening (c ≤ 0) far from h = 0: nothing to hold

        def reach_growth() -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
            """The reachable ball's rows (growing at V), and the rows held with V counted."""
            assert est.reach is not None
            still = np.zeros(balls.n)
            still[balls.n - n :] = _finite(est.reach.bound_rate_mps)
            speed = cands.per_row(still)
            if isinstance(s, np.ndarray):  # the ball rows' Q-scale (else 1)
                speed[: s.shape[0]] *= s
            return speed > 0.0, empty | opening.opens(cands.per_row(balls.v_ned_mps), speed)

        grows = grown = None
        if est.reach is not None and crowd:
            grows, grown = reach_growth()
            holdable = grown.reshape(k, n)
        else:
            v_move = balls.v_ned_mps
            if est.reach is not None:
                v_move = v_move.copy()
                v_move[balls.n - n :] = _finite(est.v_ned_mps)
            holdable = (empty | opening.opens(cands.per_row(v_move), 0.0)).reshape(k, n)
        held = np.where(holdable, h, -np.inf)
        top_held = held.argmax(axis=0)
        pick = np.where(held[top_held, cols] >= 0.0, top_held, best)
        lost = h[best, cols] < 0.0
        if lost.any():  # outside every candidate: recover along a ball where it can open
            # A still reachable ball growing faster than we fly can be neither held nor
            # recovered along: with it as the largest, envelope encounter 865 (born inside
            # every candidate, brake 3) lost separation for 5.2 s. Leave such rows out here.
            h_rec = h
            if est.reach is not None and grown is None:
                grows, grown = reach_growth()
            if grows is not None and grown is not None:
                h_rec = np.where((grows & ~grown).reshape(k, n), -np.inf, h)
            h_rec = np.where(np.isfinite(h_rec).any(axis=0), h_rec, h)
            rec_best = h_rec.argmax(axis=0)
            ball = h_rec[:k_ball].argmax(axis=0)
            j = ball * n + cols
            growth = (s * rep(balls.bound_rate_mps))[j]
            opens = opening.opens(rep(balls.v_ned_mps)[j], growth, j)
            pick = np.where(lost, np.where(opens, ball, rec_best), pick)
    if u_ref_ned_mps is not None:
        norm = None if opening is None else opening.norm
        pick = _least_intrusive(rows, h, u_ref_ned_mps, pick, cands.cfg.r_h_m, holdable, norm)
    idx = pick * n + cols
    return BarrierRows(rows.coef[idx], rows.rhs[idx], cands.h_top, rows.valid[:n])


def _finite(x: Arr) -> Arr:
    """x with NaN as 0 (and ±inf as the largest floats), as `np.nan_to_num`."""
    return x if np.isfinite(x).all() else np.nan_to_num(x)


class _Opening:
    """Whether the vehicle can open the distance along each row's normal n faster than the
    neighbor's estimate moves along it plus a growth (the bound's rate for the recovery,
    zero for the row choice): the speed part of (A4) along n, with the speed limits alone
    (octagon apothem horizontally, the box vertically). A heuristic, not a certificate:
    where it fails (a neighbor faster than us from behind, a bound growing at 40 m/s) the
    line of sight cannot recover or be held, and a half-plane may. The rows' norms, unit
    normals and our speed along them are computed once for every question asked."""

    def __init__(self, coef: Arr, vehicle: VehicleConfig) -> None:
        self.norm = np.sqrt(row_dot(coef * coef, _ONES))
        self.empty = coef.any(axis=1) == 0  # 0·u ≥ 0 (opening, far from h = 0)
        nhat = coef / np.maximum(self.norm, 1e-12)[:, None]
        ours = vehicle.speed_hor_max_mps * _COS_22_5 * np.hypot(nhat[:, 0], nhat[:, 1])
        self.ours = ours + vehicle.speed_vert_max_mps * np.abs(nhat[:, 2])
        self.nhat = nhat

    def opens(
        self, v_hat: Arr, growth: Arr | float, rows: NDArray[np.intp] | None = None
    ) -> NDArray[np.bool_]:
        """Per row (or per row of `rows`), for estimate velocities `v_hat` and `growth`."""
        norm, nhat, ours = self.norm, self.nhat, self.ours
        if rows is not None:
            norm, nhat, ours = norm[rows], nhat[rows], ours[rows]
        out: NDArray[np.bool_] = (norm > 0.0) & (ours > row_dot(nhat, v_hat) + growth)
        return out


def _least_intrusive(
    rows: BarrierRows,
    h: Arr,
    u_ref: Arr,
    best: NDArray[np.intp],
    min_h_m: float,
    holdable: NDArray[np.bool_] | None = None,
    norm: Arr | None = None,
) -> NDArray[np.intp]:
    """Per neighbor, among the candidates with h ≥ `min_h_m` (and `holdable`, if given)
    and `best` (the largest held, or the recovery's choice where every h is negative), the
    one whose row `u_ref` violates least (violation over ‖coef‖: the distance to its
    half-space), the larger h on ties. `norm`: the rows' ‖coef‖, where already known.

    `min_h_m` (r_h) keeps the choice off the boundary: at 0 it followed the nominal from
    tick to tick, PASS and FILTER alternated at h ≈ 0 beside a neighbor static on the path
    and the sampled loop lost 2 cm of separation; at 1 m two static neighbors 18 m apart on
    the path held the vehicle in front of them for ever (the tie-break acted too late).
    """
    k, n = h.shape
    gap = rows.rhs - rows.coef @ u_ref
    if norm is None:
        norm = np.sqrt(row_dot(rows.coef * rows.coef, _ONES))
    viol = np.where(gap > 0.0, gap / np.maximum(norm, 1e-12), 0.0).reshape(k, n)
    ok = h >= min_h_m
    if holdable is not None:
        ok &= holdable
    ok[best, np.arange(n)] = True
    key = np.where(ok, viol, np.inf)
    least = key.min(axis=0)
    chosen = ok & (key <= least + 1e-12)
    out: NDArray[np.intp] = np.where(chosen, h, -np.inf).argmax(axis=0)
    return out


@functools.lru_cache(maxsize=8)
def _escape_directions(count: int) -> Arr:
    """`count` horizontal unit vectors (count, 3), evenly spaced clockwise from north
    (read-only: shared between calls)."""
    az = 2.0 * np.pi * np.arange(count) / count
    dirs = np.stack((np.cos(az), np.sin(az), np.zeros(count)), axis=1)
    dirs.flags.writeable = False
    return dirs


def _half_plane_rows(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    balls: NeighborEstimates,
    b_hor: Arr,
    valid: NDArray[np.bool_],
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
    dirs: Arr,
) -> BarrierRows:
    """Sideways-escape candidates: for each of the M balls and each fixed horizontal unit
    direction m (K of them), the half-plane barrier

        σ = m·d (d = p − p̂),   c = ḃ − m·w,   h = σ − r_h − b_h − β(c)

    with b_h the bound less its vertical-only part, and less ‖L‖ − |m·L| where the bound
    states its hidden-latency part L = δt v̂ (`latency_ned_m`: that error lies on the
    segment ±L, so along m it is at most |m·L|; constant between reports, like b_v), and β,
    a_b,h as for the horizontal candidate. h ≥ 0 puts the whole horizontal error set on the
    far side of a line r_h from us, so the true horizontal separation is ≥ r_h: the neighbor
    need not be escaped along the line of sight, and one that will pass clear to the side
    needs nothing. As m is fixed (ṁ = 0), ḣ = −c − β'(b̈ − m·(v̇ − â)) exactly, and the row
    ḣ + α h ≥ 0 is

        c > 0:  m·u ≥ m·v + (τ/β')(c − α h) + τ (m·â + b̈)        (lagged)
                m·u ≥ m·v̂ + ḃ − α h                               (kinematic, ṗ = u)

    At h = 0 it asks at most m·(u − v) ≥ τ(a_b,h + a_max): (A4) along m, which a sideways
    m provides where the line of sight's cannot (a neighbor faster than us from behind),
    and (A5) of the horizontal candidate. Rows (K·M,) in the order [direction][ball]; an
    invalid ball's rows are 0·u ≥ 0 with h = NaN.
    """
    if cfg.lag_model:
        parts = _half_plane_parts(p_ned_m, v_ned_mps, balls, b_hor, valid, dirs)
        return _lagged_rows(parts, 1.0 / cfg.brake_hor_mps2, cfg, vehicle)
    k_dirs, m = dirs.shape[0], balls.n
    with np.errstate(invalid="ignore", over="ignore"):
        sigma, _, _, b_hor = _projections(p_ned_m, v_ned_mps, balls, b_hor, dirs)
        h = sigma - (cfg.r_h_m + b_hor)
        rhs = dirs @ balls.v_ned_mps.T + balls.bound_rate_mps - class_k(h, cfg)
    # A line through or beyond the neighbor (σ ≤ 0) can never have h ≥ 0: never a candidate,
    # and outside every candidate its row would lead the recovery past the neighbor.
    near = sigma > 0.0
    live = near & valid
    coef = np.where(live[..., None], dirs[:, None, :], 0.0)
    h = np.where(near, h, -np.inf)
    if not valid.all():
        h = np.where(valid, h, np.nan)
    return BarrierRows(
        coef.reshape(k_dirs * m, 3),
        np.where(live, rhs, 0.0).reshape(-1),
        h.reshape(-1),
        valid[_tile_index(m, k_dirs)],
    )


def _projections(
    p_ned_m: Arr, v_ned_mps: Arr, balls: NeighborEstimates, b_hor: Arr, dirs: Arr
) -> tuple[Arr, Arr, Arr, Arr]:
    """(σ = m·d, m·w, m·â, b_h) per direction and ball (K, M) each, b_h with the hidden
    latency's segment ±L along m (|m·L|, not ‖L‖); one product for every projection
    (numpy's cost is per call)."""
    m = balls.n
    lat = balls.latency_ned_m
    parts = [p_ned_m - balls.p_ned_m, v_ned_mps - balls.v_ned_mps, balls.a_ned_mps2]
    if lat is not None:
        parts.append(lat)
    proj = dirs @ np.concatenate(parts).T
    if lat is not None:
        b_hor = b_hor - np.sqrt(row_dot(lat * lat, _ONES)) + np.abs(proj[:, 3 * m :])
    return proj[:, :m], proj[:, m : 2 * m], proj[:, 2 * m : 3 * m], b_hor


def _half_plane_parts(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    balls: NeighborEstimates,
    b_hor: Arr,
    valid: NDArray[np.bool_],
    dirs: Arr,
) -> _Lagged:
    """The lagged half-planes' parts (`_half_plane_rows`), rows [direction][ball]."""
    k_dirs, m = dirs.shape[0], balls.n
    with np.errstate(invalid="ignore", over="ignore"):
        sigma, m_w, m_a, b_hor = _projections(p_ned_m, v_ned_mps, balls, b_hor, dirs)
        closing = balls.bound_rate_mps - m_w
        rest = m_a + balls.bound_accel_mps2
    if b_hor.ndim == 1:
        b_hor = np.broadcast_to(b_hor, (k_dirs, m))
    return _Lagged(
        np.repeat(dirs, m, axis=0),
        sigma.reshape(-1),
        b_hor.reshape(-1),
        closing.reshape(-1),
        np.repeat(dirs @ v_ned_mps, m),
        rest.reshape(-1),
        (sigma > 0.0).reshape(-1),
        valid[_tile_index(m, k_dirs)],
    )


@functools.lru_cache(maxsize=64)
def _candidate_constants(cfg: BarrierConfig, m: int) -> tuple[Arr, float | Arr, Arr]:
    """Per-row Q diagonal (2m, 3), Q-scale s (2m,; 1.0 when it is 1 for all) and
    deceleration a_b (2m,) of m balls in 3-D followed by their m horizontal candidates
    (read-only: shared between ticks)."""
    qw = np.repeat(np.stack((q_weights(cfg), _HORIZONTAL)), m, axis=0)
    s = np.repeat([cfg.bound_scale, 1.0], m)
    a_b = np.repeat([cfg.brake_accel_mps2, cfg.brake_hor_mps2], m)
    for a in (qw, s, a_b):
        a.flags.writeable = False
    return qw, (1.0 if cfg.bound_scale == 1.0 else s), a_b


_HORIZONTAL = np.array([1.0, 1.0, 0.0])  # Q of the horizontal-separation candidate
_UP, _ZERO3 = np.array((0.0, 0.0, -1.0)), np.zeros(3)  # the floor's row normals (read-only)
_UP.flags.writeable = _ZERO3.flags.writeable = False
_ONES = np.ones(3)
_COS_22_5 = float(np.cos(np.pi / 8))  # the speed octagon's apothem over its limit


def row_dot(x: Arr, y: Arr) -> Arr:
    """Row-wise x·y of (M, 3) arrays, y also (3,) (a matrix product: a fraction of the
    cost of `(x * y).sum(axis=1)` or einsum on small arrays)."""
    out: Arr = x @ y if y.ndim == 1 else (x * y) @ _ONES
    return out


def class_k(h: Arr, cfg: BarrierConfig) -> Arr:
    """γ(h) of the rows' ḣ ≥ −γ(h): α h at h ≥ 0 (how late they act), `recovery_per_s`·h
    below (how fast a violation is recovered). Strictly increasing with γ(0) = 0, so the
    certificate's argument holds as for one slope."""
    out: Arr = np.where(h >= 0.0, cfg.alpha_per_s, cfg.recovery_per_s) * h
    return out


def _rows(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    p_hat: Arr,
    v_hat: Arr,
    a_hat: Arr,
    b: Arr,
    b_dot: Arr,
    b_ddot: Arr,
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
    qw: Arr,
    s: float | Arr,
    brake_mps2: float | Arr,
) -> BarrierRows:
    """Rows for neighbors given as arrays (N, 3) and (N,); see the module docstring. `qw`
    is the diagonal of Q ((3,), or (N, 3) per row), `s` the Q-length of a unit Euclidean
    error (`cfg.bound_scale` for the protection ellipsoid's Q) and `brake_mps2` the
    planned deceleration a_b, each for all rows or per row.

    An estimate is valid when every input is finite and b ≥ 0 (tested through one sum: a
    sum of finite values that overflows marks the row invalid too, which only stops the
    vehicle). Invalid rows are computed on zeros and returned as 0·u ≥ 0 with h = NaN.
    """
    if p_hat.shape[0] == 0:
        return _no_rows()
    if cfg.form == "distance" and cfg.lag_model:
        parts = _ball_parts(p_ned_m, v_ned_mps, p_hat, v_hat, a_hat, b, b_dot, b_ddot, cfg, qw, s)
        return _lagged_rows(parts, 1.0 / brake_mps2, cfg, vehicle)
    valid, all_valid, (p_hat, v_hat, a_hat, b, b_dot, b_ddot) = _valid_inputs(
        p_hat, v_hat, a_hat, b, b_dot, b_ddot, s
    )
    rho, qd, n_vec = _normals(p_ned_m, p_hat, qw)
    if cfg.form == "paper":
        grad = 2.0 * qd
        g_norm = np.linalg.norm(grad, axis=1)
        h = rho**2 - b - cfg.r_h_m
        coef = grad
        rhs = (
            np.sum(grad * v_hat, axis=1) + g_norm * cfg.velocity_error_mps + b_dot - class_k(h, cfg)
        )
    else:
        h = rho - (cfg.r_h_m + b)
        coef = n_vec
        rhs = row_dot(n_vec, v_hat) + b_dot - class_k(h, cfg)
    if all_valid:
        return BarrierRows(coef=coef, rhs=rhs, h=h, valid=valid)
    return BarrierRows(
        coef=np.where(valid[:, None], coef, 0.0),
        rhs=np.where(valid, rhs, 0.0),
        h=np.where(valid, h, np.nan),
        valid=valid,
    )


def _valid_inputs(
    p_hat: Arr, v_hat: Arr, a_hat: Arr, b: Arr, b_dot: Arr, b_ddot: Arr, s: float | Arr
) -> tuple[NDArray[np.bool_], bool, tuple[Arr, Arr, Arr, Arr, Arr, Arr]]:
    """(valid per row, all valid, the inputs with invalid rows zeroed and the bound's three
    parts scaled by s): `_rows`' validity."""
    with np.errstate(invalid="ignore", over="ignore"):
        total = (p_hat + v_hat + a_hat) @ _ONES + b + b_dot + b_ddot
        valid = np.isfinite(total) & (b >= 0.0)
    all_valid = bool(valid.all())
    if not all_valid:
        keep = valid[:, None]
        p_hat, v_hat, a_hat = (np.where(keep, x, 0.0) for x in (p_hat, v_hat, a_hat))
        b, b_dot, b_ddot = (np.where(valid, x, 0.0) for x in (b, b_dot, b_ddot))
    if isinstance(s, np.ndarray) or s != 1.0:
        b, b_dot, b_ddot = s * b, s * b_dot, s * b_ddot
    return valid, all_valid, (p_hat, v_hat, a_hat, b, b_dot, b_ddot)


def _normals(p_ned_m: Arr, p_hat: Arr, qw: Arr) -> tuple[Arr, Arr, Arr]:
    """(ρ, Q d, n = Q d / ρ) of d = p − p̂; coincident positions get a northward d."""
    d = p_ned_m - p_hat
    rho = np.sqrt(row_dot(d * d, qw))
    coincident = rho < _EPS_DIST_M
    if coincident.any():
        # Coincident positions have no gradient: push north (any unit direction is valid).
        d = np.where(coincident[:, None], np.array([_EPS_DIST_M, 0.0, 0.0]), d)
        rho = np.maximum(rho, _EPS_DIST_M)
    qd = d * qw
    return rho, qd, qd / rho[:, None]


@dataclass(frozen=True)
class _Lagged:
    """The parts of lagged rows that do not depend on the planned deceleration, per
    candidate row (R,): the normal n (R, 3), the distance along it (ρ, or σ of a
    half-plane), the bound (b_Q, or b_h), the closing speed c = ḃ − n·w, n·v, the
    acceleration asked beyond the closing (`rest` = n·â + b̈ − ṅ·w), whether the line is
    short of the neighbor (`near`, σ > 0; None: every row) and the validity. The barrier's
    candidates share one tail (`_lagged_rows`), and a second planned deceleration (the
    crowd rule) costs only that tail."""

    normal: Arr
    dist: Arr
    bound: Arr
    closing: Arr
    n_v: Arr
    rest: Arr
    near: NDArray[np.bool_] | None
    valid: NDArray[np.bool_]

    @staticmethod
    def concat(first: _Lagged, second: _Lagged) -> _Lagged:
        near = None
        if first.near is not None or second.near is not None:
            near = np.concatenate(
                [
                    np.ones(x.valid.shape[0], dtype=bool) if x.near is None else x.near
                    for x in (first, second)
                ]
            )
        return _Lagged(
            np.concatenate((first.normal, second.normal)),
            np.concatenate((first.dist, second.dist)),
            np.concatenate((first.bound, second.bound)),
            np.concatenate((first.closing, second.closing)),
            np.concatenate((first.n_v, second.n_v)),
            np.concatenate((first.rest, second.rest)),
            near,
            np.concatenate((first.valid, second.valid)),
        )


def _ball_parts(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    p_hat: Arr,
    v_hat: Arr,
    a_hat: Arr,
    b: Arr,
    b_dot: Arr,
    b_ddot: Arr,
    cfg: BarrierConfig,
    qw: Arr,
    s: float | Arr,
) -> _Lagged:
    """The lagged distance form's parts for balls given as in `_rows`."""
    valid, _, (p_hat, v_hat, a_hat, b, b_dot, b_ddot) = _valid_inputs(
        p_hat, v_hat, a_hat, b, b_dot, b_ddot, s
    )
    rho, _, n_vec = _normals(p_ned_m, p_hat, qw)
    w = v_ned_mps - v_hat
    n_w = row_dot(n_vec, w)
    # ṅ·w ≥ 0: turning the relative velocity away lowers the closing speed. Its 1/ρ is
    # bounded by 1/r_h so that the row stays meaningful near coincidence.
    turn = np.maximum(row_dot(w * w, qw) - n_w * n_w, 0.0) / np.maximum(rho, cfg.r_h_m)
    rest = row_dot(n_vec, a_hat) + b_ddot - turn
    return _Lagged(n_vec, rho, b, b_dot - n_w, n_vec @ v_ned_mps, rest, None, valid)


def _lagged_rows(
    parts: _Lagged, inv_ab: float | Arr, cfg: BarrierConfig, vehicle: VehicleConfig
) -> BarrierRows:
    """Lagged rows from their parts and the planned deceleration's inverse 1/a_b (one, or
    per row): h = dist − r_h − bound − β(c), and for c > 0 (and near, and valid) the row
    that asks X = (c − γ(h))/β' + rest along n over the lag interval (`_lag_interval`);
    for c ≤ 0 under a held command the row of `_opening_rows`; else 0·u ≥ 0. h is −inf
    where the line is not near, NaN where the row is invalid."""
    tau = vehicle.tau_s
    closing = parts.closing
    with np.errstate(invalid="ignore", over="ignore"):  # invalid half-planes are raw NaN
        beta, scale = _standoff(closing, tau, cfg.reaction_delay_s, inv_ab)
        h = parts.dist - (cfg.r_h_m + parts.bound) - beta
        gamma = class_k(h, cfg)
        inv_beta = scale / tau  # 1/β'
        gamma_mps2 = inv_beta * gamma
        accel = inv_beta * closing - gamma_mps2 + parts.rest
        live = closing > 0.0
        if vehicle.hold_s > 0.0:
            accel, live = _opening_rows(parts, gamma_mps2, accel, live, vehicle)
        rhs = _lag_interval(parts.n_v, accel, vehicle)
    if parts.near is not None:
        live &= parts.near
        h = np.where(parts.near, h, -np.inf)
    if not parts.valid.all():
        live &= parts.valid
        h = np.where(parts.valid, h, np.nan)
    return BarrierRows(
        np.where(live[:, None], parts.normal, 0.0), np.where(live, rhs, 0.0), h, parts.valid
    )


def _opening_rows(
    parts: _Lagged, gamma_mps2: Arr, accel: Arr, live: NDArray[np.bool_], vehicle: VehicleConfig
) -> tuple[Arr, NDArray[np.bool_]]:
    """Sampled data: a command held for T = `vehicle.hold_s` can start an opening row
    (c ≤ 0, empty in continuous time) closing before the next tick. Such a row asks
    X = c/T − γ(h)₊/β'(0) + rest (`gamma_mps2` = γ(h)/β'(0)), which keeps c ≤ T γ(h)₊/β'(0)
    meanwhile, and stays empty where every command inside the limit rows meets it:
    τ_lo X ≤ −τ_slow (A_h ‖n_h‖ + A_v |n_z|) (their circumradii)."""
    n = parts.normal
    shed_mps2 = (vehicle.tau_slow_s / vehicle.tau_lo_s) * (
        vehicle.accel_hor_max_mps2 * np.hypot(n[:, 0], n[:, 1])
        + vehicle.accel_vert_max_mps2 * np.abs(n[:, 2])
    )
    opening = parts.closing / vehicle.hold_s - np.maximum(gamma_mps2, 0.0) + parts.rest
    accel = np.where(live, accel, opening)
    out: NDArray[np.bool_] = live | (accel > -shed_mps2)
    return accel, out


def _lag_interval(n_v: Arr, accel: Arr, vehicle: VehicleConfig) -> Arr:
    """The right-hand side of a lagged row n·u ≥ rhs that asks the acceleration X =
    `accel` along n (n·v = `n_v`) of a vehicle whose true time constant τ' is anywhere in
    [τ_lo, τ_hi] and that holds the command for a tick: n·v̇ = n·(u − v)/τ' ≥ X needs
    τ_slow X where X > 0 (a slower vehicle gets there later, and less so by the hold's end:
    `VehicleConfig.tau_slow_s`) and τ_lo X where X < 0 (a faster one closes sooner)."""
    lo, slow = vehicle.tau_lo_s, vehicle.tau_slow_s
    out: Arr = n_v + (slow if lo == slow else np.where(accel > 0.0, slow, lo)) * accel
    return out


def lag_part_rows(coef: Arr, rhs: Arr, v_ned_mps: Arr, vehicle: VehicleConfig) -> BarrierRows:
    """The rows that keep a lagged row n·u ≥ rhs (as `_lag_interval` wrote it, so that
    X = (rhs − n·v)/τ_slow where positive, /τ_lo where negative) for a vehicle whose
    horizontal or vertical part saturates alone: each part's rate k (u − v) has k anywhere
    in [1/τ_slow, 1/τ_lo] over the hold (any τ' in the interval; a saturated part inside the
    limit rows of the slowest lag), so n·v̇ ≥ X for every pair (k_h, k_z) of the ends, and
    the rows for the pairs other than (1/τ_slow, 1/τ_slow) and (1/τ_lo, 1/τ_lo) (the row itself
    where X > 0 or X < 0) are added: k_h n_h·u_h + k_z n_z u_z ≥ X + k_h n_h·v_h + k_z n_z v_z.
    Only rows with both a horizontal and a vertical part need them (the 3-D ball's); none
    where the interval is one lag. Along n both parts of n·(u − v) have n's sign, so a
    command along n that satisfies the row satisfies these (A4 as it was)."""
    lo, slow = vehicle.tau_lo_s, vehicle.tau_slow_s
    if lo == slow:
        return _no_rows()
    mixed = (coef[:, 2] != 0.0) & ((coef[:, 0] != 0.0) | (coef[:, 1] != 0.0))
    if not mixed.any():
        return _no_rows()
    c, d = coef[mixed], rhs[mixed] - coef[mixed] @ v_ned_mps
    x = np.where(d > 0.0, d / slow, d / lo)
    rates = np.array([[1.0 / lo, 1.0 / lo, 1.0 / slow], [1.0 / slow, 1.0 / slow, 1.0 / lo]])
    parts = (c[None, :, :] * rates[:, None, :]).reshape(-1, 3)  # [pair][row]
    out_rhs = np.tile(x, 2) + parts @ v_ned_mps
    m = parts.shape[0]
    return BarrierRows(parts, out_rhs, np.zeros(m), np.ones(m, dtype=bool))


def _standoff(closing: Arr, tau: float, delay: float, inv_ab: Arr | float) -> tuple[Arr, Arr]:
    """β(c) = (δ + τ) c₊ + c₊²/(2 a_b), the distance the lagged vehicle needs to null the
    closing speed c when it starts δ late (`barrier.reaction_delay_s`), and τ/β'
    (β' = δ + τ + c₊/a_b), the row's scale (`inv_ab` = 1/a_b)."""
    c_pos = np.maximum(closing, 0.0)
    lead = tau + delay
    return c_pos * (lead + (0.5 * inv_ab) * c_pos), tau / (lead + inv_ab * c_pos)


def floor_row(
    p_ned_m: Arr, v_ned_mps: Arr, cfg: BarrierConfig, vehicle: VehicleConfig
) -> tuple[Arr, float, float]:
    """The floor as one more barrier: (coef (3,), rhs, h) for coef·u ≥ rhs.

    A horizontal plane `cfg.floor_alt_m` above the local origin, static and exactly known:
    ρ = −p_d − floor (height above it), n = (0, 0, −1) (up), closing speed c = v_d (the
    descent rate), h = ρ − τ c₊ − c₊²/(2 a_b) and the row as for a neighbor with b ≡ 0
    (climbing, c ≤ 0, as `_opening_rows` under a held command). Valid at h = 0 because
    a_b ≤ A_min ≤ accel_vert_max (A5).
    """
    a_b, beta0_s = cfg.brake_accel_mps2, vehicle.tau_s + cfg.reaction_delay_s
    closing = float(v_ned_mps[2])
    c_pos = max(closing, 0.0)
    h = float(-p_ned_m[2] - cfg.floor_alt_m) - (beta0_s * c_pos + c_pos**2 / (2.0 * a_b))
    gamma = float(class_k(np.array(h), cfg))
    if closing > 0.0:
        accel = (closing - gamma) / (beta0_s + c_pos / a_b)
    elif vehicle.hold_s > 0.0:
        accel = closing / vehicle.hold_s - max(gamma, 0.0) / beta0_s
        if accel <= -vehicle.tau_slow_s / vehicle.tau_lo_s * vehicle.accel_vert_max_mps2:
            return _ZERO3, 0.0, h
    else:
        return _ZERO3, 0.0, h
    # n·v = −v_d = −closing
    return _UP, float(_lag_interval(np.array(-closing), np.array(accel), vehicle)), h
