"""The package's one exception tree; library errors are translated at the boundary.

Every error the flight product, the simulator and the tools raise on purpose derives from
`CompanionError`, so a caller (the CLI) catches one type and prints its message. Where a
library raises (socket, MCAP, MAVSDK, a QP solver), the seam re-raises one of these with
`raise … from` so the cause stays attached.
"""


class CompanionError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(CompanionError):
    """A configuration or scenario file is malformed; the message names the key."""


class ScenarioError(ConfigError):
    """A scenario file describes an impossible or inconsistent world."""


class SolverError(CompanionError):
    """A QP backend failed in a way the filter cannot classify (never escapes `step`)."""


class TransportError(CompanionError):
    """A link cannot be opened or is misconfigured."""


class VehicleCommandError(TransportError):
    """The autopilot (through MAVSDK) refused or failed a command; `result` is MAVSDK's."""

    def __init__(self, what: str, result: str) -> None:
        super().__init__(f"{what} failed: {result}")
        self.result = result


class LogError(CompanionError):
    """A log file cannot be read."""


class LiveViewError(CompanionError):
    """The live view cannot start (the SDK is missing or the port is taken)."""


class BrokerError(CompanionError):
    """mosquitto is missing or did not start (`tools.broker`, the tests' and benches' broker)."""
