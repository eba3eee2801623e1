"""The `companion` command line: the flight product's `run`, and whatever registers itself.

The product's own subcommand is `run` (the daemon). Other subcommands (the evidence and
analysis tools, `companion_tools`: demo, sitl, analyze, replay, campaign, fuzz, bench) are
found through the entry-point group `companion.commands`: each entry point is a
`register(subparsers)` function. The product never imports them; a subcommand whose
optional dependency is missing says which extra installs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, entry_points, version
from pathlib import Path
from typing import TypeAlias

from companion.errors import CompanionError

Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"
COMMANDS_GROUP = "companion.commands"
_log = logging.getLogger(__name__)
_OUR_LOGGERS = ("companion", "sim_bridge", "tools", "companion_tools")
# The optional dependencies of the subcommands, and the extra that installs each.
_EXTRAS = {
    "matplotlib": "tools", "tqdm": "tools", "tomli_w": "tools", "pyulog": "analysis",
    "filterpy": "bench", "ray": "cluster", "foxglove": "liveview", "cma": "search",
}  # fmt: skip


def _cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from companion.config import MQTT_PASSWORD_ENV, load_config
    from companion.daemon import run_daemon

    cfg = load_config(Path(args.config))
    password = os.environ.get(MQTT_PASSWORD_ENV, "")
    if password and not cfg.mqtt.password:  # how `sitl` hands the password over unwritten
        cfg = dataclasses.replace(cfg, mqtt=dataclasses.replace(cfg.mqtt, password=password))
    daemon = asyncio.run(run_daemon(cfg, Path(args.out) if args.out else None, args.duration))
    print(
        f"companion: {daemon.core.ticks} ticks, {daemon.overruns} overruns, "
        f"log {daemon.log.mcap_path if daemon.log else '-'}"
    )
    if daemon.stopped_by == signal.SIGINT:
        return 130  # as a shell reports an interrupted command
    if daemon.core.status is None:
        print(f"companion: error: no vehicle ever answered at {cfg.link.vehicle}", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="The drone safety companion: `run` keeps a PX4 or ArduPilot vehicle clear\n"
        "of the traffic it hears; the other subcommands simulate, analyse, replay and\n"
        "measure it (each with --help and examples).",
        epilog="examples:\n"
        "  companion run --config configs/companion.toml\n"
        "  companion sitl --lockstep --scenario configs/scenarios/crossing.toml "
        "--config configs/companion.toml --out out/crossing\n"
        "  companion analyze out/crossing/companion.mcap --out out/crossing/report",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    _log_level_options(parser, False)
    sub = parser.add_subparsers(dest="command", required=True, help="what to do")
    run = sub.add_parser(
        "run",
        help="the daemon: MAVLink in, AI-CBF, velocity setpoints out",
        epilog="examples:\n  companion run --config configs/companion.toml --out out/flight\n\n"
        "exit status: 0 stopped (SIGTERM, --duration), 1 no vehicle ever answered, 2 bad\n"
        "configuration, 130 interrupted (SIGINT)",
    )
    run.add_argument("--config", required=True, help="companion TOML (configs/companion.toml)")
    run.add_argument("--out", help="log folder (default: daemon.log_dir)")
    run.add_argument("--duration", type=float, help="stop after this many seconds")
    run.set_defaults(func=_cmd_run)
    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            register = ep.load()
        except ModuleNotFoundError as exc:  # the tools are not installed beside the product
            _log.debug("subcommands %s not available: %s", ep.value, exc)
            continue
        register(sub)
    _conventions_everywhere(parser)
    return parser


def _version() -> str:
    try:
        return version("drone-safety-companion")
    except PackageNotFoundError:  # a checkout on the path, not installed
        return "unknown (not installed)"


def _log_level_options(parser: argparse.ArgumentParser, default: object) -> None:
    """`-v` (our debug lines) or `-q` (errors only, no progress bars), never both."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "-v", "--verbose", action="store_true", default=default, help="debug logging"
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", default=default,
        help="errors only, no progress bar",
    )  # fmt: skip


def _conventions_everywhere(parser: argparse.ArgumentParser) -> None:
    """`-v`/`-q` after any subcommand too (`companion sitl … -v`), not only before it; help
    epilogs (the examples) keep their line breaks."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                child.formatter_class = argparse.RawDescriptionHelpFormatter
                _log_level_options(child, argparse.SUPPRESS)
                _conventions_everywhere(child)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if args.verbose and args.quiet:
        print("companion: error: -v and -q together", file=sys.stderr)
        return 2
    if args.verbose:  # ours in detail; asyncio's and matplotlib's debug lines stay out
        for name in _OUR_LOGGERS:
            logging.getLogger(name).setLevel(logging.DEBUG)
    elif args.quiet:
        logging.getLogger().setLevel(logging.ERROR)
    elif args.command == "run":  # the daemon tells its operator what it does
        logging.getLogger("companion").setLevel(logging.INFO)
    try:
        rc: int = args.func(args)
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # a subcommand's optional dependency
        extra = _EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(
            f"companion: error: `{args.command}` needs {exc.name}: "
            f"pip install 'drone-safety-companion[{extra}]'",
            file=sys.stderr,
        )
        return 2
    except BrokenPipeError:  # `companion analyze … | head`: the reader left before the end
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - the interpreter flushes it at exit
        return 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
