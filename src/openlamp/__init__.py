"""openlamp: open multi-robot lidar SLAM for GPS-denied, perceptually degraded places.

The Python API in one import::

    from openlamp import read_g2o, robust_optimize, write_g2o

    graph = read_g2o("robot_a.g2o", "robot_b.g2o", "inter_robot_closures.g2o")
    result = robust_optimize(graph)            # PCM + GNC by default
    graph.update_estimates(result.values)
    write_g2o(graph, "optimized.g2o", result.accepted)
"""

from openlamp.backend.pcm import PairwiseConsistency, PcmConfig, run_pcm
from openlamp.backend.robust import GncConfig, RobustConfig, RobustResult, robust_optimize
from openlamp.backend.solvers import IncrementalSolver, SolverConfig, optimize_lm
from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, Node, PoseGraph
from openlamp.core.keys import Robot, RobotRegistry, format_key, make_key, parse_key
from openlamp.errors import (
    ConfigError,
    DataError,
    GraphError,
    KeyFormatError,
    OpenLampError,
    SolverError,
)
from openlamp.io.g2o import read_g2o, write_g2o

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataError",
    "Edge",
    "EdgeKind",
    "GncConfig",
    "GraphError",
    "IncrementalGraph",
    "IncrementalSolver",
    "KeyFormatError",
    "Node",
    "OpenLampError",
    "PairwiseConsistency",
    "PcmConfig",
    "PoseGraph",
    "Robot",
    "RobotRegistry",
    "RobustConfig",
    "RobustResult",
    "SolverConfig",
    "SolverError",
    "__version__",
    "format_key",
    "make_key",
    "optimize_lm",
    "parse_key",
    "read_g2o",
    "robust_optimize",
    "run_pcm",
    "write_g2o",
]
