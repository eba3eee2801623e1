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
# Copter streams nothing but HEARTBEAT on a link until asked (its SRn_* rates default to 0):
# the companion asks with REQUEST_DATA_STREAM for these MAV_DATA_STREAM groups (id, Hz) —
# POSITION: LOCAL_POSITION_NED, GLOBAL_POSITION_INT; EXTENDED_STATUS: SYS_STATUS; EXTRA3:
# SYSTEM_TIME (the Remote ID clock) — and with MAV_CMD_SET_MESSAGE_INTERVAL for messages
# outside them (msg id, Hz): ADSB_VEHICLE (the ADSB stream has no MAV_DATA_STREAM id; Copter
# sends one vehicle of its list per message) and EXTENDED_SYS_STATE.
STREAMS_HZ = ((6, 30.0), (2, 2.0), (12, 1.0))
MESSAGE_RATES_HZ = ((246, 20.0), (245, 2.0))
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
