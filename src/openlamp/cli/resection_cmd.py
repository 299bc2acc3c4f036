"""``lamp resection``: resect the total station from prisms, convert its measurements, calibrate a map."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from openlamp.cli.app import QuietOpt, console, fail
from openlamp.errors import OpenLampError

_PrismsArg = Annotated[
    Path | None,
    typer.Argument(
        help="CSV: id,x,y,z and sx,sy,sz or range_m,horizontal_deg,vertical_deg (or use --station).",
        show_default=False,
    ),
]
_OutputOpt = Annotated[
    Path | None, typer.Option("--output", "-o", help="Where to write station.yaml (with PRISMS).")
]
_StationOpt = Annotated[
    Path | None,
    typer.Option("--station", help="A station.yaml saved by lamp resection -o, instead of PRISMS."),
]
_ConvertOpt = Annotated[
    Path | None,
    typer.Option("--convert", help="CSV to convert: id, the station columns, optional stamp,robot."),
]
_ConvertedOpt = Annotated[
    Path | None, typer.Option("--converted", help="Output CSV: id, stamp/robot if given, x,y,z,sigma_m.")
]
_MapTagsOpt = Annotated[
    Path | None,
    typer.Option("--map-tags", help="CSV: id,mx,my,mz (map frame) and the station columns."),
]
_MapOutputOpt = Annotated[
    Path | None, typer.Option("--map-output", help="Where to write map_to_world.yaml (T_world_map).")
]
_SigmaOpt = Annotated[
    float | None,
    typer.Option(
        "--sigma",
        help="A-priori accuracy of one station coordinate (m): 0.003, or the --station file's value.",
        show_default=False,
    ),
]


def resection(
    prisms: _PrismsArg = None,
    output: _OutputOpt = None,
    station: _StationOpt = None,
    convert: _ConvertOpt = None,
    converted: _ConvertedOpt = None,
    map_tags: _MapTagsOpt = None,
    map_output: _MapOutputOpt = None,
    sigma: _SigmaOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Resect the total station from prisms; convert measurements and calibrate a map with it.

    PRISMS.csv -o station.yaml: fit the station's pose in the world frame (three or more prisms).
    --station station.yaml: use a saved station instead of PRISMS.csv.
    --convert m.csv --converted w.csv: measurements into world x,y,z with a propagated sigma_m.
    --map-tags tags.csv --map-output map_to_world.yaml: the map-to-world transform from tags.
    """
    from openlamp.cli.tables import residual_table
    from openlamp.io.output_paths import check_outputs
    from openlamp.runs.survey_outputs import ResectionJob, run_resection

    job = ResectionJob(prisms, output, station, convert, converted, map_tags, map_output, sigma)
    try:
        job.check()  # which files go together, before where they go
        outputs = {"-o": output, "--converted": converted, "--map-output": map_output}
        check_outputs([prisms, station, convert, map_tags], outputs)
        done = run_resection(job)
    except OpenLampError as err:
        raise fail(err) from None
    if quiet:
        return
    result, s = done.station, done.station.sigmas
    where = f"station at {np.round(result.T_world_station[:3, 3], 4).tolist()} m"
    spread = f"sigma {np.degrees(s[:3]).max():.3f} deg, {s[3:].max() * 1000:.1f} mm"
    if prisms is not None:
        console.print(
            residual_table(f"lamp resection: {len(result.ids)} prisms", "prism", result.ids, result.residuals)
        )
        console.print(f"{where}; rms {result.rms_m * 1000:.1f} mm; {spread}; wrote {output}")
    else:
        console.print(f"{where} (from {station}); {spread}")
    if done.conversion is not None:
        sigmas = done.conversion.sigma_m
        console.print(
            f"converted {len(sigmas)} measurements into world coordinates: sigma median "
            f"{np.median(sigmas) * 1000:.1f} mm, max {sigmas.max() * 1000:.1f} mm; "
            f"wrote {converted}"
        )
    if done.calibration is not None:
        c = done.calibration
        console.print(residual_table(f"lamp resection: {len(c.ids)} map tags", "tag", c.ids, c.residuals))
        console.print(
            f"map origin at {np.round(c.T_world_map[:3, 3], 4).tolist()} m in the world; "
            f"rms {c.rms_m * 1000:.1f} mm; sigma {np.degrees(c.sigmas[:3]).max():.3f} deg, "
            f"{c.sigmas[3:].max() * 1000:.1f} mm; wrote {map_output}"
        )
