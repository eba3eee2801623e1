"""The tick record's type, the JSON Schema generated from it, and the MCAP that carries both."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema  # type: ignore[import-untyped]
import pytest
from mcap.reader import make_reader

from companion.config import CompanionConfig
from companion.logs.flightlog import flight_parts, read_ticks
from companion.logs.record import TICK_SCHEMA
from sim_bridge.scenario import load_scenario
from tests.conftest import SCENARIOS
from tools.sitl import run_lockstep


def test_schema_requires_every_field_of_the_type_and_refuses_a_wrong_one() -> None:
    nb = TICK_SCHEMA["properties"]["neighbors"]["items"]
    assert {"t_s", "u_cmd_ned_mps", "neighbors", "jitter_ms", "events"} <= set(
        TICK_SCHEMA["required"]
    )
    assert nb["properties"]["h"]["type"] == ["number", "null"]
    assert nb["properties"]["bound_m"]["type"] == "number"
    assert TICK_SCHEMA["properties"]["own_p_ned_m"]["maxItems"] == 3
    jsonschema.Draft202012Validator.check_schema(TICK_SCHEMA)


def test_a_lockstep_flights_records_match_the_schema_its_mcap_carries(tmp_path: Path) -> None:
    """Every record a real flight wrote validates against the schema read back from the
    file (not from the module); a record that lost a field or a unit-bearing vector would
    not."""
    sc = load_scenario(SCENARIOS / "head_on.toml")
    run_lockstep(sc, CompanionConfig(), tmp_path)
    (part,) = flight_parts(next(tmp_path.rglob("*.mcap")))
    with part.open("rb") as f:
        schemas = {s.name: s for s in make_reader(f).get_summary().schemas.values()}  # type: ignore[union-attr]
    carried = json.loads(schemas["companion.Tick"].data)
    assert carried == TICK_SCHEMA
    ticks = read_ticks(part)
    assert len(ticks) > 100 and any(t["neighbors"] for t in ticks)
    assert any(t["threat"] is not None for t in ticks)
    validator = jsonschema.Draft202012Validator(carried)
    for tick in ticks:
        validator.validate(tick)
    broken = dict(ticks[-1])
    del broken["jitter_ms"]
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(broken)
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(dict(ticks[-1]) | {"u_cmd_ned_mps": [0.0, 1.0]})
