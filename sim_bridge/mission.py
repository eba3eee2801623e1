"""The simulated autopilot's mission: the MAVLink mission protocol and the flight plan.

`MissionServer` answers the protocol as PX4 and ArduPilot do for the mission (not geofence or
rally): upload (MISSION_COUNT → MISSION_REQUEST_INT for each item → MISSION_ITEM_INT or the
older MISSION_ITEM → MISSION_ACK), download (MISSION_REQUEST_LIST → MISSION_COUNT → items on
request), MISSION_CLEAR_ALL, and the current item (MISSION_SET_CURRENT). It re-requests an
item the client has not sent within `_RETRY_S` and gives an upload up after `_RETRIES`.
`target_ned_m` turns an item into a local NED point; SimBridge flies them (`SimBridge._mission`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

M = mavlink
Arr = NDArray[np.float64]
MavMessage = Any

_RETRY_S = 1.0
_RETRIES = 5
# Frames whose z is above home (relative) or above mean sea level, for int and float items.
_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
# The commands with a position that the simulator flies; other commands are passed over.
NAV_WAYPOINT = M.MAV_CMD_NAV_WAYPOINT
NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF


@dataclass(frozen=True)
class MissionItem:
    """One stored item, as MISSION_ITEM_INT carries it (x, y: degrees × 1e7; z: metres)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    autocontinue: int = 1


class MissionServer:
    """The vehicle's side of the mission protocol; `send` queues a message to the client."""

    def __init__(self, mav: Any, send: Callable[[MavMessage], None]) -> None:
        self.mav = mav
        self._send = send
        self.items: list[MissionItem] = []
        self.current = 0
        self._incoming: list[MissionItem] = []
        self._count = 0
        self._peer = (0, 0)
        self._asked_s = 0.0
        self._tries = 0
        self._uploading = False
        self.changed = False  # set when a new mission replaced the old (SimBridge resets)

    # -- upload -----------------------------------------------------------------------------
    def on_count(self, msg: MavMessage, t_s: float) -> None:
        if getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            self._ack(msg, M.MAV_MISSION_UNSUPPORTED)
            return
        if msg.count == 0:
            self.items, self.current, self._uploading = [], 0, False
            self.changed = True
            self._ack(msg, M.MAV_MISSION_ACCEPTED)
            return
        self._peer = (msg.get_srcSystem(), msg.get_srcComponent())
        self._count, self._incoming, self._uploading = int(msg.count), [], True
        self._request(0, t_s)

    def on_item(self, msg: MavMessage, t_s: float) -> None:
        """MISSION_ITEM_INT, or MISSION_ITEM (x, y in degrees) from older clients."""
        if not self._uploading or getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            return
        seq = int(msg.seq)
        if seq < len(self._incoming):  # a repeat of one already stored: ask for the next again
            self._request(len(self._incoming), t_s)
            return
        if seq != len(self._incoming):
            self._ack(msg, M.MAV_MISSION_INVALID_SEQUENCE)
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        x, y = (int(msg.x), int(msg.y)) if is_int else (round(msg.x * 1e7), round(msg.y * 1e7))
        if msg.frame not in (*_RELATIVE, *_AMSL) and msg.command in (NAV_WAYPOINT, NAV_TAKEOFF):
            self._uploading = False
            self._ack(msg, M.MAV_MISSION_UNSUPPORTED_FRAME)
            return
        p = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
        # NaN params are "unset" (MAVSDK sends them); a position item needs a finite z.
        if msg.command in (NAV_WAYPOINT, NAV_TAKEOFF) and not np.isfinite(msg.z):
            self._uploading = False
            self._ack(msg, M.MAV_MISSION_INVALID)
            return
        self._incoming.append(
            MissionItem(seq, int(msg.frame), int(msg.command), *p, x, y, float(msg.z),
                        int(msg.autocontinue))
        )  # fmt: skip
        if len(self._incoming) < self._count:
            self._request(len(self._incoming), t_s)
            return
        self.items, self._uploading = self._incoming, False
        self.current = 0
        self.changed = True
        self._ack(msg, M.MAV_MISSION_ACCEPTED)

    def poll(self, t_s: float) -> None:
        """Ask again for an item the client has not sent; give the upload up at last."""
        if not self._uploading or t_s - self._asked_s < _RETRY_S:
            return
        if self._tries >= _RETRIES:
            self._uploading = False
            self._send(
                self.mav.mission_ack_encode(*self._peer, M.MAV_MISSION_OPERATION_CANCELLED, 0)
            )
            return
        self._request(len(self._incoming), t_s, retry=True)

    def _request(self, seq: int, t_s: float, retry: bool = False) -> None:
        self._tries = self._tries + 1 if retry else 0
        self._asked_s = t_s
        self._send(self.mav.mission_request_int_encode(*self._peer, seq, 0))

    def _ack(self, msg: MavMessage, result: int) -> None:
        self._send(
            self.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, 0)
        )

    # -- download, clear, current -----------------------------------------------------------
    def on_request_list(self, msg: MavMessage) -> None:
        if getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            self._ack(msg, M.MAV_MISSION_UNSUPPORTED)
            return
        self._send(
            self.mav.mission_count_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), len(self.items), 0
            )
        )

    def on_request(self, msg: MavMessage) -> None:
        """MISSION_REQUEST_INT → MISSION_ITEM_INT; MISSION_REQUEST → MISSION_ITEM."""
        if getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            return
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            self._ack(msg, M.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.items[seq]
        dst = (msg.get_srcSystem(), msg.get_srcComponent())
        cur = int(seq == self.current)
        params = (it.param1, it.param2, it.param3, it.param4)
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = self.mav.mission_item_int_encode(
                *dst, seq, it.frame, it.command, cur, it.autocontinue, *params, it.x, it.y, it.z, 0
            )
        else:
            out = self.mav.mission_item_encode(
                *dst, seq, it.frame, it.command, cur, it.autocontinue, *params,
                it.x / 1e7, it.y / 1e7, it.z, 0,
            )  # fmt: skip
        self._send(out)

    def on_clear_all(self, msg: MavMessage) -> None:
        if getattr(msg, "mission_type", 0) not in (M.MAV_MISSION_TYPE_MISSION,
                                                   M.MAV_MISSION_TYPE_ALL):  # fmt: skip
            self._ack(msg, M.MAV_MISSION_UNSUPPORTED)
            return
        self.items, self.current, self._uploading = [], 0, False
        self.changed = True
        self._ack(msg, M.MAV_MISSION_ACCEPTED)

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        return True


def target_ned_m(
    item: MissionItem, to_ned: Callable[[float, float, float], Arr], home_alt_m: float
) -> Arr:
    """The local NED point of an item: relative altitudes are above home."""
    alt = item.z + home_alt_m if item.frame in _RELATIVE else item.z
    return to_ned(item.x / 1e7, item.y / 1e7, alt)
