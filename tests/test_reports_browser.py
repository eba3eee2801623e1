"""The HTML reports in a real headless browser (Debian's chromium and chromium-driver,
driven by selenium): every figure loads, the verdict block is there and right for a
known-safe and a known-unsafe flight, and nothing overflows the viewport's width.

With `COMPANION_SCREENSHOTS=DIR` the verdict blocks are saved there as PNG (docs/guide.md's
screenshots are made this way).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.config import load_config
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tools.sitl import run_lockstep

CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
pytestmark = pytest.mark.skipif(
    not Path(CHROMEDRIVER).exists() and not os.environ.get("CI"),
    reason="chromium-driver is not installed (make test installs it)",
)
CFG = load_config(ROOT / "configs" / "companion.toml")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1280,900"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def _flight(tmp: Path, name: str, adsb: bool) -> Path:
    """A lockstep head-on and its analysis against ground truth; without ADS-B the
    companion never sees the intruder and flies through it (the known-unsafe flight)."""
    cfg = dataclasses.replace(CFG, traffic=dataclasses.replace(CFG.traffic, adsb=adsb))
    run = tmp / name
    run_lockstep(load_scenario(SCENARIOS / "head_on.toml"), cfg, run)
    out = tmp / f"{name}-report"
    args = ["analyze", str(run / "companion.mcap"), "--out", str(out)]
    args += ["--truth", str(run / "truth.csv"), "--scenario", str(SCENARIOS / "head_on.toml")]
    assert main(args) == (0 if adsb else 1)  # analyze's exit status is its verdict
    return out


def _check_page(browser: Any, page: Path, safe: str | None, shot: str) -> dict[str, Any]:
    browser.get(page.resolve().as_uri())
    state: dict[str, Any] = browser.execute_script(
        "const imgs = [...document.images];"
        "return {images: imgs.length,"
        " broken: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length,"
        " scroll: document.documentElement.scrollWidth, width: window.innerWidth,"
        " verdict: (document.getElementById('verdict') || {}).dataset,"
        " headline: (document.querySelector('#verdict h2') || {}).textContent};"
    )
    assert state["images"] > 0 and state["broken"] == 0, state
    assert state["scroll"] <= state["width"], state  # nothing runs off the page
    assert state["verdict"] is not None and state["headline"], state
    if safe is not None:
        assert state["verdict"]["safe"] == safe, state
    folder = os.environ.get("COMPANION_SCREENSHOTS")
    if folder:
        from selenium.webdriver.common.by import By

        Path(folder).mkdir(parents=True, exist_ok=True)
        browser.find_element(By.ID, "verdict").screenshot(str(Path(folder) / f"{shot}.png"))
    return state


@pytest.mark.slow
def test_flight_replay_and_campaign_reports_in_a_browser(browser: Any, tmp_path: Path) -> None:
    safe = _flight(tmp_path, "safe", adsb=True)
    state = _check_page(browser, safe / "report.html", "safe", "verdict-flight")
    assert state["headline"].startswith("SAFE: minimum true separation")
    unsafe = _flight(tmp_path, "unsafe", adsb=False)
    state = _check_page(browser, unsafe / "report.html", "unsafe", "verdict-flight-unsafe")
    assert state["headline"].startswith("NOT SAFE: minimum true separation")
    m = json.loads((unsafe / "metrics.json").read_text())
    assert m["min_separation_m"] < m["r_min_m"]

    what_if = tmp_path / "what_if.toml"
    what_if.write_text("[barrier]\nr_h_m = 25.0\nr_v_m = 25.0\n")
    rp = tmp_path / "replay"
    args = ["replay", str(tmp_path / "safe" / "companion.mcap"), "--out", str(rp)]
    assert main([*args, "--config", str(what_if)]) == 0
    _check_page(browser, rp / "report.html", None, "verdict-replay")
    v = json.loads((rp / "metrics.json").read_text())["verdict"]
    assert any(line.startswith("parameters changed") for line in v["lines"])
    assert not any("closing counters" in line for line in v["lines"])  # a replay exits cleanly

    cp = tmp_path / "campaign"
    spec = ROOT / "configs" / "campaigns" / "envelope.toml"
    args = ["campaign", "--spec", str(spec), "--encounters", "2", "--out", str(cp), "--quiet"]
    assert main(args) == 0
    doc = json.loads((cp / "campaign.json").read_text())
    first = doc["spec"]["methods"][0]
    expect = "safe" if doc["aggregate"]["methods"][first]["violations"] == 0 else "unsafe"
    _check_page(browser, cp / "index.html", expect, "verdict-campaign")
    assert "Fault injection" not in (cp / "index.html").read_text()  # no faults: no section
