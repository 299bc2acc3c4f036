"""Replay benchmark: where a mission replay's CPU goes, and the real-time factor that leaves room for.

``lamp run`` on a 2-core machine runs every robot and the base station side by side, so its
real-time factor can never beat ``span / (CPU of all parts / 2)``: that bound assumes both cores
busy all the time. This script measures, on one mission:

1. ``replay_bag`` as ``lamp run`` calls it (robots in 2 processes beside the base station): the
   wall time and the real-time factor a user gets.
2. Every robot in this process, then the base station alone on the robots' recorded outputs, in
   a fresh process as in lamp run: the CPU seconds of each part, and within them the CPU spent
   inside the compiled libraries that do the heavy lifting (small_gicp's scan preparation and
   registration, GTSAM's optimisers and eliminations; timed at their Python entry points).

It prints the CPU per part and robot, the bound on the real-time factor from all the CPU, and the
bound from the library calls alone, as if every line of Python cost nothing. The ratio of the
measured factor to the first bound is how well the processes share the two cores.

Run: .venv/bin/python benchmarks/replay.py [MISSION] [--quick] [robot options] [--second-opinion M|none]
  MISSION: a mission folder (with bag/) or a bag; without it the demo's mission is simulated
  (the mine world when its map is found, else procedural tunnels) into a temporary folder.
  --quick: a 120 s mission instead of the demo's 600 s.
  robot options (``common.robot_config``): by default lamp demo's settings; give
  --odometry-sigma-scale 1 --max-closure-sigma none for lamp run's defaults.
  --second-opinion: the base station's (``common.base_config``; by default lamp run's).
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gtsam
import small_gicp

from common import (
    VALUED_ROBOT_OPTIONS,
    base_config,
    describe_base_config,
    describe_robot_config,
    robot_config,
    table,
)
from openlamp.core.messages import SensorMessage
from openlamp.io.ros import read_bag
from openlamp.loop_closure.store import ScanStore
from openlamp.mapping.voxel_map import VoxelMap
from openlamp.nodes import robot as robot_module
from openlamp.nodes import solve as solve_module
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.nodes.robot import RobotLamp, StepOutput
from openlamp.runs.settings import demo_settings
from openlamp.runtime import replay as replay_module
from openlamp.runtime.replay import replay_bag, replay_robots

CORES = 2
"""The machine's cores: the bound assumes all of them busy for the whole replay."""
_DEMO_ROBOT = demo_settings().robot
DEMO_SETTINGS = {
    "--odometry-sigma-scale": str(_DEMO_ROBOT.odometry_sigma_scale),
    "--odometry-rotation-sigma-scale": str(_DEMO_ROBOT.odometry_rotation_sigma_scale),
    "--max-closure-sigma": str(_DEMO_ROBOT.max_closure_sigma_m),
}
"""The robot settings measured unless the options say otherwise: lamp demo's (the simulated profile)."""


class Clock:
    """CPU seconds per (owner, part), with the owner of the code running now."""

    def __init__(self) -> None:
        self.seconds: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.owner = "?"

    def add(self, part: str, seconds: float, owner: str | None = None) -> None:
        """Count ``seconds`` of CPU for ``part`` of ``owner`` (the current owner by default)."""
        self.seconds[owner or self.owner][part] += seconds


@contextmanager
def patched(
    patches: list[tuple[Any, str, Callable[[Callable[..., Any]], Callable[..., Any]]]],
) -> Iterator[None]:
    """Replace ``owner.name`` by ``make(original)`` for each patch, and put the originals back after."""
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in patches]
    try:
        for (owner, name, make), (_, _, original) in zip(patches, originals, strict=True):
            setattr(owner, name, make(original))
        yield
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)


def timer(
    clock: Clock, part: str, owner_of: Callable[..., str] | None = None, owns: bool = False
) -> Callable[..., Any]:
    """A patch maker that counts the CPU of every call in ``part`` of the owner ``owner_of`` names;
    with ``owns``, that owner is also the clock's current one during the call (for the calls inside)."""

    def make(original: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            owner = owner_of(*args) if owner_of else None
            before = clock.owner
            if owns and owner is not None:
                clock.owner = owner
            started = time.process_time()
            try:
                return original(*args, **kwargs)
            finally:
                clock.add(part, time.process_time() - started, owner)
                clock.owner = before

        return timed

    return make


def library_patches(clock: Clock) -> list[tuple[Any, str, Callable[..., Any]]]:
    """Timers on the entry points of small_gicp and GTSAM that openlamp calls (none calls another)."""
    return [
        (small_gicp, "preprocess_points", timer(clock, "lib: small_gicp")),
        (small_gicp, "align", timer(clock, "lib: small_gicp")),
        (gtsam.LevenbergMarquardtOptimizer, "optimize", timer(clock, "lib: gtsam")),
        (gtsam.GncLMOptimizer, "optimize", timer(clock, "lib: gtsam")),
        (gtsam.GaussianFactorGraph, "eliminateMultifrontal", timer(clock, "lib: gtsam")),
        (gtsam.NonlinearFactorGraph, "linearize", timer(clock, "lib: gtsam")),
    ]


def robots_alone(
    path: Path, clock: Clock, config: RobotConfig | None = None
) -> tuple[list[tuple[str, Any, Any]], float, float]:
    """Replay every robot in this process; return their outputs as the base station gets them,
    the mission span and the CPU seconds in all."""
    events: list[tuple[str, Any, Any]] = []

    def owner(lamp: RobotLamp, *_: Any) -> str:
        return lamp.robot.name

    parts = [
        (RobotLamp, "handle", timer(clock, "messages in (fusion buffers)", owner)),
        (RobotLamp, "_solve", timer(clock, "on-board solves", owner)),
        (RobotLamp, "_radius_search", timer(clock, "loop closures (search, GICP)", owner)),
        (robot_module, "deskew", timer(clock, "keyed scans: deskew")),
        (robot_module, "filter_scan", timer(clock, "keyed scans: filter")),
        (ScanStore, "add", timer(clock, "keyed scans: GICP preparation")),
        (robot_module.OdometryFusion, "advance", timer(clock, "odometry fusion (ticks)")),
        (RobotLamp, "step", timer(clock, "steps in all", owner, owns=True)),
    ]

    def messages() -> Iterator[SensorMessage]:
        stream = iter(read_bag(path))
        while True:
            started = time.process_time()
            message = next(stream, None)
            if message is None:
                return
            clock.add("bag (read, decode)", time.process_time() - started, message.robot)
            yield message

    first: list[float] = []

    def deliver(name: str, out: StepOutput) -> None:
        events.append(("out", name, out))

    def tick(stamp: float) -> None:
        if not first:
            first.append(stamp)
        events.append(("tick", stamp, None))

    started = time.process_time()
    with patched(parts + library_patches(clock)):
        _, report = replay_robots(messages(), None, config, 0.1, deliver, tick)
    return events, report.end_s - min(first or [report.end_s]), time.process_time() - started


def base_alone(blobs: list[bytes], clock: Clock, config: BaseConfig | None = None) -> float:
    """Feed the recorded robot outputs (one pickled event each) to a base station; return its CPU.

    Each event is unpickled when it is due, as lamp run's base station takes it off a queue: a
    process that held every robot's outputs as objects made its garbage collector walk them all
    (in two runs on the demo mission the base station took 69 s of CPU that way, 61 s this way).
    """
    clock.owner = "base station"
    parts = [
        (solve_module, "robust_optimize", timer(clock, "solves: robust back-end")),
        (solve_module.KeptPcm, "decide", timer(clock, "solves: PCM")),
        (BaseStationLamp, "_verify_budget", timer(clock, "loop closures (search, GICP)")),
        (BaseStationLamp, "_search_new", timer(clock, "candidate search (radius, descriptors)")),
        (BaseStationLamp, "_take_scans", timer(clock, "keyed scans in (map insert)")),
        (VoxelMap, "update", timer(clock, "map re-render")),
        (BaseStationLamp, "solve", timer(clock, "solves: the rest")),
    ]
    feed = replay_module._BaseFeed(config, 1.0, None, None, 0)
    started = time.process_time()
    with patched(parts + library_patches(clock)):
        for blob in blobs:
            kind, a, b = pickle.loads(blob)
            if kind == "out":
                feed.deliver(a, b)
            else:
                feed.tick(a)
        feed.finish()
        _ = feed.base.map  # lamp run reads the map once, at the end
    spent = time.process_time() - started
    # "solves: the rest" timed the whole solve: take out what the finer timers counted inside it.
    own = clock.seconds["base station"]
    own["solves: the rest"] -= own["solves: robust back-end"] + own["solves: PCM"]
    return spent


def base_process(events: Path, result: Path, argv: list[str]) -> None:
    """The base-station part in a process of its own: events from one file, CPU per part to another."""
    with events.open("rb") as f:
        blobs = pickle.load(f)
    clock = Clock()
    spent = base_alone(blobs, clock, base_config(argv))
    with result.open("wb") as f:
        pickle.dump((spent, {k: dict(v) for k, v in clock.seconds.items()}), f)


def mission_bag(argument: str | None, quick: bool, folder: Path) -> Path:
    """The bag to replay: the given mission's, or the demo's mission simulated into ``folder``."""
    if argument is not None:
        given = Path(argument)
        return given / "bag" if (given / "bag").is_dir() else given
    from openlamp.sim.mission import MissionConfig, simulate_mission
    from openlamp.sim.recording import write_mission
    from openlamp.sim.world_loader import find_mine, load_world

    world = "mine" if find_mine() is not None else "tunnels"
    config = MissionConfig(world=world, duration_s=120.0 if quick else 600.0)
    print(f"simulating the demo mission ({world}, {config.duration_s:.0f} s) into {folder}", flush=True)
    write_mission(simulate_mission(config, load_world(config.world, config.tunnels, config.seed)), folder)
    return folder / "bag"


STEP_PARTS = (
    "on-board solves",
    "loop closures (search, GICP)",
    "keyed scans: deskew",
    "keyed scans: filter",
    "keyed scans: GICP preparation",
    "odometry fusion (ticks)",
)
"""The robot's timed parts that run inside its ``step``."""


def robot_rows(clock: Clock, robots: list[str]) -> dict[str, dict[str, float]]:
    """Each robot's exclusive CPU per part: the step's untimed rest becomes its own row."""
    out = {}
    for name in robots:
        seconds = dict(clock.seconds[name])
        steps = seconds.pop("steps in all", 0.0)
        seconds["the rest of the step (handlers, graph, outputs)"] = steps - sum(
            seconds.get(p, 0.0) for p in STEP_PARTS
        )
        out[name] = seconds
    return out


def main() -> None:
    """Measure one mission as lamp run replays it and part by part; print where its CPU goes."""
    if "--base-process" in sys.argv:
        at = sys.argv.index("--base-process")
        base_process(Path(sys.argv[at + 1]), Path(sys.argv[at + 2]), sys.argv[at + 3 :])
        return
    argv = sys.argv[1:]
    quick = "--quick" in argv
    config = robot_config(argv, DEMO_SETTINGS)
    base = base_config(argv)
    opinion = argv[argv.index("--second-opinion") :][:2] if "--second-opinion" in argv else []
    valued = {i + 1 for i, a in enumerate(argv) if a in (*VALUED_ROBOT_OPTIONS, "--second-opinion")}
    given = [a for i, a in enumerate(argv) if not a.startswith("--") and i not in valued]
    with tempfile.TemporaryDirectory(prefix="openlamp-replay-") as temporary:
        bag = mission_bag(given[0] if given else None, quick, Path(temporary) / "mission")
        print(f"replaying {bag} as lamp run does (robots in 2 processes)", flush=True)
        print(describe_robot_config(config), flush=True)
        print(describe_base_config(base), flush=True)
        replay = replay_bag(bag, 2, config, base)
        wall, measured = replay.report.wall_s, replay.report.realtime_factor
        accepted = sum(1 for r in replay.base.closures if r.accepted)
        del replay
        print("the same, part by part: the robots here, the base station in a fresh process", flush=True)
        clock = Clock()
        events, span, robots_cpu = robots_alone(bag, clock, config)
        recording, result = Path(temporary) / "events.pkl", Path(temporary) / "base.pkl"
        with recording.open("wb") as f:
            pickle.dump([pickle.dumps(e, pickle.HIGHEST_PROTOCOL) for e in events], f)
        del events
        # The base station runs in a fresh process, as in lamp run, where it holds no robot's objects.
        subprocess.run(
            [sys.executable, __file__, "--base-process", str(recording), str(result), *opinion], check=True
        )
        with result.open("rb") as f:
            base_cpu, seconds = pickle.load(f)
        clock.seconds["base station"].update(seconds["base station"])
    robots = sorted(o for o in clock.seconds if o not in ("base station", "?"))
    columns = {**robot_rows(clock, robots), "base station": dict(clock.seconds["base station"])}
    base = columns["base station"]
    base["the rest of the base station"] = base_cpu - sum(
        v for p, v in base.items() if not p.startswith("lib")
    )
    totals = {o: sum(v for p, v in columns[o].items() if not p.startswith("lib")) for o in columns}
    # What no robot's timed call holds: the replay's own loop over the bag, shared by all robots.
    loop = robots_cpu - sum(totals[o] for o in robots)
    parts = sorted({p for c in columns.values() for p in c}, key=lambda p: (p.startswith("lib"), p))
    rows = [[p, *(f"{columns[o].get(p, 0.0):.1f}" for o in columns), ""] for p in parts]
    rows.append(["the replay loop", *([""] * len(columns)), f"{loop:.1f}"])
    rows.append(["CPU in all", *(f"{totals[o]:.1f}" for o in columns), f"{loop:.1f}"])
    table(
        f"CPU seconds per part, {span:.0f} s of mission (lib: inside small_gicp or GTSAM, in the rows above)",
        ["part", *columns, "replay"],
        rows,
    )
    cpu = robots_cpu + base_cpu
    library = sum(v for c in columns.values() for p, v in c.items() if p.startswith("lib"))
    bound = span / (cpu / CORES)
    table(
        "real-time factor: measured, and its bounds on this machine",
        ["what", "CPU s", "real-time factor"],
        [
            [f"lamp run's replay: {wall:.1f} s wall, {accepted} closures accepted", "", f"{measured:.1f}x"],
            [f"all the CPU above on {CORES} cores busy all the time", f"{cpu:.1f}", f"{bound:.1f}x"],
            [
                "the library calls alone (as if Python cost nothing)",
                f"{library:.1f}",
                f"{span / (library / CORES):.1f}x",
            ],
            ["the CPU a factor of 20 allows", f"{span * CORES / 20:.1f}", "20.0x"],
            ["measured / bound: how well the processes share the cores", "", f"{measured / bound:.2f}"],
        ],
    )


if __name__ == "__main__":
    main()
