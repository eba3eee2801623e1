"""Dense QP backends behind one result type.

Problem: min ½ xᵀPx + cᵀx  s.t.  h_l ≤ G x ≤ h_u,  x_l ≤ x ≤ x_u, with shapes P (n, n),
c (n,), G (m, n), h_l/h_u (m,), x_l/x_u (n,). `solve` never raises for numerical trouble:
it returns a `QpSolution` whose `status` says whether `x` may be used.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass
from typing import Protocol

import daqp
import numpy as np
import piqp
from numpy.typing import NDArray

from companion.errors import ConfigError, SolverError

Arr = NDArray[np.float64]


class QpStatus(enum.Enum):
    """Solver outcome; only SOLVED gives a usable x."""

    SOLVED = "solved"
    MAX_ITER = "max_iter"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NUMERICS = "numerics"
    NOT_RUN = "not_run"


@dataclass(frozen=True)
class QpProblem:
    """min ½ xᵀPx + cᵀx  s.t. h_l ≤ Gx ≤ h_u, x_l ≤ x ≤ x_u (dense)."""

    P: Arr
    c: Arr
    G: Arr
    h_l: Arr
    h_u: Arr
    x_l: Arr
    x_u: Arr


@dataclass(frozen=True)
class QpSolution:
    x: Arr  # (n,) a copy, safe to keep
    status: QpStatus
    iterations: int
    solve_time_us: float


class QpBackend(Protocol):
    name: str

    def solve(self, qp: QpProblem) -> QpSolution: ...


def check_shapes(qp: QpProblem) -> None:
    """Raise SolverError on inconsistent shapes (piqp only warns and corrupts itself)."""
    P, c, G, h_l, h_u, x_l, x_u = qp.P, qp.c, qp.G, qp.h_l, qp.h_u, qp.x_l, qp.x_u
    n = c.shape[0]
    m = G.shape[0]
    expected = {
        "P": (P.shape, (n, n)),
        "G": (G.shape, (m, n)),
        "h_l": (h_l.shape, (m,)),
        "h_u": (h_u.shape, (m,)),
        "x_l": (x_l.shape, (n,)),
        "x_u": (x_u.shape, (n,)),
    }
    for name, (got, want) in expected.items():
        if got != want:
            raise SolverError(f"QP argument {name} has shape {got}, expected {want}")


_PIQP_STATUS = {
    piqp.PIQP_SOLVED: QpStatus.SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: QpStatus.MAX_ITER,
    piqp.PIQP_PRIMAL_INFEASIBLE: QpStatus.PRIMAL_INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: QpStatus.DUAL_INFEASIBLE,
}


class PiqpBackend:
    """piqp's dense interior-point solver: set up once, updated in place while m is fixed."""

    name = "piqp"

    def __init__(self, max_iter: int = 60) -> None:
        self._max_iter = max_iter
        self._solver: piqp.DenseSolver | None = None
        self._shape: tuple[int, int] | None = None

    def _new_solver(self) -> piqp.DenseSolver:
        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.max_iter = self._max_iter
        s.settings.compute_timings = False
        return s

    def solve(self, qp: QpProblem) -> QpSolution:
        check_shapes(qp)
        shape = (qp.c.shape[0], qp.G.shape[0])
        t0 = time.perf_counter_ns()
        Pf = np.asfortranarray(qp.P)
        Gf = np.asfortranarray(qp.G)
        if self._solver is None or shape != self._shape:
            self._solver = self._new_solver()
            self._solver.setup(Pf, qp.c, None, None, Gf, qp.h_l, qp.h_u, qp.x_l, qp.x_u)
            self._shape = shape
        else:
            self._solver.update(P=Pf, c=qp.c, G=Gf, h_l=qp.h_l, h_u=qp.h_u, x_l=qp.x_l, x_u=qp.x_u)
        raw = self._solver.solve()
        elapsed_us = (time.perf_counter_ns() - t0) / 1e3
        status = _PIQP_STATUS.get(raw, QpStatus.NUMERICS)
        result = self._solver.result
        x = np.array(result.x, dtype=float, copy=True)
        if status is QpStatus.SOLVED and not np.isfinite(x).all():
            status = QpStatus.NUMERICS
        return QpSolution(x, status, int(result.info.iter), elapsed_us)


_DAQP_STATUS = {
    1: QpStatus.SOLVED,  # optimal
    2: QpStatus.SOLVED,  # soft-optimal
    -1: QpStatus.PRIMAL_INFEASIBLE,
    -2: QpStatus.NUMERICS,  # cycling
    -3: QpStatus.DUAL_INFEASIBLE,  # unbounded
    -4: QpStatus.MAX_ITER,
    -5: QpStatus.NUMERICS,  # non-convex
    -6: QpStatus.NUMERICS,  # initial point infeasible
}

_BIG = 1e20


class DaqpBackend:
    """DAQP dual active-set solver; simple bounds go first in its bound vectors."""

    name = "daqp"

    def __init__(self, max_iter: int = 60) -> None:
        self._max_iter = max(max_iter, 100)

    def solve(self, qp: QpProblem) -> QpSolution:
        check_shapes(qp)
        bu = np.clip(np.concatenate([qp.x_u, qp.h_u]), -_BIG, _BIG)
        bl = np.clip(np.concatenate([qp.x_l, qp.h_l]), -_BIG, _BIG)
        sense = np.zeros(bu.shape[0], dtype=np.int32)
        t0 = time.perf_counter_ns()
        x, _fval, flag, info = daqp.solve(
            np.ascontiguousarray(qp.P),
            np.ascontiguousarray(qp.c),
            np.ascontiguousarray(qp.G),
            bu,
            bl,
            sense,
            iter_limit=self._max_iter,
        )
        elapsed_us = (time.perf_counter_ns() - t0) / 1e3
        status = _DAQP_STATUS.get(int(flag), QpStatus.NUMERICS)
        x = np.array(x, dtype=float, copy=True)
        if status is QpStatus.SOLVED and not np.isfinite(x).all():
            status = QpStatus.NUMERICS
        return QpSolution(x, status, int(info.get("iterations", 0)), elapsed_us)


def make_backend(name: str, max_iter: int) -> QpBackend:
    if name == "piqp":
        return PiqpBackend(max_iter)
    if name == "daqp":
        return DaqpBackend(max_iter)
    raise ConfigError(f"unknown QP backend {name!r} (piqp or daqp)")
