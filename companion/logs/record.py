"""The tick record: what one control tick decided and why, made once by `CompanionCore.tick`.

Read by the flight log (MCAP channel `/companion/tick`), the MQTT status, the live view, the
analysis, the replay and the campaign. Local NED frame, SI units (names carry them); every
`Vec3` is a 3-vector, or None when its quantity is unknown that tick. The record is plain
JSON-ready data (lists, not arrays), so that a log read back is the same type.
`TICK_SCHEMA`, the JSON Schema the MCAP and the live view register, is generated from
these types: the schema and the type cannot drift apart.
"""

from __future__ import annotations

import types
import typing
from typing import Annotated, Any, Literal, TypedDict, Union

Vec3 = list[float]
Action = Literal["pass", "filter", "softened", "brake", "none"]
EventKind = Literal[
    "commanding_start",
    "commanding_stop",
    "intervention_start",
    "intervention_end",
    "fallback_start",
    "fallback_end",
    "takeover_start",
    "takeover_end",
]


class TickEvent(TypedDict):
    """A transition during the tick (also published on MQTT `.../events`)."""

    kind: EventKind
    detail: str


class NeighborRecord(TypedDict):
    """One neighbor's estimate as the filter used it."""

    id: Annotated[
        str, "track id: icao:XXXXXX, sys:N, fleet:NAME, rid:ID or utm:ID (companion.core.tracks)"
    ]
    source: Annotated[str, "the source that last updated the track"]
    heard_as: Annotated[
        list[str], "identities whose reports the track fuses, its id first (one aircraft)"
    ]
    uas_id: Annotated[str, "declared UAS ID (Remote ID BASIC_ID, UTM); '' if none"]
    p_est_ned_m: Annotated[Vec3, "estimated position, local NED, m"]
    v_est_ned_mps: Annotated[Vec3, "estimated velocity, local NED, m/s"]
    bound_m: Annotated[float, "position-error bound b_i, m"]
    bound_vertical_m: Annotated[
        float, "the part of b_i that is vertical only (a pressure altitude's offset), m"
    ]
    h: Annotated[float | None, "AI-CBF value h_i (None: the row was not valid)"]
    active: Annotated[bool, "its row binds the QP"]


class ThreatRecord(TypedDict):
    """The most urgent neighbor (the one reported in MAVLink COLLISION)."""

    id: str
    level: Annotated[int, "MAV_COLLISION_THREAT_LEVEL: 0 none, 1 low, 2 high"]
    t_cpa_s: Annotated[float, "time to the closest point of approach, s"]
    d_cpa_hor_m: Annotated[float, "horizontal distance at the closest approach, m"]


class TickRecord(TypedDict):
    """One control tick of the drone safety companion (local NED, SI units)."""

    t_s: Annotated[float, "tick time, companion clock, s"]
    own_p_ned_m: Annotated[Vec3 | None, "own position at t_s (the filter's), local NED, m"]
    own_v_ned_mps: Annotated[Vec3 | None, "own velocity at t_s (the filter's), local NED, m/s"]
    commanding: Annotated[bool, "a setpoint was sent this tick"]
    not_ready: Annotated[str, "why no setpoint was sent ('' if sent)"]
    u_nom_ned_mps: Annotated[Vec3 | None, "nominal command, m/s"]
    u_cmd_ned_mps: Annotated[Vec3 | None, "filtered command sent, m/s"]
    action: Action
    qp_status: Annotated[str, "the main QP's status (not_run: no QP this tick)"]
    soft_status: Annotated[str, "the softened QP's status"]
    solve_time_us: Annotated[float, "QP solve time, µs"]
    compute_us: Annotated[float, "whole tick compute time, µs"]
    reason: Annotated[str, "why the filter acted as it did ('' on pass)"]
    violation_mps: Annotated[
        float | None,
        "worst barrier-row violation of the command sent, at the vehicle's saturated "
        "response (0: every row holds), m/s",
    ]
    neighbors: list[NeighborRecord]
    threat: ThreatRecord | None
    jitter_ms: Annotated[float, "tick start minus its schedule, ms (0 in lockstep)"]
    events: list[TickEvent]


def json_schema(cls: type[Any], title: str | None = None) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12 subset) of a TypedDict of this module."""
    hints = typing.get_type_hints(cls, include_extras=True)
    props = {name: _schema(hint) for name, hint in hints.items()}
    out: dict[str, Any] = {"type": "object", "properties": props, "required": list(hints)}
    if title is not None:
        out = {"title": title} | out
    doc = (cls.__doc__ or "").strip()
    return ({"description": doc} if doc else {}) | out


def _schema(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    if origin is Annotated:
        base, *extra = typing.get_args(hint)
        return _schema(base) | {"description": str(extra[0])}
    if origin is Literal:
        return {"enum": list(typing.get_args(hint))}
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        (only,) = args
        inner = _schema(only)
        kind = inner.get("type", "object")
        return inner | {"type": [kind, "null"]}
    if origin is list:
        (item,) = typing.get_args(hint)
        if item is float:  # every list of floats in the record is a Vec3
            return {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
        return {"type": "array", "items": _schema(item)}
    if isinstance(hint, type) and typing.is_typeddict(hint):
        return json_schema(hint)
    simple = {float: "number", int: "integer", bool: "boolean", str: "string"}
    return {"type": simple[hint]}


TICK_SCHEMA: dict[str, Any] = json_schema(TickRecord, "companion.Tick")
