"""Neighbor state estimation from sparse, late, noisy position reports (docs/design.md §4.2-4.3).

One track per neighbor id. Three estimators share one interface (`EstimatorBank`):

* `nn` — the paper's NN adaptive observer (12), (18) with the corrections docs/design.md §4.2 asks
  for. Track-centred state z = [p − p₀, v] (6,), A = [[−a I, I], [0, −a I]] (Hurwitz, close
  to constant velocity; the origin p₀ moves to each new report), network F̂ = Ŵᵀ φ(z) with
  φ = tanh(V z_n + c) and z_n the state scaled by a length and a speed scale; V, c are fixed
  random features, Ŵ (l × 6) adapts.
  Between reports the observer predicts ż = A z + Ŵᵀφ(z); at a report it corrects with the
  output-injection gain H of (12) chosen as the constant-velocity Kalman gain for the
  report's accuracy and interval (a fixed H is either too slow for manoeuvres or too noisy
  for 3 m reports at 1 Hz: measured), and updates Ŵ by
  (18) in its sampled form: Ŵ += α Δ φ eᵀ C / (1 + ‖φ‖²) with e = ỹ̇ − C A C⁺ ỹ, ỹ̇
  estimated from the innovations and the reports' own timestamps, C⁺ the Moore-Penrose
  pseudo-inverse (C = [I 0] for position-only reports, I₆ when velocity is valid). Weights
  stay bounded by σ-modification (a leak σ, against drift under noise) *and* projection
  onto ‖Ŵ‖_F ≤ W_M (a hard bound whatever the data).
* `kalman` — the same filter without the network (Ŵ ≡ 0): a constant-velocity Kalman
  filter on the same reports, the yardstick; the difference between the two is exactly
  what learning buys.
* `imm` — an interacting multiple model filter (Blom & Bar-Shalom) on the same reports:
  a quiet constant velocity (PSD `imm_quiet_accel_psd`: straight flight), a manoeuvring one
  (`kalman_accel_psd`) and coordinated turns at ±`imm_turn_rate_dps`, each a linear Kalman
  filter, mixed and reweighed at every report. Between reports the estimate is its combined
  state extrapolated at constant velocity, as for `kalman`: â = 0, so the barrier's (A2)
  holds as it does for the Kalman filter (the bound's growth rests on the true aircraft's
  acceleration ≤ a_max, not on the models). Its covariance (the models' spread included)
  feeds σ_P and σ_V; a report is tested against the constant-velocity prediction, as the
  previous ball is.
* `raw` — a baseline, not for flight: the last report's position and velocity, held
  until the next report (no observer). With `bound = "none"` (b ≡ 0) it is the raw-report
  CBF the paper improves on; `companion campaign` compares against it.

Accuracy (docs/design.md §4.3), one semantic everywhere: `accuracy_m` is the 95 % horizontal radius
of the position error (ADS-B NACp's EPU), √(−2 ln 0.05) ≈ 2.448 σ for a Gaussian error of σ
per axis (`SIGMAS_PER_ACCURACY`); velocity accuracies alike. The Kalman gain uses exactly
that σ as its measurement noise.

Error bound b_i on the *position* error of the estimate (default, docs/design.md §4.3):

    b = max(k σ_P, ‖ỹ‖/√γ) + δt (‖v̂‖ + k σ_V) + D + e_v a + ½ a a²,   e_v = max(ε_v, k σ_V) + ‖F̂_p‖
    ḃ = e_v + a·age,   b̈ = a = a_max + ‖F̂_v‖

ỹ the last innovation, a the age of the newest used report, σ_P and σ_V the largest standard
deviations (√λ_max) of the filter's position and velocity covariance blocks after that
report (σ_P² plus `bias_share` × the report's σ²: the slowly varying part of its error,
which no filtering averages out), D = association_resolution_m on a track that another
source's identity was ever merged into (two aircraft closer than D may be one track:
companion.core.association; else 0), k = bound_sigmas (4: 99.9 % of a 3-D Gaussian error
norm), and δt the report time's uncertainty (half the whole-second `tslc` resolution for
ADS-B: the latency it hides), F̂ = Ŵᵀφ the network's learned term (rate and acceleration
parts; zero for the Kalman filter: the learned drift is inside the bound, and the barrier's
assumption A2 holds for the NN only while ‖F̂_v‖ is small). The estimator keeps the track as
it was before its last report too (`NeighborEstimates.previous`), so the barrier can use the
better of the two balls.

This is where the neighbor's velocity error and acceleration a_max are counted, once:
the barrier rows add nothing for them (companion.core.barrier). `bound = "paper"` keeps
(21): b = ‖ỹ‖/√γ, ḃ = b̈ = 0. `bound = "none"`: b = ḃ = b̈ = 0 (baseline).

Reports with non-finite fields, time going backwards (or repeated), a future time stamp or
older than `max_report_age_s` at arrival are rejected with a counted reason. A position no
aircraft on the track could have flown to starts a second (then third) track under the
same address, `id~2`, `id~3`: two aircraft
sharing an ICAO address are both tracked (found by `companion campaign`'s duplicate-ICAO
fault: with one track, one of them was invisible and separation was lost); a split track
without a second report within 3 s is dropped as a glitch. Tracks silent for
`retire_after_s` are retired. One aircraft heard on several sources (ADS-B, Remote ID, UTM,
the fleet feed, MAVLink) becomes one track, its identities merged after a confirmed
statistical association and unmerged at the first sign of two aircraft
(companion.core.association).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.config import EstimatorConfig
from companion.core import tracks
from companion.core.association import CHI2_3, CHI2_6, Associations
from companion.core.barrier import NeighborEstimates
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport

Arr = NDArray[np.float64]

_GATE_FORGET = 0.1  # EWMA weight of the innovation-bias test (≈ 19 reports)
_GATE_CHI2 = CHI2_3  # a bias this significant switches learning on
_SPLITS = 2  # extra tracks one address may carry (duplicated ICAO)
_SPLIT_CONFIRM_S = 3.0  # a split track without a second report by then was a glitch
_ASSOC_CANDIDATES = 16  # more tracks than this within a report's pre-gate: ambiguous
_ACCURACY_MAX_M = 1e5  # a stated accuracy (m, m/s) above this is refused as invalid
# The smallest radius of curvature of the WGS-84 ellipsoid (meridional, at the equator,
# a(1 − e²)): an altitude error along a neighbor's local vertical, D metres away, has a
# horizontal part of at most D / this in the local NED frame of the origin.
_EARTH_RADIUS_MIN_M = 6_335_439.0
_IMM_MODELS = 4  # quiet constant velocity, constant velocity, coordinated turn at +ω, at −ω

# Constants of the receive path (read-only: shared between reports).
_EYE6 = np.eye(6)
_H_POS = np.hstack([np.eye(3), np.zeros((3, 3))])  # a position-only report's H
# white_noise_accel_q's blocks as disjoint 0/1 masks: position, cross and velocity terms.
_Q_PP, _Q_PV, _Q_VV = (
    np.kron(np.array(m, dtype=float), np.eye(3))
    for m in ([[1, 0], [0, 0]], [[0, 1], [1, 0]], [[0, 0], [0, 1]])
)
for _a in (_EYE6, _H_POS, _Q_PP, _Q_PV, _Q_VV):
    _a.flags.writeable = False
del _a
_IMM_MU0 = np.array([0.4, 0.4, 0.1, 0.1])  # a new track: most aircraft fly straight


@dataclass(frozen=True)
class _Noise:
    """A report's stated uncertainty: 95 % radii (m, m/s), time half-width (s) and the
    bound on its altitude's offset (m)."""

    accuracy_m: float
    velocity_accuracy_mps: float
    time_uncertainty_s: float
    altitude_error_m: float
    speed_max_mps: float = math.inf  # the report's stated speed bound (inf: none)

    @property
    def sigma_m(self) -> float:
        return self.accuracy_m / SIGMAS_PER_ACCURACY

    @property
    def sigma_v_mps(self) -> float:
        return self.velocity_accuracy_mps / SIGMAS_PER_ACCURACY


class _NoiseEntry(NamedTuple):
    """One identity's last report, as the bound of its track reads it (`_Tracks.last_noise`)."""

    hidden_m: float  # hidden-latency term δt (‖v̂‖ + k σ_V)
    latency_ned_m: Arr  # its part along the velocity, δt v̂ (3,)
    sigma2_m2: float  # σ² of its position error
    alt_m: float  # its altitude offset bound
    tilt_m: float  # that offset's horizontal part at the report's distance (D / R_min)
    speed_max_mps: float  # its speed bound (inf: none)

    @staticmethod
    def of(hidden: tuple[float, Arr], noise: _Noise, p_ned_m: Arr) -> _NoiseEntry:
        tilt = noise.altitude_error_m * math.hypot(p_ned_m[0], p_ned_m[1]) / _EARTH_RADIUS_MIN_M
        return _NoiseEntry(
            *hidden, noise.sigma_m**2, noise.altitude_error_m, tilt, noise.speed_max_mps
        )


@dataclass(frozen=True)
class IngestResult:
    accepted: bool
    reason: str = ""


# Columns of `_Tracks.both`: what the bound reads, per storage row.
_BOTH: dict[str, int | slice] = {
    "origin": slice(0, 3),
    "z_now": slice(3, 9),  # state predicted to t_state (centred)
    "t_meas": 9,
    "innov_m": 10,  # ‖last position innovation‖
    # association_resolution_m once another identity is merged in (else 0): two aircraft
    # closer than that may be one track, and its ball must hold both.
    "merge_m": 11,
    "hidden_m": 12,  # ‖v̂‖·δt at the last report: hidden latency
    "vert_m": 13,  # the altitude's offset bound (vertical only)
    "tilt_m": 14,  # its horizontal part in the origin's frame (D/R)
    # √λ_max of the position and velocity blocks of `cov`, for the bound: they change only
    # at a report, so they are computed there and not every tick.
    "sd": slice(15, 17),
    # δt v̂ of a single identity's last report: the hidden latency's error lies on the
    # segment ±δt v̂ (its norm is inside hidden_m); zero on a merged track (isotropic).
    "latency_ned_m": slice(17, 20),
    # The estimate's position at the last report (absolute) and the track's speed bound
    # (inf: none), for the reachable ball: current rows only.
    "p_meas": slice(20, 23),
    "speed_max_mps": 23,
}
_BOTH_COLUMNS = max(c.stop if isinstance(c, slice) else c + 1 for c in _BOTH.values())


class _Tracks:
    """Slot storage shared by the estimators; arrays indexed by slot."""

    def __init__(self, cap: int, hidden: int) -> None:
        self.ids: dict[str, int] = {}
        self.free = list(range(cap - 1, -1, -1))
        # What the bound reads is stored for the current track (rows [0, cap)) and, right
        # after it, for the track as it was before its last report (rows [cap, 2 cap)), in
        # one array whose columns are named below, so that one tick gathers both
        # uncertainty balls with one index; `x` and `prev_x` are views.
        self.both = both = np.zeros((2 * cap, _BOTH_COLUMNS))
        cols = {name: both[:, c] for name, c in _BOTH.items()}
        self.origin, self.prev_origin = cols["origin"][:cap], cols["origin"][cap:]
        self.z_now, self.prev_z_now = cols["z_now"][:cap], cols["z_now"][cap:]
        self.t_meas, self.prev_t_meas = cols["t_meas"][:cap], cols["t_meas"][cap:]
        self.innov_m, self.prev_innov_m = cols["innov_m"][:cap], cols["innov_m"][cap:]
        self.merge_m = cols["merge_m"]
        self.hidden_m, self.prev_hidden_m = cols["hidden_m"][:cap], cols["hidden_m"][cap:]
        self.vert_m, self.prev_vert_m = cols["vert_m"][:cap], cols["vert_m"][cap:]
        self.tilt_m, self.prev_tilt_m = cols["tilt_m"][:cap], cols["tilt_m"][cap:]
        self.sd, self.prev_sd = cols["sd"][:cap], cols["sd"][cap:]
        lat = cols["latency_ned_m"]
        self.latency_ned_m, self.prev_latency_ned_m = lat[:cap], lat[cap:]
        self.p_meas, self.speed_max = cols["p_meas"][:cap], cols["speed_max_mps"][:cap]
        self.too_fast = np.zeros(cap, dtype=bool)  # a report fell outside the reachable ball
        self.cap = cap
        self.z_meas = np.zeros((cap, 6))  # state at the last used report (centred)
        self.t_state = np.zeros(cap)
        self.t_rx = np.zeros(cap)
        self.innov_post = np.zeros((cap, 3))  # output error right after the last correction
        self.accuracy = np.zeros(cap)
        self.nu_mean = np.zeros((cap, 3))  # EWMA of whitened position innovations
        self.innov_sd = np.ones(cap)  # √λ_max of the last position innovation covariance
        self.has_vel = np.zeros(cap, dtype=bool)
        self.n_reports = np.zeros(cap, dtype=np.int64)
        self.cov = np.zeros((cap, 6, 6))
        self.W = np.zeros((cap, hidden, 6))
        # The IMM's per-model states (centred), covariances and model probabilities after
        # the last report (kind "imm"; models: constant velocity, turn +ω, turn −ω).
        self.imm_x = np.zeros((cap, _IMM_MODELS, 6))
        self.imm_P = np.zeros((cap, _IMM_MODELS, 6, 6))
        self.imm_mu = np.zeros((cap, _IMM_MODELS))
        self.active = np.zeros(cap, dtype=bool)
        self.source: dict[int, str] = {}
        self.kind: dict[int, str] = {}  # the identity kind of the track's name (tracks.parse)
        # identity → its last report's terms of the bound
        self.last_noise: dict[int, dict[str, _NoiseEntry]] = {}
        # The track as it was before its last report (predicted on), for the barrier's
        # max over the two uncertainty balls (companion.core.barrier).
        self.prev_ok = np.zeros(cap, dtype=bool)
        self.prev_t_state = np.zeros(cap)


class EstimatorBank:
    """All neighbor tracks; `ingest` takes reports, `step(t)` returns estimates at t."""

    def __init__(
        self,
        cfg: EstimatorConfig,
        velocity_error_mps: float,
        neighbor_accel_max_mps2: float,
    ) -> None:
        self.cfg = cfg
        self.eps_v = velocity_error_mps
        self.a_max = neighbor_accel_max_mps2
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.retired = 0
        self.too_fast = 0  # tracks whose reports outran their stated speed bound
        self.t_now = -math.inf
        self._tr = _Tracks(cfg.max_tracks, cfg.hidden)
        self.assoc = Associations(
            cfg.association_min_reports, cfg.association_min_span_s, cfg.association_resolution_m
        )
        gen = np.random.default_rng(cfg.seed)
        self._V = gen.normal(0.0, 1.0, (cfg.hidden, 6))
        self._c = gen.uniform(-1.0, 1.0, cfg.hidden)
        self._scale = np.array([cfg.length_scale_m] * 3 + [cfg.speed_scale_mps] * 3)
        a = cfg.cv_damping_per_s
        self._A = np.block([[-a * np.eye(3), np.eye(3)], [np.zeros((3, 3)), -a * np.eye(3)]])
        # Output maps for position-only and position+velocity reports, and C A C⁺ for each
        # (C⁺ the Moore-Penrose pseudo-inverse: CᵀC is singular for position-only output).
        c_pos = np.hstack([np.eye(3), np.zeros((3, 3))])
        c_full = np.eye(6)
        self._C = {False: c_pos, True: c_full}
        self._CACp = {k: c @ self._A @ np.linalg.pinv(c) for k, c in self._C.items()}
        # The switching chain in continuous time: each of the M models is left at rate r, to
        # every other alike, so P_stay(t) = 1/M + (M−1)/M g^t with g = e^{−Mr/(M−1)} =
        # (Mp − 1)/(M − 1) set by P_stay(1 s) = p = `imm_stay_per_s`.
        m = _IMM_MODELS
        self._imm_log_g = math.log((m * cfg.imm_stay_per_s - 1.0) / (m - 1.0))
        w = math.radians(cfg.imm_turn_rate_dps)
        self._imm_omega_rps = [0.0, 0.0, w, -w]
        self._imm_psd = np.array(
            [cfg.imm_quiet_accel_psd, cfg.kalman_accel_psd, *[cfg.imm_turn_accel_psd] * 2]
        )

    # -- queries ----------------------------------------------------------------------------
    def n_tracks(self) -> int:
        return len(self._tr.ids)

    def weight_norms(self) -> dict[str, float]:
        return {k: float(np.linalg.norm(self._tr.W[s])) for k, s in self._tr.ids.items()}

    def source_of(self, ident: str) -> str:
        return self._tr.source[self._tr.ids[ident]]

    def heard_as(self, ident: str) -> list[str]:
        """The identities whose reports track `ident` fuses, itself first."""
        return self.assoc.heard_as(ident)

    def uas_id(self, heard_as: list[str]) -> str:
        """The UAS IDs that a track's identities (`heard_as`) declared, comma-separated
        ('' if none: the common case, read every tick)."""
        found = [label for label in map(self.assoc.label, heard_as) if label]
        return ",".join(sorted(set().union(*found))) if found else ""

    def declare_identity(self, ident: str, uas_id: str) -> None:
        """Identity `ident` states it is UAS `uas_id` (Remote ID BASIC_ID, UTM): a second
        source declaring the same UAS ID is merged after one gated report."""
        tr = self._tr
        self.assoc.declare(
            ident, uas_id, self.cfg.max_tracks, lambda i: i in tr.ids or i in self.assoc.alias
        )

    # -- dynamics ---------------------------------------------------------------------------
    def _features(self, z: Arr) -> Arr:
        """φ(z) (..., l): tanh random features of the normalised centred state."""
        out: Arr = np.tanh((z / self._scale) @ self._V.T + self._c)
        return out

    def _f(self, z: Arr, W: Arr) -> Arr:
        """ż = A z + Ŵᵀφ(z) for z (k, 6), W (k, l, 6) (NN); A z only for the Kalman filter."""
        dz: Arr = z @ self._A.T
        if self.cfg.kind == "nn":
            dz = dz + np.einsum("kl,kln->kn", self._features(z), W)
        return dz

    def _propagate(self, z: Arr, slots: NDArray[np.intp] | list[int], dt: float | Arr) -> Arr:
        """Prediction of states z (k, 6) of tracks `slots` over dt (scalar or (k,)); dt ≤ 0
        is no change.

        Kalman and IMM: exact constant velocity (the IMM's combined state; its turn models
        are used from report to report only, docs/design.md §4.2). NN: RK2 on
        ż = A z + Ŵᵀφ(z), substeps ≤ 0.1 s.
        """
        if self.cfg.kind == "raw":
            return z  # baseline: the last report, held
        dt_k = np.maximum(np.asarray(dt, dtype=float), 0.0)
        if self.cfg.kind in ("kalman", "imm"):
            out = z.copy()
            out[:, :3] += (dt_k[:, None] if dt_k.ndim else dt_k) * z[:, 3:]
            return out
        dt_k = np.broadcast_to(dt_k, (z.shape[0],))
        if not (dt_k > 0.0).any():
            return z
        W = self._tr.W[slots]
        n_sub = max(1, math.ceil(float(np.max(dt_k)) / 0.1))
        h = (dt_k / n_sub)[:, None]
        for _ in range(n_sub):
            k1 = self._f(z, W)
            z = z + h * self._f(z + 0.5 * h * k1, W)
        return z

    # -- reports ----------------------------------------------------------------------------
    def _reject(self, reason: str) -> IngestResult:
        self.rejected[reason] += 1
        return IngestResult(False, reason)

    def ingest(self, rep: NeighborReport, t_rx_s: float) -> IngestResult:
        """Use one report received at `t_rx_s` (companion clock); says why if it is not used."""
        p = np.asarray(rep.p_ned_m, dtype=float)
        v = None if rep.v_ned_mps is None else np.asarray(rep.v_ned_mps, dtype=float)
        if p.shape != (3,) or (v is not None and v.shape != (3,)):
            return self._reject("bad shape")
        if not (math.isfinite(rep.t_s) and np.isfinite(p).all()):
            return self._reject("non-finite position or time")
        if v is not None and not np.isfinite(v).all():
            return self._reject("non-finite velocity")
        acc = self.cfg.default_accuracy_m if rep.accuracy_m is None else float(rep.accuracy_m)
        if not 0.0 < acc <= _ACCURACY_MAX_M:  # NaN fails too; huge ones overflow σ²
            return self._reject("invalid accuracy")
        v_acc = (
            self.cfg.default_velocity_accuracy_mps
            if rep.velocity_accuracy_mps is None
            else float(rep.velocity_accuracy_mps)
        )
        dt_unc = float(rep.time_uncertainty_s)
        alt_err = float(rep.altitude_error_m)
        if not (
            0.0 < v_acc <= _ACCURACY_MAX_M
            and 0.0 <= dt_unc <= self.cfg.max_report_age_s
            and 0.0 <= alt_err <= _ACCURACY_MAX_M
        ):
            return self._reject("invalid accuracy")
        speed_max = math.inf if rep.speed_max_mps is None else float(rep.speed_max_mps)
        if not 0.0 < speed_max <= math.inf:  # NaN fails too
            return self._reject("invalid speed bound")
        noise = _Noise(acc, v_acc, dt_unc, alt_err, speed_max)
        if not rep.t_s <= t_rx_s + self.cfg.future_tolerance_s:
            return self._reject("future time stamp")
        if max(t_rx_s, self.t_now) - rep.t_s > self.cfg.max_report_age_s:
            return self._reject("stale report")  # old at arrival, or behind the bank's clock
        tr = self._tr
        target = self.assoc.alias.get(rep.id)
        if target is not None:
            return self._ingest_merged(rep, target, p, v, noise)
        if rep.id not in tr.ids:
            res = self._new_track(rep.id, rep, p, v, noise)
            if res.accepted:
                self._try_merge(rep, p, v, noise)
            return res
        if self.assoc.merged(rep.id):
            return self._ingest_merged(rep, rep.id, p, v, noise)
        # One address may carry several aircraft (duplicated ICAO): each has its own track
        # (id, id~2, id~3); a report goes to the one it fits, or starts the next.
        names = [rep.id, *(tracks.split(rep.id, k) for k in range(2, _SPLITS + 2))]
        best: tuple[float, int] | None = None
        stale = False
        for name in names:
            slot = tr.ids.get(name)
            if slot is None:
                continue
            dt = rep.t_s - tr.t_meas[slot]
            predicted = tr.z_meas[slot, :3] + tr.origin[slot] + dt * tr.z_meas[slot, 3:]
            gate = self.cfg.max_speed_mps * abs(dt) + 3.0 * (acc + tr.accuracy[slot])
            miss = float(np.linalg.norm(p - predicted)) / gate
            if miss > 1.0:
                continue
            if dt <= 0.0:
                stale = True  # fits this aircraft's past: a late or repeated report
            elif best is None or miss < best[0]:
                best = (miss, slot)
        if best is None:
            if stale:
                return self._reject("out of order or duplicate")
            free = next((n for n in names if n not in tr.ids), None)
            if free is None:
                return self._reject("implausible jump")
            self.rejected["split track (duplicated address?)"] += 1
            return self._new_track(free, rep, p, v, noise)
        slot = best[1]
        self._correct(slot, rep.id, rep.t_s, p, v, noise, rep.t_s - tr.t_meas[slot])
        tr.source[slot] = rep.source
        self.accepted += 1
        if slot == tr.ids[rep.id]:
            self._try_merge(rep, p, v, noise)
        else:  # the report was another aircraft's under the same identity
            self.assoc.observe(rep.id, [], rep.t_s)
        return IngestResult(True)

    # -- one aircraft, one track (companion.core.association) -------------------------------
    def _gate(
        self, slot: int, t_s: float, p: Arr, v: Arr | None, noise: _Noise
    ) -> tuple[Arr, float] | None:
        """(whitened position innovation (3,), √λ_max of its covariance in m) of a report
        against track `slot`'s constant-velocity prediction; None outside χ²(3 or 6, 0.999)."""
        tr = self._tr
        dt = t_s - tr.t_meas[slot]
        z_pred, P = self._predict_cov(tr.z_meas[slot], tr.cov[slot], dt)
        Hm, meas, R = self._measurement(p - tr.origin[slot], v, noise)
        mine = self._hidden_m(noise, z_pred[3:], float(tr.sd[slot, 1]))[0]
        hidden = mine**2 + float(tr.hidden_m[slot]) ** 2  # m²: both reports' hidden latency
        S = Hm @ P @ Hm.T + R
        S[:3, :3] += hidden * np.eye(3)
        innov = meas - Hm @ z_pred
        if float(innov @ np.linalg.solve(S, innov)) > (CHI2_3 if v is None else CHI2_6):
            return None
        nu: Arr = np.linalg.solve(np.linalg.cholesky(S[:3, :3]), innov[:3])
        return nu, math.sqrt(float(np.linalg.eigvalsh(S[:3, :3])[-1]))

    def _try_merge(self, rep: NeighborReport, p: Arr, v: Arr | None, noise: _Noise) -> None:
        """Test a report of identity `rep.id` (its own track) against the tracks of other
        sources; merge the identity into the one it is confirmed to be."""
        if not self.cfg.associate or self.cfg.kind == "raw":
            return  # the raw baseline holds each identity's last report: nothing to fuse
        tr = self._tr
        ident = rep.id
        if self._has_splits(ident):
            self.assoc.observe(ident, [], rep.t_s)  # breaks any window
            return  # an identity carrying two aircraft is no one's alias
        kind = tracks.parse(ident)[0]
        names = [
            n
            for n, s in tr.ids.items()
            if tr.kind[s] != kind and self.assoc.may_merge(ident, n)  # kind: a quick no
        ]
        if not names:
            self.assoc.observe(ident, [], rep.t_s)
            return
        slots = np.array([tr.ids[n] for n in names], dtype=np.intp)
        # Pre-gate on all candidates at once, a superset of the exact gate (`_gate`): the
        # position part of a χ²(6) Mahalanobis test is at most χ²(6) · tr S_pp, and tr S_pp
        # ≤ 3 [(σ_P + |Δ| σ_V)² + q|Δ|³/3 + σ_R² + hidden²] (same prediction, same terms).
        dt = rep.t_s - tr.t_meas[slots]
        vel = tr.z_meas[slots, 3:]
        pred = tr.origin[slots] + tr.z_meas[slots, :3] + dt[:, None] * vel
        sd = tr.sd[slots]
        speed = np.linalg.norm(vel, axis=1) + self.cfg.bound_sigmas * sd[:, 1]
        hidden = (noise.time_uncertainty_s * speed) ** 2 + tr.hidden_m[slots] ** 2
        q = self.cfg.kalman_accel_psd * np.abs(dt) ** 3 / 3.0
        trace = 3.0 * ((sd[:, 0] + np.abs(dt) * sd[:, 1]) ** 2 + q + noise.sigma_m**2 + hidden)
        near = np.flatnonzero(np.linalg.norm(pred - p, axis=1) ** 2 <= CHI2_6 * trace)
        fits: list[tuple[str, Arr, float]] = []
        if near.size > _ASSOC_CANDIDATES:  # a crowd: ambiguous whatever the exact gates say
            self.assoc.counts["association: too many candidates"] += 1
            near = near[:0]
            fits = [("", np.zeros(3), 0.0)] * 2
        for i in near:
            if self._has_splits(names[i]):
                continue  # it carries two aircraft: no one's alias target
            g = self._gate(int(slots[i]), rep.t_s, p, v, noise)
            if g is not None:
                fits.append((names[i], *g))
                if len(fits) > 1:
                    break  # two fit: ambiguous, never merged on a guess
        target = self.assoc.observe(ident, fits, rep.t_s)
        if target is None:
            return
        own = tr.ids.pop(ident)
        tr.active[own] = False
        tr.free.append(own)
        slot = tr.ids[target]
        tr.merge_m[[slot, slot + tr.cap]] = self.cfg.association_resolution_m
        tr.last_noise[slot][ident] = tr.last_noise.pop(own)[ident]
        self._merged_noise(slot)

    def _ingest_merged(
        self, rep: NeighborReport, target: str, p: Arr, v: Arr | None, noise: _Noise
    ) -> IngestResult:
        """A report of an identity of merged track `target` (one merged into it, or its own):
        used there while it fits. Tested whatever its time (the gate predicts either way): a
        report older than the track's newest still shows whether it is the same aircraft;
        only its update waits. The track's own identity that no longer fits hands the track
        to its merged identities and starts again from this report."""
        tr = self._tr
        slot = tr.ids[target]
        dt = rep.t_s - tr.t_meas[slot]
        g = self._gate(slot, rep.t_s, p, v, noise)
        own = rep.id == target
        if g is None or not (own or self.assoc.still_same(rep.id, g[0])):
            if own:
                new = self.assoc.hand_over(target)
                tr.ids[new] = tr.ids.pop(target)
                tr.kind[slot] = tracks.parse(new)[0]
            elif g is None:
                self.assoc.undo(rep.id, "association undone (report outside the gate)")
            tr.last_noise[slot].pop(rep.id, None)
            return self._new_track(rep.id, rep, p, v, noise)
        if dt <= 0.0:
            return self._reject("older than the merged track's newest report")
        self._correct(slot, rep.id, rep.t_s, p, v, noise, dt)
        tr.source[slot] = rep.source
        self.accepted += 1
        return IngestResult(True)

    def _new_track(
        self, name: str, rep: NeighborReport, p: Arr, v: Arr | None, noise: _Noise
    ) -> IngestResult:
        tr = self._tr
        if not tr.free:
            return self._reject("too many tracks")
        slot = tr.free.pop()
        tr.ids[name] = slot
        tr.source[slot] = rep.source
        tr.kind[slot] = tracks.parse(name)[0]
        tr.merge_m[[slot, slot + tr.cap]] = 0.0
        tr.active[slot] = True
        tr.origin[slot] = p
        z = np.zeros(6)
        if v is not None:
            z[3:] = v
        tr.z_meas[slot] = z
        tr.t_meas[slot] = rep.t_s
        tr.innov_m[slot] = 0.0
        tr.innov_post[slot] = 0.0
        tr.accuracy[slot] = noise.accuracy_m
        tr.has_vel[slot] = v is not None
        tr.n_reports[slot] = 1
        tr.W[slot] = 0.0
        tr.nu_mean[slot] = 0.0
        tr.prev_ok[slot] = False
        tr.too_fast[slot] = False
        # Unknown velocity: one speed scale per axis; else the report's own velocity noise.
        v_sd = self.cfg.speed_scale_mps if v is None else noise.sigma_v_mps
        tr.cov[slot] = np.diag([noise.sigma_m**2] * 3 + [v_sd**2] * 3)
        tr.sd[slot] = _block_sd(tr.cov[slot], 0.0)
        tr.imm_x[slot], tr.imm_P[slot], tr.imm_mu[slot] = z, tr.cov[slot], _IMM_MU0
        hidden = self._hidden_m(noise, z[3:], float(tr.sd[slot, 1]))
        tr.last_noise[slot] = {name: _NoiseEntry.of(hidden, noise, p)}
        self._merged_noise(slot)
        now = max(self.t_now, rep.t_s)
        tr.z_now[slot] = self._propagate(z[None, :], [slot], now - rep.t_s)[0]
        tr.t_state[slot] = now
        tr.p_meas[slot] = p
        self.accepted += 1
        return IngestResult(True)

    def _correct(
        self, slot: int, ident: str, t_m: float, p: Arr, v: Arr | None, noise: _Noise, dt: float
    ) -> None:
        """Update track `slot` with a report of identity `ident`. On a merged track the
        bound's hidden-latency and bias terms are the largest over its identities' last
        reports: the estimate still carries what the other sources' reports left in it."""
        tr = self._tr
        self._check_speed(slot, t_m, p, noise)
        tr.prev_ok[slot] = True
        tr.prev_origin[slot] = tr.origin[slot]
        tr.prev_z_now[slot] = tr.z_now[slot]
        tr.prev_t_state[slot] = tr.t_state[slot]
        tr.prev_t_meas[slot] = tr.t_meas[slot]
        tr.prev_innov_m[slot] = tr.innov_m[slot]
        tr.prev_hidden_m[slot] = tr.hidden_m[slot]
        tr.prev_latency_ned_m[slot] = tr.latency_ned_m[slot]
        tr.prev_vert_m[slot] = tr.vert_m[slot]
        tr.prev_tilt_m[slot] = tr.tilt_m[slot]
        tr.prev_sd[slot] = tr.sd[slot]
        z0 = tr.z_meas[slot]
        y = p - tr.origin[slot]
        z_pred = self._propagate(z0[None, :], [slot], dt)[0]
        innov_p = y - z_pred[:3]
        if self.cfg.kind == "raw":
            z_new = np.concatenate([y, np.zeros(3) if v is None else v])
        elif self.cfg.kind == "imm":
            z_new = self._imm_update(slot, z_pred, y, v, noise, dt)
        else:
            z_new = self._kalman_update(slot, z_pred, y, v, noise, dt)
        if self.cfg.kind == "nn":
            self._learn(slot, z0, z_pred, innov_p, v, dt)
        tr.innov_m[slot] = float(np.linalg.norm(innov_p))
        tr.innov_post[slot] = y - z_new[:3]
        # Re-centre on the report: the network sees positions relative to the newest report.
        tr.origin[slot] = p
        z_new[:3] -= y
        tr.z_meas[slot] = z_new
        tr.t_meas[slot] = t_m
        tr.accuracy[slot] = noise.accuracy_m
        hidden = self._hidden_m(noise, z_new[3:], float(tr.sd[slot, 1]))
        tr.last_noise[slot][ident] = _NoiseEntry.of(hidden, noise, p)
        self._merged_noise(slot)
        tr.has_vel[slot] = v is not None
        tr.n_reports[slot] += 1
        now = max(self.t_now, t_m)
        tr.z_now[slot] = self._propagate(z_new[None, :], [slot], now - t_m)[0]
        tr.t_state[slot] = now
        tr.p_meas[slot] = p + z_new[:3]

    def _check_speed(self, slot: int, t_m: float, p: Arr, noise: _Noise) -> None:
        """A report farther from the track's reachable ball than its own error (k σ, its
        time's uncertainty at that speed, its altitude's offset bound) shows that the speed
        bound its source states is wrong for this aircraft: the track loses its reachable
        ball for good (counted in `too_fast`)."""
        tr = self._tr
        speed = float(tr.speed_max[slot])
        if tr.too_fast[slot] or not math.isfinite(speed):
            return
        one = np.array([slot], dtype=np.intp)
        b_report = float(self._ball(one, one, t_m)[1][0])
        reach = b_report + speed * max(t_m - float(tr.t_meas[slot]), 0.0)
        # The new report's own error: k σ, its time's uncertainty at that speed, its altitude's.
        own = self.cfg.bound_sigmas * noise.sigma_m + noise.time_uncertainty_s * speed
        own += noise.altitude_error_m
        if float(np.linalg.norm(p - tr.p_meas[slot])) > reach + own:
            tr.too_fast[slot] = True
            self.too_fast += 1

    def _merged_noise(self, slot: int) -> None:
        """The bound's hidden-latency term, σ_P (with its bias part) and altitude offset of
        track `slot` from its identities' last reports: the largest of each (one identity:
        its own). A track ever merged keeps the largest altitude offset it has had: its
        estimate may still carry a departed identity's (like its D term)."""
        tr = self._tr
        last = tr.last_noise[slot].values()
        tr.hidden_m[slot] = max(e.hidden_m for e in last)
        tr.latency_ned_m[slot] = next(iter(last)).latency_ned_m if len(last) == 1 else 0.0
        vert, tilt = max(e.alt_m for e in last), max(e.tilt_m for e in last)
        speed = math.inf if tr.too_fast[slot] else max(e.speed_max_mps for e in last)
        if tr.merge_m[slot] > 0.0:
            vert, tilt = max(vert, float(tr.vert_m[slot])), max(tilt, float(tr.tilt_m[slot]))
            speed = max(speed, float(tr.speed_max[slot]))
        tr.vert_m[slot], tr.tilt_m[slot], tr.speed_max[slot] = vert, tilt, speed
        bias_var = self.cfg.bias_share * max(e.sigma2_m2 for e in last)
        tr.sd[slot] = _block_sd(tr.cov[slot], bias_var)

    def _has_splits(self, ident: str) -> bool:
        """Whether identity `ident` carries more than one aircraft (split tracks alive)."""
        return any(tracks.split(ident, k) in self._tr.ids for k in range(2, _SPLITS + 2))

    def _hidden_m(self, noise: _Noise, v_ned_mps: Arr, vel_sd: float) -> tuple[float, Arr]:
        """Position error from the report's time uncertainty: δt (‖v̂‖ + k σ_V), and its
        part along the velocity, δt v̂ (3,): the true error δt' v (|δt'| ≤ δt, ‖v − v̂‖ ≤
        k σ_V) lies on the segment ±δt v̂ plus a ball of δt k σ_V."""
        speed = float(np.linalg.norm(v_ned_mps)) + self.cfg.bound_sigmas * vel_sd
        along: Arr = noise.time_uncertainty_s * np.array(v_ned_mps, dtype=float)
        return noise.time_uncertainty_s * speed, along

    def learning_on(self, slot: int) -> bool:
        """The innovation-bias test: EWMA m of whitened innovations has variance
        λ/(2−λ) per axis under a right model; learn when ‖m‖²(2−λ)/λ > χ²(3, 0.999)."""
        m = self._tr.nu_mean[slot]
        return float(m @ m) * (2.0 - _GATE_FORGET) / _GATE_FORGET > _GATE_CHI2

    def covariance(self, ident: str) -> Arr:
        """Copy of track `ident`'s covariance (6, 6) after its last report (centred state)."""
        out: Arr = self._tr.cov[self._tr.ids[ident]].copy()
        return out

    def imm_state(self, ident: str) -> tuple[Arr, Arr, Arr]:
        """Track `ident`'s combined state [p_ned_m, v_ned_mps] (6,), covariance (6, 6) and
        model probabilities (quiet CV, CV, turn +ω, turn −ω) (4,) after its last report (kind
        "imm")."""
        tr = self._tr
        slot = tr.ids[ident]
        z: Arr = tr.z_meas[slot] + np.concatenate([tr.origin[slot], np.zeros(3)])
        return z, self.covariance(ident), tr.imm_mu[slot].copy()

    def learning(self, ident: str) -> bool:
        """Whether track `ident`'s innovation test currently lets the network learn."""
        return self.learning_on(self._tr.ids[ident])

    def _learn(
        self, slot: int, z0: Arr, z_pred: Arr, innov_p: Arr, v: Arr | None, dt: float
    ) -> None:
        """Sampled (18): Ŵ += min(αΔ/(1+‖φ‖²), 1) d φ eᵀC − ασΔŴ, ‖Ŵ‖_F ≤ W_M.

        Learning is gated by a test of the innovations: only when the windowed mean of the
        whitened innovations is biased beyond χ²(3) at 0.999 (the model is consistently
        wrong, not noisy) does it learn, and then with the dead zone
        d = max(0, 1 − dead_zone·σ_S/‖ỹ‖), σ_S the innovation standard deviation.
        """
        tr = self._tr
        cfg = self.cfg
        with_vel = v is not None
        C = self._C[with_vel]
        if v is None:
            y_err = innov_p
            y_err_prev = tr.innov_post[slot]
        else:
            y_err = np.concatenate([innov_p, v - z_pred[3:]])
            y_err_prev = np.concatenate([tr.innov_post[slot], np.zeros(3)])
        y_err_rate = (y_err - y_err_prev) / dt
        e = y_err_rate - self._CACp[with_vel] @ y_err_prev
        # Dead zone: innovations within the report noise carry no model information.
        noise = tr.innov_sd[slot] * cfg.dead_zone
        mag = float(np.linalg.norm(innov_p))
        shrink = max(0.0, 1.0 - noise / mag) if mag > 0.0 else 0.0
        if not self.learning_on(slot):
            shrink = 0.0
        phi = self._features(z0)
        step = min(cfg.learning_rate * dt / (1.0 + float(phi @ phi)), 1.0)
        W = tr.W[slot]
        W = W + step * shrink * np.outer(phi, e @ C) - cfg.learning_rate * dt * cfg.sigma_mod * W
        norm = float(np.linalg.norm(W))
        if norm > cfg.weight_max:
            W *= cfg.weight_max / norm
        tr.W[slot] = W

    def _kalman_update(
        self, slot: int, z_pred: Arr, y: Arr, v: Arr | None, noise: _Noise, dt: float
    ) -> Arr:
        """Constant-velocity Kalman update with the report's true R (its stated 95 % radii
        as σ per axis) and white-noise-acceleration Q of PSD `kalman_accel_psd`."""
        tr = self._tr
        _, P = self._predict_cov(z_pred, tr.cov[slot], dt)
        Hm, meas, R = self._measurement(y, v, noise)
        S = Hm @ P @ Hm.T + R
        self._innovation_test(slot, S[:3, :3], y - z_pred[:3])
        K = np.linalg.solve(S, Hm @ P).T
        z_new: Arr = z_pred + K @ (meas - Hm @ z_pred)
        tr.cov[slot] = (_EYE6 - K @ Hm) @ P
        tr.sd[slot] = _block_sd(tr.cov[slot], 0.0)  # `_correct` adds the bias term
        return z_new

    def _innovation_test(self, slot: int, S_pos: Arr, innov_p: Arr) -> None:
        """The tests of a position innovation `innov_p` (3,) of covariance `S_pos` (3, 3):
        the learning gate's windowed bias test, and whether the report falsifies the prior."""
        tr = self._tr
        nu = np.linalg.solve(np.linalg.cholesky(S_pos), innov_p)  # whitened
        tr.nu_mean[slot] = (1.0 - _GATE_FORGET) * tr.nu_mean[slot] + _GATE_FORGET * nu
        if float(nu @ nu) > _GATE_CHI2:
            # The report falsifies the prior (a manoeuvre beyond the model, or a second
            # aircraft under the same address): the ball from before it no longer holds
            # the neighbor, so the barrier must not use it (found by the duplicate-ICAO
            # fault campaign: the max picked the ball of the farther aircraft).
            tr.prev_ok[slot] = False
        tr.innov_sd[slot] = math.sqrt(float(np.linalg.eigvalsh(S_pos)[-1]))

    def _imm_update(
        self, slot: int, z_pred: Arr, y: Arr, v: Arr | None, noise: _Noise, dt: float
    ) -> Arr:
        """One IMM cycle of track `slot` on a report dt after its last (Blom & Bar-Shalom:
        mix, predict each model, update each with the report's true R, reweigh by the
        likelihoods, combine). `z_pred` is the combined state's constant-velocity prediction.
        Returns the combined state (6,), centred; stores the combined covariance (the
        models' spread included) for the bound.

        Models: quiet constant velocity (PSD `imm_quiet_accel_psd`), constant velocity
        (`kalman_accel_psd`) and coordinated turns at ±`imm_turn_rate_dps` (PSD
        `imm_turn_accel_psd`), each linear for its fixed rate.
        """
        tr = self._tr
        x, P, mu = tr.imm_x[slot], tr.imm_P[slot], tr.imm_mu[slot]
        pi = self.imm_switching(dt)
        c = mu @ pi  # predicted model probabilities (M,), each > 0 (pi's entries are)
        w = pi * mu[:, None] / c[None, :]  # [i, j]: P(was i | is j)
        x0 = w.T @ x
        d = x[:, None, :] - x0[None, :, :]
        P0 = np.einsum("ij,iab->jab", w, P) + np.einsum("ij,ija,ijb->jab", w, d, d)
        F, Q = self._imm_transition(dt)
        xp = np.einsum("jab,jb->ja", F, x0)
        Pp = F @ P0 @ F.transpose(0, 2, 1) + Q
        Hm, meas, R = self._measurement(y, v, noise)
        S = Hm @ Pp @ Hm.T + R
        innov = meas - xp @ Hm.T
        sol = np.linalg.solve(S, innov[..., None])[..., 0]
        log_lik = -0.5 * (np.einsum("ja,ja->j", innov, sol) + np.linalg.slogdet(S)[1])
        K = np.linalg.solve(S, Hm @ Pp).transpose(0, 2, 1)
        x_new = xp + np.einsum("jam,jm->ja", K, innov)
        I_KH = _EYE6 - K @ Hm
        P_new = I_KH @ Pp @ I_KH.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)  # Joseph
        mu_new = c * np.exp(log_lik - log_lik.max())
        mu_new /= mu_new.sum()
        # The report's tests run on the constant-velocity prediction z_pred of the combined
        # state, as for `kalman`: that is what the previous ball holds between reports.
        _, P_cv = self._predict_cov(z_pred, tr.cov[slot], dt)
        self._innovation_test(slot, P_cv[:3, :3] + R[:3, :3], y - z_pred[:3])
        z_new, tr.cov[slot] = _mixture(mu_new, x_new, P_new)
        tr.sd[slot] = _block_sd(tr.cov[slot], 0.0)  # `_correct` adds the bias term
        x_new[:, :3] -= y  # re-centred on the report, as `_correct` re-centres z
        tr.imm_x[slot], tr.imm_P[slot], tr.imm_mu[slot] = x_new, P_new, mu_new
        return z_new

    def imm_switching(self, dt: float) -> Arr:
        """The IMM's model switching over a report interval dt > 0 (s), (M, M), [i, j] from
        model i to model j: the continuous-time chain's transition matrix, so intervals
        compose (five of 0.2 s are one of 1 s) and a model stays in force over 1 s with
        p = `imm_stay_per_s`. Every entry is positive for dt > 0 (expm1 keeps a tiny dt's
        switching from rounding to zero), so no predicted model probability is zero."""
        switch = -math.expm1(dt * self._imm_log_g) / _IMM_MODELS
        pi = np.full((_IMM_MODELS, _IMM_MODELS), switch)
        np.fill_diagonal(pi, 1.0 - (_IMM_MODELS - 1) * switch)
        return pi

    def _imm_transition(self, dt: float) -> tuple[Arr, Arr]:
        """(F, Q) of the IMM's models over dt, (M, 6, 6) each (`turn_transition` at each
        model's rate; white-noise acceleration of each model's PSD)."""
        # One constant-velocity F copied per model, the turns' entries written in place.
        F = np.repeat(turn_transition(0.0, dt)[None], _IMM_MODELS, axis=0)
        for j, om in enumerate(self._imm_omega_rps):
            if om != 0.0:
                _turn_entries(F[j], om, dt)
        return F, self._imm_psd[:, None, None] * white_noise_accel_q(dt)

    def _predict_cov(self, z: Arr, cov: Arr, dt: float) -> tuple[Arr, Arr]:
        """Constant-velocity prediction of state z (6,) and covariance (6, 6) over dt (either
        sign), with white-noise-acceleration Q of PSD `kalman_accel_psd` over |dt|."""
        F = turn_transition(0.0, dt)
        return F @ z, F @ cov @ F.T + self.cfg.kalman_accel_psd * white_noise_accel_q(dt)

    @staticmethod
    def _measurement(y: Arr, v: Arr | None, noise: _Noise) -> tuple[Arr, Arr, Arr]:
        """(H, measurement, R) of a report: position y (centred), velocity v if valid; R the
        stated 95 % radii as σ per axis."""
        sigma = noise.sigma_m
        if v is None:
            return _H_POS, y, np.eye(3) * sigma**2
        R = np.diag([sigma**2] * 3 + [noise.sigma_v_mps**2] * 3)
        return _EYE6, np.concatenate([y, v]), R

    def predict_position(self, ident: str, t_s: float) -> Arr | None:
        """Position of track `ident` predicted from its last report to t_s (no state change)."""
        slot = self._tr.ids.get(ident)
        if slot is None:
            return None
        tr = self._tr
        z = self._propagate(tr.z_meas[slot][None, :], [slot], t_s - tr.t_meas[slot])
        out: Arr = z[0, :3] + tr.origin[slot]
        return out

    # -- tick -------------------------------------------------------------------------------
    def step(self, t_s: float) -> tuple[list[str], NeighborEstimates]:
        """Predict every track to time t_s; retire silent ones; estimates in `ids` order."""
        tr = self._tr
        if math.isfinite(self.t_now) and t_s < self.t_now:
            t_s = self.t_now  # the bank's clock never runs backwards
        for ident, slot in list(tr.ids.items()):
            age = t_s - tr.t_meas[slot]
            if age > self.cfg.retire_after_s or (
                age > _SPLIT_CONFIRM_S and tr.n_reports[slot] <= 1 and tracks.is_split(ident)
            ):
                del tr.ids[ident]
                del tr.last_noise[slot]
                self.assoc.forget(ident)
                tr.active[slot] = False
                tr.free.append(slot)
                self.retired += 1
        ids = list(tr.ids)
        slots = np.fromiter(tr.ids.values(), dtype=np.intp, count=len(ids))
        if slots.size:
            tr.z_now[slots] = self._propagate(tr.z_now[slots], slots, t_s - tr.t_state[slots])
            tr.t_state[slots] = np.maximum(tr.t_state[slots], t_s)
            prev = slots[tr.prev_ok[slots]]
            tr.prev_z_now[prev] = self._propagate(
                tr.prev_z_now[prev], prev, t_s - tr.prev_t_state[prev]
            )
            tr.prev_t_state[prev] = np.maximum(tr.prev_t_state[prev], t_s)
        self.t_now = t_s
        return ids, self._estimates(slots, t_s)

    def _estimates(self, slots: NDArray[np.intp], t_s: float) -> NeighborEstimates:
        tr = self._tr
        n = slots.size
        if n == 0:
            return NeighborEstimates.empty()
        if self.cfg.bound != "default":
            return self._ball(slots, slots, t_s)[0]
        both, b_report = self._ball(
            np.concatenate((slots, slots + tr.cap)), np.concatenate((slots, slots)), t_s
        )
        missing = ~tr.prev_ok[slots]
        if missing.any():  # no ball before the last report: NaN rows (the arrays are fresh)
            _nan_rows(both, n + np.flatnonzero(missing))
        speed = tr.speed_max[slots]
        if not np.isfinite(speed).any():
            return NeighborEstimates.stacked(both, 2)
        reach = self._reach(both, b_report[:n], slots, speed, t_s)
        return NeighborEstimates.stacked(NeighborEstimates.concat(both, reach), 3)

    def _reach(
        self,
        both: NeighborEstimates,
        b_report: Arr,
        slots: NDArray[np.intp],
        speed: Arr,
        t_s: float,
    ) -> NeighborEstimates:
        """The reachable balls of tracks `slots` (the current rows of `both`): where the
        estimate was at the last report, still, with the bound then plus the speed bound V
        times the age. Sound whatever the motion model: the true neighbor was within that
        bound of it at the report (A1 at age 0) and has flown at most V·age since. Its
        growth ḃ = V does not accelerate (b̈ = 0, â = 0: A2 holds), so it is the smaller
        ball after a long silence, and from the first report of a track whose reports carry
        no velocity (there ḃ = k σ_V of the velocity prior, 40 m/s). NaN rows: no bound."""
        tr = self._tr
        n = slots.size
        age = np.maximum(t_s - tr.t_meas[slots], 0.0)
        with np.errstate(invalid="ignore"):
            b = b_report + speed * age
        zeros = np.zeros((n, 3))
        reach = NeighborEstimates(
            tr.p_meas[slots],
            zeros,
            b,
            speed.copy(),
            np.zeros(n),
            zeros.copy(),
            None if both.vertical_m is None else both.vertical_m[:n].copy(),
            None if both.latency_ned_m is None else both.latency_ned_m[:n].copy(),
        )
        none = ~np.isfinite(speed)
        if none.any():
            _nan_rows(reach, np.flatnonzero(none))
        return reach

    def _ball(
        self, rows: NDArray[np.intp], slots: NDArray[np.intp], t_s: float
    ) -> tuple[NeighborEstimates, Arr]:
        """Estimates and bounds at t_s of storage rows `rows` (current track states are rows
        [0, cap), those before the last report [cap, 2 cap)) of tracks `slots`, and each
        row's bound at its report (age 0; the default bound only, else zeros)."""
        tr = self._tr
        col = tr.both[rows]  # one gather of every column the bound reads (a fresh copy)
        z = col[:, _BOTH["z_now"]]
        p = z[:, :3] + col[:, _BOTH["origin"]]
        # Velocity estimate: ṗ̂ of the model (the network corrects the position rows too), and
        # its rate v̂̇ (zero for the constant-velocity filter and the held report).
        if self.cfg.kind == "nn":
            z = np.ascontiguousarray(z)
            W = tr.W[slots]
            dz = self._f(z, W)
            v = dz[:, :3]
            step = 1e-3
            a = (self._f(z + step * dz, W)[:, :3] - v) / step
            # What the network adds to the CV model may be wrong: its rate and acceleration
            # parts widen the bound (docs/design.md §4.3: the learned drift inside the bound).
            learned = np.einsum("kl,kln->kn", self._features(z), W)
            drift_v = np.linalg.norm(learned[:, :3], axis=1)
            drift_a = np.linalg.norm(learned[:, 3:], axis=1)
        else:
            v = z[:, 3:]  # a view of the fresh copy
            a = np.zeros_like(v)
            drift_v = drift_a = np.zeros(rows.size)
        age = np.maximum(t_s - col[:, _BOTH["t_meas"]], 0.0)
        innov = col[:, _BOTH["innov_m"]] / math.sqrt(self.cfg.gamma)
        b_ddot = np.zeros(rows.size)
        b_report = np.zeros(rows.size)
        vert = lat = None
        if self.cfg.bound == "none":
            b = np.zeros(rows.size)
            b_dot = np.zeros_like(b)
        elif self.cfg.bound == "paper":
            b = innov
            b_dot = np.zeros_like(b)
        else:
            sd = col[:, _BOTH["sd"]]
            k = self.cfg.bound_sigmas
            eps_v = np.maximum(self.eps_v, k * sd[:, 1]) + drift_v
            acc = self.a_max + drift_a
            b0 = (
                np.maximum(innov, k * sd[:, 0])
                + col[:, _BOTH["hidden_m"]]
                + col[:, _BOTH["merge_m"]]
            )
            # An altitude offset passes through the filter unchanged (a constant position
            # offset is a solution of the CV model): it adds to the bound, vertically only
            # but for its tilt into the origin's horizontal plane (D/R, in b − b_v).
            vert = col[:, _BOTH["vert_m"]]
            b_report = b0 + vert + col[:, _BOTH["tilt_m"]]
            b = b_report + eps_v * age + 0.5 * acc * age**2
            b_dot = eps_v + acc * age
            b_ddot = acc
            if not vert.any():
                vert = None
            lat = col[:, _BOTH["latency_ned_m"]]
        return NeighborEstimates(p, v, b, b_dot, b_ddot, a, vert, lat), b_report


def _nan_rows(est: NeighborEstimates, rows: NDArray[np.intp]) -> None:
    """Mark `rows` of freshly built estimates as none (NaN: the barrier never picks them)."""
    for a in (est.p_ned_m, est.v_ned_mps, est.a_ned_mps2):
        a[rows] = np.nan
    for b in (est.bound_m, est.bound_rate_mps, est.bound_accel_mps2):
        b[rows] = np.nan
    if est.vertical_m is not None:
        est.vertical_m[rows] = np.nan


def turn_transition(omega_rps: float, dt_s: float) -> Arr:
    """State transition (6, 6) of z = [p_ned_m, v_ned_mps] over dt_s (either sign) for a
    coordinated turn at omega_rps: horizontal velocity rotating north to east for
    omega_rps > 0, vertical at constant velocity; omega_rps = 0 is constant velocity."""
    F = np.eye(6)
    F[:3, 3:] = dt_s * np.eye(3)
    if omega_rps != 0.0:
        _turn_entries(F, omega_rps, dt_s)
    return F


def _turn_entries(F: Arr, omega_rps: float, dt_s: float) -> None:
    """Write a coordinated turn's horizontal entries into a constant-velocity F (6, 6)."""
    s, c = math.sin(omega_rps * dt_s), math.cos(omega_rps * dt_s)
    F[0, 3], F[0, 4] = s / omega_rps, -(1.0 - c) / omega_rps
    F[1, 3], F[1, 4] = (1.0 - c) / omega_rps, s / omega_rps
    F[3, 3], F[3, 4], F[4, 3], F[4, 4] = c, -s, s, c


def white_noise_accel_q(dt_s: float) -> Arr:
    """Process noise (6, 6) of z = [p, v] over |dt_s| for continuous white-noise
    acceleration of unit PSD (m²/s³) per axis; scale by the PSD."""
    # kron([[a³/3, a²/2], [a²/2, a]], I₃) as disjoint 0/1 masks scaled and summed (exact).
    a = abs(dt_s)
    out: Arr = (a**3 / 3) * _Q_PP + (a**2 / 2) * _Q_PV + a * _Q_VV
    return out


def _mixture(mu: Arr, x: Arr, P: Arr) -> tuple[Arr, Arr]:
    """Mean (6,) and covariance (6, 6) of a Gaussian mixture of weights mu (M,), means x
    (M, 6) and covariances P (M, 6, 6): the spread of the means is part of the covariance."""
    mean: Arr = mu @ x
    d = x - mean
    cov: Arr = np.einsum("j,jab->ab", mu, P) + np.einsum("j,ja,jb->ab", mu, d, d)
    return mean, cov


def _block_sd(cov: Arr, bias_var: float) -> Arr:
    """√λ_max of the position and velocity blocks of a (6, 6) covariance, (2,): the worst
    direction's standard deviation, not a 3-D RMS. `bias_var` (m²) is added to the position
    block's: the part of the report error no filtering averages out (`bias_share`). The
    filter takes every report's error as white, so its P already holds the white part (and
    more); the sum is conservative at every report count."""
    pos = float(np.linalg.eigvalsh(cov[:3, :3])[-1]) + bias_var
    vel = float(np.linalg.eigvalsh(cov[3:, 3:])[-1])
    out: Arr = np.sqrt(np.maximum(np.array([pos, vel]), 0.0))
    return out
