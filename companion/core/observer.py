"""Neighbor state estimation from sparse, late, noisy position reports (DESIGN 3.1, 3.2).

One track per neighbor id. Two estimators share one interface (`EstimatorBank`):

* `nn` — the paper's NN adaptive observer (12), (18) with the corrections DESIGN 3.1 asks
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
* `raw` — a baseline, not for flight: the last report's position and velocity, held
  until the next report (no observer). With `bound = "none"` (b ≡ 0) it is the raw-report
  CBF the paper improves on; `companion campaign` compares against it.

Error bound b_i on the *position* error of the estimate (default, DESIGN 3.2):

    b = max(σ, ‖ỹ‖/√γ, k σ_P) + max(ε_v, k σ_V) a + ½ a_max a²,   ḃ = max(ε_v, k σ_V) + a_max a,
    b̈ = a_max

σ the report's accuracy, ỹ the last innovation, a the age of the newest used report, σ_P and
σ_V the filter's own position and velocity standard deviations (√trace of its covariance
blocks after the last report) and k = bound_sigmas. The covariance terms are our addition
to DESIGN 3.2: without them the bound missed 1.4 % of ticks on 1 Hz, 3 m, 0.5 s-late reports
of a manoeuvring intruder, where the velocity error exceeds a fixed ε_v.
This is where the neighbor's velocity error ε_v and acceleration a_max are counted, once:
the barrier rows add nothing for them (companion.core.barrier). `bound = "paper"` keeps
(21): b = ‖ỹ‖/√γ, ḃ = b̈ = 0. `bound = "none"`: b = ḃ = b̈ = 0 (baseline).

Reports with non-finite fields, time going backwards (or repeated), a future time stamp or
older than `max_report_age_s` at arrival are rejected with a counted reason. A position no
aircraft on the track could have flown to starts a second (then third) track under the
same address, `id~2`, `id~3`: two aircraft
sharing an ICAO address are both tracked (found by `companion campaign`'s duplicate-ICAO
fault: with one track, one of them was invisible and separation was lost); a split track
without a second report within 3 s is dropped as a glitch. Tracks silent for
`retire_after_s` are retired.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import EstimatorConfig
from companion.core.barrier import NeighborEstimates

Arr = NDArray[np.float64]

_SPLITS = 2  # extra tracks one address may carry (duplicated ICAO)
_SPLIT_CONFIRM_S = 3.0  # a split track without a second report by then was a glitch


@dataclass(frozen=True)
class NeighborReport:
    """One position report of a neighbor, in local NED, time-stamped at measurement.

    `t_s` is the measurement time on the companion's clock (receive time minus the latency
    the source states, e.g. ADS-B `tslc`). `v_ned_mps` is None when the source does not flag
    velocity valid. `accuracy_m` bounds the position error (NACp's EPU for ADS-B).
    """

    id: str
    t_s: float
    p_ned_m: Arr
    v_ned_mps: Arr | None = None
    accuracy_m: float | None = None
    source: str = "adsb"


@dataclass(frozen=True)
class IngestResult:
    accepted: bool
    reason: str = ""


class _Tracks:
    """Slot storage shared by both estimators; arrays indexed by slot."""

    def __init__(self, cap: int, hidden: int) -> None:
        self.ids: dict[str, int] = {}
        self.free = list(range(cap - 1, -1, -1))
        self.origin = np.zeros((cap, 3))
        self.z_meas = np.zeros((cap, 6))  # state at the last used report (centred)
        self.z_now = np.zeros((cap, 6))  # state predicted to t_state (centred)
        self.t_state = np.zeros(cap)
        self.t_meas = np.zeros(cap)
        self.t_rx = np.zeros(cap)
        self.innov = np.zeros((cap, 3))  # last position innovation
        self.innov_post = np.zeros((cap, 3))  # output error right after the last correction
        self.accuracy = np.zeros(cap)
        self.has_vel = np.zeros(cap, dtype=bool)
        self.n_reports = np.zeros(cap, dtype=np.int64)
        self.cov = np.zeros((cap, 6, 6))
        self.W = np.zeros((cap, hidden, 6))
        self.active = np.zeros(cap, dtype=bool)
        self.source: dict[int, str] = {}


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
        self.t_now = -math.inf
        self._tr = _Tracks(cfg.max_tracks, cfg.hidden)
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

    # -- queries ----------------------------------------------------------------------------
    @property
    def track_ids(self) -> list[str]:
        return list(self._tr.ids)

    def n_tracks(self) -> int:
        return len(self._tr.ids)

    def weight_norms(self) -> dict[str, float]:
        return {k: float(np.linalg.norm(self._tr.W[s])) for k, s in self._tr.ids.items()}

    def source_of(self, ident: str) -> str:
        return self._tr.source[self._tr.ids[ident]]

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

    def _propagate(self, z: Arr, W: Arr, dt: float | Arr) -> Arr:
        """Prediction of states z (k, 6) over dt (scalar or (k,)); dt ≤ 0 is no change.

        Kalman: exact constant velocity. NN: RK2 on ż = A z + Ŵᵀφ(z), substeps ≤ 0.1 s.
        """
        dt_k = np.maximum(np.broadcast_to(np.asarray(dt, dtype=float), (z.shape[0],)), 0.0)
        if not np.any(dt_k > 0.0):
            return z
        if self.cfg.kind == "raw":
            return z  # baseline: the last report, held
        if self.cfg.kind == "kalman":
            out = z.copy()
            out[:, :3] += dt_k[:, None] * z[:, 3:]
            return out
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
        if not (math.isfinite(rep.t_s) and np.all(np.isfinite(p))):
            return self._reject("non-finite position or time")
        if v is not None and not np.all(np.isfinite(v)):
            return self._reject("non-finite velocity")
        acc = self.cfg.default_accuracy_m if rep.accuracy_m is None else float(rep.accuracy_m)
        if not (math.isfinite(acc) and acc > 0.0):
            return self._reject("invalid accuracy")
        if not rep.t_s <= t_rx_s + self.cfg.future_tolerance_s:
            return self._reject("future time stamp")
        if max(t_rx_s, self.t_now) - rep.t_s > self.cfg.max_report_age_s:
            return self._reject("stale report")  # old at arrival, or behind the bank's clock
        tr = self._tr
        if rep.id not in tr.ids:
            return self._new_track(rep.id, rep, p, v, acc)
        # One address may carry several aircraft (duplicated ICAO): each has its own track
        # (id, id~2, id~3); a report goes to the one it fits, or starts the next.
        names = [rep.id, *(f"{rep.id}~{k}" for k in range(2, _SPLITS + 2))]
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
            return self._new_track(free, rep, p, v, acc)
        slot = best[1]
        self._correct(slot, rep.t_s, p, v, acc, rep.t_s - tr.t_meas[slot])
        tr.source[slot] = rep.source
        self.accepted += 1
        return IngestResult(True)

    def _new_track(
        self, name: str, rep: NeighborReport, p: Arr, v: Arr | None, acc: float
    ) -> IngestResult:
        tr = self._tr
        if not tr.free:
            return self._reject("too many tracks")
        slot = tr.free.pop()
        tr.ids[name] = slot
        tr.source[slot] = rep.source
        tr.active[slot] = True
        tr.origin[slot] = p
        z = np.zeros(6)
        if v is not None:
            z[3:] = v
        tr.z_meas[slot] = z
        tr.t_meas[slot] = rep.t_s
        tr.innov[slot] = 0.0
        tr.innov_post[slot] = 0.0
        tr.accuracy[slot] = acc
        tr.has_vel[slot] = v is not None
        tr.n_reports[slot] = 1
        tr.W[slot] = 0.0
        v_var = (self.cfg.speed_scale_mps if v is None else max(acc, 1.0)) ** 2
        tr.cov[slot] = np.diag([acc**2] * 3 + [v_var] * 3)
        now = max(self.t_now, rep.t_s)
        tr.z_now[slot] = self._propagate(z[None, :], tr.W[slot][None], now - rep.t_s)[0]
        tr.t_state[slot] = now
        self.accepted += 1
        return IngestResult(True)

    def _correct(self, slot: int, t_m: float, p: Arr, v: Arr | None, acc: float, dt: float) -> None:
        tr = self._tr
        W = tr.W[slot]
        z0 = tr.z_meas[slot]
        z_pred = self._propagate(z0[None, :], W[None], dt)[0]
        y = p - tr.origin[slot]
        innov_p = y - z_pred[:3]
        if self.cfg.kind == "raw":
            z_new = np.concatenate([y, np.zeros(3) if v is None else v])
        else:
            z_new = self._kalman_update(slot, z_pred, y, v, acc, dt)
        if self.cfg.kind == "nn":
            self._learn(slot, z0, z_pred, innov_p, v, dt)
        tr.innov[slot] = innov_p
        tr.innov_post[slot] = y - z_new[:3]
        # Re-centre on the report: the network sees positions relative to the newest report.
        tr.origin[slot] = p
        z_new[:3] -= y
        tr.z_meas[slot] = z_new
        tr.t_meas[slot] = t_m
        tr.accuracy[slot] = acc
        tr.has_vel[slot] = v is not None
        tr.n_reports[slot] += 1
        now = max(self.t_now, t_m)
        tr.z_now[slot] = self._propagate(z_new[None, :], tr.W[slot][None], now - t_m)[0]
        tr.t_state[slot] = now

    def _learn(
        self, slot: int, z0: Arr, z_pred: Arr, innov_p: Arr, v: Arr | None, dt: float
    ) -> None:
        """Sampled (18): Ŵ += min(αΔ/(1+‖φ‖²), 1) d φ eᵀC − ασΔŴ, ‖Ŵ‖_F ≤ W_M.

        d = max(0, 1 − dead_zone·accuracy/‖ỹ‖) switches learning off inside the noise.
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
        noise = tr.accuracy[slot] * cfg.dead_zone
        mag = float(np.linalg.norm(innov_p))
        shrink = max(0.0, 1.0 - noise / mag) if mag > 0.0 else 0.0
        phi = self._features(z0)
        step = min(cfg.learning_rate * dt / (1.0 + float(phi @ phi)), 1.0)
        W = tr.W[slot]
        W = W + step * shrink * np.outer(phi, e @ C) - cfg.learning_rate * dt * cfg.sigma_mod * W
        norm = float(np.linalg.norm(W))
        if norm > cfg.weight_max:
            W *= cfg.weight_max / norm
        tr.W[slot] = W

    def _kalman_update(
        self, slot: int, z_pred: Arr, y: Arr, v: Arr | None, acc: float, dt: float
    ) -> Arr:
        tr = self._tr
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        q = self.cfg.kalman_accel_psd
        Q1 = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q
        Q = np.kron(Q1, np.eye(3))
        P = F @ tr.cov[slot] @ F.T + Q
        sigma = acc / 2.0  # accuracy is a ~95 % bound
        if v is None:
            Hm = np.hstack([np.eye(3), np.zeros((3, 3))])
            meas = y
            R = np.eye(3) * sigma**2
        else:
            Hm = np.eye(6)
            meas = np.concatenate([y, v])
            R = np.diag([sigma**2] * 3 + [max(sigma / 2.0, 0.05) ** 2] * 3)
        S = Hm @ P @ Hm.T + R
        K = np.linalg.solve(S, Hm @ P).T
        z_new: Arr = z_pred + K @ (meas - Hm @ z_pred)
        tr.cov[slot] = (np.eye(6) - K @ Hm) @ P
        return z_new

    def predict_position(self, ident: str, t_s: float) -> Arr | None:
        """Position of track `ident` predicted from its last report to t_s (no state change)."""
        slot = self._tr.ids.get(ident)
        if slot is None:
            return None
        tr = self._tr
        z = self._propagate(tr.z_meas[slot][None, :], tr.W[slot][None], t_s - tr.t_meas[slot])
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
                "~" in ident and tr.n_reports[slot] <= 1 and age > _SPLIT_CONFIRM_S
            ):
                del tr.ids[ident]
                tr.active[slot] = False
                tr.free.append(slot)
                self.retired += 1
        ids = list(tr.ids)
        slots = np.fromiter(tr.ids.values(), dtype=np.intp, count=len(ids))
        if slots.size:
            tr.z_now[slots] = self._propagate(tr.z_now[slots], tr.W[slots], t_s - tr.t_state[slots])
            tr.t_state[slots] = np.maximum(tr.t_state[slots], t_s)
        self.t_now = t_s
        return ids, self._estimates(slots, t_s)

    def _estimates(self, slots: NDArray[np.intp], t_s: float) -> NeighborEstimates:
        tr = self._tr
        if slots.size == 0:
            return NeighborEstimates.empty()
        z = tr.z_now[slots]
        p = z[:, :3] + tr.origin[slots]
        # Velocity estimate: ṗ̂ of the model (the network corrects the position rows too), and
        # its rate v̂̇ (zero for the constant-velocity filter and the held report).
        if self.cfg.kind == "nn":
            W = tr.W[slots]
            dz = self._f(z, W)
            v = dz[:, :3]
            step = 1e-3
            a = (self._f(z + step * dz, W)[:, :3] - v) / step
        else:
            v = z[:, 3:].copy()
            a = np.zeros_like(v)
        age = np.maximum(t_s - tr.t_meas[slots], 0.0)
        innov = np.linalg.norm(tr.innov[slots], axis=1) / math.sqrt(self.cfg.gamma)
        b_ddot = np.zeros(slots.size)
        if self.cfg.bound == "none":
            b = np.zeros(slots.size)
            b_dot = np.zeros_like(b)
        elif self.cfg.bound == "paper":
            b = innov
            b_dot = np.zeros_like(b)
        else:
            cov = tr.cov[slots]
            pos_sd = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
            vel_sd = np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2))
            k = self.cfg.bound_sigmas
            eps_v = np.maximum(self.eps_v, k * vel_sd)
            b0 = np.maximum(np.maximum(tr.accuracy[slots], innov), k * pos_sd)
            b = b0 + eps_v * age + 0.5 * self.a_max * age**2
            b_dot = eps_v + self.a_max * age
            b_ddot = np.full(slots.size, self.a_max)
        return NeighborEstimates(p, v, b, b_dot, b_ddot, a)
