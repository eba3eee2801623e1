"""ArduCopter's flight modes: the one place their numbers live.

ArduPilot puts the mode number itself in HEARTBEAT.custom_mode (autopilot
MAV_AUTOPILOT_ARDUPILOTMEGA) and takes it as MAV_CMD_DO_SET_MODE's param2 (or SET_MODE's
custom_mode). GUIDED is what OFFBOARD is on PX4: it follows SET_POSITION_TARGET_LOCAL_NED;
unlike PX4 it neither needs a setpoint stream before the switch nor leaves the mode when
the stream stops — a velocity target older than GUID_TIMEOUT (3 s by default) is dropped
and the vehicle stops and holds, still in GUIDED.
"""

from __future__ import annotations

import enum

GUID_TIMEOUT_S = 3.0  # ArduCopter's default GUID_TIMEOUT
# HEARTBEAT.type values ArduCopter flies (MAV_TYPE_QUADROTOR, COAXIAL, HELICOPTER, HEXAROTOR,
# OCTOROTOR, TRICOPTER, DODECAROTOR, DECAROTOR): Plane and Rover number their modes
# differently (their 4 is not GUIDED), so the companion does not command them.
COPTER_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35})


class CopterMode(enum.IntEnum):
    """ArduCopter mode numbers (Copter's `Mode::Number`) the companion and simulator use."""

    STABILIZE = 0
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17
