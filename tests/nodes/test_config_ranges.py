"""Every numeric setting has a range that makes physical sense, and a value outside it is one line that
names the key, the value, the range and the unit."""

from __future__ import annotations

import importlib
import inspect
import math
import types
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.errors import ConfigError
from openlamp.io.setting_errors import unit_of
from openlamp.runs.settings import RunSettings, apply_setting, parse_settings

runner = CliRunner()
MODULES = [
    "nodes.config",
    "frontend.fusion",
    "frontend.scan_filter",
    "loop_closure.verify",
    "loop_closure.search",
    "loop_closure.descriptors",
    "backend.solvers",
    "backend.robust",
    "backend.pcm",
    "mapping.artifact_table",
    "mapping.voxel_map",
    "eval.anchoring",
    "sim.mission",
    "sim.world",
    "sim.instruments",
    "sim.odometry",
    "sim.routes",
    "sim.artifact_placement",
    "sim.lidar",
    "sim.imu",
    "sim.uwb",
]


def _models() -> list[type[BaseModel]]:
    out = []
    for name in MODULES:
        module = importlib.import_module(f"openlamp.{name}")
        out += [
            c
            for c in vars(module).values()
            if inspect.isclass(c) and issubclass(c, BaseModel) and c.__module__ == module.__name__
        ]
    return out


def _is_number(annotation: object) -> bool:
    """A float or int field (or one of them or None), not a bool or a tuple."""
    args = (
        typing.get_args(annotation)
        if typing.get_origin(annotation) in (typing.Union, types.UnionType)
        else ()
    )
    return any(a in (int, float) for a in (args or (annotation,)))


def _elements(annotation: object) -> list[object]:
    """The numeric element types of a tuple field (nested tuples and ``| None`` looked into), else []."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return [e for a in typing.get_args(annotation) for e in _elements(a)]
    if origin is tuple:
        return [e for a in typing.get_args(annotation) if a is not Ellipsis for e in _elements(a) or [a]]
    return []


def _bounds(info: object) -> tuple[float | None, float | None]:
    low = high = None
    for bound in getattr(info, "metadata", []):
        low = next((getattr(bound, n) for n in ("ge", "gt") if getattr(bound, n, None) is not None), low)
        high = next((getattr(bound, n) for n in ("le", "lt") if getattr(bound, n, None) is not None), high)
    return low, high


def _element_bounds(element: object) -> tuple[float | None, float | None]:
    """The bounds an ``Annotated[float, Field(...)]`` element carries."""
    metadata = [m for a in typing.get_args(element)[1:] for m in getattr(a, "metadata", [a])]
    return _bounds(types.SimpleNamespace(metadata=metadata))


# Checked by their own validators (finite, one per robot): an offset of a turn and more only wraps.
OWN_CHECKS = {"GateConfig.yaw_offsets_deg[]", "GateConfig.translation_offsets_m[]"}


def test_every_numeric_setting_is_bounded_both_ways_and_its_default_is_inside() -> None:
    unbounded = []
    for model in _models():
        for name, info in model.model_fields.items():
            for element in _elements(info.annotation):
                low, high = _element_bounds(element)
                if low is None or high is None:
                    unbounded.append(f"{model.__name__}.{name}[]")
            if not _is_number(info.annotation):
                continue
            low, high = _bounds(info)
            if low is None or high is None or not math.isfinite(high):
                unbounded.append(f"{model.__name__}.{name}")
            if isinstance(info.default, int | float) and not isinstance(info.default, bool):
                assert low is None or info.default >= low, (model.__name__, name)
                assert high is None or info.default <= high, (model.__name__, name)
        if _constructible(model):  # the defaults, validated, are in range
            model.model_validate(model().model_dump())
    assert set(unbounded) == OWN_CHECKS, unbounded


def _constructible(model: type[BaseModel]) -> bool:
    """Whether ``model()`` needs no argument."""
    return all(not f.is_required() for f in model.model_fields.values())


def test_angles_are_within_a_turn_and_ticks_between_a_millisecond_and_10_s() -> None:
    for model in _models():
        for name, info in model.model_fields.items():
            if not name.endswith("_deg") or f"{model.__name__}.{name}[]" in OWN_CHECKS:
                continue
            for low, high in [_element_bounds(e) for e in _elements(info.annotation)] or [_bounds(info)]:
                assert high is not None and high <= 360.0 and (low is None or low >= -360.0), name
    from openlamp.frontend.fusion import FusionConfig

    assert _bounds(FusionConfig.model_fields["tick_s"]) == (0.001, 10.0)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        (
            "robot.fusion.tick_s=1e-12",
            "--set robot.fusion.tick_s=1e-12: robot.fusion.tick_s = 1e-12 s: Input should be greater than or "
            "equal to 0.001 (allowed: 0.001 to 10 s)",
        ),
        ("robot.fusion.tick_s=.inf", "robot.fusion.tick_s = inf s: Input should be less than or equal to 10"),
        ("robot.node_rotation_deg=400", "robot.node_rotation_deg = 400 deg: Input should be less than"),
        ("base.solve_period_s=1e9", "(allowed: more than 0 and at most 86400 s)"),
        ("robot.fusion.max_speed_m_s=5e6", "robot.fusion.max_speed_m_s = 5000000.0 m/s:"),
        (
            "base.gicp.threads=100000",
            "base.gicp.threads = 100000: Input should be less than or equal to 1024",
        ),
    ],
)
def test_an_out_of_range_setting_names_key_value_range_and_unit_in_one_line(
    setting: str, message: str
) -> None:
    with pytest.raises(ConfigError) as err:
        apply_setting(RunSettings(), setting)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_settings_file_with_a_picosecond_tick_is_refused_before_the_run(tmp_path: Path) -> None:
    text = "robot:\n  fusion:\n    tick_s: 1.0e-12\n"
    with pytest.raises(ConfigError, match=r"tick\.yaml: robot\.fusion\.tick_s = 1e-12 s: .*0\.001 to 10 s"):
        parse_settings(text, "tick.yaml")
    settings = tmp_path / "tick.yaml"
    settings.write_text(text)
    args = ["run", str(tmp_path / "none"), "-o", str(tmp_path / "out"), "--settings", str(settings)]
    result = runner.invoke(app, args, env={"COLUMNS": "250"})
    assert result.exit_code == 1 and "robot.fusion.tick_s = 1e-12 s" in result.output, result.output


def test_simulate_refuses_a_billion_second_mission_with_its_range(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["simulate", "-o", str(tmp_path / "m"), "--duration", "1e9"], env={"COLUMNS": "250"}
    )
    assert result.exit_code == 1
    assert (
        "bad option duration_s = 1000000000.0 s: Input should be less than or equal to 86400" in result.output
    )
    assert "(allowed: more than 0 and at most 86400 s)" in result.output
    assert not (tmp_path / "m" / "mission.yaml").exists()


def test_a_duration_longer_than_the_worlds_routes_is_refused_not_cut_short() -> None:
    from openlamp.sim.mission import MissionConfig, _robot_trajectories
    from openlamp.sim.world import TunnelConfig, procedural_tunnels

    world = procedural_tunnels(TunnelConfig(grid=(2, 2), dead_ends=0, alcoves=0, rocks=0), 1)
    config = MissionConfig(robots=1, duration_s=20_000.0, start_interval_s=0.0)
    with pytest.raises(
        ConfigError, match=r"duration_s = 20000 s: the routes this world allows end after [\d,]+ s"
    ):
        _robot_trajectories(world, config, ["alpha"], [config.epoch_s])


@pytest.mark.parametrize(
    "key", ["tick_s", "max_speed_m_s", "node_rotation_deg", "rate_hz", "voxel_m", "threads"]
)
def test_the_unit_comes_from_the_name(key: str) -> None:
    expected = {
        "tick_s": "s",
        "max_speed_m_s": "m/s",
        "node_rotation_deg": "deg",
        "rate_hz": "Hz",
        "voxel_m": "m",
    }
    assert unit_of(key) == expected.get(key, "")
