"""The field's risk figures for a campaign: exact binomial intervals and the risk ratio.

Risk ratio (as in ACAS X and DAA evaluations): P(loss of separation | method) over
P(loss of separation | no avoidance), both estimated over the same n encounters, so that it
is k_m / k_0 for k_m and k_0 encounters with a loss. Its interval combines the two exact
(Clopper-Pearson) intervals at (1 + conf)/2 each: [lo_m / hi_0, hi_m / lo_0] covers the
true ratio with probability ≥ conf (a union bound; conservative, no normal approximation,
meaningful at k_m = 0, where the point estimate is 0 and the upper end is what counts).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X ≤ k) for X ~ Binomial(n, p), summed in log space (exact for n up to ~10⁶)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    lp, lq = math.log(p), math.log1p(-p)
    lg_n = math.lgamma(n + 1)
    terms = [lg_n - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * lp + (n - i) * lq
             for i in range(k + 1)]  # fmt: skip
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _solve(f: Callable[[float], float], target: float) -> float:
    """p in [0, 1] with f(p) = target for a decreasing f, by bisection (60 halvings)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if f(mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    """Exact two-sided interval (lo, hi) for a binomial proportion k/n at level `conf`."""
    if not (0 <= k <= n and n > 0 and 0.0 < conf < 1.0):
        raise ValueError(f"need 0 <= k <= n, n > 0, 0 < conf < 1 (got k={k}, n={n}, {conf})")
    alpha = 1.0 - conf
    # P(X ≥ k | lo) = α/2 and P(X ≤ k | hi) = α/2; the binomial CDF falls as p grows.
    lo = 0.0 if k == 0 else _solve(lambda p: _binom_cdf(k - 1, n, p), 1.0 - alpha / 2)
    hi = 1.0 if k == n else _solve(lambda p: _binom_cdf(k, n, p), alpha / 2)
    return lo, hi


@dataclass(frozen=True)
class RiskRatio:
    """k_method / k_none over the same n encounters, with its `conf` interval."""

    k_method: int
    k_none: int
    n: int
    ratio: float | None  # None when no unmitigated encounter lost separation
    lo: float | None
    hi: float | None
    conf: float = 0.95


def risk_ratio(k_method: int, k_none: int, n: int, conf: float = 0.95) -> RiskRatio:
    """Risk ratio with the conservative interval of the module docstring."""
    if k_none == 0:
        return RiskRatio(k_method, k_none, n, None, None, None, conf)
    each = (1.0 + conf) / 2.0
    m_lo, m_hi = clopper_pearson(k_method, n, each)
    z_lo, z_hi = clopper_pearson(k_none, n, each)
    return RiskRatio(k_method, k_none, n, k_method / k_none, m_lo / z_hi, m_hi / z_lo, conf)
