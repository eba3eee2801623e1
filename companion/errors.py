"""The package's one exception tree; library errors are translated at the boundary."""


class CompanionError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(CompanionError):
    """A configuration or scenario file is malformed; the message names the key."""


class ScenarioError(ConfigError):
    """A scenario file describes an impossible or inconsistent world."""


class SolverError(CompanionError):
    """A QP backend failed in a way the filter cannot classify (never escapes `step`)."""
