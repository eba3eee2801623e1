"""Neighbor state estimation from sparse, late, noisy position reports (docs/design.md §4.2-4.3).

One track per neighbor id, in a slot of the track store. What a track's state does between
and at reports is its estimator's (`companion.core.estimators`: the NN adaptive observer, the
constant-velocity Kalman filter, the IMM, the raw baseline, one object per kind behind one
protocol); what the bound around it is, the bound model's (`companion.core.bound`). The
bank here owns the tracks' lives: checking reports, gating, splitting, merging identities,
retiring, and stepping every track to the tick.

The bank keeps each track as it was before its last report too
(`NeighborEstimates.previous`), so the barrier can use the better of the two balls. Every
report of a model-based estimator is first tested against the track's constant-velocity
prediction (what the previous ball holds between reports): a whitened innovation beyond
χ²(3, 0.999) drops that previous ball, and a windowed bias of them lets the NN learn.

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
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from companion.config import EstimatorConfig
from companion.core import tracks
from companion.core.association import CHI2_3, CHI2_6, Associations
from companion.core.barrier import NeighborEstimates
from companion.core.bound import (
    COLUMNS,
    COLUMNS_N,
    BoundModel,
    Noise,
    NoiseEntry,
    ball,
    block_sd,
    hidden_m,
    nan_rows,
    reach_rows,
)
from companion.core.estimators import (
    Imm,
    NnObserver,
    Prior,
    make_estimator,
    measurement,
    predict_cov,
)
from companion.core.report import NeighborReport

Arr = NDArray[np.float64]

_GATE_FORGET = 0.1  # EWMA weight of the innovation-bias test (≈ 19 reports)
_GATE_CHI2 = CHI2_3  # a bias this significant switches learning on
_SPLITS = 2  # extra tracks one address may carry (duplicated ICAO)
_SPLIT_CONFIRM_S = 3.0  # a split track without a second report by then was a glitch
_ASSOC_CANDIDATES = 16  # more tracks than this within a report's pre-gate: ambiguous
_ACCURACY_MAX_M = 1e5  # a stated accuracy (m, m/s) above this is refused as invalid


@dataclass(frozen=True)
class IngestResult:
    accepted: bool
    reason: str = ""


class _Tracks:
    """Slot storage of what every kind of track has; arrays indexed by slot (each
    estimator keeps what only its kind needs)."""

    def __init__(self, cap: int) -> None:
        self.ids: dict[str, int] = {}
        self.free = list(range(cap - 1, -1, -1))
        # What the bound reads is stored for the current track (rows [0, cap)) and, right
        # after it, for the track as it was before its last report (rows [cap, 2 cap)), in
        # one array whose columns are named below, so that one tick gathers both
        # uncertainty balls with one index; `x` and `prev_x` are views.
        self.both = both = np.zeros((2 * cap, COLUMNS_N))
        cols = {name: both[:, c] for name, c in COLUMNS.items()}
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
        self.active = np.zeros(cap, dtype=bool)
        self.source: dict[int, str] = {}
        self.kind: dict[int, str] = {}  # the identity kind of the track's name (tracks.parse)
        # identity → its last report's terms of the bound
        self.last_noise: dict[int, dict[str, NoiseEntry]] = {}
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
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.retired = 0
        self.too_fast = 0  # tracks whose reports outran their stated speed bound
        self.t_now = -math.inf
        self._tr = _Tracks(cfg.max_tracks)
        self.est = make_estimator(cfg)
        self._bound = BoundModel(
            cfg.bound, cfg.bound_sigmas, cfg.gamma, velocity_error_mps, neighbor_accel_max_mps2
        )
        self.assoc = Associations(
            cfg.association_min_reports, cfg.association_min_span_s, cfg.association_resolution_m
        )

    # -- queries ----------------------------------------------------------------------------
    def n_tracks(self) -> int:
        return len(self._tr.ids)

    def weight_norms(self) -> dict[str, float]:
        """‖Ŵ‖_F of every track's network (zeros but for the NN observer)."""
        est = self.est
        if not isinstance(est, NnObserver):
            return dict.fromkeys(self._tr.ids, 0.0)
        return {k: est.weight_norm(s) for k, s in self._tr.ids.items()}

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
        noise = Noise(acc, v_acc, dt_unc, alt_err, speed_max)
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
        self, slot: int, t_s: float, p: Arr, v: Arr | None, noise: Noise
    ) -> tuple[Arr, float] | None:
        """(whitened position innovation (3,), √λ_max of its covariance in m) of a report
        against track `slot`'s constant-velocity prediction; None outside χ²(3 or 6, 0.999)."""
        tr = self._tr
        dt = t_s - tr.t_meas[slot]
        z_pred, P = predict_cov(tr.z_meas[slot], tr.cov[slot], dt, self.cfg.kalman_accel_psd)
        Hm, meas, R = measurement(p - tr.origin[slot], v, noise)
        mine = self._hidden(slot, noise, z_pred[3:], float(tr.sd[slot, 1]))[0]
        hidden = mine**2 + float(tr.hidden_m[slot]) ** 2  # m²: both reports' hidden latency
        S = Hm @ P @ Hm.T + R
        S[:3, :3] += hidden * np.eye(3)
        innov = meas - Hm @ z_pred
        if float(innov @ np.linalg.solve(S, innov)) > (CHI2_3 if v is None else CHI2_6):
            return None
        nu: Arr = np.linalg.solve(np.linalg.cholesky(S[:3, :3]), innov[:3])
        return nu, math.sqrt(float(np.linalg.eigvalsh(S[:3, :3])[-1]))

    def _try_merge(self, rep: NeighborReport, p: Arr, v: Arr | None, noise: Noise) -> None:
        """Test a report of identity `rep.id` (its own track) against the tracks of other
        sources; merge the identity into the one it is confirmed to be."""
        if not self.cfg.associate or not self.est.model_based:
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
        self, rep: NeighborReport, target: str, p: Arr, v: Arr | None, noise: Noise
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
        self, name: str, rep: NeighborReport, p: Arr, v: Arr | None, noise: Noise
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
        tr.nu_mean[slot] = 0.0
        tr.prev_ok[slot] = False
        tr.too_fast[slot] = False
        # Unknown velocity: one speed scale per axis; else the report's own velocity noise.
        v_sd = self.cfg.speed_scale_mps if v is None else noise.sigma_v_mps
        tr.cov[slot] = np.diag([noise.sigma_m**2] * 3 + [v_sd**2] * 3)
        tr.sd[slot] = block_sd(tr.cov[slot], 0.0)
        self.est.start(slot, z, tr.cov[slot])
        hidden = self._hidden(slot, noise, z[3:], float(tr.sd[slot, 1]))
        tr.last_noise[slot] = {name: NoiseEntry.of(hidden, noise, p)}
        self._merged_noise(slot)
        now = max(self.t_now, rep.t_s)
        tr.z_now[slot] = self.est.propagate(z[None, :], [slot], now - rep.t_s)[0]
        tr.t_state[slot] = now
        tr.p_meas[slot] = p
        self.accepted += 1
        return IngestResult(True)

    def _correct(
        self, slot: int, ident: str, t_m: float, p: Arr, v: Arr | None, noise: Noise, dt: float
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
        z_pred = self.est.propagate(z0[None, :], [slot], dt)[0]
        innov_p = y - z_pred[:3]
        _, cov_pred = predict_cov(z_pred, tr.cov[slot], dt, self.cfg.kalman_accel_psd)
        meas = measurement(y, v, noise)
        if self.est.model_based:
            self._innovation_test(slot, cov_pred[:3, :3] + meas.R[:3, :3], innov_p)
        prior = Prior(
            z0,
            z_pred,
            tr.cov[slot],
            cov_pred,
            tr.innov_post[slot],
            float(tr.innov_sd[slot]),
            self.learning_on(slot),
        )
        z_new, tr.cov[slot] = self.est.update(slot, prior, y, v, meas, dt)
        tr.sd[slot] = block_sd(tr.cov[slot], 0.0)  # `_merged_noise` adds the bias term
        tr.innov_m[slot] = float(np.linalg.norm(innov_p))
        tr.innov_post[slot] = y - z_new[:3]
        # Re-centre on the report: the network sees positions relative to the newest report.
        tr.origin[slot] = p
        z_new[:3] -= y
        tr.z_meas[slot] = z_new
        tr.t_meas[slot] = t_m
        tr.accuracy[slot] = noise.accuracy_m
        hidden = self._hidden(slot, noise, z_new[3:], float(tr.sd[slot, 1]))
        tr.last_noise[slot][ident] = NoiseEntry.of(hidden, noise, p)
        self._merged_noise(slot)
        tr.has_vel[slot] = v is not None
        tr.n_reports[slot] += 1
        now = max(self.t_now, t_m)
        tr.z_now[slot] = self.est.propagate(z_new[None, :], [slot], now - t_m)[0]
        tr.t_state[slot] = now
        tr.p_meas[slot] = p + z_new[:3]

    def _check_speed(self, slot: int, t_m: float, p: Arr, noise: Noise) -> None:
        """A report farther from the track's reachable ball than its own error (k σ, its
        time's uncertainty at that speed, its altitude's offset bound) shows that the speed
        bound its source states is wrong for this aircraft: the track loses its reachable
        ball for good (counted in `too_fast`)."""
        tr = self._tr
        speed = float(tr.speed_max[slot])
        if tr.too_fast[slot] or not math.isfinite(speed):
            return
        one = np.array([slot], dtype=np.intp)
        b_report = float(self._ball(one, t_m)[1][0])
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
        tr.sd[slot] = block_sd(tr.cov[slot], bias_var)

    def _has_splits(self, ident: str) -> bool:
        """Whether identity `ident` carries more than one aircraft (split tracks alive)."""
        return any(tracks.split(ident, k) in self._tr.ids for k in range(2, _SPLITS + 2))

    def _hidden(self, slot: int, noise: Noise, v_ned_mps: Arr, vel_sd: float) -> tuple[float, Arr]:
        """`hidden_m` of a report to track `slot`: with its speed bound only on a track of
        one identity not shown faster than it (a merged track's bound is checked only
        against the largest of its identities' bounds, and not at all if one has none)."""
        if self._tr.too_fast[slot] or self._tr.merge_m[slot] > 0.0:
            noise = replace(noise, speed_max_mps=math.inf)
        return hidden_m(noise, v_ned_mps, vel_sd, self.cfg.bound_sigmas)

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
        model probabilities (quiet CV, CV, turn +ω, turn −ω, horizontal constant acceleration)
        (5,) after its last report (kind "imm")."""
        tr = self._tr
        slot = tr.ids[ident]
        if not isinstance(self.est, Imm):
            raise TypeError(f"estimator kind {self.cfg.kind!r} has no models")
        z: Arr = tr.z_meas[slot] + np.concatenate([tr.origin[slot], np.zeros(3)])
        return z, self.covariance(ident), self.est.mu[slot].copy()

    def learning(self, ident: str) -> bool:
        """Whether track `ident`'s innovation test currently lets the network learn."""
        return self.learning_on(self._tr.ids[ident])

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

    def predict_position(self, ident: str, t_s: float) -> Arr | None:
        """Position of track `ident` predicted from its last report to t_s (no state change)."""
        slot = self._tr.ids.get(ident)
        if slot is None:
            return None
        tr = self._tr
        z = self.est.propagate(tr.z_meas[slot][None, :], [slot], t_s - tr.t_meas[slot])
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
            tr.z_now[slots] = self.est.propagate(tr.z_now[slots], slots, t_s - tr.t_state[slots])
            tr.t_state[slots] = np.maximum(tr.t_state[slots], t_s)
            prev = slots[tr.prev_ok[slots]]
            tr.prev_z_now[prev] = self.est.propagate(
                tr.prev_z_now[prev], prev + tr.cap, t_s - tr.prev_t_state[prev]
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
            return self._ball(slots, t_s)[0]
        speed = tr.speed_max[slots]
        reach = bool(np.isfinite(speed).any())  # rows [2n, 3n): the reachable balls
        rows = (slots, slots + tr.cap, slots) if reach else (slots, slots + tr.cap)
        whole, b_report = self._ball(np.concatenate(rows), t_s)
        missing = ~tr.prev_ok[slots]
        if missing.any():  # no ball before the last report: NaN rows (the arrays are fresh)
            nan_rows(whole, n + np.flatnonzero(missing))
        if not reach:
            return NeighborEstimates.stacked(whole, 2)
        age = np.maximum(t_s - tr.t_meas[slots], 0.0)
        reach_rows(whole, slice(2 * n, 3 * n), b_report[:n], tr.p_meas[slots], age, speed)
        return NeighborEstimates.stacked(whole, 3)

    def _ball(self, rows: NDArray[np.intp], t_s: float) -> tuple[NeighborEstimates, Arr]:
        """Estimates and bounds at t_s of storage rows `rows` (current track states are rows
        [0, cap), those before the last report [cap, 2 cap)), and each row's bound at its
        report (`companion.core.bound.ball`)."""
        col = self._tr.both[rows]  # one gather of every column the bound reads (a fresh copy)
        rates = self.est.rates(col[:, COLUMNS["z_now"]], rows)
        return ball(col, rates, self._bound, t_s)
