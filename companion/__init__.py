"""Drone safety companion: AI-CBF traffic avoidance beside a PX4 or ArduPilot autopilot."""

from companion.errors import CompanionError, ConfigError, ScenarioError, SolverError

__all__ = ["CompanionError", "ConfigError", "ScenarioError", "SolverError"]
__version__ = "0.1.0"
