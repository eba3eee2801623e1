"""Risk-ratio and interval arithmetic on constructed sets (scipy as the independent check)."""

from __future__ import annotations

import math

import pytest
from scipy import stats

from tools.campaign import aggregate
from tools.risk import clopper_pearson, risk_ratio


@pytest.mark.parametrize(("k", "n"), [(0, 10), (0, 1000), (3, 40), (17, 300), (40, 40), (1, 2)])
def test_clopper_pearson_matches_the_beta_quantiles(k: int, n: int) -> None:
    lo, hi = clopper_pearson(k, n, 0.95)
    want_lo = 0.0 if k == 0 else float(stats.beta.ppf(0.025, k, n - k + 1))
    want_hi = 1.0 if k == n else float(stats.beta.ppf(0.975, k + 1, n - k))
    assert lo == pytest.approx(want_lo, abs=1e-9) and hi == pytest.approx(want_hi, abs=1e-9)


def test_zero_losses_give_the_rule_of_three_upper_end() -> None:
    lo, hi = clopper_pearson(0, 1000, 0.95)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-9)  # ≈ 3.7/n


def test_risk_ratio_point_and_interval_on_a_constructed_set() -> None:
    rr = risk_ratio(2, 50, 200)
    assert rr.ratio == pytest.approx(0.04)
    ppf = stats.beta.ppf  # Clopper-Pearson ends at 98.75 % each (two intervals, 95 % jointly)
    m_lo, m_hi = float(ppf(0.0125, 2, 199)), float(ppf(0.9875, 3, 198))
    z_lo, z_hi = float(ppf(0.0125, 50, 151)), float(ppf(0.9875, 51, 150))
    assert rr.lo == pytest.approx(m_lo / z_hi, rel=1e-7)
    assert rr.hi == pytest.approx(m_hi / z_lo, rel=1e-7)
    assert rr.lo is not None and rr.ratio is not None and rr.hi is not None
    assert rr.lo < rr.ratio < rr.hi
    none = risk_ratio(0, 0, 10)
    assert none.ratio is None and none.hi is None


def _row(index: int, method: str, min_sep: float, nominal: float, interventions: int,
         fallback: bool = False) -> dict[str, object]:  # fmt: skip
    return {
        "index": index, "class": "head_on", "method": method, "in_envelope": True,
        "min_sep_m": min_sep, "min_sep_ratio": min_sep / 10.0, "r_min_m": 10.0,
        "nominal_min_sep_m": nominal, "conflict": nominal < 10.0,
        "violation_s": 0.5 if min_sep < 10.0 else 0.0, "goal_reached": True,
        "time_overhead_s": 1.0, "path_overhead": 0.05, "interventions": interventions,
        "intervention_total_s": 2.0 * interventions, "bound_coverage": 1.0,
        "bad_setpoints": 0, "qp_status": {},
        "actions": {"softened": 3} if fallback else {"pass": 100},
        "deviation_episodes": interventions, "lead_time_s": None,
    }  # fmt: skip


def test_aggregate_reports_risk_nmac_nuisance_and_fallback_share() -> None:
    # 10 encounters: 4 conflicts unmitigated (2 of them NMACs, < 5 m), 6 clear.
    nominal = [3.0, 4.0, 8.0, 9.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0]
    ours = [12.0, 11.0, 9.5, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0]
    acts = [1, 2, 1, 1, 1, 0, 0, 0, 0, 3]  # nuisance interventions on 2 of 6 clear encounters
    rows = [
        _row(i, "ours", s, n, a, fallback=(i == 0))
        for i, (s, n, a) in enumerate(zip(ours, nominal, acts, strict=True))
    ]
    m = aggregate(rows, ("ours",))["methods"]["ours"]
    assert m["risk_ratio"] == pytest.approx(1 / 4)  # one loss against four
    assert m["risk_ratio_ci"][0] < 0.25 < m["risk_ratio_ci"][1]
    assert m["nmac_risk_ratio"] == pytest.approx(0.0)  # no NMAC against two
    assert math.isfinite(m["nmac_risk_ratio_ci"][1]) and m["nmac_risk_ratio_ci"][0] == 0.0
    assert m["nuisance_rate"] == pytest.approx(2 / 6)  # all six clear passes (≥ 3 r_min)
    assert m["intervened_non_conflicts_rate"] == pytest.approx(2 / 6)
    assert m["interventions_per_conflict"] == pytest.approx(5 / 4)
    assert m["intervention_s_per_conflict"] == pytest.approx(10 / 4)
    assert m["fallback_share"] == pytest.approx(1 / 10)


def test_aggregate_counts_softened_ticks_beside_one_intruder_slower_than_us() -> None:
    def row(
        i: int, intruders: int, speed: float, softened: int, scale: float = 1.0, certified: int = 0
    ) -> dict[str, object]:
        r = _row(i, "ours", 20.0, 40.0, 0)
        r["intruders"] = intruders
        r["params"] = {
            "own_speed_mps": 8.0, "intruder_speed_mps": speed, "accel_scale": scale,
            "speed_scale": 1.1,
        }  # fmt: skip
        r["actions"] = {"pass": 100, "softened": softened}
        r["softened_certified_ticks"] = certified
        return r

    rows = [
        row(0, 1, 5.0, 0), row(1, 1, 7.9, 4, certified=1), row(2, 1, 8.1, 9, certified=9),
        row(3, 2, 3.0, 7, certified=7), row(4, 1, 2.0, 3, scale=0.9, certified=2),
    ]  # fmt: skip
    m = aggregate(rows, ("ours",))["methods"]["ours"]
    # faster than us (2) or two intruders (3): outside the claim, not counted
    assert m["slow_single_encounters"] == 3
    assert m["slow_single_softened"] == 2 and m["slow_single_softened_ticks"] == 7
    # a simulated vehicle weaker than configured (4, accel_scale 0.9) breaks A3: split out
    assert m["slow_single_strong_encounters"] == 2 and m["slow_single_strong_softened"] == 1
    # softened with the certificate holding (h ≥ 0): 1 and 4, 3 ticks; of the strong, 1
    assert m["slow_single_certified_softened"] == 2
    assert m["slow_single_certified_softened_ticks"] == 3
    assert m["slow_single_strong_certified_softened"] == 1
