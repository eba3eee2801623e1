"""Falsification: search the encounter space for the worst encounter, do not only sample.

The space is the campaign generator's own: every random quantity `tools.campaign.generate`
draws (class, speeds, angles, offsets, meeting time, report model, vehicle lag and limits,
pressure altitudes when the spec has `pressure_share`, wind) is one coordinate of a point
x in [0, 1]^D, mapped linearly into the spec's draw ranges (`VectorDraws`); the noise seeds
stay fixed, so a point is one deterministic encounter. CMA-ES (the `cma` package)
minimises min true separation / r_min of one method over a budget of flights; an encounter
drawn outside the design envelope scores `_OUTSIDE_PENALTY` higher, so what is found lies
inside it. A point whose encounter cannot happen (an intruder starting closer than the own
vehicle needs to react from rest, `tools.campaign.start_margins_m`, or first reported outside
its certificate, `birth_h_m`) is not flown: it scores
`_INVALID_SCORE` plus its shortfall in metres, above every flown point's score (their
ratios capped at `_RATIO_CAP`), so it is never the worst found; the result counts such
points. This is what adaptive stress
testing did for ACAS X, with a plain evolution strategy instead of reinforcement learning.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import CompanionConfig
from companion.errors import ConfigError

from .campaign import (
    CampaignSpec,
    Encounter,
    generate,
    impossible,
    quiet_worker_logs,
    run_method,
)

DIMENSIONS = 64  # draws one encounter may take (a converging one with ten intruders uses ~90)
_OUTSIDE_PENALTY = 100.0
_RATIO_CAP = 1e6  # a flown point's ratio counts at most this much in its score
_INVALID_SCORE = 1e9  # a point that cannot happen: above every flown point's score


class VectorDraws:
    """numpy-Generator stand-in whose k-th draw is x[k] (cycled), scaled to the asked range.

    `integers` (noise seeds) ignores x: the k-th call gives a fixed value, so the search
    moves the encounter, never the noise realisation.
    """

    def __init__(self, x: Sequence[float]) -> None:
        self._x = [min(max(float(v), 0.0), 1.0) for v in x]
        self._k = 0
        self._seeds = 0

    def _next(self) -> float:
        v = self._x[self._k % len(self._x)]
        self._k += 1
        return v

    def uniform(self, low: float = 0.0, high: float = 1.0) -> float:
        return float(low + (high - low) * self._next())

    def choice(self, a: Any, p: Any = None) -> Any:
        items = list(range(a)) if isinstance(a, int) else list(a)
        weights = np.full(len(items), 1.0 / len(items)) if p is None else np.asarray(p, float)
        k = int(np.searchsorted(np.cumsum(weights), self._next() * weights.sum(), side="right"))
        return items[min(k, len(items) - 1)]

    def integers(self, high: int) -> int:
        self._seeds += 1
        return (self._seeds * 2_654_435_761) % high


@dataclass(frozen=True)
class Flight:
    """One evaluated point: its encounter's figures for the searched method."""

    x: tuple[float, ...]
    score: float
    min_sep_ratio: float
    in_envelope: bool
    cls: str
    params: dict[str, float]
    invalid: str | None = None  # why its encounter cannot happen (then not flown)


@dataclass
class SearchResult:
    method: str
    budget: int
    flights: list[Flight] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def worst(self) -> Flight:
        """The flown point of lowest score (an invalid one only when none was flown)."""
        valid = [f for f in self.flights if f.invalid is None]
        return min(valid or self.flights, key=lambda f: f.score)

    @property
    def invalid_reasons(self) -> dict[str, int]:
        """Points whose encounter could not happen (not flown, but counted in the budget),
        by reason."""
        return dict(Counter(f.invalid for f in self.flights if f.invalid is not None))

    def best_so_far(self) -> list[float]:
        """Convergence curve: the lowest score after each flight."""
        return [float(v) for v in np.minimum.accumulate([f.score for f in self.flights])]


def encounter_at(
    spec: CampaignSpec, x: Sequence[float], cfg: CompanionConfig | None = None
) -> Encounter:
    """The encounter at point x of `spec`'s space; with `cfg` (the spec's companion
    configuration) marked `invalid` when it cannot happen (`tools.campaign.generate`)."""
    return generate(spec, 0, VectorDraws(x), cfg)


def flown_score(min_sep_ratio: float, in_envelope: bool) -> float:
    """A flown point's score: its ratio (capped at `_RATIO_CAP`), `_OUTSIDE_PENALTY` higher
    outside the envelope; always below `_INVALID_SCORE`."""
    return min(min_sep_ratio, _RATIO_CAP) + (0.0 if in_envelope else _OUTSIDE_PENALTY)


def _evaluate(args: tuple[CampaignSpec, CompanionConfig, str, tuple[float, ...]]) -> Flight:
    spec, base, method, x = args
    quiet_worker_logs()
    enc = encounter_at(spec, x)
    why = impossible(enc, base)
    if why is not None:
        score = _INVALID_SCORE + why[1]  # graded by the shortfall: towards what can happen
        return Flight(x, score, math.nan, enc.in_envelope, enc.cls, dict(enc.params), why[0])
    row = run_method(enc, base, method)
    ratio = float(row["min_sep_ratio"])
    return Flight(
        x, flown_score(ratio, enc.in_envelope), ratio, enc.in_envelope, enc.cls, dict(enc.params)
    )


def search(
    spec: CampaignSpec,
    base: CompanionConfig,
    method: str,
    budget: int,
    seed: int = 1,
    workers: int = 1,
    popsize: int | None = None,
) -> SearchResult:
    """CMA-ES over the encounter space for `budget` flights of `method`."""
    try:
        import cma
    except ImportError as exc:
        raise ConfigError(
            "campaign --search needs the cma package: pip install 'drone-safety-companion[search]'"
        ) from exc

    if method not in spec.methods and method != "nominal":
        raise ConfigError(f"search: method {method!r} is not one of the spec's {spec.methods}")
    if budget < 2:
        raise ConfigError(f"search: budget {budget} flights is too small (at least 2)")
    opts = {"bounds": [0.0, 1.0], "seed": seed, "verbose": -9, "maxfevals": budget}
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy([0.5] * DIMENSIONS, 0.3, opts)
    result = SearchResult(method, budget)
    t0 = time.perf_counter()
    pool = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        while len(result.flights) < budget and not es.stop():
            xs = es.ask()[: budget - len(result.flights)]
            args = [(spec, base, method, tuple(float(v) for v in x)) for x in xs]
            flights = list(pool.map(_evaluate, args) if pool else map(_evaluate, args))
            result.flights += flights
            if len(xs) == es.popsize:
                es.tell(xs, [f.score for f in flights])
    finally:
        if pool is not None:
            pool.shutdown()
    result.elapsed_s = time.perf_counter() - t0
    return result


def summary(result: SearchResult, spec_path: Path | str, out: Path) -> dict[str, Any]:
    """What `companion campaign --search` writes to search-<method>.json."""
    w = result.worst
    return {
        "method": result.method,
        "budget": result.budget,
        "flights": len(result.flights),
        # points of `flights` not flown: their encounter could not happen (and why)
        "invalid_flights": sum(result.invalid_reasons.values()),
        "invalid_reasons": result.invalid_reasons,
        "elapsed_s": result.elapsed_s,
        "worst": {
            "min_sep_ratio": w.min_sep_ratio,
            "in_envelope": w.in_envelope,
            "valid": w.invalid is None,
            "class": w.cls,
            "params": w.params,
            "x": list(w.x),
            "found_at_flight": next(i for i, f in enumerate(result.flights, 1) if f is w),
        },
        "best_so_far": result.best_so_far(),
        "replay": (
            f"companion campaign --spec {spec_path} --replay-search "
            f"{out / f'search-{result.method}.json'} --out DIR"
        ),
        "violation_found": w.invalid is None and w.in_envelope and w.min_sep_ratio < 1.0,
    }
