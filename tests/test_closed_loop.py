"""Closed-loop safety measured on ground truth (perfect neighbor knowledge)."""

from typing import Any

import pytest

from companion.config import BarrierConfig, FilterConfig, GoalConfig, VehicleConfig, load_config
from sim_bridge.offline import run_closed_loop
from sim_bridge.scenario import load_scenario, parse_scenario
from tools.demo import DEFAULT_CONFIG, DEFAULT_SCENARIO

TOP_SPEED = 12.0
VEH = VehicleConfig(tau_s=0.3, speed_hor_max_mps=TOP_SPEED, accel_hor_max_mps2=5.0)


def _encounter(kind: str, angle: float = 180.0, speed: float = 12.0, offset: float = 2.0) -> Any:
    return parse_scenario(
        {
            "name": f"{kind}-{angle:g}",
            "duration_s": 90.0,
            "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [500, 0, -50]},
            "intruder": [
                {
                    "id": "X",
                    "icao": 0xABC123,
                    "motion": {
                        "kind": kind,
                        "speed_mps": speed,
                        "meet_time_s": 20.0,
                        "own_speed_mps": TOP_SPEED,
                        "angle_deg": angle,
                        "lateral_offset_m": offset,
                    },
                }
            ],
        }
    )


def _cfg(lag: bool) -> FilterConfig:
    return FilterConfig(
        vehicle=VEH,
        barrier=BarrierConfig(r_h_m=10.0, lag_model=lag),
        goal=GoalConfig(cruise_mps=TOP_SPEED),
    )


def test_head_on_at_top_speed_lag_model_keeps_separation() -> None:
    sc = _encounter("head_on")
    lag = run_closed_loop(sc, _cfg(lag=True)).summary()
    assert lag["violations"] == 0
    assert lag["min_true_separation_m"] >= 10.0
    assert lag["reached_goal"]
    # Documented contrast: the same barrier assuming ṗ = u (no lag, no braking distance)
    # reacts too late for a vehicle that needs τ and a limited deceleration to respond. A
    # head-on on our path is now turned right 6 s ahead whatever the barrier (the
    # tie-break), so the contrast is shown 30° off head-on, outside the tie-break's cone.
    oblique = _encounter("crossing", angle=150.0)
    assert run_closed_loop(oblique, _cfg(lag=True)).summary()["violations"] == 0
    kin = run_closed_loop(oblique, _cfg(lag=False)).summary()
    assert kin["min_true_separation_m"] < 10.0
    assert kin["violations"] > 0


@pytest.mark.parametrize("angle", [30.0, 60.0, 90.0, 135.0])
def test_crossing_encounters_keep_separation(angle: float) -> None:
    summary = run_closed_loop(_encounter("crossing", angle=angle, speed=10.0), _cfg(True)).summary()
    assert summary["violations"] == 0
    assert summary["min_true_separation_m"] >= 10.0
    assert summary["reached_goal"]


def test_paper_scenario_with_perfect_knowledge() -> None:
    rec = run_closed_loop(load_scenario(DEFAULT_SCENARIO), load_config(DEFAULT_CONFIG).filter)
    s = rec.summary()
    assert s["reached_goal"]
    assert s["violations"] == 0
    assert (rec.protection_m > rec.r_min_m).all()
    assert s["interventions_steps"] > 0  # both intruders actually cross the path
    for ident in ("UAV-1", "UAV-2"):
        assert s["intruders"][ident]["min_true_separation_m"] < 1.0
