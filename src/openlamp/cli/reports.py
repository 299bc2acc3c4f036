"""The lines ``lamp run`` and ``lamp demo`` print below their table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rich.markup import escape

from openlamp.cli.app import console
from openlamp.eval.sigma_factors import applied_factors, honest_factors, measured_robots, self_calibrated


def print_input_warnings(robots: dict[str, Any], skipped: dict[str, int]) -> None:
    """Say which robots made no node or had odometry without covariance, and what of the bag was
    skipped (a user's own bag, mostly)."""
    for name, entry in robots.items():
        for source, count in entry.get("odometry_covariance_modelled", {}).items():
            console.print(
                f"odometry: {count:,} {source} messages of {name} carry no covariance; their sigmas "
                "are the fusion's motion model's (settings: robot.fusion.motion_noise)"
            )
        if entry.get("nodes") == 0:
            console.print(
                f"[yellow]warning:[/] {escape(name)} made no node: a node needs a keyed scan, and no point "
                f"cloud (sensor_msgs/PointCloud2 on /{escape(name)}/points) was read for it. If "
                f"{escape(name)} is a topic namespace (/imu/data), not a robot, map the bag's topics to "
                "robots in a settings file's topics section",
                markup=True,  # the one styled prefix; the names in it are escaped
            )
    if skipped:
        worst = sorted(skipped.items(), key=lambda item: -item[1])
        listed = "; ".join(f"{reason} ({count:,})" for reason, count in worst[:4])
        more = f"; and {len(worst) - 4} more" if len(worst) > 4 else ""
        console.print(f"bag: {sum(skipped.values()):,} messages skipped: {listed}{more}")


def print_odometry_self_estimate(robots: dict[str, dict[str, Any]]) -> None:
    """Say what the robots estimate of their odometry's honesty from their own data (no ground truth)."""
    estimates = {
        name: e["odometry_self_estimate"] for name, e in robots.items() if "odometry_self_estimate" in e
    }
    if not estimates:
        return

    def factor(value: float | None) -> str:
        return "-" if value is None else f"{value:.1f}x"

    translation = ", ".join(f"{name} {factor(e['translation_factor'])}" for name, e in estimates.items())
    rotation = ", ".join(factor(e["rotation_factor"]) for e in estimates.values())
    how = (
        "applied to new odometry edges"
        if any(self_calibrated(e) for e in robots.values())
        else "not applied: robot.odometry_self_calibration is off"
    )
    console.print(
        f"odometry, by the robots' own scans: their true error is {translation} the translation sigma the "
        f"sources claim, {rotation} the rotation sigma (- : not enough evidence; {how})"
    )


def print_odometry_consistency(robots: dict[str, dict[str, Any]]) -> None:
    """Say how the robots' odometry errors compare with the sigmas their odometry claims."""
    known = measured_robots(robots)
    if not known:
        return
    scales = ", ".join(f"{name} {c['sigma_scale']:.1f}x" for name, c in known.items())
    turns = ", ".join(f"{c.get('rotation_sigma_scale', float('nan')):.1f}x" for c in known.values())
    window = next(iter(known.values()))["window_m"]
    applied = {name: applied_factors(robots[name]) for name in known}
    where, note = "it claims", ""
    if set(applied.values()) != {(1.0, 1.0)}:
        factors = ", ".join(f"{name} x{t:.2g} (rotation x{r:.2g})" for name, (t, r) in applied.items())
        where, note = "in the graph", f"; the graph has the sources' sigmas times {factors}"
    console.print(
        f"odometry: over {window:.0f} m windows the true error is {scales} the translation sigma "
        f"{where}, {turns} the rotation sigma (1.0 is honest{note})"
    )
    honest = honest_factors(robots, known)
    if honest is not None and not any(self_calibrated(e) for e in robots.values()):
        # calibrating, the robots' own factors replace these
        console.print(
            f"  honest sigmas for these robots: --set robot.odometry_sigma_scale={honest[0]:.2g} "
            f"--set robot.odometry_rotation_sigma_scale={honest[1]:.2g} (the median over the robots)"
        )


def print_run_footer(summary: dict[str, Any], output: Path) -> None:
    """The closures, warnings, odometry, artifacts, speed and files of a full run, a line each."""
    closures = summary["loop_closures"]
    line = (
        f"loop closures: {closures['accepted']} accepted ({closures['accepted_inter']} between robots), "
        f"{closures['rejected']} rejected"
    )
    if "false_accepted" in closures:
        line += f", {closures['false_accepted']} false accepted"
        if closures["false_accepted"]:
            line += f" ({closures['false_accepted_beyond_3_sigma']} beyond 3 sigma of their own covariance)"
    console.print(line)
    print_input_warnings(summary["robots"], summary.get("skipped_by_reason", {}))
    print_odometry_self_estimate(summary["robots"])
    print_odometry_consistency(summary["robots"])
    if "artifacts_total" in summary:
        seen = summary.get("artifacts_seen")
        console.print(
            f"artifacts: {summary['artifacts_within_5m']} of {summary['artifacts_total']} within 5 m"
            + ("" if seen is None else f", of the {seen} a camera ever saw")
            + f"; mean error {summary['artifact_error_mean_m']:.2f} m"
            + f"; {summary['artifacts_reported']} reported"
        )
    else:
        console.print(f"artifacts: {summary['artifacts_reported']} reported")
    base_rtf = summary.get("base_realtime_factor")
    console.print(
        f"{summary['mission_s']:.0f} s of mission in {summary['wall_s']:.0f} s "
        f"({summary['realtime_factor']:.1f}x real time for every robot and the base on this machine; "
        f"base station alone {'-' if base_rtf is None else f'{base_rtf:.0f}x'})"
    )
    console.print(
        f"map: {output / 'map.ply'} ({summary['map_points']:,} points); report: {output / 'report'}/; "
        f"summary: {output / 'summary.json'}"
    )


def print_robots_footer(summaries: dict[str, dict[str, Any]], done: Any, output: Path) -> None:
    """The shares, warnings, odometry and speed of ``lamp run --robots-only``, a line each."""
    shares = [
        f"{name} {s['ate_percent']:.2f} %" for name, s in summaries.items() if s.get("ate_m") is not None
    ]
    if shares:
        console.print(f"ATE as a share of the distance: {', '.join(shares)}")
    print_input_warnings(summaries, dict(done.bag_report.skipped))
    print_odometry_self_estimate(summaries)
    print_odometry_consistency(summaries)
    replay = done.replay
    skipped = sum(done.bag_report.skipped.values())
    console.print(
        f"{sum(replay.messages.values()):,} messages in {replay.wall_s:.1f} s "
        f"({replay.realtime_factor:.1f}x real time); {skipped} skipped; results in {output}/robots/"
    )
