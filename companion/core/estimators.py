"""How one track's state moves and is corrected: one estimator per kind (docs/design.md §4.2).

The track store, association and the bound (`companion.core.observer`,
`companion.core.bound`) are the same for every kind; what differs is behind `Estimator`, the
predictor and updater of the tracking literature's split (Stone Soup's parts):

* `propagate` predicts states between reports,
* `update` corrects one track with one report (the bank has already tested the report
  against the constant-velocity prediction: `Prior`),
* `rates` gives the velocity, acceleration and learned drift the bound reads,
* `start` sets up a new track's own storage (each kind allocates only what it needs).

Kinds: `KalmanFilter` (constant velocity), `Imm` (quiet constant velocity, constant velocity,
coordinated turns at ±ω, horizontal constant acceleration; constant velocity between
reports), `NnObserver` (the paper's observer (12), (18) on the Kalman gain) and
`HeldReport` (the raw baseline: the last report, held; no model, so nothing to test a report
against or to fuse identities on). The state is track-centred: z = [p − p₀, v] (6,), p₀ the
newest report's position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.config import EstimatorConfig
from companion.core.bound import Noise, Rates

Arr = NDArray[np.float64]
# Rows of the track store: slot k's track now is row k, as it was before its last report
# row k + max_tracks (what an estimator keeps per track it keeps for both where it changes
# at a report).
Rows = NDArray[np.intp] | list[int]

# The IMM's models: quiet constant velocity, constant velocity, coordinated turns at +ω and
# −ω, and a horizontal constant acceleration (its vertical at the quiet model's PSD).
_IMM_MODELS = 5
_IMM_MU0 = np.array([0.35, 0.35, 0.1, 0.1, 0.1])  # a new track: most aircraft fly straight
# The models' common state: [p, v] and the horizontal acceleration a_h (north, east), the
# last model's; the others have none (a_h ≡ 0: their F zeroes it, their Q adds none).
_IMM_DIM = 8
# A new track's a_h σ per axis in that model: a manoeuvre of the envelope's order.
_CA_ACCEL0_SD_MPS2 = 1.0
_EYE6 = np.eye(6)
_EYE8 = np.eye(_IMM_DIM)
_H_POS = np.hstack([np.eye(3), np.zeros((3, 3))])  # a position-only report's H
# The same H on the IMM's state (position only, or with velocity), keyed by H's rows.
_H_IMM = {k: np.eye(k, _IMM_DIM) for k in (3, 6)}
# white_noise_accel_q's blocks as disjoint 0/1 masks: position, cross and velocity terms.
_Q_PP, _Q_PV, _Q_VV = (
    np.kron(np.array(m, dtype=float), np.eye(3))
    for m in ([[1, 0], [0, 0]], [[0, 1], [1, 0]], [[0, 0], [0, 1]])
)
# The constant-acceleration model's horizontal axes in that state: (p, v, a_h) per axis.
_CA_AXES = (np.ix_((0, 3, 6), (0, 3, 6)), np.ix_((1, 4, 7), (1, 4, 7)))
_VERT = np.ix_((2, 5), (2, 5))  # the vertical (p, v) of the state
for _a in (_EYE6, _EYE8, _H_POS, *_H_IMM.values(), _Q_PP, _Q_PV, _Q_VV, _IMM_MU0):
    _a.flags.writeable = False
del _a


class Measurement(NamedTuple):
    """A report as a linear measurement of the centred state: z = H x + noise of R."""

    H: Arr  # (3, 6) position only, or (6, 6) with velocity
    z: Arr  # (3,) or (6,)
    R: Arr  # the stated 95 % radii as σ per axis


def measurement(y: Arr, v: Arr | None, noise: Noise) -> Measurement:
    """The measurement of a report: position y (centred), velocity v if valid."""
    sigma = noise.sigma_m
    if v is None:
        return Measurement(_H_POS, y, np.eye(3) * sigma**2)
    R = np.diag([sigma**2] * 3 + [noise.sigma_v_mps**2] * 3)
    return Measurement(_EYE6, np.concatenate([y, v]), R)


@dataclass(frozen=True)
class Prior:
    """A track just before a report, as an estimator's update reads it."""

    z: Arr  # state at the last used report (6,), centred on it
    z_pred: Arr  # its constant-velocity prediction to this report (6,)
    cov: Arr  # covariance after the last report (6, 6)
    cov_pred: Arr  # the prediction's covariance (PSD `kalman_accel_psd`)
    innov_post_m: Arr  # output error right after the last correction (3,)
    innov_sd_m: float  # √λ_max of this report's position innovation covariance
    learning: bool  # the innovation-bias test finds the model consistently wrong


class Estimator(Protocol):
    """One kind of track estimator (the bank holds one for all its tracks)."""

    @property
    def model_based(self) -> bool:
        """Whether it has a motion model: reports are tested against it, identities fused."""

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        """A new track in `slot` with state z (6,) and covariance (6, 6)."""

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        """States z (k, 6) of store rows `rows` predicted over dt (scalar or (k,)); dt ≤ 0:
        no change."""

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        """(state (6,), covariance (6, 6)) of track `slot` after a report at position y
        (centred on the last report), velocity v, dt after the last one; centred as y is."""

    def rates(self, z: Arr, rows: Rows) -> Rates:
        """Velocity, acceleration and learned drift of states z (k, 6) of store rows `rows`."""


def _no_rates(z: Arr) -> Rates:
    zero = np.zeros(z.shape[0])
    return Rates(z[:, 3:], np.zeros_like(z[:, 3:]), zero, zero)


def _constant_velocity(z: Arr, dt: float | Arr) -> Arr:
    dt_k = np.maximum(np.asarray(dt, dtype=float), 0.0)
    out = z.copy()
    out[:, :3] += (dt_k[:, None] if dt_k.ndim else dt_k) * z[:, 3:]
    return out


def _random_features(cfg: EstimatorConfig, count: int) -> tuple[Arr, Arr, Arr]:
    """(V (count, 6), c (count,), the state's scale (6,)) of tanh(V z/scale + c): fixed
    random features, seeded by `cfg.seed`, of a state scaled by a length and a speed."""
    gen = np.random.default_rng(cfg.seed)
    V = gen.normal(0.0, 1.0, (count, 6))
    c = gen.uniform(-1.0, 1.0, count)
    return V, c, np.array([cfg.length_scale_m] * 3 + [cfg.speed_scale_mps] * 3)


class HeldReport:
    """The raw baseline, not for flight: the last report's position and velocity, held
    until the next (no observer). With `bound = "none"` (b ≡ 0) it is the raw-report CBF the
    paper improves on; `companion campaign` compares against it."""

    model_based = False

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        pass

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        return z

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        return np.concatenate([y, np.zeros(3) if v is None else v]), prior.cov

    def rates(self, z: Arr, rows: Rows) -> Rates:
        return _no_rates(z)


class KalmanFilter:
    """Constant-velocity Kalman filter with the report's true R and white-noise-acceleration
    Q of PSD `kalman_accel_psd`: the yardstick."""

    model_based = True

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        pass

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        return _constant_velocity(z, dt)

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        P = prior.cov_pred
        H = meas.H
        S = H @ P @ H.T + meas.R
        K = np.linalg.solve(S, H @ P).T
        z_new: Arr = prior.z_pred + K @ (meas.z - H @ prior.z_pred)
        cov: Arr = (_EYE6 - K @ H) @ P
        return z_new, cov

    def rates(self, z: Arr, rows: Rows) -> Rates:
        return _no_rates(z)


class Imm:
    """Interacting multiple models (Blom & Bar-Shalom): quiet constant velocity (PSD
    `imm_quiet_accel_psd`), constant velocity (`kalman_accel_psd`), coordinated turns at
    ±`imm_turn_rate_dps` (PSD `imm_turn_accel_psd`) and a horizontal constant acceleration
    (white jerk of PSD `imm_jerk_psd`, its vertical as the quiet model's: a speed change or a
    turn of changing rate, as a figure-eight or a waypoint's turn flies them), each a linear
    Kalman filter, mixed and reweighed at every report. The models share one state, [p, v]
    and the horizontal acceleration, which only the last one has (the others' F zeroes it).
    Between reports the combined [p, v] is extrapolated at constant velocity, as the Kalman
    filter's: â = 0, so the barrier's (A2) holds as it does there (the bound rests on the
    true aircraft's acceleration ≤ a_max, not on the models)."""

    model_based = True

    def __init__(self, cfg: EstimatorConfig) -> None:
        cap, m = cfg.max_tracks, _IMM_MODELS
        # Per track, after its last report: each model's state (centred), covariance, and
        # the model probabilities (in the order above).
        self.x = np.zeros((cap, m, _IMM_DIM))
        self.P = np.zeros((cap, m, _IMM_DIM, _IMM_DIM))
        self.mu = np.zeros((cap, m))
        # The switching chain in continuous time: each of the M models is left at rate r, to
        # every other alike, so P_stay(t) = 1/M + (M−1)/M g^t with g = e^{−Mr/(M−1)} =
        # (Mp − 1)/(M − 1) set by P_stay(1 s) = p = `imm_stay_per_s`.
        self._log_g = math.log((m * cfg.imm_stay_per_s - 1.0) / (m - 1.0))
        w = math.radians(cfg.imm_turn_rate_dps)
        self._omega_rps = [0.0, 0.0, w, -w]
        self._psd = np.array(
            [cfg.imm_quiet_accel_psd, cfg.kalman_accel_psd, *[cfg.imm_turn_accel_psd] * 2]
        )
        self._jerk_psd = cfg.imm_jerk_psd
        self._P_a0 = np.zeros((m, _IMM_DIM, _IMM_DIM))
        self._P_a0[-1, 6:, 6:] = np.eye(2) * _CA_ACCEL0_SD_MPS2**2

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        self.x[slot] = 0.0
        self.x[slot, :, :6] = z
        self.P[slot] = self._P_a0
        self.P[slot, :, :6, :6] = cov
        self.mu[slot] = _IMM_MU0

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        return _constant_velocity(z, dt)

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        """One cycle: mix, predict each model, update each with the report's true R,
        reweigh by the likelihoods, combine [p, v] (the models' spread is part of the
        covariance returned, for the bound)."""
        x, P, mu = self.x[slot], self.P[slot], self.mu[slot]
        pi = self.switching(dt)
        c = mu @ pi  # predicted model probabilities (M,), each > 0 (pi's entries are)
        w = pi * mu[:, None] / c[None, :]  # [i, j]: P(was i | is j)
        x0 = w.T @ x
        d = x[:, None, :] - x0[None, :, :]
        P0 = np.einsum("ij,iab->jab", w, P) + np.einsum("ij,ija,ijb->jab", w, d, d)
        F, Q = self._transition(dt)
        xp = np.einsum("jab,jb->ja", F, x0)
        Pp = F @ P0 @ F.transpose(0, 2, 1) + Q
        Hm = _H_IMM[meas.H.shape[0]]
        R = meas.R
        S = Hm @ Pp @ Hm.T + R
        innov = meas.z - xp @ Hm.T
        sol = np.linalg.solve(S, innov[..., None])[..., 0]
        log_lik = -0.5 * (np.einsum("ja,ja->j", innov, sol) + np.linalg.slogdet(S)[1])
        K = np.linalg.solve(S, Hm @ Pp).transpose(0, 2, 1)
        x_new = xp + np.einsum("jam,jm->ja", K, innov)
        I_KH = _EYE8 - K @ Hm
        P_new = I_KH @ Pp @ I_KH.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)  # Joseph
        mu_new = c * np.exp(log_lik - log_lik.max())
        mu_new /= mu_new.sum()
        z_new, cov = _mixture(mu_new, x_new[:, :6], P_new[:, :6, :6])
        x_new[:, :3] -= y  # re-centred on the report, as the bank re-centres z
        self.x[slot], self.P[slot], self.mu[slot] = x_new, P_new, mu_new
        return z_new, cov

    def switching(self, dt: float) -> Arr:
        """The model switching over a report interval dt > 0 (s), (M, M), [i, j] from model
        i to model j: the continuous-time chain's transition matrix, so intervals compose
        (five of 0.2 s are one of 1 s) and a model stays in force over 1 s with p =
        `imm_stay_per_s`. Every entry is positive for dt > 0 (expm1 keeps a tiny dt's
        switching from rounding to zero), so no predicted model probability is zero."""
        switch = -math.expm1(dt * self._log_g) / _IMM_MODELS
        pi = np.full((_IMM_MODELS, _IMM_MODELS), switch)
        np.fill_diagonal(pi, 1.0 - (_IMM_MODELS - 1) * switch)
        return pi

    def _transition(self, dt: float) -> tuple[Arr, Arr]:
        """(F, Q) of the models over dt, (M, 8, 8) each, on the state [p, v, a_h]:
        `turn_transition` at each constant-velocity or turn model's rate with white-noise
        acceleration of its PSD, a_h zeroed; the last, constant acceleration horizontally
        (p += v dt + ½ a_h dt², v += a_h dt) with white jerk of `imm_jerk_psd`, and constant
        velocity vertically with white-noise acceleration of the quiet model's PSD."""
        m = _IMM_MODELS
        F = np.zeros((m, _IMM_DIM, _IMM_DIM))
        F[:, :6, :6] = turn_transition(0.0, dt)
        Q = np.zeros_like(F)
        wq = white_noise_accel_q(dt)
        Q[: m - 1, :6, :6] = self._psd[:, None, None] * wq
        for j, om in enumerate(self._omega_rps):
            if om != 0.0:
                _turn_entries(F[j], om, dt)
        ca = F[-1]
        ca[6, 6] = ca[7, 7] = 1.0
        ca[0, 6] = ca[1, 7] = 0.5 * dt * dt
        ca[3, 6] = ca[4, 7] = dt
        a = abs(dt)
        jerk = self._jerk_psd * np.array(
            [[a**5 / 20, a**4 / 8, a**3 / 6], [a**4 / 8, a**3 / 3, a**2 / 2],
             [a**3 / 6, a**2 / 2, a]]
        )  # fmt: skip
        for axis in _CA_AXES:
            Q[-1][axis] = jerk
        Q[-1][_VERT] = self._psd[0] * wq[_VERT]
        return F, Q

    def rates(self, z: Arr, rows: Rows) -> Rates:
        return _no_rates(z)


class NnObserver(KalmanFilter):
    """The paper's NN adaptive observer (12), (18) with the corrections docs/design.md §4.2
    asks for: A = [[−a I, I], [0, −a I]] (Hurwitz, close to constant velocity), network
    F̂ = Ŵᵀ φ(z) with φ = tanh(V z_n + c), z_n the state scaled by a length and a speed
    scale, V and c fixed random features, Ŵ (l × 6) adapting per track. Between reports it
    predicts ż = A z + Ŵᵀφ(z) (RK2, substeps ≤ 0.1 s); at a report it corrects with the
    constant-velocity Kalman gain (the output-injection gain H of (12)) and learns."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self.W = np.zeros((cfg.max_tracks, cfg.hidden, 6))
        self._V, self._c, self._scale = _random_features(cfg, cfg.hidden)
        a = cfg.cv_damping_per_s
        self._A = np.block([[-a * np.eye(3), np.eye(3)], [np.zeros((3, 3)), -a * np.eye(3)]])
        # Output maps for position-only and position+velocity reports, and C A C⁺ for each
        # (C⁺ the Moore-Penrose pseudo-inverse: CᵀC is singular for position-only output).
        c_pos = np.hstack([np.eye(3), np.zeros((3, 3))])
        self._C = {False: c_pos, True: np.eye(6)}
        self._CACp = {k: c @ self._A @ np.linalg.pinv(c) for k, c in self._C.items()}

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        self.W[slot] = 0.0

    def weight_norm(self, slot: int) -> float:
        return float(np.linalg.norm(self.W[slot]))

    def _features(self, z: Arr) -> Arr:
        """φ(z) (..., l): tanh random features of the normalised centred state."""
        out: Arr = np.tanh((z / self._scale) @ self._V.T + self._c)
        return out

    def _f(self, z: Arr, W: Arr) -> Arr:
        """ż = A z + Ŵᵀφ(z) for z (k, 6), W (k, l, 6)."""
        dz: Arr = z @ self._A.T + np.einsum("kl,kln->kn", self._features(z), W)
        return dz

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        dt_k = np.broadcast_to(np.maximum(np.asarray(dt, dtype=float), 0.0), (z.shape[0],))
        if not (dt_k > 0.0).any():
            return z
        W = self.W[np.asarray(rows) % self.cfg.max_tracks]  # one Ŵ for both rows
        n_sub = max(1, math.ceil(float(np.max(dt_k)) / 0.1))
        h = (dt_k / n_sub)[:, None]
        for _ in range(n_sub):
            k1 = self._f(z, W)
            z = z + h * self._f(z + 0.5 * h * k1, W)
        return z

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        out = super().update(slot, prior, y, v, meas, dt)
        self._learn(slot, prior, y - prior.z_pred[:3], v, dt)
        return out

    def _learn(self, slot: int, prior: Prior, innov_p: Arr, v: Arr | None, dt: float) -> None:
        """Sampled (18): Ŵ += min(αΔ/(1+‖φ‖²), 1) d φ eᵀC − ασΔŴ, ‖Ŵ‖_F ≤ W_M, with
        e = ỹ̇ − C A C⁺ ỹ, ỹ̇ estimated from the innovations and the reports' timestamps.

        Learning is gated by the bank's test of the innovations (`Prior.learning`: the
        windowed mean of the whitened innovations biased beyond χ²(3) at 0.999, the model
        consistently wrong, not noisy), and then has the dead zone
        d = max(0, 1 − dead_zone·σ_S/‖ỹ‖), σ_S the innovation standard deviation.
        """
        cfg = self.cfg
        with_vel = v is not None
        C = self._C[with_vel]
        if v is None:
            y_err = innov_p
            y_err_prev = prior.innov_post_m
        else:
            y_err = np.concatenate([innov_p, v - prior.z_pred[3:]])
            y_err_prev = np.concatenate([prior.innov_post_m, np.zeros(3)])
        y_err_rate = (y_err - y_err_prev) / dt
        e = y_err_rate - self._CACp[with_vel] @ y_err_prev
        # Dead zone: innovations within the report noise carry no model information.
        noise = prior.innov_sd_m * cfg.dead_zone
        mag = float(np.linalg.norm(innov_p))
        shrink = max(0.0, 1.0 - noise / mag) if mag > 0.0 else 0.0
        if not prior.learning:
            shrink = 0.0
        phi = self._features(prior.z)
        step = min(cfg.learning_rate * dt / (1.0 + float(phi @ phi)), 1.0)
        W = self.W[slot]
        W = W + step * shrink * np.outer(phi, e @ C) - cfg.learning_rate * dt * cfg.sigma_mod * W
        norm = float(np.linalg.norm(W))
        if norm > cfg.weight_max:
            W *= cfg.weight_max / norm
        self.W[slot] = W

    def rates(self, z: Arr, rows: Rows) -> Rates:
        """ṗ̂ of the model (the network corrects the position rows too), its rate v̂̇, and
        what the network adds to the CV model (its rate and acceleration parts widen the
        bound: docs/design.md §4.3, the learned drift inside the bound)."""
        z = np.ascontiguousarray(z)
        W = self.W[np.asarray(rows) % self.cfg.max_tracks]
        dz = self._f(z, W)
        v = dz[:, :3]
        step = 1e-3
        a = (self._f(z + step * dz, W)[:, :3] - v) / step
        learned = np.einsum("kl,kln->kn", self._features(z), W)
        return Rates(
            v, a, np.linalg.norm(learned[:, :3], axis=1), np.linalg.norm(learned[:, 3:], axis=1)
        )


class LearnedResidual(Imm):
    """The IMM with a learned residual acceleration: what its constant-velocity
    extrapolation keeps missing on this track, as a function of where the track is relative
    to its own history, learned online and used only while it predicts better.

    â = Wᵀφ(x), x = [(p − p̄)/L, v/S] (p̄ the mean of the track's report positions, L and S
    `length_scale_m` and `speed_scale_mps`), φ = [x, tanh(V x + c)] (`residual_hidden`
    random features, as the paper's network has, beside the linear terms: an orbit or a
    figure-eight about p̄ is a linear field, a survey pattern's turns are not). At each
    report, W (prior σ `residual_weight_sd`, its covariance never above it) is fitted by
    recursive least squares (memory `residual_memory_s`) to what the IMM's extrapolation
    missed, r = y − (p̂ + v̂Δ) = ½ â Δ² + noise, with the features of the state at the
    previous report. The gate is a paired test on the track's own reports:
    d = ‖r‖² − ‖r − ½ â Δ²‖² with â as predicted at the previous report; â is used only
    after `residual_min_reports` reports, while d's windowed mean is positive by
    `residual_gate_z` standard errors and its mean over `residual_recent_s` is not
    negative, else â = 0 (the IMM alone). ‖â‖ ≤ `residual_accel_max_mps2`.

    Between reports â is held constant (computed at the report): p̂ + v̂ t + ½ â t², and the
    bound's b̈ grows by ‖â‖ (`Rates.drift_a_mps2`), so the ball stays sound whatever W
    learned: the error's second derivative is a − â with ‖a‖ ≤ a_max. The barrier's (A2)
    holds for it as for the NN observer: while ‖â‖ is small (docs/design.md §4.5)."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        super().__init__(cfg)
        cap, n = cfg.max_tracks, 6 + cfg.residual_hidden
        self.cfg = cfg
        self._V, self._c, self._scale = _random_features(cfg, cfg.residual_hidden)
        self.W = np.zeros((cap, n, 3))
        self.P_rls = np.zeros((cap, n, n))
        self.centre = np.zeros((cap, 3))  # p̄ − the newest report's position
        self.n = np.zeros(cap, dtype=np.int64)
        self.phi = np.zeros((cap, n))  # features of the state after the last report
        self.a_cand = np.zeros((cap, 3))  # the learned â there, used or not
        # The gate's windowed sums: of the weights, their squares, the gain d and d²; and
        # d's over the recent `residual_recent_s` alone (its sign is all the gate reads).
        self.gain = np.zeros((cap, 5))
        self.a_hat = np.zeros((2 * cap, 3))  # the â in use, now and before the last report

    def features(self, z: Arr, centre: Arr) -> Arr:
        """φ (n,) of a centred state z (6,) about the track's mean position `centre`."""
        x = np.concatenate([z[:3] - centre, z[3:]]) / self._scale
        return np.concatenate([x, np.tanh(self._V @ x + self._c)])

    def start(self, slot: int, z: Arr, cov: Arr) -> None:
        super().start(slot, z, cov)
        self.W[slot] = 0.0
        self.P_rls[slot] = np.eye(self.W.shape[1]) * self.cfg.residual_weight_sd**2
        self.centre[slot] = 0.0
        self.n[slot] = 1
        self.phi[slot] = self.features(z, self.centre[slot])
        self.a_cand[slot] = 0.0
        self.gain[slot] = 0.0
        self.a_hat[[slot, slot + self.cfg.max_tracks]] = 0.0

    def propagate(self, z: Arr, rows: Rows, dt: float | Arr) -> Arr:
        dt_k = np.maximum(np.asarray(dt, dtype=float), 0.0)
        t = dt_k[:, None] if dt_k.ndim else dt_k
        a = self.a_hat[rows]
        out = z.copy()
        out[:, :3] += t * z[:, 3:] + 0.5 * t * t * a
        out[:, 3:] += t * a
        return out

    def update(
        self, slot: int, prior: Prior, y: Arr, v: Arr | None, meas: Measurement, dt: float
    ) -> tuple[Arr, Arr]:
        cfg = self.cfg
        z_new, cov = super().update(slot, prior, y, v, meas, dt)
        r = y - prior.z[:3] - dt * prior.z[3:]  # what the IMM's extrapolation missed
        keep = math.exp(-dt / cfg.residual_memory_s)
        # The gate, a paired test on the track's own reports: d = what the learned term (as
        # predicted at the previous report) took off the squared miss.
        d = float(r @ r - np.sum((r - 0.5 * dt * dt * self.a_cand[slot]) ** 2))
        w, k_r = 1.0 - keep, math.exp(-dt / cfg.residual_recent_s)
        decay = np.array([keep, keep * keep, keep, keep, k_r])
        new = np.array([w, w * w, w * d, w * d * d, (1.0 - k_r) * d])
        self.gain[slot] = decay * self.gain[slot] + new
        # Recursive least squares with forgetting: r ≈ (½ Δ² φ)ᵀ W.
        h = 0.5 * dt * dt * self.phi[slot]
        P = self.P_rls[slot] / keep
        Ph = P @ h
        gain = Ph / (1.0 + h @ Ph)
        self.W[slot] += np.outer(gain, r - h @ self.W[slot])
        self.P_rls[slot] = self._capped(P - np.outer(gain, Ph))
        # The mean position moves to the report, then everything re-centres on it.
        self.n[slot] += 1
        step = max(1.0 / float(self.n[slot]), 1.0 - keep)
        centre = self.centre[slot] + step * (y - self.centre[slot])
        self.phi[slot] = phi = self.features(z_new, centre)
        self.centre[slot] = centre - y
        a = phi @ self.W[slot]
        norm = float(np.linalg.norm(a))
        if norm > cfg.residual_accel_max_mps2:
            a *= cfg.residual_accel_max_mps2 / norm
        self.a_cand[slot] = a
        cap = cfg.max_tracks
        self.a_hat[slot + cap] = self.a_hat[slot]
        self.a_hat[slot] = a if self._better(slot) else 0.0
        return z_new, cov

    def _capped(self, P: Arr) -> Arr:
        """P symmetric with no variance above the prior's: forgetting grows the directions
        the reports never excite (steady flight) by e^{Δ/memory} each report, without
        limit, and a later manoeuvre would then meet huge gains (then NaN)."""
        P = 0.5 * (P + P.T)
        prior = self.cfg.residual_weight_sd**2
        lam, vec = np.linalg.eigh(P)
        if lam[-1] <= prior:
            return P
        out: Arr = (vec * np.minimum(lam, prior)) @ vec.T
        return out

    def _better(self, slot: int) -> bool:
        """Whether the learned term has taken off the squared miss, over the memory, more
        than `residual_gate_z` standard errors of that mean, and has not added to it over
        the last `residual_recent_s` (a motion it learned that has stopped)."""
        if self.n[slot] <= self.cfg.residual_min_reports:
            return False
        w_sum, w2_sum, d_sum, d2_sum, recent = map(float, self.gain[slot])
        mean = d_sum / w_sum
        var = max(d2_sum / w_sum - mean * mean, 0.0)
        n_eff = w_sum * w_sum / w2_sum
        significant = mean > 0.0 and mean * mean * n_eff > self.cfg.residual_gate_z**2 * var
        return significant and recent >= 0.0

    def rates(self, z: Arr, rows: Rows) -> Rates:
        a = self.a_hat[rows]
        return Rates(z[:, 3:], a.copy(), np.zeros(z.shape[0]), np.linalg.norm(a, axis=1))


def make_estimator(cfg: EstimatorConfig) -> Estimator:
    """The estimator of `cfg.kind`."""
    if cfg.kind == "nn":
        return NnObserver(cfg)
    if cfg.kind == "imm":
        return Imm(cfg)
    if cfg.kind == "imm_nn":
        return LearnedResidual(cfg)
    if cfg.kind == "raw":
        return HeldReport()
    return KalmanFilter()


def predict_cov(z: Arr, cov: Arr, dt: float, psd: float) -> tuple[Arr, Arr]:
    """Constant-velocity prediction of state z (6,) and covariance (6, 6) over dt (either
    sign), with white-noise-acceleration Q of PSD `psd` over |dt|."""
    F = turn_transition(0.0, dt)
    return F @ z, F @ cov @ F.T + psd * white_noise_accel_q(dt)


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
