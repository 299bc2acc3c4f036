"""`lamp run` (robots and base station) and `lamp run --robots-only` on a small simulated mission."""

from __future__ import annotations

import collections
import csv
import json
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.cli.run_cmd import old_flag_sets, settings_from_options
from openlamp.io.g2o import read_g2o
from openlamp.io.trajectory import read_tum
from openlamp.nodes.config import SECOND_OPINION_SHIFT_M, BaseConfig, RobotConfig
from openlamp.nodes.odometry_calibration import APPLIED_RANGE
from openlamp.runs.run_outputs import reason_kind
from openlamp.runs.settings import DEMO_PROFILE, RunSettings, demo_settings, parse_settings, read_settings

runner = CliRunner()

# lamp demo's robot settings, as its profile (openlamp/profiles/simulated.yaml, empty now) has them
SIMULATED_ODOMETRY_SIGMA_SCALE = demo_settings().robot.odometry_sigma_scale
SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE = demo_settings().robot.rotation_sigma_scale
DEMO_MAX_CLOSURE_SIGMA_M = demo_settings().robot.max_closure_sigma_m


def test_run_robots_only_writes_every_output_with_accuracy(mission_folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["run", str(mission_folder), "-o", str(out), "--robots-only"], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    robot = out / "robots" / "alpha"
    for name in ("pose_graph.g2o", "trajectory.tum", "odometry.tum", "loop_closures.csv", "summary.json"):
        assert (robot / name).is_file(), name
    summary = json.loads((robot / "summary.json").read_text())
    assert summary["nodes"] > 50
    # The robot's own consecutive keyed scans taught it what a true match of its scans looks like.
    match = summary["match_reference"]
    assert match["pairs"] >= 10 and match["registered"] >= match["pairs"]
    assert 0.5 < match["median_overlap"] <= 1.0 and 0.0 < match["residual_p90"] < 0.71
    assert match["min_overlap"] < match["median_overlap"] and match["max_residual"] > match["residual_p90"]
    # Its own estimate of its odometry's honesty, with no ground truth, printed and in the summary.
    own = summary["odometry_self_estimate"]
    assert own["applied"] is True and own["pairs"] > 0 and own["windows_m"] == 20.0
    low, high = APPLIED_RANGE  # applied by default, held to the calibration's range
    assert low <= own["last_translation_factor"] <= high and low <= own["last_rotation_factor"] <= high
    said = " ".join(result.output.split())
    assert "odometry, by the robots' own scans" in said and "applied to new odometry edges" in said
    consistency = summary["odometry_consistency"]
    assert consistency["windows"] >= 2 and consistency["sigma_scale"] > 0
    assert 0.0 <= summary["ate_m"] < 3.0
    assert summary["ate_percent"] == pytest.approx(100 * summary["ate_m"] / summary["true_distance_m"])
    graph = read_g2o(robot / "pose_graph.g2o")
    assert len(graph.keys()) == summary["nodes"]
    assert len(read_tum(robot / "trajectory.tum")) == summary["nodes"]
    with (robot / "loop_closures.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["from", "to", "type", "proposed_by", "accepted", "reason", "sigma_m"]
    assert "alpha" in result.output and "real time" in result.output
    # The mission's tunnel is smooth: most of the robot's candidates are refused as degenerate, and
    # what it accepts (against the target's local map) lies inside the default 0.5 m refusal. Allowed
    # up to 1 m, closures stretched along the tunnel past it are added with their stretched sigma,
    # above the closures' floor of 0.08 m.
    refusal = RobotConfig().max_closure_sigma_m
    assert refusal is not None and rows
    assert all(float(r["sigma_m"]) < refusal for r in rows if r["accepted"] == "True")
    assert sum("degenerate" in r["reason"] for r in rows) > len(rows) / 2
    lenient = tmp_path / "lenient"
    args = ["run", str(mission_folder), "-o", str(lenient), "--robots-only"]
    result = runner.invoke(app, [*args, "--set", "robot.max_closure_sigma_m=1"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    with (lenient / "robots" / "alpha" / "loop_closures.csv").open() as handle:
        accepted = [r for r in csv.DictReader(handle) if r["accepted"] == "True"]
    assert accepted and all(0.08 <= float(r["sigma_m"]) < 1.0 for r in accepted)
    assert any(float(r["sigma_m"]) >= refusal for r in accepted)


def test_odometry_sigma_scale_widens_every_odometry_edge_and_is_reported(
    mission_folder: Path, tmp_path: Path
) -> None:
    runs = {}
    hinted: list[bool] = []
    for scale in ("1", "2.5"):
        out = tmp_path / scale
        args = ["run", str(mission_folder), "-o", str(out), "--robots-only", "--odometry-sigma-scale", scale]
        args += ["--set", "robot.odometry_self_calibration=false"]  # the fixed factors throughout
        if scale != "1":
            args += ["--max-closure-sigma", "0.3", "--odometry-rotation-sigma-scale", "0.5"]
        else:  # the robots' refusal of stretched closures off (it is on by default, at 1 m)
            args += ["--set", "robot.max_closure_sigma_m=null"]
        result = runner.invoke(app, args, env={"COLUMNS": "200"})
        assert result.exit_code == 0, result.output
        summary = json.loads((out / "robots" / "alpha" / "summary.json").read_text())
        assert summary["odometry_sigma_scale"] == float(scale)
        assert summary["odometry_rotation_sigma_scale"] == (1.0 if scale == "1" else 0.5)
        runs[scale] = (read_g2o(out / "robots" / "alpha" / "pose_graph.g2o"), summary, result.output)
        # The line after the odometry line: the factors that would make the median robot honest.
        entries = [json.loads((f / "summary.json").read_text()) for f in sorted((out / "robots").iterdir())]
        honest = [
            np.median([e[applied] * e["odometry_consistency"][measured] for e in entries])
            for applied, measured in (
                ("odometry_sigma_scale", "sigma_scale"),
                ("odometry_rotation_sigma_scale", "rotation_sigma_scale"),
            )
        ]
        applied = (float(scale), 1.0 if scale == "1" else 0.5)
        shown = any(abs(h / a - 1.0) > 0.25 for h, a in zip(honest, applied, strict=True))
        hint = (
            f"--set robot.odometry_sigma_scale={honest[0]:.2g} "
            f"--set robot.odometry_rotation_sigma_scale={honest[1]:.2g}"
        )
        assert (hint in " ".join(result.output.split())) == shown
        hinted.append(shown)
        closures = []
        for folder in (out / "robots").iterdir():
            with (folder / "loop_closures.csv").open() as handle:
                closures += [r for r in csv.DictReader(handle) if r["accepted"] == "True"]
        sigmas = [float(r["sigma_m"]) for r in closures]
        if scale == "1":
            assert summary["max_closure_sigma_m"] is None
            stretched = sum(1 for s in sigmas if s > 0.3)
        else:
            # every robot refuses a registration that leaves a direction more uncertain than 0.3 m
            assert summary["max_closure_sigma_m"] == 0.3
            assert sigmas and max(sigmas) <= 0.3
    assert stretched > 0, "the mission has no corridor closure: the refusal is not exercised"
    assert any(hinted), "neither run's sigmas were off by a quarter: the hint is not exercised"
    (plain, plain_summary, plain_out), (wide, wide_summary, wide_out) = runs["1"], runs["2.5"]
    plain_out, wide_out = " ".join(plain_out.split()), " ".join(wide_out.split())  # undo rich's wrapping
    assert "the graph has" not in plain_out and "the translation sigma it claims" in plain_out
    assert "the graph has the sources' sigmas times alpha x2.5 (rotation x0.5)" in wide_out

    def odometry(graph: Any) -> dict[tuple[int, int], Any]:
        return {e.keys: e for e in graph.edges if e.kind.name == "ODOMETRY"}

    before, after = odometry(plain), odometry(wide)
    assert len(before) > 50 and before.keys() == after.keys()
    for keys, edge in before.items():
        # the same motion, with 2.5 times the translation sigmas and half the rotation sigmas
        np.testing.assert_allclose(after[keys].measurement.matrix(), edge.measurement.matrix(), atol=1e-9)
        cov_before = np.linalg.inv(edge.information)
        cov_after = np.linalg.inv(after[keys].information)
        widen = np.r_[np.full(3, 0.5), np.full(3, 2.5)]
        np.testing.assert_allclose(cov_after, np.outer(widen, widen) * cov_before, rtol=1e-3, atol=1e-5)
    # The consistency is measured against the scaled sigmas: the rotation's twice as large (its composed
    # covariance holds rotations only), the translation's smaller, though by less than 2.5: over 20 m
    # part of the composed translation sigma is the heading's lever arm, which was halved.
    plain_c, wide_c = plain_summary["odometry_consistency"], wide_summary["odometry_consistency"]
    assert wide_c["rotation_sigma_scale"] / plain_c["rotation_sigma_scale"] == pytest.approx(2.0, rel=0.01)
    assert 1.5 < plain_c["sigma_scale"] / wide_c["sigma_scale"] < 2.5


def test_run_writes_the_base_station_outputs_with_scores(full_run: Any) -> None:
    out, result = full_run.folder, full_run
    assert result.exit_code == 0, result.output
    for name in (
        "pose_graph.g2o",
        "map.ply",
        "artifacts.csv",
        "loop_closures.csv",
        "summary.json",
        "session.json.gz",
    ):
        assert (out / name).is_file(), name
    for name in ("map_top_view.png", "error_over_distance.png", "odometry_consistency.png"):
        assert (out / "report" / name).stat().st_size > 10_000, name
    # the consistency figure has a translation and a rotation panel, 3.2 inches each at 110 dpi (one
    # panel would be 352 pixels high)
    assert mpimg.imread(out / "report" / "odometry_consistency.png").shape[0] > 1.5 * 3.2 * 110
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["robots"]) == {"alpha", "bravo"}
    for name, entry in summary["robots"].items():
        assert (out / "trajectories" / f"{name}.tum").is_file()
        assert entry["distance_m"] > 30
        assert entry["ate_m"] <= entry["ate_odometry_m"] + 0.05, (name, entry)
        # The simulated odometry is checked against the truth over 20 m windows of its own edges.
        consistency = entry["odometry_consistency"]
        assert consistency["window_m"] == 20.0 and consistency["windows"] >= 2
        assert consistency["sigma_scale"] == pytest.approx(np.sqrt(consistency["nees_median"] / 2.366))
        assert consistency["rotation_sigma_scale"] > 0.0
        assert 0.0 <= consistency["share_beyond_95"] <= 1.0
    assert "odometry: over 20 m windows the true error is alpha" in result.output
    closures = summary["loop_closures"]
    assert closures["accepted_inter"] >= 1 and closures["false_accepted"] == 0
    assert closures["second_opinion_shift_m"] == SECOND_OPINION_SHIFT_M  # lamp run's default
    # Every rejection is counted once, under its reason without the numbers.
    assert sum(closures["rejected_by_reason"].values()) == closures["rejected"] > 0
    assert not any(ch.isdigit() for reason in closures["rejected_by_reason"] for ch in reason)
    assert closures["false_accepted_beyond_3_sigma"] == 0
    assert summary["gate_priors_rejected"] == {}  # both gates are calibrated within 2 deg
    # 80 s is too short to reach a true artifact; the scores must still be consistent.
    assert (
        0 <= summary["artifacts_within_5m"] <= min(summary["artifacts_total"], summary["artifacts_reported"])
    )
    assert summary["artifacts_within_5m"] <= summary["artifacts_seen"] <= summary["artifacts_total"]
    assert summary["realtime_factor"] > 0 and summary["base_realtime_factor"] > summary["realtime_factor"]
    header = (out / "artifacts.csv").read_text().splitlines()[0]
    assert header == "id,class,x,y,z,sigma_m,robots,observations"
    rows = (out / "loop_closures.csv").read_text().splitlines()
    assert (
        rows[0]
        == "from,to,type,proposed_by,accepted,reason,true_error_m,true_error_deg,true_error_sigmas,sigma_m"
    )
    assert any(",inter,base:radius,True," in row for row in rows[1:])
    table = list(csv.DictReader(rows))
    accepted = [r for r in table if r["accepted"] == "True"]
    # Every accepted closure has an edge, so a covariance: at least the verifier's 8 cm floor.
    assert accepted and all(float(r["sigma_m"]) >= 0.08 - 1e-6 for r in accepted)
    assert all(float(r["true_error_sigmas"]) >= 0.0 for r in accepted)
    # A refused registration is measured against the truth where it ended; a pair refused before
    # registering (a degenerate scene) has nothing to measure.
    refused = [r for r in table if r["accepted"] == "False"]
    unregistered = [r for r in refused if r["reason"].endswith("not registered")]
    registered = [r for r in refused if r not in unregistered and not r["sigma_m"]]  # no edge
    # On this short mission every pair the base registered passed (refused ones: the test below).
    assert all(r["true_error_m"] and not r["true_error_sigmas"] for r in registered)
    assert unregistered and all(not r["true_error_m"] for r in unregistered)
    true_refusals = collections.Counter(
        reason_kind(r["reason"])
        for r in refused
        if r["true_error_m"] and float(r["true_error_m"]) <= 1.0 and float(r["true_error_deg"]) <= 5.0
    )
    assert closures["rejected_true_by_reason"] == dict(true_refusals)
    graph = read_g2o(out / "pose_graph.g2o")
    assert len(graph.keys()) == summary["nodes"]
    from openlamp.io.pointcloud import read_ply

    cloud = read_ply(out / "map.ply")
    assert len(cloud["x"]) == summary["map_points"] and set(cloud["robot"].tolist()) == {0, 1}
    assert "ATE multi-robot" in result.output and "map.ply" in result.output


@pytest.mark.parametrize(
    ("reason", "kind"),
    [
        ("inlier RMS 0.212 m > 0.150 m", "inlier RMS"),
        ("degenerate scene (sigma 1.3 m along it), not registered", "degenerate scene"),
        ("ambiguous: a second fit 3.0 m away passes too", "ambiguous"),
        ("robust back-end: gnc threshold: error 4.1 above 3.3 after a warm solve", "robust back-end"),
        ("did not converge", "did not converge"),
    ],
)
def test_a_rejection_is_counted_under_its_reason_without_numbers(reason: str, kind: str) -> None:
    assert reason_kind(reason) == kind


def test_run_on_something_that_is_not_a_bag_is_one_clear_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "readme.txt").write_text("not a bag")
    result = runner.invoke(
        app, ["run", str(junk), "-o", str(tmp_path / "o"), "--robots-only"], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(junk) in lines[0]


def test_demo_simulates_runs_and_prints_the_table(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    # A settings file reaches the robots (keyed scans 1.5 m apart) and the base station (its second
    # opinion from 1.5 m), over the demo's own robot settings, which it leaves alone.
    settings_file = tmp_path / "mine.yaml"
    settings_file.write_text(
        "robot:\n  node_spacing_m: 1.5\nbase:\n  gicp:\n    second_opinion_shift_m: 1.5\n"
    )
    result = runner.invoke(
        app,
        ["demo", "-o", str(out), "--duration", "100", "--world", "tunnels", "--settings", str(settings_file)],
        env={"COLUMNS": "200"},
    )
    assert result.exit_code == 0, result.output
    used = read_settings(out / "run" / "settings.yaml")
    robot = demo_settings().robot.model_copy(update={"node_spacing_m": 1.5})
    assert used == RunSettings(robot=robot, base=BaseConfig().with_second_opinion(1.5))
    assert (out / "mission" / "bag").is_dir() and (out / "mission" / "ground_truth").is_dir()
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert set(summary["robots"]) == {"alpha", "bravo", "charlie"}
    assert {e["odometry_sigma_scale"] for e in summary["robots"].values()} == {SIMULATED_ODOMETRY_SIGMA_SCALE}
    assert {e["max_closure_sigma_m"] for e in summary["robots"].values()} == {DEMO_MAX_CLOSURE_SIGMA_M}
    rotation = {e["odometry_rotation_sigma_scale"] for e in summary["robots"].values()}
    assert rotation == {SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE}
    for entry in summary["robots"].values():
        # the simulated bag has a sweep every metre: at 1.5 m (a node from 0.75 of it) every other one
        assert entry["nodes"] < 0.7 * entry["distance_m"], entry
    assert summary["loop_closures"]["second_opinion_shift_m"] == 1.5
    for column in ("ATE odometry", "ATE single-robot", "ATE multi-robot", "artifacts:", "map.ply"):
        assert column in result.output, column
    # lamp demo is lamp run with the simulated profile: the same settings file over it, the same settings
    again = tmp_path / "again"
    args = ["run", str(out / "mission"), "-o", str(again), "--robots-only", "--profile", "simulated"]
    rerun = runner.invoke(app, [*args, "--settings", str(settings_file)], env={"COLUMNS": "200"})
    assert rerun.exit_code == 0, rerun.output
    assert read_settings(again / "settings.yaml") == used
    assert (again / "settings.yaml").read_text() == (out / "run" / "settings.yaml").read_text()


def test_the_run_writes_the_settings_it_used(full_run: Any) -> None:
    assert full_run.exit_code == 0, full_run.output
    assert read_settings(full_run.folder / "settings.yaml") == RunSettings()  # lamp run's defaults


def test_robots_only_takes_a_settings_file_and_an_option_overrides_it(
    mission_folder: Path, full_run: Any, tmp_path: Path
) -> None:
    settings_file = tmp_path / "robots.yaml"
    settings_file.write_text("robot:\n  node_spacing_m: 2.0\n  odometry_sigma_scale: 2.0\n")
    out = tmp_path / "out"
    args = ["run", str(mission_folder), "-o", str(out), "--robots-only", "--settings", str(settings_file)]
    result = runner.invoke(app, [*args, "--odometry-sigma-scale", "3"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    used = read_settings(out / "settings.yaml")
    assert used.robot.node_spacing_m == 2.0 and used.robot.odometry_sigma_scale == 3.0
    default_nodes = json.loads((full_run.folder / "summary.json").read_text())["robots"]
    for name in ("alpha", "bravo"):
        summary = json.loads((out / "robots" / name / "summary.json").read_text())
        assert summary["odometry_sigma_scale"] == 3.0
        # keyed scans every 2 m instead of every metre: about half the nodes of lamp run's default
        assert 0.3 < summary["nodes"] / default_nodes[name]["nodes"] < 0.7, (name, summary["nodes"])


def test_a_bad_settings_file_is_one_error_before_anything_runs(mission_folder: Path, tmp_path: Path) -> None:
    settings_file = tmp_path / "bad.yaml"
    settings_file.write_text("robot:\n  node_spacing: 2.0\n")
    out = tmp_path / "never"
    for extra in ([], ["--robots-only"]):
        args = ["run", str(mission_folder), "-o", str(out), "--settings", str(settings_file), *extra]
        result = runner.invoke(app, args, env={"COLUMNS": "200"})
        assert result.exit_code == 1
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), result.output
        assert "bad.yaml: robot.node_spacing: Extra inputs are not permitted" in lines[0]
    assert not out.exists()


def test_options_go_over_the_settings_file_and_second_opinion_0_turns_it_off(tmp_path: Path) -> None:
    settings_file = tmp_path / "s.yaml"
    settings_file.write_text(
        "robot:\n  odometry_sigma_scale: 2\n  max_closure_sigma_m: 0.7\n"
        "base:\n  gicp:\n    second_opinion_shift_m: 1.5\ntopics:\n  /odom: /husky/odometry/wheel\n"
    )
    from_file = settings_from_options(None, settings_file, None)
    assert from_file == parse_settings(settings_file.read_text())
    over = settings_from_options(None, settings_file, None, old_flag_sets(3.0, 0.5, 0.4, 0.0))
    assert over.robot.odometry_sigma_scale == 3.0 and over.robot.odometry_rotation_sigma_scale == 0.5
    assert over.robot.max_closure_sigma_m == 0.4
    assert over.base.gicp.second_opinion_shift_m is None  # 0: no second opinion, whatever the file says
    assert over.topics == {"/odom": "/husky/odometry/wheel"}  # the rest of the file stays
    assert (
        settings_from_options(
            None, None, None, old_flag_sets(second_opinion=2.5)
        ).base.gicp.second_opinion_shift_m
        == 2.5
    )
    # without a file, the defaults given (lamp demo's) are the start
    assert settings_from_options(DEMO_PROFILE, None, None) == demo_settings()


def test_lamp_settings_prints_a_file_that_reads_back_as_the_defaults(tmp_path: Path) -> None:
    result = runner.invoke(app, ["settings"])
    assert result.exit_code == 0, result.output
    assert parse_settings(result.output) == RunSettings()
    result = runner.invoke(app, ["settings", "--demo", "-o", str(tmp_path / "demo.yaml")])
    assert result.exit_code == 0 and result.output == ""
    assert read_settings(tmp_path / "demo.yaml") == demo_settings()


def test_a_bag_of_its_own_topic_names_runs_through_the_settings_topics(
    mission_folder: Path, full_run: Any, tmp_path: Path, renamed_copy: Any, own_topic_names: Any
) -> None:
    # alpha's topics under a driver's bare names, as a robot's own bag has them; bravo's as they were
    own = tmp_path / "own"
    own.mkdir()
    names = own_topic_names("alpha")
    renamed_copy(mission_folder / "bag", own / "bag", names)
    (own / "ground_truth").symlink_to(mission_folder / "ground_truth")
    out = tmp_path / "out"
    args = ["run", str(own), "-o", str(out), "--robots-only"]
    unmapped = runner.invoke(app, args, env={"COLUMNS": "200"})
    assert unmapped.exit_code == 0, unmapped.output
    text = " ".join(unmapped.output.split())
    # Unmapped, alpha's bare topics are skipped (and said so), and /imu/data's namespace is taken for
    # a robot "imu" that makes no node (and is warned of).
    assert not (out / "robots" / "alpha").exists()
    assert "/velodyne_points: no robot (map it to /<robot>/... in the settings' topics)" in text
    assert "warning: imu made no node" in text and "map the bag's topics to robots" in text
    settings_file = tmp_path / "topics.yaml"
    settings_file.write_text(yaml.safe_dump({"topics": {theirs: ours for ours, theirs in names.items()}}))
    out = tmp_path / "mapped"
    args = ["run", str(own), "-o", str(out), "--robots-only", "--settings", str(settings_file)]
    mapped = runner.invoke(app, args, env={"COLUMNS": "200"})
    assert mapped.exit_code == 0, mapped.output
    assert "warning" not in mapped.output and "; 0 skipped;" in " ".join(mapped.output.split())
    assert sorted(p.name for p in (out / "robots").iterdir()) == ["alpha", "bravo"]
    # The same robot as from the mission's own bag (lamp run there, the robots' half of it)
    default = json.loads((full_run.folder / "summary.json").read_text())
    summary = json.loads((out / "robots" / "alpha" / "summary.json").read_text())
    assert summary["nodes"] == default["robots"]["alpha"]["nodes"]
    assert summary["ate_m"] == pytest.approx(default["robots"]["alpha"]["ate_robot_only_m"], abs=1e-6)
    assert read_settings(out / "settings.yaml").topics == {t: o for o, t in names.items()}
    # And the whole run, robots in their processes (each told the map) and the base station: the
    # same as lamp run on the mission's own bag.
    out = tmp_path / "full"
    full = runner.invoke(app, ["run", str(own), "-o", str(out), "--settings", str(settings_file)])
    assert full.exit_code == 0, full.output
    fused = json.loads((out / "summary.json").read_text())
    assert fused["loop_closures"]["accepted"] == default["loop_closures"]["accepted"]
    for name in ("alpha", "bravo"):
        assert fused["robots"][name]["nodes"] == default["robots"][name]["nodes"]
        assert fused["robots"][name]["ate_m"] == pytest.approx(default["robots"][name]["ate_m"], abs=1e-6)


def test_the_real_turtlebot_bag_runs_through_a_topic_map_and_says_what_it_lacks(
    shared_data: Path, tmp_path: Path
) -> None:
    bag = shared_data / "trajectories" / "bags" / "nav2_turtlebot.mcap"
    if not bag.is_file():
        pytest.skip(f"{bag} is absent")
    out = tmp_path / "tb"
    bare = runner.invoke(app, ["run", str(bag), "-o", str(out), "--robots-only"], env={"COLUMNS": "200"})
    assert bare.exit_code == 1 and "no topic belongs to a robot" in bare.output and not out.exists()
    # lamp settings proposes the map from the bag's topics: its /odom as the robot's wheel odometry
    settings_file = tmp_path / "tb.yaml"
    propose = ["settings", "--bag", str(bag), "--robot", "turtlebot", "-o", str(settings_file)]
    proposed = runner.invoke(app, propose)
    assert proposed.exit_code == 0, proposed.output
    assert read_settings(settings_file).topics == {"/odom": "/turtlebot/odometry/wheel"}
    assert "# note: no point cloud: the robot will make no node" in settings_file.read_text()
    args = ["run", str(bag), "-o", str(out), "--robots-only", "--settings", str(settings_file)]
    result = runner.invoke(app, args, env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    summary = json.loads((out / "robots" / "turtlebot" / "summary.json").read_text())
    # Its wheel odometry carries all-zero covariances: every message gets the motion model's, and
    # the run says so. It has no lidar, so no node: the run says that too.
    assert summary["odometry_covariance_modelled"] == {"wheel": 2639}
    assert "odometry: 2,639 wheel messages of turtlebot carry no covariance" in text
    assert summary["nodes"] == 0 and "warning: turtlebot made no node" in text
    assert 30.0 < summary["distance_m"] < 40.0
    assert "/amcl_pose: no robot" in text and "/tf: type tf2_msgs/msg/TFMessage not used" in text


def test_a_registration_refused_for_its_fit_is_measured_against_the_truth_where_it_ended(
    mission_folder: Path, tmp_path: Path
) -> None:
    # Asked to overlap as much as the robots' median, some fits fall short: refused for their fit.
    out = tmp_path / "strict"
    strict = ["--set", "base.gicp.min_overlap_share=1.0", "--set", "base.gicp.coarse_correspondence_m=null"]
    strict += ["--set", "base.gicp.local_map_m=null"]  # no second start against the local map either
    result = runner.invoke(app, ["run", str(mission_folder), "-o", str(out), *strict], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    table = list(csv.DictReader((out / "loop_closures.csv").read_text().splitlines()))
    refused = [r for r in table if r["accepted"] == "False" and r["proposed_by"].startswith("base")]
    registered = [r for r in refused if r["reason"].startswith(("overlap", "residual", "did not converge"))]
    assert registered
    assert all(r["true_error_m"] and not r["true_error_sigmas"] and not r["sigma_m"] for r in registered)
    summary = json.loads((out / "summary.json").read_text())
    closures = summary["loop_closures"]
    true_refusals = collections.Counter(
        reason_kind(r["reason"])
        for r in table
        if r["accepted"] == "False"
        and r["true_error_m"]
        and float(r["true_error_m"]) <= 1.0
        and float(r["true_error_deg"]) <= 5.0
    )
    assert closures["rejected_true_by_reason"] == dict(true_refusals)
    # True pairs among those refused for their fit are counted as such (a true pair whose registration
    # did not converge or overlapped too little is a recall loss the summary names).
    fit = ("overlap", "residual", "did not converge")
    assert sum(closures["rejected_true_by_reason"].get(k, 0) for k in fit) > 0, closures
