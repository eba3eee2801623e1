"""The distribution: a wheel built from the checkout carries the tools (as `companion_tools`)
and the bundled configurations, and in a venv of its own analyses a real PX4 log and flies
a lockstep SITL scenario."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from tests.conftest import ROOT, ULOG_DIR

ULOG = ULOG_DIR / "sample_px4_events.ulg"
_SOURCES = ("pyproject.toml", "README.md", "companion", "sim_bridge", "tools", "configs")


def _run(*cmd: str | Path) -> subprocess.CompletedProcess[str]:
    """`cmd` run from `/`, never the checkout (`python -c` puts the working folder on the
    path, and the checkout would provide `companion` instead of the wheel)."""
    return subprocess.run(
        [str(c) for c in cmd], cwd="/", capture_output=True, text=True, timeout=600
    )


@pytest.mark.slow
def test_the_wheel_carries_the_tools_and_runs_them_in_a_venv_of_its_own(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in _SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(path, src / name)
    built = _run(
        sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
        "-w", tmp_path / "dist", src)  # fmt: skip
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("drone_safety_companion-*.whl")
    # every package of the checkout is in it (pyproject lists them by hand), tools renamed
    names = set(zipfile.ZipFile(wheel).namelist())
    for init in [*ROOT.glob("companion/**/__init__.py"), *ROOT.glob("sim_bridge/**/__init__.py")]:
        assert init.relative_to(ROOT).as_posix() in names, init
    for init in ROOT.glob("tools/**/__init__.py"):
        assert "companion_tools/" + init.relative_to(ROOT / "tools").as_posix() in names, init
    assert "companion_tools/configs/companion.toml" in names

    # A venv of its own; the dependencies (not the product) come from this one's
    # site-packages, as a plain path: its .pth files (the editable install, the checkout on
    # the path) are not read, so only the wheel can provide companion and its tools.
    venv = tmp_path / "venv"
    assert _run(sys.executable, "-m", "venv", "--without-pip", venv).returncode == 0
    py = venv / "bin" / "python"
    site = Path(
        _run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    )
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = _run(sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", wheel)
    assert inst.returncode == 0, inst.stderr

    where = _run(
        py, "-c",
        "import companion, companion_tools, importlib.util as u; "
        "print(companion.__file__); print(companion_tools.CONFIGS); "
        "print(u.find_spec('tools'))",
    )  # fmt: skip
    assert where.returncode == 0, where.stderr
    product, configs, tools = where.stdout.split("\n")[:3]
    assert product.startswith(str(site)) and configs.startswith(str(site))
    assert tools == "None"  # nothing installed under the clashing name `tools`

    exe = venv / "bin" / "companion"
    version = _run(exe, "--version")
    assert version.returncode == 0 and version.stdout.startswith("companion 0.")
    scenario = Path(configs) / "scenarios" / "head_on.toml"
    flown = _run(
        exe, "sitl", "--lockstep", "--scenario", scenario,
        "--config", Path(configs) / "companion.toml", "--out", tmp_path / "sitl")  # fmt: skip
    assert flown.returncode == 0, flown.stderr
    summary = json.loads((tmp_path / "sitl" / "summary.json").read_text())
    assert summary["violations"] == 0
    assert summary["min_true_separation_m"] >= summary["r_min_m"]
    if ULOG.is_file():  # a real third-party PX4 log (../shared/data)
        analysed = _run(exe, "analyze", ULOG, "--out", tmp_path / "ulog")
        assert analysed.returncode == 2, analysed.stderr  # reported; no r_min to judge by
        m = json.loads((tmp_path / "ulog" / "metrics.json").read_text())
        assert m["source"] == "ulog" and m["duration_s"] > 5
        assert (tmp_path / "ulog" / "report.html").stat().st_size > 10_000
