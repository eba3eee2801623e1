"""Traffic sources: the one table of what the companion hears neighbors on (issue 35).

Each source names its `NeighborReport.source` value, the message it arrives in, the kind
of track identity it gives (`companion.core.tracks`), the `TrafficConfig` keys that switch
it and state its accuracies and speed bound, what its accuracy means, and whether the
simulator can announce an intruder on it and whether a pressure altitude can come in it. The
configuration, the codec's switches, the status schema's enum, the simulator's scenarios
and the campaign's deaf baseline read this table, so adding a source starts here
(docs/design.md §5). Pure data: no I/O, no imports of the product.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Source:
    """One traffic source."""

    name: str  # `NeighborReport.source`, the status record's and schema's value
    message: str  # what its reports arrive in
    track_kind: str  # `companion.core.tracks` kind of the identities it names
    # The `TrafficConfig` keys: the boolean that switches it ("": switched elsewhere, the
    # fleet feed by `mqtt.fleet`), its configured 95 % accuracy ("": its reports state
    # theirs) and its speed bound.
    enable: str
    accuracy_key: str
    velocity_accuracy_key: str  # its configured 95 % velocity accuracy ("": its reports')
    speed_key: str
    accuracy: str  # what `NeighborReport.accuracy_m` is for it
    simulated: bool  # `sim_bridge` scenarios can announce an intruder on it
    pressure_altitude: bool = False  # its message can carry a pressure altitude


SOURCES: dict[str, Source] = {
    s.name: s
    for s in (
        Source(
            "adsb", "ADSB_VEHICLE", "icao", "adsb", "adsb_accuracy_m",
            "adsb_velocity_accuracy_mps", "adsb_speed_max_mps",
            "configured: ADSB_VEHICLE carries no NACp", True, True,
        ),
        Source(
            "mavlink", "GLOBAL_POSITION_INT of another system", "sys", "cooperative",
            "cooperative_accuracy_m", "cooperative_velocity_accuracy_mps",
            "cooperative_speed_max_mps", "configured", True,
        ),
        Source(
            "remote_id", "OPEN_DRONE_ID_LOCATION (+ BASIC_ID)", "rid", "remote_id",
            "remote_id_accuracy_m", "remote_id_velocity_accuracy_mps", "remote_id_speed_max_mps",
            "its accuracy enums; configured where they say unknown", True, True,
        ),
        Source(
            "utm", "UTM_GLOBAL_POSITION", "utm", "utm", "utm_accuracy_m",
            "utm_velocity_accuracy_mps", "utm_speed_max_mps",
            "its h_acc as a 95 % radius; configured where it is 0", True,
        ),
        Source(
            "mqtt", "the fleet feed (MQTT)", "fleet", "", "", "", "cooperative_speed_max_mps",
            "the sender's own; mqtt.fleet_accuracy_m where it states none", False,
        ),
    )
}  # fmt: skip

SIMULATED = tuple(s.name for s in SOURCES.values() if s.simulated)
PRESSURE_ALTITUDE = tuple(s.name for s in SOURCES.values() if s.pressure_altitude)
