"""The error classes of openlamp: one base, one subclass per kind of mistake."""


class OpenLampError(Exception):
    """Base class of every error openlamp raises on purpose; the CLI prints it as one line."""


class ConfigError(OpenLampError):
    """A configuration value is missing, out of range or inconsistent with another one."""


class DataError(OpenLampError):
    """Input data (a file, a message, a number) is malformed or not finite."""


class WireError(DataError):
    """A message of the robots' link could not be read or written; ``reason`` is a short fixed code.

    The codes (``bad_magic``, ``version``, ``truncated``, ``oversized``, ``checksum``, ``schema``,
    ``non_finite``) are what a base station counts its refusals under (``openlamp.io.wire``).
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"wire message refused ({reason}): {message}")
        self.reason = reason


class KeyFormatError(OpenLampError):
    """A key string or prefix does not follow the robot key conventions."""


class GraphError(OpenLampError):
    """A pose-graph operation is impossible: unknown node, conflicting edge, disconnected graph."""


class SolverError(OpenLampError):
    """An optimiser failed (indeterminate system, divergence, non-finite result)."""


class ReplayError(OpenLampError):
    """A replay could not go on (a robot process failed or died)."""
