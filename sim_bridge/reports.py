"""Simulated neighbor reports: rate, latency, noise, dropout and ADS-B quantisation.

Pure and seeded. `ReportGenerator.poll(t, p, v)` is called with the intruder's true state
at every simulation step at or after `next_event_s` (calls before it change nothing); it
returns the reports that *arrive* at t (measured earlier, at their own `t_s`, when
latency > 0).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.config import TrafficConfig
from companion.core.barrier import NeighborEstimates
from companion.core.observer import EstimatorBank
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from sim_bridge.scenario import ReportModel, Scenario

Arr = NDArray[np.float64]

# ADS-B carries lat/lon in 1e-7 deg (≈ 1.1 cm), altitude in mm, velocity in cm/s.
QUANT_POS_M = np.array([0.0111, 0.0111, 0.001])
QUANT_VEL_MPS = 0.01
ACCURACY_FLOOR_M = 0.05
_PRESSURE_BOUND_M = TrafficConfig().pressure_altitude_extra_m


class ReportGenerator:
    """Reports of one intruder as its source would send them."""

    def __init__(self, ident: str, model: ReportModel, seed_offset: int = 0) -> None:
        self.ident = ident
        self.model = model
        self._rng = np.random.default_rng(model.seed + 7919 * seed_offset)
        self._period = 1.0 / model.rate_hz
        self._next_t = float(self._rng.uniform(0.0, self._period))
        self._in_flight: deque[tuple[float, NeighborReport]] = deque()
        # The estimator's semantic: 95 % horizontal radii of the whole error drawn here
        # (white noise and the slowly varying bias: what a source must state).
        sigma_m = float(np.hypot(model.pos_noise_m, model.bias_m))
        self.accuracy_m = max(SIGMAS_PER_ACCURACY * sigma_m, ACCURACY_FLOOR_M)
        # The bias has its own stream, so that the white noise of a seed is unchanged.
        self._bias_rng = np.random.default_rng([model.seed, 7919 * seed_offset, 1])
        self._bias = self._bias_rng.normal(0.0, model.bias_m, 3) if model.bias_m else np.zeros(3)
        self._bias_phi = float(np.exp(-self._period / model.bias_tau_s))
        self._offset = np.array([0.0, 0.0, -model.altitude_offset_m])  # NED: up is −z
        self.velocity_accuracy_mps = max(SIGMAS_PER_ACCURACY * model.vel_noise_mps, 0.01)
        self.sent = 0
        self.dropped = 0

    def poll(self, t_s: float, p_true_ned_m: Arr, v_true_ned_mps: Arr) -> list[NeighborReport]:
        m = self.model
        while self._next_t <= t_s + 1e-12:
            t_meas = t_s  # measured at this step, from the truth we were given
            self._next_t += self._period
            if m.bias_m:  # first-order Gauss-Markov, stationary σ = bias_m
                drive = m.bias_m * np.sqrt(1.0 - self._bias_phi**2)
                self._bias = self._bias_phi * self._bias + self._bias_rng.normal(0.0, drive, 3)
            if self._rng.uniform() < m.dropout:
                self.dropped += 1
                continue
            p = (
                p_true_ned_m + self._rng.normal(0.0, m.pos_noise_m, 3)
                if m.pos_noise_m
                else p_true_ned_m
            ) + (self._bias + self._offset)
            p = np.round(p / QUANT_POS_M) * QUANT_POS_M
            v = None
            if m.velocity_valid:
                v = v_true_ned_mps + (
                    self._rng.normal(0.0, m.vel_noise_mps, 3) if m.vel_noise_mps else 0.0
                )
                v = np.round(v / QUANT_VEL_MPS) * QUANT_VEL_MPS
            # A pressure altitude states the default `traffic.pressure_altitude_extra_m` as its
            # offset bound, as the decoder does for ADS-B (never the drawn offset).
            rep = NeighborReport(
                self.ident,
                t_meas,
                p,
                v,
                self.accuracy_m,
                "sim",
                self.velocity_accuracy_mps,
                altitude_error_m=_PRESSURE_BOUND_M if m.altitude_type == "pressure" else 0.0,
            )
            self._in_flight.append((t_meas + m.latency_s, rep))
            self.sent += 1
        out = []
        while self._in_flight and self._in_flight[0][0] <= t_s + 1e-12:
            out.append(self._in_flight.popleft()[1])
        return out

    @property
    def next_event_s(self) -> float:
        """When `poll` next has something to do (draw a report or deliver one): a poll
        at t_s with t_s + 1e-12 below this changes nothing and returns nothing."""
        return min(self._next_t, self._in_flight[0][0]) if self._in_flight else self._next_t


class ObservedNeighbors:
    """`NeighborSource` for the offline loop: simulated reports → estimator bank.

    Returns estimates in scenario intruder order; rows of neighbors without a track are NaN
    (the offline loop hands only tracked neighbors to the filter).
    """

    def __init__(self, scenario: Scenario, bank: EstimatorBank) -> None:
        self.bank = bank
        self.ids = [s.id for s in scenario.intruders]
        self.generators = [
            ReportGenerator(s.id, s.report, i) for i, s in enumerate(scenario.intruders)
        ]

    def observe(self, t_s: float, p_true_ned_m: Arr, v_true_ned_mps: Arr) -> NeighborEstimates:
        for i, gen in enumerate(self.generators):
            for rep in gen.poll(t_s, p_true_ned_m[i], v_true_ned_mps[i]):
                self.bank.ingest(rep, t_s)
        ids, est = self.bank.step(t_s)
        index = {k: j for j, k in enumerate(ids)}
        return est.select(np.array([index.get(ident, -1) for ident in self.ids], dtype=np.intp))
