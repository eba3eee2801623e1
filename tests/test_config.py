from pathlib import Path

import pytest

from companion.config import (
    BarrierConfig,
    CompanionConfig,
    FilterConfig,
    load_config,
    load_section,
    redacted,
)
from companion.errors import ConfigError
from sim_bridge.scenario import load_scenario, parse_scenario
from tools.demo import DEFAULT_CONFIG

ROOT = Path(__file__).resolve().parent.parent


def test_unknown_key_is_named() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'barrier\.r_mni_m'"):
        load_section(FilterConfig, {"barrier": {"r_mni_m": 3.0}})


def test_the_command_hold_is_the_tick_period_not_a_key() -> None:
    """`VehicleConfig.hold_s` (the sampled-data certificate's hold) comes from
    daemon.tick_hz; written as a key it is refused by name, and the configuration the logs
    and tools write (`redacted`) loads again."""
    with pytest.raises(ConfigError, match=r"vehicle\.hold_s: .*daemon\.tick_hz"):
        load_section(CompanionConfig, {"vehicle": {"hold_s": 0.02}})
    cfg = load_config(ROOT / "configs" / "companion.toml")
    assert cfg.vehicle.hold_s == 0.0
    assert cfg.filter.vehicle.hold_s == pytest.approx(1.0 / cfg.daemon.tick_hz)
    assert load_section(CompanionConfig, redacted(cfg)) == cfg


def test_out_of_range_names_key_and_range() -> None:
    with pytest.raises(
        ConfigError, match=r"vehicle\.tau_s = -1\.0 is out of range; allowed \(0\.0, 2\.0\]"
    ):
        load_section(FilterConfig, {"vehicle": {"tau_s": -1.0}})


def test_wrong_type_and_choice() -> None:
    with pytest.raises(ConfigError, match=r"qp\.backend = 'osqp' is not one of"):
        load_section(FilterConfig, {"qp": {"backend": "osqp"}})
    with pytest.raises(ConfigError, match=r"barrier\.lag_model must be true or false"):
        load_section(FilterConfig, {"barrier": {"lag_model": 1}})
    with pytest.raises(ConfigError, match=r"barrier\.max_neighbors must be an integer"):
        load_section(FilterConfig, {"barrier": {"max_neighbors": 2.5}})


def test_inconsistent_sections_rejected() -> None:
    with pytest.raises(ConfigError, match="lag_model"):
        BarrierConfig(form="paper", lag_model=True)
    with pytest.raises(ConfigError, match="brake_accel_mps2"):
        load_section(FilterConfig, {"barrier": {"brake_accel_mps2": 4.8}})


def test_bundled_files_load() -> None:
    cfg = load_config(DEFAULT_CONFIG).filter
    assert cfg.barrier.r_h_m == pytest.approx(0.2)
    for path in sorted((ROOT / "configs" / "scenarios").glob("*.toml")):
        sc = load_scenario(path)
        assert sc.duration_s > 0
        assert len(sc.build_motions()) == len(sc.intruders)


def test_scenario_errors_name_the_key(tmp_path: Path) -> None:
    base = {
        "name": "x",
        "duration_s": 1.0,
        "own": {"start_ned_m": [0, 0, 0], "goal_ned_m": [1, 0, 0]},
    }
    bad_motion = base | {
        "intruder": [
            {
                "id": "a",
                "icao": 1,
                "motion": {
                    "kind": "straight",
                    "p0_ned_m": [0, 0, 0],
                    "v_ned_mps": [1, 0, 0],
                    "speeed": 2,
                },
            }
        ]
    }
    with pytest.raises(ConfigError, match=r"intruder\[0\]\.motion\.speeed"):
        parse_scenario(bad_motion)
    with pytest.raises(ConfigError, match=r"intruder\[0\]\.motion\.kind = 'teleport'"):
        parse_scenario(
            base | {"intruder": [{"id": "a", "icao": 1, "motion": {"kind": "teleport"}}]}
        )
    with pytest.raises(ConfigError, match=r"unknown key 'durration_s'"):
        parse_scenario(base | {"durration_s": 3})
    with pytest.raises(ConfigError, match=r"own\.start_ned_m must have 3 elements"):
        parse_scenario(base | {"own": {"start_ned_m": [0, 0], "goal_ned_m": [1, 0, 0]}})
    motion = {"kind": "straight", "p0_ned_m": [0, 0, 0], "v_ned_mps": [1, 0, 0]}
    other_sources = {
        r"intruder\[0\]\.also\[0\]\.announce = 'adsb': the aircraft is already heard on it": [
            {"announce": "adsb"}
        ],
        r"intruder\[0\]\.also\[0\]\.announce = 'radar' is not one of": [{"announce": "radar"}],
        r"unknown key intruder\[0\]\.also\[0\]\.'rate_hz'": [{"announce": "utm", "rate_hz": 1}],
        r"intruder\[0\]\.also\[0\]\.sysid must be in \[2, 255\]": [{"announce": "mavlink"}],
        r"intruder\[0\]\.also\[1\]\.announce = 'utm': the aircraft is already heard on it": [
            {"announce": "utm"},
            {"announce": "utm"},
        ],
        r"intruder\[0\]\.also\[0\]\.report\.rate_hz": [
            {"announce": "remote_id", "report": {"rate_hz": -1.0}}
        ],
        r"intruder\[0\]\.also\[0\]\.report: altitude_offset_m needs altitude_type = 'pressure'": [
            {"announce": "remote_id", "report": {"altitude_offset_m": 8.0}}
        ],
        r"also\[0\]\.report\.altitude_type = 'pressure': announce = 'utm' sends a geometric": [
            {"announce": "utm", "report": {"altitude_type": "pressure"}}
        ],
    }
    for match, also in other_sources.items():
        with pytest.raises(ConfigError, match=match):
            parse_scenario(
                base | {"intruder": [{"id": "a", "icao": 1, "motion": motion, "also": also}]}
            )
    ok = parse_scenario(
        base
        | {"intruder": [{"id": "a", "icao": 1, "motion": motion, "also": [{"announce": "utm"}]}]}
    )
    assert ok.intruders[0].track_ids == ("icao:000001", "utm:a")
    assert ok.intruders[0].also[0][1].seed == ok.intruders[0].report.seed + 1
    # A pressure altitude is the ADS-B source's; the same aircraft on UTM reports a height.
    qnh = {"altitude_type": "pressure", "altitude_offset_m": 24.0}
    both = parse_scenario(base | {"intruder": [{
        "id": "a", "icao": 1, "motion": motion, "report": qnh,
        "also": [{"announce": "utm"}, {"announce": "remote_id"}],
    }]})  # fmt: skip
    [(_, utm), (_, rid)] = both.intruders[0].also
    assert (utm.altitude_type, utm.altitude_offset_m) == ("geometric", 0.0)
    assert (rid.altitude_type, rid.altitude_offset_m) == ("pressure", 24.0)  # its barometer
    with pytest.raises(ConfigError, match=r"intruder\[0\]\.report\.altitude_type = 'pressure'"):
        parse_scenario(base | {"intruder": [
            {"id": "a", "sysid": 7, "announce": "mavlink", "motion": motion, "report": qnh}
        ]})  # fmt: skip
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(broken)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
