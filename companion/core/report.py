"""What a traffic source hands the estimator: one neighbor report (docs/design.md §2.1).

Below both the link (`companion.link`, `companion.fleet`, the simulator) that produces
reports and the estimator (`companion.core.observer`) that consumes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Arr = NDArray[np.float64]

SIGMAS_PER_ACCURACY = math.sqrt(-2.0 * math.log(0.05))  # 95 % horizontal radius / σ per axis


@dataclass(frozen=True)
class NeighborReport:
    """One position report of a neighbor, in local NED, time-stamped at measurement.

    `t_s` is the measurement time on the companion's clock (receive time minus the latency
    the source states, e.g. ADS-B `tslc`). `v_ned_mps` is None when the source does not flag
    velocity valid. `accuracy_m` and `velocity_accuracy_mps` are 95 % horizontal radii of
    the position and velocity errors (NACp's EPU for ADS-B); None: the configured default.
    `time_uncertainty_s` is the half-width of what `t_s` may be off by (a latency the source
    cannot state, e.g. below `tslc`'s whole second). `altitude_error_m` bounds an error of
    the altitude alone that no filtering averages out (a pressure altitude's offset from the
    geometric height: QNH or standard pressure); the bound carries it as a vertical-only part.
    `speed_max_mps` bounds the aircraft's 3-D ground speed, as its source or category
    states it (the configured cap of a traffic source: `TrafficConfig`); None: no bound. With
    it the estimator also offers the reachable ball about the report (its growth saturates).
    """

    id: str
    t_s: float
    p_ned_m: Arr
    v_ned_mps: Arr | None = None
    accuracy_m: float | None = None
    source: str = "adsb"
    velocity_accuracy_mps: float | None = None
    time_uncertainty_s: float = 0.0
    altitude_error_m: float = 0.0
    speed_max_mps: float | None = None
