"""``lamp view`` and the live view of ``lamp run --viz``, in rerun (the optional extra openlamp[viz])."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from openlamp.cli.app import QuietOpt, console, fail, warn
from openlamp.errors import OpenLampError


def viz_sink(fallback: Path, save: Path | None) -> tuple[Any, Path | None]:
    """Where a view goes: the --save file, else a viewer, else ``fallback`` when there is no display."""
    from openlamp.viz.live import default_sink, require_rerun

    require_rerun()  # the install hint before any work is done
    return default_sink(save, fallback)


def viz_note(sink: Any, path: Path | None, save: Path | None, done: bool = False) -> None:
    """Say where the view went (and why, when it fell back to a file)."""
    if sink == "spawn":
        console.print(f"live view: {'sent to' if done else 'opening'} the rerun viewer")
    else:
        reason = "" if save is not None else "no display: "
        verb = "saved to" if done else "saving to"
        line = f"live view: {reason}{verb} {path} (open it with: rerun {path})"
        console.print(line, soft_wrap=True, markup=False)  # a path may hold brackets


def live_view(fallback: Path, save: Path | None, quiet: bool, shown: Path | None = None) -> Any:
    """A LiveView for lamp run --viz (a base listener that must be closed).

    ``shown`` is where the fallback file will be once the run folder is in place (the note says it).
    """
    from openlamp.viz.live import LiveView

    sink, path = viz_sink(fallback, save)
    view = LiveView(sink, path)
    if not quiet:
        viz_note(sink, shown if shown is not None and path == fallback else path, save)
    return view


def view(
    run_dir: Annotated[Path, typer.Argument(help="A folder written by lamp run.", show_default=False)],
    save: Annotated[
        Path | None, typer.Option("--save", help="Write a .rrd file instead of opening the viewer.")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Open a finished run (map, trajectories, loop closures, artifacts) in the rerun viewer."""
    from openlamp.io.folder_record import record_problem
    from openlamp.io.output_paths import check_outputs
    from openlamp.viz.live import view_run

    try:
        if not run_dir.is_dir():
            raise OpenLampError(f"{run_dir}: no such run folder")
        check_outputs([run_dir / "map.ply", run_dir / "trajectories"], {"--save": save})
        sink, path = viz_sink(run_dir / "view.rrd", save)
        counts = view_run(run_dir, sink, path)
        # after the view, so that a folder that is no run at all gets its one error line alone
        warn(record_problem(run_dir, "run"))
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        viz_note(sink, path, save, done=True)
        console.print(
            f"{counts['trajectories']} trajectories ({counts['trajectory_poses']:,} poses), "
            f"{counts['map_points']:,} map points, {counts['artifacts']} artifacts, "
            f"{counts['accepted_closures']} accepted and {counts['rejected_closures']} rejected loop closures"
        )
