"""One aircraft, one track: which identities of different sources are one aircraft.

An aircraft may be heard under several identities at once: its ICAO address on ADS-B, its
Remote ID transmitter, its UTM id, the MQTT fleet sender, a MAVLink system id. No message
carries the others' identities, so `EstimatorBank` associates by statistics: a report of
identity B that has its own track is tested against every other track A of *another source
kind* (two ICAO addresses, two Remote ID transmitters are two aircraft by definition) with
A's predicted position (and velocity, when both have one) and covariance:

    d² = νᵀ S⁻¹ ν ≤ χ²(3 or 6, 0.999),  ν the report's innovation against A, S = P + R + δ²,

δ the hidden latency of both. B is merged into A (`Associations.observe`) only when, over n
consecutive reports spanning `association_min_span_s`, A was the *only* track B fitted and
the mean whitened position innovation of the window is unbiased (n‖ν̄‖² ≤ χ²(3, 0.999)).
n is at least `association_min_reports` and large enough for that test to find, with 99 %
power, a constant offset of D = `association_resolution_m` at the window's innovation σ:
n ≥ 40.5 (σ/D)² (`reports_needed`). So two aircraft flying side by side more than D apart
are told apart before any merge, however noisy the sources (a noisy source just takes
longer, or is never merged); two closer than D may become one track, and its error bound
grows by D (`EstimatorBank`) so that the ball holds both. Where one is known, a declared
identity (Remote ID's BASIC_ID UAS ID equal to a UTM UAS ID) confirms after one report,
still gated.

After the merge every report of B is still tested against A, and an EWMA of its whitened
innovations must stay unbiased; a report outside the gate, or a bias, undoes the merge, B
gets its own track again from that report and the pair is never merged again (A keeps the
D term: its estimate may have mixed the two).

Assumptions: reports of one aircraft from different sources are unbiased relative to each
other within their stated accuracies (same altitude reference: a pressure and a geometric
height of one aircraft fail the gate and stay two tracks, which is safe), and their time
stamps are right within their stated uncertainties.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core import tracks

Arr = NDArray[np.float64]

CHI2_3 = 16.27  # χ²(3) at 0.999
CHI2_6 = 22.46  # χ²(6) at 0.999
_FORGET = 0.1  # EWMA weight of the merged identity's bias test (≈ 19 reports)
_NONCENTRALITY = (math.sqrt(CHI2_3) + 2.33) ** 2  # 99 % power of the 0.999 bias test


@dataclass
class _Pairing:
    target: str
    t_first_s: float
    n: int = 0
    nu_sum: Arr = field(default_factory=lambda: np.zeros(3))
    sigma_m: float = 0.0  # the largest innovation standard deviation of the window
    # for the trend test: Σt, Σt², Σtν (t from the window's first report)
    t_sum: float = 0.0
    tt_sum: float = 0.0
    tnu_sum: Arr = field(default_factory=lambda: np.zeros(3))


class Associations:
    """Identity → track map of merged identities, and the pairings not yet confirmed."""

    def __init__(self, min_reports: int, min_span_s: float, resolution_m: float) -> None:
        self.min_reports = min_reports
        self.min_span_s = min_span_s
        self.resolution_m = resolution_m
        self.alias: dict[str, str] = {}  # merged identity → the track its reports feed
        self.labels: dict[str, set[str]] = {}  # identity → its declared UAS IDs (BASIC_ID)
        self.counts: Counter[str] = Counter()
        self._pending: dict[str, _Pairing] = {}
        self._groups: dict[str, list[str]] = {}  # track → its merged identities, sorted
        self._barred: set[tuple[str, str]] = set()  # (identity, track) shown to be two aircraft
        self._nu_mean: dict[str, Arr] = {}

    def heard_as(self, track: str) -> list[str]:
        """Every identity whose reports feed `track`, itself first (read every tick)."""
        merged = self._groups.get(track)
        return [track, *merged] if merged else [track]

    def may_merge(self, ident: str, track: str) -> bool:
        """Whether identity `ident` (with a track of its own) may ever join `track`."""
        if ident == track or tracks.is_split(ident) or tracks.is_split(track):
            return False
        if self._groups.get(ident) or {(ident, track), (track, ident)} & self._barred:
            return False  # a track with identities of its own stays the one they feed
        kinds = {tracks.parse(i)[0] for i in self.heard_as(track)}
        return tracks.parse(ident)[0] not in kinds

    def label(self, ident: str) -> set[str]:
        """The UAS IDs `ident` declared (a UTM identity is its UAS ID; a Remote ID one may
        state a serial number and a registration)."""
        if ident.startswith("utm:"):
            return {tracks.parse(ident)[1]}
        return self.labels.get(ident, set())

    def declared_same(self, ident: str, track: str) -> bool:
        """Whether a declared identity ties `ident` to `track` (a UAS ID in common)."""
        mine = self.label(ident)
        return bool(mine) and any(mine & self.label(i) for i in self.heard_as(track))

    def reports_needed(self, sigma_m: float) -> int:
        """Window length that detects a constant offset of `resolution_m` with 99 % power
        at the 0.999 test: n (D/σ)² ≥ (√χ²(3, 0.999) + 2.33)² ≈ 40.5."""
        need = math.ceil(_NONCENTRALITY * (sigma_m / self.resolution_m) ** 2)
        return max(self.min_reports, need)

    def observe(self, ident: str, fits: list[tuple[str, Arr, float]], t_s: float) -> str | None:
        """One report of `ident` fitted the tracks in `fits` (name, whitened position
        innovation, its σ in m); the track to merge `ident` into once confirmed."""
        if len(fits) != 1:
            self._pending.pop(ident, None)  # none, or ambiguous: never merge on a guess
            return None
        target, nu, sigma_m = fits[0]
        pairing = self._pending.get(ident)
        if pairing is None or pairing.target != target:
            pairing = self._pending[ident] = _Pairing(target, t_s)
        pairing.n += 1
        pairing.nu_sum = pairing.nu_sum + nu
        pairing.sigma_m = max(pairing.sigma_m, sigma_m)
        t = t_s - pairing.t_first_s
        pairing.t_sum += t
        pairing.tt_sum += t * t
        pairing.tnu_sum = pairing.tnu_sum + t * nu
        mean = pairing.nu_sum / pairing.n
        if pairing.n * float(mean @ mean) > CHI2_3 or self._trend(pairing) > CHI2_3:
            # A constant offset (another aircraft beside this one) or a drift (one passing
            # it): two aircraft. Start the window again.
            self.counts["association refused (biased innovations)"] += 1
            del self._pending[ident]
            return None
        # A declared identity needs no resolution count, but the minimum window all the same
        # (BASIC_ID is not authenticated: one report must not fuse a spoof into a track).
        need = (
            self.min_reports
            if self.declared_same(ident, target)
            else self.reports_needed(pairing.sigma_m)
        )
        if pairing.n < need or t < self.min_span_s:
            return None
        del self._pending[ident]
        self.alias[ident] = target
        self._groups.pop(ident, None)
        self._groups[target] = sorted([*self._groups.get(target, []), ident])
        # Start the EWMA from the window's mean, shrunk so that its spread under a right
        # association (1/n per axis) is no larger than the EWMA's own (λ/(2−λ)).
        self._nu_mean[ident] = mean * min(1.0, math.sqrt(pairing.n * _FORGET / (2.0 - _FORGET)))
        for other in [i for i, p in self._pending.items() if p.target == ident]:
            del self._pending[other]
        self.counts["associated"] += 1
        return target

    @staticmethod
    def _trend(p: _Pairing) -> float:
        """‖β̂‖² Σ(t − t̄)², β̂ the least-squares slope of the whitened innovations over time:
        χ²(3) under a right association (unit-variance innovations)."""
        s_tt = p.tt_sum - p.t_sum**2 / p.n
        if p.n < 3 or s_tt <= 1e-9:
            return 0.0
        s_tnu = p.tnu_sum - p.t_sum * p.nu_sum / p.n
        return float(s_tnu @ s_tnu) / s_tt

    def still_same(self, ident: str, nu: Arr) -> bool:
        """A merged identity's report fitted its track with whitened innovation `nu`;
        False (and the merge is undone) if the innovations have become biased."""
        m = (1.0 - _FORGET) * self._nu_mean[ident] + _FORGET * nu
        self._nu_mean[ident] = m
        if float(m @ m) * (2.0 - _FORGET) / _FORGET > CHI2_3:
            self.undo(ident, "association undone (biased innovations)")
            return False
        return True

    def undo(self, ident: str, reason: str) -> None:
        """Unmerge `ident`: the pair was shown to be two aircraft and is never merged again."""
        track = self.alias.pop(ident)
        self._barred.add((ident, track))
        self._groups[track].remove(ident)
        self._nu_mean.pop(ident, None)
        self.counts[reason] += 1

    def merged(self, track: str) -> bool:
        """Whether other identities feed `track`."""
        return bool(self._groups.get(track))

    def hand_over(self, track: str) -> str:
        """`track`'s own identity no longer fits it (its aircraft left the others): the
        track, as estimated, goes on under its first merged identity, which the others keep
        feeding; the pair is barred. Returns the track's new name."""
        new, *rest = self._groups.pop(track)
        del self.alias[new]
        self._nu_mean.pop(new, None)
        for ident in rest:
            self.alias[ident] = new
        if rest:
            self._groups[new] = rest
        self._barred.add((track, new))
        self.counts["association undone (the track's own identity left it)"] += 1
        return new

    def declare(self, ident: str, uas_id: str, cap: int, heard: Callable[[str], bool]) -> None:
        """Identity `ident` says it is UAS `uas_id` (up to two: a serial number and a
        registration). At most `cap` identities are kept: when full, those no longer heard
        (`heard` false) make room, so a flood of made-up identities cannot crowd out real
        ones for long; else this one is not kept."""
        if ident not in self.labels and len(self.labels) >= cap:
            self.labels = {i: u for i, u in self.labels.items() if heard(i)}
            if len(self.labels) >= cap:
                self.counts["identity not kept (too many)"] += 1
                return
        ids = self.labels.setdefault(ident, set())
        if uas_id in ids or len(ids) < 2:
            ids.add(uas_id)

    def forget(self, track: str) -> None:
        """`track` was retired: the identities it fed and its pairings go with it."""
        gone = {track, *self._groups.pop(track, [])}
        for ident in gone - {track}:
            del self.alias[ident]
            self._nu_mean.pop(ident, None)
        for ident in gone:
            self.labels.pop(ident, None)
        self._barred = {pair for pair in self._barred if not gone & set(pair)}
        self._pending.pop(track, None)
        for ident in [i for i, p in self._pending.items() if p.target == track]:
            del self._pending[ident]
