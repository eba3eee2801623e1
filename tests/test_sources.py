"""The traffic-source table (`companion.sources`): every reader agrees with it."""

import dataclasses
import json
import typing
from pathlib import Path

import pytest

from companion.config import TrafficConfig
from companion.core import tracks
from companion.sources import PRESSURE_ALTITUDE, SIMULATED, SOURCES
from sim_bridge.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[1]
TRAFFIC = {f.name: f for f in dataclasses.fields(TrafficConfig)}


@pytest.mark.parametrize("name", list(SOURCES))
def test_each_source_names_keys_the_configuration_has(name: str) -> None:
    src = SOURCES[name]
    assert src.name == name
    keys = (src.accuracy_key, src.velocity_accuracy_key, src.speed_key)
    for key, kind in ((src.enable, "bool"), *((k, "float") for k in keys)):
        if key:
            assert TRAFFIC[key].type == kind, key
    assert src.track_kind in typing.get_args(tracks.Kind)


def test_every_switch_accuracy_and_speed_bound_of_the_configuration_is_a_sources() -> None:
    """A key the table does not name is a source the readers would not know."""
    named = {
        k
        for s in SOURCES.values()
        for k in (s.enable, s.accuracy_key, s.velocity_accuracy_key, s.speed_key)
    }
    switches = {n for n, f in TRAFFIC.items() if f.type == "bool"}
    per_source = {
        n for n in TRAFFIC if n.endswith(("_speed_max_mps", "_accuracy_m", "_accuracy_mps"))
    }
    extra = {"adsb_uav_speed_max_mps"}  # ADS-B's UAV category: `TrafficConfig.speed_max`
    assert switches | per_source - extra == named - {""}


def test_the_deaf_configuration_hears_no_source() -> None:
    deaf = TrafficConfig().deaf()
    assert not any(getattr(deaf, s.enable) for s in SOURCES.values() if s.enable)


def test_the_status_schema_names_the_same_sources() -> None:
    schema = json.loads((ROOT / "docs" / "schemas" / "status.schema.json").read_text())
    neighbor = schema["properties"]["neighbors"]["items"]["properties"]
    assert sorted(neighbor["source"]["enum"]) == sorted(SOURCES)


@pytest.mark.parametrize("announce", SIMULATED)
def test_the_simulator_announces_an_intruder_on_every_simulated_source(announce: str) -> None:
    report = {"altitude_type": "pressure"} if announce in PRESSURE_ALTITUDE else {}
    sc = parse_scenario({
        "name": "one", "duration_s": 1.0,
        "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [100, 0, -50]},
        "intruder": [{
            "id": "X1", "icao": 0xABC123, "sysid": 7, "announce": announce, "report": report,
            "motion": {"kind": "straight", "p0_ned_m": [50, 0, -50], "v_ned_mps": [0, 0, 0]},
        }],
    })  # fmt: skip
    kind, _ = tracks.parse(sc.intruders[0].track_id)
    assert kind == SOURCES[announce].track_kind
