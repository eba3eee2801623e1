"""Monte Carlo campaigns: the small in-envelope campaign, replay by index, Ray, faults."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli import main
from companion.errors import ConfigError
from tests.conftest import ROOT
from tools.campaign import (
    FAULTS,
    CampaignSpec,
    generate,
    load_spec,
    method_config,
    run_campaign,
    run_encounter,
    write_outputs,
)

SMALL = ROOT / "configs" / "campaigns" / "small.toml"


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], list[Any]]:
    spec, cfg = load_spec(SMALL)
    rows = run_campaign(spec, cfg, workers=2)
    out = tmp_path_factory.mktemp("campaign")
    doc = write_outputs(out, spec, rows, 0.0, f"companion campaign --spec {SMALL} --out {out}")
    return out, doc, rows


@pytest.mark.slow
def test_small_campaign_keeps_separation_inside_the_envelope(
    small: tuple[Path, dict[str, Any], list[Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    out, doc, rows = small
    ours = doc["aggregate"]["methods"]["ours"]
    assert ours["encounters"] == 40  # every encounter of this spec is inside the envelope
    assert ours["conflicts"] >= 20  # and most would have lost separation without avoidance
    assert ours["violations"] == 0, [r for r in rows if r["method"] == "ours" and r["violation_s"]]
    assert ours["goal_rate"] >= 0.9
    assert ours["bad_setpoints"] == 0
    assert ours["bound_coverage_min"] >= 0.99
    assert {"campaign.json", "encounters.csv", "index.html", "min_separation.png"} <= {
        p.name for p in out.iterdir()
    }
    with capsys.disabled():  # the baselines' figures are shown, not asserted
        for method, fig in doc["aggregate"]["methods"].items():
            sys.stdout.write(
                f"\n{method:>11}: violations {fig['violations']}/{fig['encounters']}, goal rate "
                f"{fig['goal_rate']:.2f}, min sep/r_min {fig['min_sep_ratio_min']:.2f}, "
                f"time overhead p50 {fig['time_overhead_p50_s']:.1f} s"
            )


@pytest.mark.slow
def test_replay_of_the_worst_encounter_reproduces_its_figures(
    small: tuple[Path, dict[str, Any], list[Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, doc, rows = small
    worst = doc["worst"][0]["index"]
    assert (
        main(["campaign", "--spec", str(SMALL), "--replay", str(worst), "--out", str(tmp_path)])
        == 0
    )
    replayed = json.loads(capsys.readouterr().out)
    original = [r for r in rows if r["index"] == worst]
    for a, b in zip(original, replayed, strict=True):
        logs = b.pop("logs")
        assert json.loads(json.dumps(a, default=str)) == b  # exactly the same figures
        assert Path(logs["flight_log"]).exists() and Path(logs["truth"]).exists()
    summary = json.loads((tmp_path / "ours" / "summary.json").read_text())
    assert summary["min_true_separation_m"] == pytest.approx(replayed[0]["min_sep_m"], abs=1e-3)


@pytest.mark.slow
def test_ray_backend_flies_the_same_encounters(tmp_path: Path) -> None:
    spec, cfg = load_spec(SMALL)
    spec = dataclasses.replace(spec, encounters=2, methods=("ours", "cpa_switch"))
    local = run_campaign(spec, cfg, workers=1)
    on_ray = run_campaign(spec, cfg, backend="ray", address="local")
    assert on_ray == local


def test_spec_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nencounterz = 3\n')
    with pytest.raises(ConfigError, match="unknown key 'encounterz'"):
        load_spec(bad)
    bad.write_text('config = "../../configs/companion.toml"\n[classes]\nhead_on_x = 1.0\n')
    with pytest.raises(ConfigError, match="unknown class 'head_on_x'"):
        load_spec(bad)
    bad.write_text("[envelope]\nlatency_s = [1.0, 0.5]\n")
    with pytest.raises(ConfigError, match="latency_s"):
        load_spec(bad)
    with pytest.raises(ConfigError, match="unknown method"):
        CampaignSpec(methods=("ours", "magic"))


def test_generation_is_deterministic_and_labels_the_envelope() -> None:
    spec = CampaignSpec(encounters=50, classes=dict.fromkeys(["crossing", "converging"], 1.0))
    assert generate(spec, 7) == generate(spec, 7)
    assert generate(spec, 7) != generate(spec, 8)
    wide = dataclasses.replace(
        spec, sample=dataclasses.replace(spec.envelope, latency_s=(1.5, 2.0))
    )
    assert not any(generate(wide, i).in_envelope for i in range(10))
    assert all(generate(spec, i).in_envelope for i in range(10))


@pytest.mark.slow
@pytest.mark.parametrize("fault", FAULTS)
def test_fault_classes_keep_their_guarantees(
    fault: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """What the design guarantees is asserted: no setpoint from stale own state, every
    setpoint finite and in limits, the fallback when boxed in. Whether separation held under
    the report faults is shown (the campaign counts it)."""
    spec, cfg = load_spec(SMALL)
    spec = dataclasses.replace(spec, methods=("ours",), classes={fault: 1.0})
    row = run_encounter(spec, cfg, 3)[0]
    assert row["bad_setpoints"] == 0
    assert row["stale_setpoints"] == 0
    if fault in ("own_state_loss", "link_loss", "boxed_in", "clock_jump", "multi_source"):
        assert row["expected_held"], row
    if fault == "multi_source":
        assert row["merged_track_ticks"] > 0 and row["mixed_track_ticks"] == 0, row
    with capsys.disabled():
        sys.stdout.write(
            f"\n{fault}: expected held {row['expected_held']}, min sep {row['min_sep_m']:.1f} m"
        )


def test_model_mismatch_is_applied_and_never_handed_to_the_companion(tmp_path: Path) -> None:
    """The simulated vehicle flies the drawn τ and limits; the companion keeps its model.
    The simulated lag is measured from the simulator's own response, not read back."""
    from tools.sitl import Lockstep

    spec, cfg = load_spec(SMALL)
    assert spec.model_mismatch
    enc = next(
        e
        for e in (generate(spec, i) for i in range(40))
        if abs(e.params["tau_s"] - cfg.vehicle.tau_s) > 0.1
    )
    ls = Lockstep(enc.scenario, method_config(cfg, "ours", enc), tmp_path, record=False)
    assert ls.core.cfg.vehicle == cfg.vehicle  # the companion's model, untouched
    truth = ls.sim.limits
    assert truth.tau_s == pytest.approx(enc.params["tau_s"])
    assert truth.speed_hor_max_mps == pytest.approx(
        cfg.vehicle.speed_hor_max_mps * enc.params["speed_scale"]
    )
    # A small velocity step (no limit binds): v reaches 1 − 1/e of it after the true τ.
    veh = ls.sim.vehicle
    veh.state.v_ned_mps[:] = 0.0
    t, dt = 0.0, 0.001
    while veh.state.v_ned_mps[0] < (1.0 - 1.0 / np.e) * 0.2:
        veh.step(np.array([0.2, 0.0, 0.0]), dt)
        t += dt
    assert t == pytest.approx(enc.params["tau_s"], abs=0.01)
    assert abs(t - cfg.vehicle.tau_s) > 0.05
    off = dataclasses.replace(spec, model_mismatch=False)
    before = generate(off, enc.index)
    assert before.scenario.sim.vehicle_tau_s is None and before.tau_s == enc.params["tau_s"]
    assert before.scenario.own == enc.scenario.own  # the same encounter either way


PRESSURE = ROOT / "configs" / "campaigns" / "pressure.toml"


def test_pressure_altitudes_are_drawn_on_their_own_stream_within_the_stated_bound(
    tmp_path: Path,
) -> None:
    """The pressure spec flies the envelope spec's encounters, some intruders reporting a
    pressure altitude off the true height by at most the decoder's stated bound; one heard
    on a second source keeps its geometric height (the other source states a height)."""
    spec, cfg = load_spec(PRESSURE)
    plain = dataclasses.replace(spec, pressure_share=0.0)
    offsets: list[float] = []
    for i in range(60):
        enc, ref = generate(spec, i), generate(plain, i)
        assert [s.motion for s in enc.scenario.intruders] == [
            s.motion for s in ref.scenario.intruders
        ]
        assert enc.scenario.sim == ref.scenario.sim and enc.cls == ref.cls
        assert all(s.report.altitude_type == "geometric" for s in ref.scenario.intruders)
        mine = [
            s.report.altitude_offset_m
            for s in enc.scenario.intruders
            if s.report.altitude_type == "pressure"
        ]
        if mine:
            assert enc.params["altitude_offset_m"] == max(map(abs, mine))
        offsets += mine
    assert len(offsets) > 20 and min(offsets) < -15.0 and max(offsets) > 15.0
    assert max(map(abs, offsets)) <= cfg.traffic.pressure_altitude_extra_m
    both = dataclasses.replace(spec, classes={"multi_source": 1.0})
    heard_twice = [s for i in range(10) for s in generate(both, i).scenario.intruders]
    assert heard_twice and all(s.report.altitude_type == "geometric" for s in heard_twice)
    wide = tmp_path / "wide.toml"
    flight_config = ROOT / "configs" / "companion.toml"
    wide.write_text(
        PRESSURE.read_text()
        .replace('config = "../companion.toml"', f'config = "{flight_config}"')
        .replace("altitude_offset_m = [0.0, 30.0]", "altitude_offset_m = [0.0, 45.0]")
    )
    with pytest.raises(ConfigError, match="pressure_altitude_extra_m"):
        load_spec(wide)


@pytest.mark.slow
def test_a_drawn_pressure_altitude_encounter_keeps_the_true_separation() -> None:
    """Encounter 71 of the pressure spec: a climbing or descending intruder on a collision
    course (unmitigated: under r_min / 2) whose reports read 28.5 m off its true height,
    near the stated 30 m. Separation is the simulator's truth; the bound covers the true
    error at every tick and the mission still ends at its goal."""
    spec, cfg = load_spec(PRESSURE)
    (intruder,) = generate(spec, 71).scenario.intruders
    assert intruder.report.altitude_type == "pressure"
    assert abs(intruder.report.altitude_offset_m) > 25.0
    row = run_encounter(spec, cfg, 71)[0]
    assert row["conflict"] and row["nominal_min_sep_m"] < 0.5 * row["r_min_m"], row
    assert row["violation_s"] == 0.0 and row["min_sep_m"] >= row["r_min_m"], row
    assert row["bound_coverage"] == 1.0 and row["goal_reached"], row
