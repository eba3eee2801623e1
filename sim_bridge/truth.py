"""Ground truth of every vehicle at every simulation step, as CSV (pandas reads it).

Columns: t_s, id ("own" or the intruder id), north_m, east_m, down_m, vn_mps, ve_mps,
vd_mps, mode, armed, t_unix_s (wall clock at the row: aligns the truth of several
simulators run side by side in real time). Flushed at least once per simulated second, so
a killed simulator loses at most the last second.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from sim_bridge.core import SimBridge

HEADER = "t_s,id,north_m,east_m,down_m,vn_mps,ve_mps,vd_mps,mode,armed,t_unix_s\n"


class TruthWriter:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: TextIO = path.open("w", buffering=1 << 16)
        self._fh.write(HEADER)
        self._last_flush_s = 0.0

    def write(self, sim: SimBridge) -> None:
        st = sim.vehicle.state
        rows = [("own", st.p_ned_m, st.v_ned_mps, sim.mode.name, int(sim.armed))]
        rows += [
            (nb.spec.id, nb.motion.p_ned_m, nb.motion.v_ned_mps, "", 0) for nb in sim.neighbors
        ]
        t = sim.t_s
        wall = time.time()
        for ident, p, v, mode, armed in rows:
            self._fh.write(
                f"{t:.4f},{ident},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},"
                f"{v[0]:.4f},{v[1]:.4f},{v[2]:.4f},{mode},{armed},{wall:.4f}\n"
            )
        if t - self._last_flush_s >= 1.0:
            self._fh.flush()
            self._last_flush_s = t

    def close(self) -> None:
        self._fh.close()
