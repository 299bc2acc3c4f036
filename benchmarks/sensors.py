"""Real sensors (issue 21): one mission per simulated lidar model and world, run with ``lamp run``'s defaults.

For each world and each lidar of ``sim.lidar.LIDAR_MODELS`` (read when the script starts, so a model
added there is measured too), this simulates a mission as ``lamp simulate --lidar NAME --world W
--robots N --duration S --seed K`` does and runs it as ``lamp run MISSION -o OUT`` does with no
option: no profile, no settings file, no ``--set``, so what is measured is what a user gets. Every
mission of one world has the same seed, so the robots drive the same routes with the same odometry
errors and only the lidar changes.

    .venv/bin/python benchmarks/sensors.py [--worlds mine,tunnels] [--lidars vlp16,os1-64] [--robots 3]
                                           [--duration 600] [--seed 0] [--keep DIR | --rescore DIR]
                                           [--quick]

``--quick``: 2 robots, 180 s, the vlp16 and one other model (the os1-64, or the first other one).
Missions and runs are written under a temporary folder and removed afterwards, or kept in
``--keep DIR`` (``DIR/<world>-<lidar>/mission`` and ``.../run``, as the two commands write them);
``--rescore DIR`` scores what an earlier ``--keep DIR`` kept again, without simulating or running.

One row per (world, lidar):

- points per sweep: the mean over the bag's lidar messages (keyed sweeps as the driver gives them);
- closures true / false: the base station's accepted closures the truth confirms and those it does
  not (``summary.json`` ``loop_closures.accepted``, ``false_accepted``: more than 1 m or 5 deg off);
- recall against the mission's true revisits (``openlamp.eval.revisits``): a node is a revisit when
  its true position lies within the search radius (``BaseConfig.search.search_radius_m``) of a node
  of another robot, or of its own robot at least ``search.skip_recent_m`` of travel earlier; it is
  recalled when an accepted true closure (within 1 m and 5 deg of the truth) ends within 3 nodes of
  it on its robot. The reclosing distance keeps it well below 1: compare rows, not against 1;
- recall in view: the same over the revisits the lidar could see, for a lidar that looks one way
  (the Mid-70's 70 deg cone): pairs of nodes whose headings differ by less than its field of view;
- ATE m per robot of the base station's trajectories, and of the fused odometry;
- artifacts within 5 m of those seen (a camera had them in view), and their mean error;
- the odometry factor: the robots' own estimate of how far their odometry sigmas must be scaled
  (``robots.<name>.odometry_self_estimate``, translation and rotation; n/a where a run has none)
  against the ground truth's (``odometry_consistency.sigma_scale``, ``rotation_sigma_scale``);
- wall seconds to simulate the mission and to run it.

A second table says why the revisits in view that no true closure reached were missed: for each, the
commonest verdict on the estimate's candidates near it, or "no candidate".

Then the issue's targets, row by row: 0 false closures, every seen artifact within 5 m, their mean
error under 1 m, and a recall no worse than the vlp16's in the same world.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common import console, option, simulate_folder, table, timed
from openlamp.cli.run_cmd import full_run, settings_from_options
from openlamp.core.keys import key_index, key_prefix, parse_key
from openlamp.errors import OpenLampError
from openlamp.eval.revisits import RevisitRecall, revisit_nodes, revisit_recall
from openlamp.eval.truth_scores import ClosureError, truth_at
from openlamp.io.ground_truth import read_ground_truth
from openlamp.io.ros_codec import typestore
from openlamp.io.session import FILENAME as SESSION_FILE
from openlamp.io.session import read_session
from openlamp.loop_closure.search import SearchConfig
from openlamp.runs.run_outputs import reason_kind
from openlamp.sim.lidar import LIDAR_MODELS, horizontal_fov_deg, lidar_model
from openlamp.sim.world_loader import find_mine

REFERENCE = "vlp16"
"""The lidar whose recall every other one must match in the same world."""
QUICK_OTHER = "os1-64"
"""The second lidar of ``--quick`` (the first other model when this one is gone)."""
RECALL_WINDOW = 3
"""A closure recalls the revisits within this many nodes of its ends."""


def points_per_sweep(bag: Path) -> float:
    """The mean number of points of the bag's lidar messages."""
    from rosbags.highlevel import AnyReader

    counts = []
    with AnyReader([bag], default_typestore=typestore()) as reader:
        clouds = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        for connection, _, raw in reader.messages(connections=clouds):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            counts.append(int(msg.width) * int(msg.height))
    return statistics.fmean(counts) if counts else float("nan")


def node_positions(
    mission: Path, run: Path
) -> tuple[dict[str, np.ndarray], dict[int, tuple[str, int]], dict[str, np.ndarray]]:
    """Each robot's true node positions in node order, every node key's (robot, index) among them, and
    each robot's true node headings (yaw, radians).

    The keys and stamps are the run's (its session file); the positions the mission's ground truth
    at those stamps. A node the truth does not cover is left out.
    """
    truth = read_ground_truth(mission).trajectories
    session = read_session(run / SESSION_FILE)
    keys: dict[str, list[tuple[int, float]]] = {name: [] for name in session.robots.values()}
    for node in session.graph.nodes():
        name = session.robots.get(key_prefix(node.key))
        if name is not None and node.stamp is not None:
            keys[name].append((node.key, node.stamp))
    positions, where, headings = {}, {}, {}
    for name, nodes in keys.items():
        nodes.sort(key=lambda item: key_index(item[0]))
        if name not in truth or not nodes:
            positions[name], headings[name] = np.zeros((0, 3)), np.zeros(0)
            continue
        poses = truth_at(truth[name], np.array([stamp for _, stamp in nodes]))
        covered = np.all(np.isfinite(poses[:, :3, 3]), axis=1)
        positions[name] = poses[covered, :3, 3]
        headings[name] = np.arctan2(poses[covered, 1, 0], poses[covered, 0, 0])
        for index, (key, _) in enumerate(k for k, ok in zip(nodes, covered, strict=True) if ok):
            where[key] = (name, index)
    return positions, where, headings


def true_closures(run: Path) -> list[tuple[str, str]]:
    """The accepted closures of a run (its ``loop_closures.csv``) the truth confirms: within 1 m and 5 deg."""
    with (run / "loop_closures.csv").open() as handle:
        rows = [r for r in csv.DictReader(handle) if r["accepted"] == "True" and r.get("true_error_m")]
    return [
        (r["from"], r["to"])
        for r in rows
        if not ClosureError(float(r["true_error_m"]), float(r["true_error_deg"])).is_false()
    ]


def run_recall(
    mission: Path, run: Path, search: SearchConfig, field_of_view_deg: float = 360.0
) -> tuple[RevisitRecall, RevisitRecall]:
    """The run's recall of the mission's true revisits, and of those in the lidar's view (the module
    docstring says how)."""
    positions, where, headings = node_positions(mission, run)
    ends = [(parse_key(a), parse_key(b)) for a, b in true_closures(run)]
    closures = [(where[a], where[b]) for a, b in ends if a in where and b in where]
    radius, skip = search.search_radius_m, search.skip_recent_m
    every = revisit_recall(positions, closures, radius, skip, RECALL_WINDOW)
    if field_of_view_deg >= 360.0:
        return every, every
    in_view = revisit_recall(positions, closures, radius, skip, RECALL_WINDOW, headings, field_of_view_deg)
    return every, in_view


def missed_in_view(mission: Path, run: Path, search: SearchConfig, field_of_view_deg: float) -> Counter[str]:
    """Why the in-view revisits no true closure reached were missed: for each, the commonest verdict on
    the estimate's candidates (radius search, the robots' seeds) ending within the recall window of
    it, or "no candidate" where none was registered there (never proposed, held back by the
    reclosing distance or the view test, or dropped for the base's budget)."""
    positions, where, headings = node_positions(mission, run)
    revisits = revisit_nodes(
        positions, search.search_radius_m, search.skip_recent_m, headings, field_of_view_deg
    )
    true = set(true_closures(run))
    reached = {name: np.zeros(len(flags), dtype=bool) for name, flags in revisits.items()}
    verdicts: dict[str, list[list[str]]] = {name: [[] for _ in flags] for name, flags in revisits.items()}
    with (run / "loop_closures.csv").open() as handle:
        for r in csv.DictReader(handle):
            is_true = (r["from"], r["to"]) in true
            for end in (r["from"], r["to"]):
                if (ref := where.get(parse_key(end))) is None:
                    continue
                name, index = ref
                window = range(
                    max(index - RECALL_WINDOW, 0), min(index + RECALL_WINDOW + 1, len(reached[name]))
                )
                if is_true:
                    reached[name][window.start : window.stop] = True
                elif "descriptor" not in r["proposed_by"]:  # a descriptor's proposal is not the estimate's
                    for j in window:
                        verdicts[name][j].append(reason_kind(r["reason"]))
    out: Counter[str] = Counter()
    for name, flags in revisits.items():
        for index in np.flatnonzero(flags & ~reached[name]):
            near = verdicts[name][index]
            out[Counter(near).most_common(1)[0][0] if near else "no candidate"] += 1
    return out


def per_robot(summary: dict[str, Any], value: Any) -> str:
    """``value(entry)`` of each robot of a summary, in name order, as "a/b/c" ("-" where a robot has none,
    "n/a" when none has)."""
    out = []
    for _, entry in sorted(summary["robots"].items()):
        got = value(entry)
        out.append(None if got is None or not math.isfinite(got) else f"{got:.2f}")
    return "n/a" if all(v is None for v in out) else "/".join("-" if v is None else v for v in out)


def odometry_factors(summary: dict[str, Any]) -> tuple[str, str]:
    """The robots' own odometry factors and the ground truth's, each as translation over rotation."""

    def lines(section: str, translation: str, rotation: str) -> str:
        def pick(name: str) -> Any:
            return lambda entry: (entry.get(section) or {}).get(name)

        return f"t {per_robot(summary, pick(translation))}\nr {per_robot(summary, pick(rotation))}"

    return (
        lines("odometry_self_estimate", "translation_factor", "rotation_factor"),
        lines("odometry_consistency", "sigma_scale", "rotation_sigma_scale"),
    )


def row(world: str, lidar: str, result: dict[str, Any]) -> list[str]:
    """One table row of a measured mission."""
    summary, recall = result["summary"], result["recall"]
    closures = summary["loop_closures"]
    false = closures.get("false_accepted", 0)
    true = closures.get("checked_against_truth", closures["accepted"]) - false
    seen = summary.get("artifacts_seen", summary.get("artifacts_total", 0))
    mean = summary.get("artifact_error_mean_m")
    estimated, measured = odometry_factors(summary)
    return [
        world,
        lidar,
        f"{result['points']:,.0f}",
        f"{true}/{false}",
        f"{recall.recall:.2f} ({recall.recalled}/{recall.revisits})",
        f"{result['in_view'].recall:.2f} ({result['in_view'].revisits})",
        per_robot(summary, lambda e: e.get("ate_m")),
        per_robot(summary, lambda e: e.get("ate_odometry_m")),
        f"{summary.get('artifacts_within_5m', 0)}/{seen}",
        "n/a" if mean is None or not math.isfinite(mean) else f"{mean:.2f}",
        estimated,
        measured,
        "-" if result["run_s"] is None else f"{result['simulate_s']:.0f}+{result['run_s']:.0f}",
    ]


def verdicts(results: dict[tuple[str, str], dict[str, Any]]) -> list[list[str]]:
    """The issue's targets for every measured mission: PASS, FAIL or n/a each, and all that apply.

    The mean error is n/a when no artifact was seen; the recall is n/a for the vlp16 itself (the
    reference) and in a world without a vlp16 row.
    """
    rows = []
    for (world, lidar), result in results.items():
        summary = result["summary"]
        seen = summary.get("artifacts_seen", summary.get("artifacts_total", 0))
        mean = summary.get("artifact_error_mean_m")
        reference = results.get((world, REFERENCE))
        recall = result["recall"].recall
        checks: list[bool | None] = [
            summary["loop_closures"].get("false_accepted", 0) == 0,
            summary.get("artifacts_within_5m", 0) >= seen,
            None if seen == 0 else mean is not None and math.isfinite(mean) and mean < 1.0,
            # NaN (no revisit) fails: a mission without revisits says nothing about recall.
            None
            if reference is None or lidar == REFERENCE
            else math.isfinite(recall) and recall >= reference["recall"].recall,
        ]
        words = ["n/a" if ok is None else "PASS" if ok else "FAIL" for ok in checks]
        every = all(ok is not False for ok in checks)
        rows.append([world, lidar, *words, "PASS" if every else "FAIL"])
    return rows


def measure(world: str, lidar: str, folder: Path, robots: int, duration: float, seed: int) -> dict[str, Any]:
    """Simulate one mission, run it with lamp run's defaults, and gather what the table shows."""
    mission, run = folder / "mission", folder / "run"
    _, simulate_s = timed(simulate_folder, world, lidar, robots, duration, seed, mission)
    settings = settings_from_options(None, None, None)
    summary, run_s = timed(full_run, mission, run, True, settings)
    return scored(lidar, folder, summary, simulate_s, run_s)


def scored(
    lidar: str, folder: Path, summary: dict[str, Any], simulate_s: float | None, run_s: float | None
) -> dict[str, Any]:
    """What the table shows of one written mission and its run (``folder/mission``, ``folder/run``)."""
    search = settings_from_options(None, None, None).base.search
    view = horizontal_fov_deg(lidar_model(lidar))
    every, in_view = run_recall(folder / "mission", folder / "run", search, view)
    missed = missed_in_view(folder / "mission", folder / "run", search, view)
    return {
        "missed": missed,
        "summary": summary,
        "recall": every,
        "in_view": in_view,
        "points": points_per_sweep(folder / "mission" / "bag"),
        "simulate_s": simulate_s,
        "run_s": run_s,
    }


def rescored(folder: Path, worlds: list[str], lidars: list[str]) -> dict[tuple[str, str], dict[str, Any]]:
    """The rows of missions and runs kept by an earlier ``--keep DIR``, scored again without running."""
    results = {}
    for world in worlds:
        for lidar in lidars:
            kept = folder / f"{world}-{lidar}"
            if (kept / "run" / "summary.json").is_file():
                summary = json.loads((kept / "run" / "summary.json").read_text())
                results[(world, lidar)] = scored(lidar, kept, summary, None, None)
    return results


def chosen_lidars(argv: list[str], quick: bool) -> list[str]:
    """The lidars to measure: ``--lidars``, else every model (the vlp16 and one other with ``--quick``)."""
    given = option(argv, "--lidars", "")
    if given:
        names = [name.strip().lower() for name in given.split(",") if name.strip()]
        for name in names:
            lidar_model(name)  # a DataError naming the models for an unknown one
        return names
    models = list(LIDAR_MODELS)
    if not quick:
        return models
    others = [name for name in models if name != REFERENCE]
    other = QUICK_OTHER if QUICK_OTHER in others else others[0]
    return [REFERENCE, other]


def main(argv: list[str]) -> None:
    """Measure every (world, lidar) mission and print the table and the targets."""
    quick = "--quick" in argv
    worlds = [w.strip() for w in option(argv, "--worlds", "mine,tunnels").split(",") if w.strip()]
    robots = int(option(argv, "--robots", "2" if quick else "3"))
    duration = float(option(argv, "--duration", "180" if quick else "600"))
    seed = int(option(argv, "--seed", "0"))
    keep = option(argv, "--keep", "")
    try:
        lidars = chosen_lidars(argv, quick)
    except OpenLampError as err:
        console.print(f"[red]{err}[/]")
        sys.exit(2)
    if "mine" in worlds and find_mine() is None:
        console.print("[red]the mine map was not found ($OPENLAMP_MINE): give --worlds tunnels[/]")
        sys.exit(2)
    search = settings_from_options(None, None, None).base.search
    console.print(
        f"{robots} robots, {duration:.0f} s, seed {seed}; lamp run's defaults (no profile, no --set); "
        f"recall: revisits within {search.search_radius_m:g} m (own robot {search.skip_recent_m:g} m of "
        f"travel earlier), closures within {RECALL_WINDOW} nodes"
    )
    started = time.perf_counter()
    results: dict[tuple[str, str], dict[str, Any]] = {}
    again = option(argv, "--rescore", "")
    if again:
        results = rescored(Path(again), worlds, lidars)
    else:
        with tempfile.TemporaryDirectory(prefix="openlamp-sensors-") as temporary:
            scratch = Path(keep or temporary)
            for world in worlds:
                for lidar in lidars:
                    folder = scratch / f"{world}-{lidar}"
                    results[(world, lidar)] = measure(world, lidar, folder, robots, duration, seed)
                    console.print(f"{world}, {lidar}: done ({time.perf_counter() - started:.0f} s)")
    columns = [
        "world",
        "lidar",
        "points/sweep",
        "closures true/false",
        "recall",
        "recall in view (revisits)",
        "base ATE m",
        "odometry ATE m",
        "artifacts 5 m/seen",
        "artifact error m",
        "odometry factor own",
        "odometry factor truth",
        "wall s sim+run",
    ]
    table(
        f"lidar models, {robots} robots, {duration:.0f} s, seed {seed}, lamp run's defaults",
        columns,
        [row(world, lidar, result) for (world, lidar), result in results.items()],
    )
    table(
        "why the revisits in view were missed (the commonest verdict on the estimate's candidates near each)",
        ["world", "lidar", "missed", "verdicts"],
        [
            [
                world,
                lidar,
                f"{sum(r['missed'].values()):,}",
                ", ".join(f"{k} {n}" for k, n in r["missed"].most_common()),
            ]
            for (world, lidar), r in results.items()
        ],
    )
    judged = verdicts(results)
    targets = ["0 false closures", "seen within 5 m", "mean < 1 m", "recall >= vlp16's"]
    table("the issue's targets", ["world", "lidar", *targets, "all"], judged)
    failing = [
        f"{world} {lidar} ({', '.join(t for t, v in zip(targets, rest, strict=False) if v == 'FAIL')})"
        for world, lidar, *rest in judged
        if rest[-1] == "FAIL"
    ]
    passed = len(judged) - len(failing)
    console.print(
        f"targets: {passed} of {len(judged)} missions meet every target"
        + (f"; failing: {'; '.join(failing)}" if failing else "")
    )
    console.print(f"{time.perf_counter() - started:.0f} s wall")


if __name__ == "__main__":
    main(sys.argv[1:])
