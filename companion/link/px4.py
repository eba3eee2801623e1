"""PX4's custom modes: the one place their numbers live.

PX4 packs a flight mode into HEARTBEAT.custom_mode as main mode << 16 | sub mode << 24
(px4_custom_mode.h); MAV_CMD_DO_SET_MODE carries them as param2 (main) and param3 (sub).
`Mode` lists the modes the companion requests and the simulator implements.
"""

from __future__ import annotations

import enum

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_OFFBOARD = 6
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6


def main_mode(custom_mode: int) -> int:
    """The main mode of a HEARTBEAT custom_mode."""
    return (custom_mode >> 16) & 0xFF


def sub_mode(custom_mode: int) -> int:
    """The sub mode of a HEARTBEAT custom_mode (AUTO's sub modes; 0 otherwise)."""
    return (custom_mode >> 24) & 0xFF


def pack(main: int, sub: int) -> int:
    """HEARTBEAT custom_mode of a (main, sub) mode."""
    return (main << 16) | (sub << 24)


class Mode(enum.Enum):
    """Flight modes with their PX4 (main, sub) custom modes."""

    POSCTL = (MAIN_POSCTL, 0)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    OFFBOARD = (MAIN_OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        return pack(*self.value)

    @staticmethod
    def from_custom(main: int, sub: int) -> Mode | None:
        for m in Mode:
            if m.value == (main, sub) or (m.value[0] == main and main != MAIN_AUTO and sub == 0):
                return m
        return None

    @staticmethod
    def decode(custom_mode: int) -> Mode | None:
        return Mode.from_custom(main_mode(custom_mode), sub_mode(custom_mode))
