"""`sim-bridge --scenario FILE`: run the simulator in real time over UDP."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from companion.config import VehicleConfig, load_config
from companion.errors import CompanionError
from companion.link.signing import read_signing_key
from sim_bridge.core import SimBridge
from sim_bridge.scenario import load_scenario, with_autopilot
from sim_bridge.server import parse_addr, run_realtime


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-bridge", description=__doc__)
    p.add_argument("--scenario", required=True, help="scenario TOML (configs/scenarios/)")
    p.add_argument("--bind", default="127.0.0.1:14580", help="vehicle's UDP address")
    p.add_argument(
        "--target",
        default="127.0.0.1:14540",
        help="where to send (the offboard program); 'none' to only answer peers",
    )
    p.add_argument("--truth", help="write ground truth CSV here")
    p.add_argument("--counters", help="write what was received and refused here (JSON) at exit")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--config", help="companion TOML whose [vehicle] is the truth model")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes or 64 hex)")
    p.add_argument("--step", type=float, default=0.01, help="real-time step, s")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], help="override [sim] autopilot")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        scenario = load_scenario(Path(args.scenario))
        if args.autopilot:
            scenario = with_autopilot(scenario, args.autopilot)
        vehicle = load_config(Path(args.config)).vehicle if args.config else VehicleConfig()
        key = read_signing_key(Path(args.signing_key)) if args.signing_key else None
        bind = parse_addr(args.bind)
        target = None if args.target == "none" else parse_addr(args.target)
    except (CompanionError, ValueError) as exc:
        print(f"sim-bridge: error: {exc}", file=sys.stderr)
        return 2
    sim = SimBridge(scenario, vehicle, Path(args.truth) if args.truth else None, key)
    try:
        asyncio.run(run_realtime(sim, bind, target, args.step, args.duration))
    except OSError as exc:
        print(f"sim-bridge: error: cannot use {args.bind}: {exc.strerror}", file=sys.stderr)
        return 2
    finally:
        if args.counters:
            Path(args.counters).write_text(json.dumps(sim.counters.as_dict(), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
