"""Monte Carlo campaigns: the small in-envelope campaign, replay by index, Ray, faults, miss
distances, the nuisance figure and lead time, encounters that can happen."""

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
from sim_bridge.scenario import (
    IntruderSpec,
    OwnSpec,
    ReportModel,
    Scenario,
    SimSpec,
    StraightMotion,
)
from tests.conftest import ROOT
from tools.campaign import (
    BORN_OUTSIDE,
    FAULTS,
    TOO_CLOSE,
    CampaignSpec,
    Envelope,
    aggregate,
    birth_h_m,
    deviation_episodes,
    generate,
    load_spec,
    method_config,
    run_campaign,
    run_encounter,
    run_method,
    start_margins_m,
    write_outputs,
)
from tools.risk import clopper_pearson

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
def test_results_page_is_generated_from_campaign_json(
    small: tuple[Path, dict[str, Any], list[Any]], tmp_path: Path
) -> None:
    """`companion results`: the campaign's own figures and provenance, not copied by hand."""
    out, doc, _ = small
    page = tmp_path / "results.md"
    assert main(["results", str(out / "campaign.json"), "--out", str(page)]) == 0
    text = page.read_text()
    ours = doc["aggregate"]["methods"]["ours"]
    row = next(line for line in text.splitlines() if line.startswith("| ours |"))
    assert f"| {ours['encounters']} | {ours['violations']} (" in row
    assert f"{100 * ours['goal_rate']:.1f} %" in row
    assert doc["code"] in text and doc["command"] in text
    assert len([ln for ln in text.splitlines() if ln.startswith("| ")]) == 1 + len(
        doc["aggregate"]["methods"]
    )
    (tmp_path / "bad.json").write_text('{"rows": [{"x": 1}]}')
    assert main(["results", str(tmp_path / "bad.json"), "--out", str(page)]) == 2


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


# -- issue 36: miss distances, the nuisance figure and lead time, encounters that can happen
ENVELOPE = ROOT / "configs" / "campaigns" / "envelope.toml"
BACKGROUND = ROOT / "configs" / "campaigns" / "background.toml"


def _flat(obj: Any) -> list[str]:
    """Every number of `obj` (dataclasses, containers) exactly, as float.hex."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [v for f in dataclasses.fields(obj) for v in _flat(getattr(obj, f.name))]
    if isinstance(obj, dict):
        return [v for k in sorted(obj) for v in [str(k), *_flat(obj[k])]]
    if isinstance(obj, list | tuple):
        return [v for x in obj for v in _flat(x)]
    if isinstance(obj, bool | str) or obj is None:
        return [str(obj)]
    return [float(obj).hex()]


def _fingerprint(encounters: list[Any]) -> str:
    import hashlib

    parts: list[str] = []
    for e in encounters:
        sc = e.scenario
        parts += [e.cls, *_flat((sc.own.start_ned_m, sc.own.goal_ned_m, sc.sim.wind_ned_mps))]
        parts += _flat((sc.sim.seed, e.params, e.meet_time_s, e.cruise_mps))
        for s in sc.intruders:
            r = s.report
            parts += [s.id, s.motion_kind, *_flat(s.motion)]
            parts += _flat((r.rate_hz, r.latency_s, r.pos_noise_m, r.dropout, r.velocity_valid))
            parts += _flat(r.seed)
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def test_encounters_without_a_miss_distance_are_those_drawn_before_it() -> None:
    """The first 30 encounters of the envelope spec, drawn unchecked, are bit for bit those
    of the generator before miss distances and the start check (its fingerprint, taken
    then); checked, an encounter whose first draw can happen is that same draw."""
    spec, cfg = load_spec(ENVELOPE)
    raw = [generate(spec, i) for i in range(30)]
    assert _fingerprint(raw) == "42e11c1e67a4281ec371984768fad3b7302285ffbfa99fb4efbb2d5d260b8ec6"
    checked = [generate(spec, i, cfg=cfg) for i in range(30)]
    kept = [c for c, r in zip(checked, raw, strict=True) if not c.rejected_draws]
    assert 20 < len(kept) < 30  # some are drawn again (overtaking from behind, mostly)
    assert all(c == r for c, r in zip(checked, raw, strict=True) if not c.rejected_draws)
    assert all("miss_distance_m" not in e.params for e in raw)


def _unmitigated_cpa(enc: Any) -> tuple[float, float, float, bool]:
    """Horizontal miss (m), its time (s), the vertical offset then (m) and the side (left
    of the relative velocity) of the single straight intruder against the own vehicle
    flying its mission straight at its speed, reaching the generator's meeting point
    (cruise × (t_meet − 1.5 s) along the mission) at the meeting time."""
    own = enc.scenario.own
    start, goal = np.array(own.start_ned_m), np.array(own.goal_ned_m)
    fwd = (goal - start) / np.linalg.norm(goal - start)
    v_own = fwd * enc.cruise_mps
    meet = start + v_own * max(enc.meet_time_s - 1.5, 1.0)
    (intruder,) = enc.scenario.intruders
    p0, v = np.array(intruder.motion.p0_ned_m), np.array(intruder.motion.v_ned_mps)
    rel0 = p0 - (meet - v_own * enc.meet_time_s)  # relative position at t = 0
    w = v - v_own
    t_cpa = -float(rel0[:2] @ w[:2]) / float(w[:2] @ w[:2])
    rel = rel0 + w * t_cpa
    left = w[0] * rel[1] - w[1] * rel[0] > 0.0
    return float(np.hypot(rel[0], rel[1])), t_cpa, float(rel[2]), bool(left)


def test_a_drawn_miss_distance_is_the_unmitigated_closest_approach() -> None:
    """With miss_distance_m, the straight intruder passes the own vehicle's straight path at
    exactly the drawn horizontal miss, at the meeting time, on either side; every other
    draw of the encounter is that of the same spec without the key (its own stream)."""
    spec, cfg = load_spec(BACKGROUND)
    assert spec.envelope.miss_distance_m == (20.0, 80.0)
    assert set(spec.classes) == {"head_on", "crossing", "overtaking", "vertical"}
    plain = dataclasses.replace(
        spec, envelope=dataclasses.replace(spec.envelope, miss_distance_m=None)
    )
    misses, sides = [], set()
    for i in range(60):
        enc, ref = generate(spec, i), generate(plain, i)
        miss, t_cpa, _, left = _unmitigated_cpa(enc)
        assert miss == pytest.approx(enc.params["miss_distance_m"], abs=1e-6), i
        assert t_cpa == pytest.approx(enc.meet_time_s, abs=1e-6), i
        assert enc.in_envelope
        misses.append(miss)
        (a,), (b,) = enc.scenario.intruders, ref.scenario.intruders
        assert a.motion.v_ned_mps == b.motion.v_ned_mps and a.report == b.report
        assert (enc.cls, enc.scenario.own, enc.scenario.sim) == (
            ref.cls,
            ref.scenario.own,
            ref.scenario.sim,
        )
        assert {k: v for k, v in enc.params.items() if k != "miss_distance_m"} == ref.params
        sides.add(left)
    assert min(misses) >= 20.0 and max(misses) <= 80.0
    assert min(misses) < 30.0 and max(misses) > 70.0 and sides == {True, False}
    # ... and without the key, the lateral offset of before: a miss under 0.8 r_min
    assert all(_unmitigated_cpa(generate(plain, i))[0] < 8.0 + 1e-6 for i in range(20))
    # every background encounter can happen; those refused were drawn again
    assert all(
        min(start_margins_m(generate(spec, i, cfg=cfg).scenario, cfg)) >= 0 for i in range(30)
    )


def test_a_drawn_vertical_miss_sets_the_height_difference_at_closest_approach() -> None:
    spec, _ = load_spec(BACKGROUND)
    both = dataclasses.replace(
        spec, envelope=dataclasses.replace(spec.envelope, vertical_miss_m=(5.0, 15.0))
    )
    heights = []
    for i in range(30):
        enc = generate(both, i)
        miss, _, dz, _ = _unmitigated_cpa(enc)
        assert miss == pytest.approx(enc.params["miss_distance_m"], abs=1e-6)
        assert abs(dz) == pytest.approx(enc.params["vertical_miss_m"], abs=1e-6)
        heights.append(dz)
        # the horizontal draw is that of the spec without the vertical key
        assert enc.params["miss_distance_m"] == generate(spec, i).params["miss_distance_m"]
    assert min(map(abs, heights)) >= 5.0 and max(map(abs, heights)) <= 15.0
    assert min(heights) < 0.0 < max(heights)


def test_the_envelope_bounds_a_miss_distance_only_when_it_states_one(tmp_path: Path) -> None:
    assert Envelope().contains({"miss_distance_m": 500.0, "vertical_miss_m": 1.0})
    box = Envelope(miss_distance_m=(20.0, 80.0))
    assert box.contains({"miss_distance_m": 20.0}) and not box.contains({"miss_distance_m": 85.0})
    with pytest.raises(ConfigError, match="miss_distance_m"):
        Envelope(miss_distance_m=(-5.0, 10.0))
    with pytest.raises(ConfigError, match="vertical_miss_m"):
        Envelope(vertical_miss_m=(10.0, 5.0))
    bad = tmp_path / "bad.toml"
    bad.write_text(
        f'config = "{ROOT / "configs" / "companion.toml"}"\n[envelope]\nmiss_distance_m = [1.0]\n'
    )
    with pytest.raises(ConfigError, match="miss_distance_m"):
        load_spec(bad)


def test_start_margin_is_distance_less_what_reacting_from_rest_needs() -> None:
    """An intruder 100 m north closing at 5 m/s on ADS-B: c = 5 + ε_v; needed
    r_h + adsb_accuracy + (δ + τ) c + c²/(2 a_b). Also heard on MAVLink, its better accuracy
    counts; one flying away closes at ε_v only."""
    _, cfg = load_spec(ENVELOPE)
    bar, tr = cfg.barrier, cfg.traffic
    own = OwnSpec((0.0, 0.0, -50.0), (200.0, 0.0, -50.0))
    report = ReportModel()

    def scenario(v_north: float, also: tuple[Any, ...] = ()) -> Scenario:
        motion = StraightMotion((100.0, 0.0, -50.0), (v_north, 0.0, 0.0))
        return Scenario(
            "t",
            10.0,
            0.02,
            own,
            (IntruderSpec("I0", "straight", motion, report, also=also),),
            SimSpec(),
        )

    def need(c: float, b0: float) -> float:
        return bar.r_h_m + b0 + cfg.vehicle.tau_s * c + c * c / (2.0 * bar.brake_hor_mps2)

    c = 5.0 + bar.velocity_error_mps
    (m,) = start_margins_m(scenario(-5.0), cfg)
    assert m == pytest.approx(100.0 - need(c, tr.adsb_accuracy_m))
    (m2,) = start_margins_m(scenario(-5.0, (("mavlink", report),)), cfg)
    assert m2 == pytest.approx(100.0 - need(c, min(tr.adsb_accuracy_m, tr.cooperative_accuracy_m)))
    (m3,) = start_margins_m(scenario(5.0), cfg)
    assert m3 == pytest.approx(100.0 - need(bar.velocity_error_mps, tr.adsb_accuracy_m))
    (m4,) = start_margins_m(scenario(-40.0), cfg)
    assert m4 < 0.0  # 100 m at 40 m/s cannot be flown safely from rest
    # A reaction delay δ (shield mode's takeover) is flown at the closing speed first.
    late = dataclasses.replace(cfg, barrier=dataclasses.replace(bar, reaction_delay_s=0.5))
    (m5,) = start_margins_m(scenario(-5.0), late)
    assert m5 == pytest.approx(m - 0.5 * c)
    # Two intruders: the rows plan the crowded deceleration, and so does the margin.
    crowded = bar.brake_accel_hor_crowded_mps2
    assert crowded is not None and crowded < bar.brake_hor_mps2
    two = dataclasses.replace(scenario(-5.0), intruders=scenario(-5.0).intruders * 2)
    want = (
        100.0
        - need(c, tr.adsb_accuracy_m)
        - c * c / 2.0 * (1.0 / crowded - 1.0 / bar.brake_hor_mps2)
    )
    assert start_margins_m(two, cfg) == pytest.approx([want, want])


def test_draws_that_cannot_happen_are_drawn_again_in_their_class() -> None:
    """Envelope spec: a draw whose intruder starts too close for the own vehicle to react
    from rest (overtaking from behind, mostly) is drawn again, keeping its class; the count
    is recorded. A loitering intruder circling near the own start (a slow own vehicle: the
    meeting point is close) is refused the same way."""
    spec, cfg = load_spec(ENVELOPE)
    redrawn = []
    reasons = {f"{c}: {why}" for c in spec.classes for why in (TOO_CLOSE, BORN_OUTSIDE)}
    for i in range(40):
        enc, raw = generate(spec, i, cfg=cfg), generate(spec, i)
        assert min(start_margins_m(enc.scenario, cfg)) >= 0.0
        assert min(birth_h_m(enc.scenario, cfg)) >= 0.0
        assert enc.cls == raw.cls and enc == generate(spec, i, cfg=cfg)
        if enc.rejected_draws:
            assert (
                min(start_margins_m(raw.scenario, cfg)) < 0.0
                or min(birth_h_m(raw.scenario, cfg)) < 0.0
            )
            assert set(enc.rejected_draws) <= reasons and all(
                k.startswith(f"{enc.cls}: ") for k in enc.rejected_draws
            )
            assert enc.scenario != raw.scenario and enc.in_envelope
            redrawn.append(enc.cls)
        else:
            assert enc == raw
    assert redrawn and redrawn.count("overtaking") >= len(redrawn) / 2, redrawn
    slow = dataclasses.replace(
        spec,
        classes={"loitering": 1.0},
        sample=dataclasses.replace(spec.envelope, own_speed_mps=(1.0, 1.5)),
    )
    near = [generate(slow, i) for i in range(40)]
    own = np.array(near[0].scenario.own.start_ned_m)
    dists = [
        float(np.linalg.norm(m.p_ned_m - own)) for e in near for m in e.scenario.build_motions()
    ]
    assert min(dists) < 10.0  # the offender: a loiterer starting within r_min of the start
    fixed = [generate(slow, i, cfg=cfg) for i in range(40)]
    assert sum(bool(e.rejected_draws) for e in fixed) >= 5
    assert all(min(start_margins_m(e.scenario, cfg)) >= 0.0 for e in fixed)
    assert all(e.cls == "loitering" for e in fixed)


@pytest.mark.parametrize("index", [50, 164])
def test_a_draw_first_reported_outside_its_certificate_is_drawn_again(
    index: int, tmp_path: Path
) -> None:
    """Background spec: an intruder far enough to react to by physics (`start_margins_m`)
    may still be first reported outside its certificate, the bound it is born with being
    the companion's (k σ of ADS-B's assumed 15 m, the hidden half-second, its growth at
    k σ_V or, without a velocity, at the speed bound of 13 m/s). Nothing certified can
    start there; such a draw is refused (`birth_h_m` < 0) and drawn again. Flown, the
    refused draw's first recorded h is below 0 (within 2 m of the prediction) and the
    redrawn one's is not. A fault class starts where it was drawn (boxed_in, inside)."""
    from tools.sitl import Lockstep

    spec, cfg = load_spec(BACKGROUND)
    raw, enc = generate(spec, index), generate(spec, index, cfg=cfg)
    assert min(start_margins_m(raw.scenario, cfg)) >= 0.0
    assert enc.rejected_draws.get(f"{enc.cls}: {BORN_OUTSIDE}", 0) >= 1

    def first_h(e: Any) -> float:
        ls = Lockstep(e.scenario, method_config(cfg, "ours", e), tmp_path, record=False)
        for _ in range(round(5.0 / ls.dt)):
            ls.step()
            assert ls.last_record is not None
            nbs = ls.last_record["neighbors"]
            if nbs and nbs[0]["h"] is not None:
                return float(nbs[0]["h"])
        raise AssertionError("no track in 5 s")

    boxed = dataclasses.replace(spec, classes={"boxed_in": 1.0})  # a fault class: not checked
    assert min(birth_h_m(generate(boxed, 3, cfg=cfg).scenario, cfg)) < 0.0
    predicted = birth_h_m(raw.scenario, cfg)[0]
    assert predicted < 0.0 and first_h(raw) < 0.0
    assert abs(first_h(raw) - predicted) <= 2.0
    assert birth_h_m(enc.scenario, cfg)[0] >= 0.0 and first_h(enc) >= 0.0


def test_deviation_episodes_are_held_deviations_only() -> None:
    dt = 0.02
    flags = [False] * 10 + [True] * 49 + [False] * 5 + [True] * 50 + [False] + [True] * 80
    times = [dt * (k + 1) for k in range(len(flags))]
    count, first = deviation_episodes(times, flags, dt)
    assert count == 2  # 0.98 s is not held long enough; 1.0 s and 1.6 s are
    assert first == pytest.approx(times[10 + 49 + 5])
    assert deviation_episodes(times, [False] * len(times), dt) == (0, None)
    assert deviation_episodes(times[:50], [True] * 50, dt) == (1, times[0])


def test_nuisance_rate_is_the_share_of_clear_passes_with_a_deviation() -> None:
    """Clear passes are the encounters that flown deaf keep ≥ 3 r_min; the old figure (any
    intervention on a non-conflict) keeps its own name."""
    nominal = [5.0, 20.0, 29.9, 30.0, 45.0, 60.0, 80.0, 90.0]
    episodes = [2, 1, 1, 1, 0, 2, 0, 0]
    interventions = [1, 1, 0, 1, 1, 1, 0, 0]
    leads = [8.0, 6.0, 4.0, 2.0, None, 10.0, None, None]
    rows = [
        {
            "index": i, "class": "head_on", "method": "ours", "in_envelope": True,
            "min_sep_m": max(n, 12.0), "min_sep_ratio": max(n, 12.0) / 10.0, "r_min_m": 10.0,
            "nominal_min_sep_m": n, "conflict": n < 10.0, "violation_s": 0.0,
            "goal_reached": True, "time_overhead_s": 0.0, "path_overhead": 0.0,
            "interventions": a, "intervention_total_s": float(a), "bound_coverage": 1.0,
            "bad_setpoints": 0, "qp_status": {}, "actions": {"pass": 1},
            "deviation_episodes": e, "lead_time_s": lead,
        }
        for i, (n, e, a, lead) in enumerate(
            zip(nominal, episodes, interventions, leads, strict=True)
        )
    ]  # fmt: skip
    m = aggregate(rows, ("ours",))["methods"]["ours"]
    assert m["clear_passes"] == 5  # 30, 45, 60, 80, 90 m
    assert m["nuisance_rate"] == pytest.approx(2 / 5)  # deviations at 30 m and at 60 m
    assert m["nuisance_rate_ci"] == pytest.approx(list(clopper_pearson(2, 5)))
    assert m["intervened_non_conflicts_rate"] == pytest.approx(4 / 7)
    assert m["lead_time_p50_s"] == pytest.approx(6.0)
    assert m["lead_time_p95_s"] == pytest.approx(float(np.percentile([8, 6, 4, 2, 10], 95)))
    none = aggregate([r | {"nominal_min_sep_m": 12.0} for r in rows], ("ours",))["methods"]["ours"]
    assert none["clear_passes"] == 0 and none["nuisance_rate"] is None
    assert none["nuisance_rate_ci"] is None


@pytest.mark.slow
def test_a_background_encounter_reports_its_deviation_and_lead_time(tmp_path: Path) -> None:
    """Background encounter 55 (head on, 78 m unmitigated miss): the nominal run's closest
    approach comes at the drawn miss near the meeting time; `ours` deviates first well
    before it. (Encounter 0, a head-on 25.6 m clear, was this test's case until the
    flight configuration planned 3.0 m/s² for a neighbor alone: now it is left alone;
    this one, ours' deviation on a clear pass, is a nuisance the campaign counts.)
    An envelope encounter drawn again reports its refused draws in campaign.json, and
    encounters.csv carries the new columns."""
    spec, cfg = load_spec(BACKGROUND)
    spec = dataclasses.replace(spec, methods=("ours",))
    enc = generate(spec, 55, cfg=cfg)
    assert enc.cls == "head_on"
    (row,) = run_encounter(spec, cfg, 55)
    assert row["nominal_min_sep_m"] == pytest.approx(enc.params["miss_distance_m"], abs=3.0)
    assert abs(row["nominal_cpa_t_s"] - enc.meet_time_s) < 1.5
    assert row["deviation_episodes"] >= 1 and row["first_deviation_t_s"] is not None
    assert row["lead_time_s"] == pytest.approx(row["nominal_cpa_t_s"] - row["first_deviation_t_s"])
    assert row["lead_time_s"] > 0.0 and row["rejected_draws"] == {}
    env, _ = load_spec(ENVELOPE)
    env = dataclasses.replace(env, encounters=1, methods=("ours",))
    index = next(i for i in range(40) if generate(env, i, cfg=cfg).rejected_draws)
    (again,) = run_encounter(env, cfg, index)
    doc = write_outputs(tmp_path, env, [again, row | {"method": "other"}], 0.0, "test")
    saved = json.loads((tmp_path / "campaign.json").read_text())
    assert saved["rejected_draws"] == doc["rejected_draws"] == again["rejected_draws"] != {}
    header = (tmp_path / "encounters.csv").read_text().splitlines()[0].split(",")
    assert {"lead_time_s", "deviation_episodes", "nominal_min_sep_m"} <= set(header)


@pytest.mark.slow
def test_overtaken_from_behind_with_hard_braking_holds_with_sideways_escape() -> None:
    """Issue 36: envelope encounter 865 as drawn before the start check (overtaken from
    behind, model mismatch). With the horizontal candidate braking at 3 m/s², braking along
    the line of sight alone lost separation (6.2 m for 7.7 s: why the flight configuration
    braked at 1.5); with the half-plane candidates the vehicle escapes sideways and the
    simulator's truth stays ≥ r_min."""
    spec, base = load_spec(ENVELOPE)
    enc = generate(spec, 865)  # no configuration: the draw as it was
    assert enc.cls == "overtaking"

    def flown(escape_directions: int) -> dict[str, Any]:
        bar = dataclasses.replace(
            base.barrier, brake_accel_hor_mps2=3.0, escape_directions=escape_directions
        )
        return run_method(enc, dataclasses.replace(base, barrier=bar), "ours")

    old = flown(0)
    assert old["violation_s"] > 0
    new = flown(16)
    assert new["violation_s"] == 0.0 and new["min_sep_m"] >= base.barrier.r_h_m


@pytest.mark.slow
def test_eight_converging_intruders_are_escaped_with_the_crowd_rule() -> None:
    """Envelope encounter 880: eight intruders converging on our path, no velocity in their
    reports. Planning 3.0 m/s² for every row, with rows for the 0.3 s lag alone, lost
    separation (8.98 m for 1.04 s, measured): the rows bind late and together, and their
    escapes do not fit one acceleration. (With the lag interval and no crowd rule the truth
    keeps 12.0 m: barely.) With the flight configuration's crowd rule (1.5 where two or
    more are near and it still certifies) the simulator's truth stays ≥ r_min (28.8 m)."""
    spec, base = load_spec(ENVELOPE)
    enc = generate(spec, 880, cfg=base)
    assert enc.cls == "converging" and len(enc.scenario.intruders) == 8
    assert base.barrier.brake_accel_hor_crowded_mps2 is not None
    flat = dataclasses.replace(base.barrier, brake_accel_hor_crowded_mps2=None)
    exact = dataclasses.replace(base.vehicle, tau_min_s=None, tau_max_s=None)
    old = run_method(enc, dataclasses.replace(base, barrier=flat, vehicle=exact), "ours")
    assert old["violation_s"] > 0
    new = run_method(enc, base, "ours")
    assert new["violation_s"] == 0.0 and new["min_sep_m"] >= base.barrier.r_h_m


@pytest.mark.slow
def test_a_vehicle_slower_than_its_model_beside_a_slower_intruder_is_never_softened() -> None:
    """Envelope encounter 510 (a vertical encounter, one intruder at 4.4 m/s, slower than our
    4.8, reports with velocity at 4 Hz; the simulated vehicle's lag 0.41 s against the 0.3 s
    the companion plans with). Rows for the 0.3 s lag alone promise the slower vehicle more
    than it delivers: h ran below zero as the rows bound and 93 ticks were SOFTENED
    (measured). With the flight configuration's lag interval (0.2-0.5 s: `tau_min_s`,
    `tau_max_s`) the rows ask what the slowest lag needs: no softened tick, the truth
    ≥ r_min."""
    spec, base = load_spec(ENVELOPE)
    enc = generate(spec, 510, cfg=base)
    assert enc.cls == "vertical" and len(enc.scenario.intruders) == 1
    assert enc.params["intruder_speed_mps"] < enc.params["own_speed_mps"]
    assert (base.vehicle.tau_lo_s, base.vehicle.tau_s, base.vehicle.tau_hi_s) == (0.2, 0.3, 0.5)
    exact = dataclasses.replace(base.vehicle, tau_min_s=None, tau_max_s=None)
    old = run_method(enc, dataclasses.replace(base, vehicle=exact), "ours")
    assert old["actions"].get("softened", 0) > 0
    new = run_method(enc, base, "ours")
    assert new["actions"].get("softened", 0) == 0
    assert new["violation_s"] == 0.0 and new["min_sep_m"] >= base.barrier.r_h_m


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [1.0, 3.0])
def test_a_slow_crossing_neighbor_is_passed_not_flown_beside(alpha: float) -> None:
    """Envelope encounter 368 (a 4.6 m/s crossing, model mismatch): while the row choice
    refused candidates the vehicle could not open along faster than the neighbor closes
    *plus its bound grows*, a slow neighbor's line of sight was refused whenever the bound
    grew fast (ḃ ≈ 7 m/s after a report); the vehicle flew beside it on a half-plane for
    40 s, 200 m off its path, and missed the goal (measured). Against the estimate's speed
    alone the line of sight is held: the goal is reached, the truth ≥ r_min."""
    spec, base = load_spec(ENVELOPE)
    enc = generate(spec, 368, cfg=base)
    assert enc.cls == "crossing"
    cfg = dataclasses.replace(base, barrier=dataclasses.replace(base.barrier, alpha_per_s=alpha))
    row = run_method(enc, cfg, "ours")
    assert row["goal_reached"]
    assert row["violation_s"] == 0.0 and row["min_sep_m"] >= base.barrier.r_h_m
