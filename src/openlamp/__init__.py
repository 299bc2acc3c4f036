"""openlamp: open multi-robot lidar SLAM for GPS-denied, perceptually degraded places.

The Python API in one import. A recorded mission through every robot and the base station::

    from openlamp import read_settings, replay_bag

    settings = read_settings("my_settings.yaml")  # or RunSettings() for the defaults
    replay = replay_bag("mission/bag", config=settings.robot, base_config=settings.base,
                        topics=settings.topics)
    base = replay.base                            # a BaseStationLamp: graph, map, artifacts
    print(base.closure_counts(), [a.id for a in base.artifacts()])

The robust back-end alone on pose graphs::

    from openlamp import read_g2o, robust_optimize, write_g2o

    graph = read_g2o("robot_a.g2o", "robot_b.g2o", "inter_robot_closures.g2o")
    result = robust_optimize(graph)            # PCM + GNC by default
    graph.update_estimates(result.values)
    write_g2o(graph, "optimized.g2o", result.accepted)

The nodes themselves (``RobotLamp``, ``BaseStationLamp``) are pure state machines: ``handle(message)``
buffers, ``step(now)`` processes and returns what changed; a runtime decides when they step.
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # typing itself is not imported: lamp's first line should cost nothing
if TYPE_CHECKING:  # the names as a type checker sees them; at run time each is imported when first used
    from typing import Any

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
    from openlamp.nodes.base_station import BaseStationLamp
    from openlamp.nodes.config import BaseConfig, RobotConfig
    from openlamp.nodes.robot import RobotLamp
    from openlamp.runs.settings import RunSettings, read_settings
    from openlamp.runtime.replay import MissionReplay, replay_bag

_WHERE = {
    "PairwiseConsistency": "openlamp.backend.pcm",
    "PcmConfig": "openlamp.backend.pcm",
    "run_pcm": "openlamp.backend.pcm",
    "GncConfig": "openlamp.backend.robust",
    "RobustConfig": "openlamp.backend.robust",
    "RobustResult": "openlamp.backend.robust",
    "robust_optimize": "openlamp.backend.robust",
    "IncrementalSolver": "openlamp.backend.solvers",
    "SolverConfig": "openlamp.backend.solvers",
    "optimize_lm": "openlamp.backend.solvers",
    "Edge": "openlamp.core.graph",
    "EdgeKind": "openlamp.core.graph",
    "IncrementalGraph": "openlamp.core.graph",
    "Node": "openlamp.core.graph",
    "PoseGraph": "openlamp.core.graph",
    "Robot": "openlamp.core.keys",
    "RobotRegistry": "openlamp.core.keys",
    "format_key": "openlamp.core.keys",
    "make_key": "openlamp.core.keys",
    "parse_key": "openlamp.core.keys",
    "ConfigError": "openlamp.errors",
    "DataError": "openlamp.errors",
    "GraphError": "openlamp.errors",
    "KeyFormatError": "openlamp.errors",
    "OpenLampError": "openlamp.errors",
    "SolverError": "openlamp.errors",
    "read_g2o": "openlamp.io.g2o",
    "write_g2o": "openlamp.io.g2o",
    "BaseStationLamp": "openlamp.nodes.base_station",
    "BaseConfig": "openlamp.nodes.config",
    "RobotConfig": "openlamp.nodes.config",
    "RobotLamp": "openlamp.nodes.robot",
    "RunSettings": "openlamp.runs.settings",
    "read_settings": "openlamp.runs.settings",
    "MissionReplay": "openlamp.runtime.replay",
    "replay_bag": "openlamp.runtime.replay",
}
"""Where each public name lives. Imported on first use (PEP 562): ``import openlamp`` and ``lamp``'s
first line cost nothing, and a Ctrl-C while GTSAM loads reaches ``lamp``'s own handler."""


def __getattr__(name: str) -> Any:
    """The public name ``name``, imported from its module on first use."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'openlamp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's names, the public ones not yet imported included."""
    return sorted(set(globals()) | set(__all__))


__version__ = "0.1.0"

__all__ = [
    "BaseConfig",
    "BaseStationLamp",
    "ConfigError",
    "DataError",
    "Edge",
    "EdgeKind",
    "GncConfig",
    "GraphError",
    "IncrementalGraph",
    "IncrementalSolver",
    "KeyFormatError",
    "MissionReplay",
    "Node",
    "OpenLampError",
    "PairwiseConsistency",
    "PcmConfig",
    "PoseGraph",
    "Robot",
    "RobotConfig",
    "RobotLamp",
    "RobotRegistry",
    "RobustConfig",
    "RobustResult",
    "RunSettings",
    "SolverConfig",
    "SolverError",
    "__version__",
    "format_key",
    "make_key",
    "optimize_lm",
    "parse_key",
    "read_g2o",
    "read_settings",
    "replay_bag",
    "robust_optimize",
    "run_pcm",
    "write_g2o",
]
