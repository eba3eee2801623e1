"""Shared fixtures: free loopback ports and simulator processes."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tools.broker import terminate
from tools.sitl import free_udp_port

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "configs" / "scenarios"
# The real third-party PX4 logs (../shared/data beside the project's folder): looked for
# beside every folder above the checkout, so a clone elsewhere on the machine finds them.
ULOG_DIR = next(
    (
        d / "shared" / "data" / "ulog"
        for d in ROOT.parents
        if (d / "shared" / "data" / "ulog").is_dir()
    ),
    ROOT.parent / "shared" / "data" / "ulog",
)


class SimProcess:
    """A `sim-bridge` OS process on loopback ports."""

    def __init__(
        self,
        scenario: Path,
        tmp: Path,
        extra: list[str] | None = None,
        ports: tuple[int, int] | None = None,
    ) -> None:
        self.vehicle_port, self.client_port = ports or (free_udp_port(), free_udp_port())
        tmp.mkdir(parents=True, exist_ok=True)
        self.truth = tmp / "truth.csv"
        self.log = tmp / "sim.log"
        cmd = [
            sys.executable,
            "-m",
            "sim_bridge",
            "--scenario",
            str(scenario),
            "--bind",
            f"127.0.0.1:{self.vehicle_port}",
            "--target",
            f"127.0.0.1:{self.client_port}",
            "--truth",
            str(self.truth),
            *(extra or []),
        ]
        self._log_fh = self.log.open("w")
        self.proc = subprocess.Popen(cmd, stdout=self._log_fh, stderr=subprocess.STDOUT)
        time.sleep(0.3)

    def stop(self) -> int:
        code = terminate(self.proc)
        self._log_fh.close()
        return code


@pytest.fixture
def sim_process(tmp_path: Path) -> Iterator[SimProcess]:
    sim = SimProcess(SCENARIOS / "head_on.toml", tmp_path)
    yield sim
    sim.stop()


def run_sitl_processes(
    names: list[str],
    out: Path,
    backend: str = "pymavlink",
    parallel: int = 2,
    autopilot: str = "px4",
) -> dict[str, Any]:
    """`companion sitl` (real time, two OS processes each) for several bundled scenarios,
    `parallel` at a time (more would starve 2 cores); returns each summary after asserting
    that every run exited cleanly."""
    import json

    summaries = {}
    for start in range(0, len(names), parallel):
        procs = {}
        for name in names[start : start + parallel]:
            cfg = ROOT / "configs" / ("paper.toml" if name == "paper" else "companion.toml")
            procs[name] = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "companion",
                    "sitl",
                    "--scenario",
                    str(SCENARIOS / f"{name}.toml"),
                    "--config",
                    str(cfg),
                    "--backend",
                    backend,
                    "--autopilot",
                    autopilot,
                    "--out",
                    str(out / name),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
        errors = {}
        try:
            for name, proc in procs.items():
                errors[name] = proc.communicate(timeout=200)[1]
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
        for name, proc in procs.items():
            assert proc.returncode == 0, errors[name].decode()[-2000:]
            s = json.loads((out / name / "summary.json").read_text())
            assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}, (name, s["exit_codes"])
            summaries[name] = s
    return summaries


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow tests first (stable otherwise): with `-n 2` the long real-time flights and
    campaigns start at once instead of leaving one worker alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
