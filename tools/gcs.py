"""A ground station's side of the MAVLink mission protocol, as a state machine without I/O.

`MissionUpload` uploads local NED waypoints as MISSION_ITEM_INT NAV_WAYPOINT items (global
frame, altitude relative to home) the way QGroundControl and MAVSDK do: MISSION_COUNT, then
each item the vehicle asks for, until its MISSION_ACK. The caller moves the bytes: lockstep
feeds it the simulator's packets, a real-time run a pymavlink connection's messages.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.errors import VehicleCommandError

M = mavlink
GCS_SYSID = 255  # a ground station's customary system id
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER


class MissionUpload:
    """Upload waypoints to system `target`; `done` once the vehicle has acknowledged."""

    def __init__(
        self,
        waypoints_ned_m: Sequence[Sequence[float]],
        to_geodetic: Callable[[float, float, float], tuple[float, float, float]],
        home_alt_m: float,
        autopilot: str,
        target: int = 1,
    ) -> None:
        """`to_geodetic(n, e, d)` → (lat, lon, alt AMSL) of the vehicle's frame. ArduPilot's
        item 0 is home: a placeholder goes first there, as its ground stations send."""
        self.mav = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.target = target
        self.result: int | None = None
        self.items: list[bytes] = []
        points = list(waypoints_ned_m)
        if autopilot == "ardupilot":
            points = [points[0], *points]
        for seq, (n, e, d) in enumerate(points):
            lat, lon, alt = to_geodetic(float(n), float(e), float(d))
            msg = self.mav.mission_item_int_encode(
                target, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                0, 1, 0.0, 0.0, 0.0, float("nan"), round(lat * 1e7), round(lon * 1e7),
                float(alt - home_alt_m), M.MAV_MISSION_TYPE_MISSION,
            )  # fmt: skip
            self.items.append(bytes(msg.pack(self.mav)))

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def accepted(self) -> bool:
        return self.result == int(M.MAV_MISSION_ACCEPTED)

    def start(self) -> bytes:
        msg = self.mav.mission_count_encode(
            self.target, 1, len(self.items), M.MAV_MISSION_TYPE_MISSION
        )
        return bytes(msg.pack(self.mav))

    def handle(self, msg: Any) -> list[bytes]:
        """What to send in answer to one message from the vehicle."""
        kind = msg.get_type()
        if msg.get_srcSystem() != self.target or getattr(msg, "target_system", 0) != GCS_SYSID:
            return []
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and 0 <= msg.seq < len(self.items):
            return [self.items[msg.seq]]
        if kind == "MISSION_ACK":
            self.result = int(msg.type)
        return []

    def start_mission(self) -> bytes:
        """MAV_CMD_MISSION_START from the first item: AUTO.MISSION / AUTO."""
        msg = self.mav.command_long_encode(
            self.target, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0
        )
        return bytes(msg.pack(self.mav))


def await_vehicle(conn: Any, target: int = 1, timeout_s: float = 10.0) -> None:
    """Our HEARTBEAT until the vehicle's arrives: a UDP vehicle sends to whoever spoke to
    it, and one that is still starting loses what came before."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == target:
            return
    raise VehicleCommandError("connecting", f"no HEARTBEAT from system {target}")


def upload_over(conn: Any, upload: MissionUpload, timeout_s: float = 15.0) -> None:
    """Upload and start a mission through a pymavlink connection (`mavutil`, real sockets),
    as a ground station (`await_vehicle` first; MISSION_COUNT again while no item is asked
    for); VehicleCommandError when the vehicle refuses or stays silent."""
    deadline = time.monotonic() + timeout_s
    await_vehicle(conn, upload.target, timeout_s)
    asked = False
    sent_s = -math.inf
    while not upload.done:
        now = time.monotonic()
        if now > deadline:
            raise VehicleCommandError("mission upload", "no MISSION_ACK from the vehicle")
        if not asked and now - sent_s > 1.0:
            conn.write(upload.start())
            sent_s = now
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is not None:
            answers = upload.handle(msg)
            asked = asked or bool(answers)
            for out in answers:
                conn.write(out)
    if not upload.accepted:
        raise VehicleCommandError("mission upload", f"MAV_MISSION_RESULT {upload.result}")
    conn.write(upload.start_mission())
