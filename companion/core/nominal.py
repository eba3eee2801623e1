"""Nominal commands ū: fly to a destination at a cruise speed (the paper's goal task)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.config import GoalConfig

Vec = NDArray[np.float64]


def goal_velocity(p_ned_m: Vec, goal_ned_m: Vec, cfg: GoalConfig) -> Vec:
    """ū = k (p_d − p), capped at the cruise speed: straight at the goal, slowing on arrival."""
    e = np.asarray(goal_ned_m, dtype=float) - np.asarray(p_ned_m, dtype=float)
    dist = math.sqrt(float(e @ e))  # np.linalg.norm's arithmetic, without its call cost
    if dist < 1e-9:
        return np.zeros(3)
    out: Vec = e * min(cfg.gain_per_s, cfg.cruise_mps / dist)
    return out
