"""sim_bridge: a point-mass PX4-like multicopter and ADS-B intruders over MAVLink 2."""

from sim_bridge.core import SimBridge, SimCounters

__all__ = ["SimBridge", "SimCounters"]
