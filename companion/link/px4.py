"""PX4 custom-mode encoding (main mode << 16 | sub mode << 24) and the modes we implement."""

from __future__ import annotations

import enum

MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_OFFBOARD = 6
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_LAND = 6


class Mode(enum.Enum):
    """Flight modes of the simulated vehicle, with their PX4 (main, sub) custom modes."""

    POSCTL = (MAIN_POSCTL, 0)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    OFFBOARD = (MAIN_OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @staticmethod
    def from_custom(main: int, sub: int) -> Mode | None:
        for m in Mode:
            if m.value == (main, sub) or (m.value[0] == main and main != MAIN_AUTO and sub == 0):
                return m
        return None

    @staticmethod
    def decode(custom_mode: int) -> Mode | None:
        return Mode.from_custom((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)
