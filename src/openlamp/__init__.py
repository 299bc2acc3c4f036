"""openlamp: open multi-robot lidar SLAM for GPS-denied, perceptually degraded places."""

from openlamp.errors import (
    ConfigError,
    DataError,
    GraphError,
    KeyFormatError,
    OpenLampError,
    SolverError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataError",
    "GraphError",
    "KeyFormatError",
    "OpenLampError",
    "SolverError",
    "__version__",
]
