"""The vehicle's mission, read with the MAVLink mission protocol (no I/O here).

Shield mode flies towards the mission's current waypoint while it has taken over, so it
keeps a copy of the mission: MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT for
each item → MISSION_ITEM_INT, then MISSION_ACK. A request unanswered for `_RETRY_S` is sent
again (after `_RETRIES`, every `_BACKOFF_S`: an autopilot without missions is not flooded);
the copy is read again whenever the item count MISSION_CURRENT states changes (a new
mission was uploaded).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from companion.link.codec import MissionCount, MissionCurrent, MissionItem

Arr = NDArray[np.float64]

_RETRY_S = 1.0
_RETRIES = 5  # unanswered this many times, a request is repeated every _BACKOFF_S only
_BACKOFF_S = 30.0
# Commands whose position the vehicle flies to (MAV_CMD_NAV_WAYPOINT, NAV_LOITER_*, NAV_LAND,
# NAV_TAKEOFF): the others (DO_*, conditions) have no destination.
_NAV_WITH_POSITION = frozenset({16, 17, 18, 19, 21, 22, 31})


class MissionReader:
    """A copy of the vehicle's mission and where it flies now."""

    def __init__(self) -> None:
        self.items: dict[int, MissionItem] = {}
        self.count: int | None = None  # items in the copy being read (None: not asked yet)
        self.current: MissionCurrent | None = None
        self._total: int | None = None  # the count MISSION_CURRENT stated last
        self._asked_s = -math.inf
        self._want: int | None = -1  # -1: the list; a seq: that item; None: nothing
        self._tries = 0

    @property
    def complete(self) -> bool:
        return self.count is not None and len(self.items) == self.count

    def on_current(self, ev: MissionCurrent) -> None:
        changed = self.current is not None and ev.total != self._total
        self.current, self._total = ev, ev.total
        if changed:  # a new mission: read it again
            self.refresh()

    def refresh(self) -> None:
        """Read the mission again (at each takeover: a new mission may hold as many items)."""
        self.count, self.items, self._want = None, {}, -1
        self._asked_s, self._tries = -math.inf, 0

    def on_count(self, ev: MissionCount, t_s: float) -> str | int | None:
        """What to send in answer at `t_s` (as `poll` says it)."""
        if self._want != -1:
            return None  # not asked for (another client's download, or a repeat)
        self.count, self.items = ev.count, {}
        self._want = 0 if ev.count > 0 else None
        self._asked_s, self._tries = t_s, 0
        return "ack" if ev.count == 0 else 0

    def on_item(self, ev: MissionItem, t_s: float) -> str | int | None:
        if self.count is None or ev.seq != self._want:
            return None
        self.items[ev.seq] = ev
        self._asked_s, self._tries = t_s, 0
        if ev.seq + 1 < self.count:
            self._want = ev.seq + 1
            return ev.seq + 1
        self._want = None
        return "ack"

    def poll(self, t_s: float) -> str | int | None:
        """What to send now: "list" (MISSION_REQUEST_LIST), an item's seq
        (MISSION_REQUEST_INT), or None; "ack" answers are returned by `on_*` instead."""
        if self._want is not None and self._want >= 0 and self._tries >= _RETRIES:
            self.refresh()  # an item asked for in vain: the vehicle dropped the transfer
        wait = _RETRY_S if self._tries < _RETRIES else _BACKOFF_S
        if self._want is None or t_s - self._asked_s < wait:
            return None
        self._asked_s, self._tries = t_s, self._tries + 1
        return "list" if self._want == -1 else self._want

    def target_ned_m(self, locate: Callable[[MissionItem], Arr | None]) -> Arr | None:
        """The position of the item flown to now (or the next item with one), placed by
        `locate` (`Placement.locate_item`, the frame as it is now), if known."""
        if self.current is None or not self.complete:
            return None
        for seq in range(self.current.seq, len(self.items)):
            item = self.items.get(seq)
            if item is not None and item.command in _NAV_WITH_POSITION:
                p = locate(item)
                if p is not None:
                    return p
        return None
