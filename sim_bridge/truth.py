"""Ground truth of every vehicle at every simulation step, as CSV (pandas reads it): the
writer the simulator uses and the reader the tools use.

Columns: t_s, id ("own" or the intruder id), north_m, east_m, down_m, vn_mps, ve_mps,
vd_mps, mode, armed, t_unix_s (wall clock at the row: aligns the truth of several
simulators run side by side in real time). Flushed at least once per simulated second, so
a killed simulator loses at most the last second.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError

Arr = NDArray[np.float64]
HEADER = "t_s,id,north_m,east_m,down_m,vn_mps,ve_mps,vd_mps,mode,armed,t_unix_s\n"
_STATE = ("north_m", "east_m", "down_m", "vn_mps", "ve_mps", "vd_mps")


@dataclass(frozen=True)
class TruthRow:
    """One vehicle at one step: id, position (3,) and velocity (3,) in local NED, and for
    the own vehicle its mode name and armed flag ("" and False for intruders)."""

    id: str
    p_ned_m: Arr
    v_ned_mps: Arr
    mode: str = ""
    armed: bool = False


class TruthWriter:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: TextIO = path.open("w", buffering=1 << 16)
        self._fh.write(HEADER)
        self._last_flush_s = 0.0

    def write(self, t_s: float, rows: Iterable[TruthRow]) -> None:
        wall = time.time()
        for r in rows:
            p, v = r.p_ned_m, r.v_ned_mps
            self._fh.write(
                f"{t_s:.4f},{r.id},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},"
                f"{v[0]:.4f},{v[1]:.4f},{v[2]:.4f},{r.mode},{int(r.armed)},{wall:.4f}\n"
            )
        if t_s - self._last_flush_s >= 1.0:
            self._fh.flush()
            self._last_flush_s = t_s

    def close(self) -> None:
        self._fh.close()


@dataclass
class Truth:
    """A truth CSV read back: t_s (T,) of the own vehicle's rows, and per id (T, 6) [p, v]."""

    t_s: Arr
    tracks: dict[str, Arr]


def read_truth(path: Path) -> Truth:
    """A sim_bridge ground-truth CSV; a file that is not one is a CompanionError."""
    rows: dict[str, list[list[float]]] = {}
    times: list[float] = []
    try:
        with path.open() as fh:
            for r in csv.DictReader(fh):
                if r["id"] == "own":
                    times.append(float(r["t_s"]))
                rows.setdefault(r["id"], []).append([float(r[k]) for k in _STATE])
    except (OSError, KeyError, ValueError) as exc:
        raise CompanionError(f"{path}: not a sim_bridge truth CSV ({exc})") from exc
    n = len(times)
    return Truth(np.asarray(times), {k: np.asarray(v[:n]) for k, v in rows.items()})
