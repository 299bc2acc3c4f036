"""What ``lamp survey`` and ``lamp resection`` do with their files: survey a simulated mission,
resect a total station, convert its measurements and calibrate a map with it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from openlamp.core.surveying import DEFAULT_SIGMA_M, Conversion, MapCalibration, Resection
from openlamp.errors import ConfigError, OpenLampError
from openlamp.eval.resection import calibrate_map, convert_measurements, resect
from openlamp.eval.simulated_survey import survey_fixes, survey_landmarks
from openlamp.io.anchors import write_fixes, write_landmarks
from openlamp.io.artifacts import read_artifacts
from openlamp.io.ground_truth import read_ground_truth
from openlamp.io.survey import (
    read_map_tags,
    read_measurements,
    read_prisms,
    read_station,
    write_converted,
    write_map_calibration,
    write_station,
)


def write_simulated_survey(
    mission: Path,
    run: Path,
    output: Path,
    landmarks: int,
    fixes_every_s: float | None,
    noise_m: float,
    seed: int,
) -> list[str]:
    """Write the survey a total station would have measured on a simulated mission; say what was written.

    ``landmarks`` of the run's reported artifacts (``run/artifacts.csv``) go to ``landmarks.csv``
    at their true places, and with ``fixes_every_s`` a fix of every robot that often to ``fixes.csv``.
    """
    truth = read_ground_truth(mission)
    written = []
    if landmarks:
        reported = [(i, label, xyz) for i, label, xyz, _ in read_artifacts(run / "artifacts.csv")]
        picked = survey_landmarks(reported, truth, landmarks, noise_m, seed)
        write_landmarks(picked, output / "landmarks.csv")
        written.append(
            f"{len(picked)} landmarks ({', '.join(p.id for p in picked)}) to {output}/landmarks.csv"
        )
    if fixes_every_s is not None:
        fixes = survey_fixes(truth, fixes_every_s, noise_m, seed)
        write_fixes(fixes, output / "fixes.csv")
        written.append(f"{len(fixes)} fixes to {output}/fixes.csv")
    if not written:
        raise OpenLampError("nothing to survey: give --landmarks N and/or --fixes-every S")
    return written


@dataclass(frozen=True)
class ResectionJob:
    """What ``lamp resection`` is asked: a station to resect (or read) and what to do with it.

    ``prisms`` with ``output`` resects the station and writes it; ``station`` reads one instead.
    ``convert`` and ``converted`` go together (measurements in, world coordinates out), as do
    ``map_tags`` and ``map_output`` (tags in, the map-to-world transform out).
    """

    prisms: Path | None = None
    output: Path | None = None
    station: Path | None = None
    convert: Path | None = None
    converted: Path | None = None
    map_tags: Path | None = None
    map_output: Path | None = None
    sigma_m: float | None = None

    def check(self) -> None:
        """Refuse an inconsistent set of files before any of them is read (ConfigError)."""
        if (self.prisms is None) == (self.station is None):
            raise ConfigError(
                "give PRISMS.csv (to resect the station) or --station station.yaml, one of the two"
            )
        if self.prisms is not None and self.output is None:
            raise ConfigError("PRISMS.csv needs -o station.yaml: where to write the resected station")
        if self.station is not None and self.output is not None:
            raise ConfigError("-o writes a resected station: it goes with PRISMS.csv, not with --station")
        pairs = [
            (self.convert, self.converted, "--convert", "--converted"),
            (self.map_tags, self.map_output, "--map-tags", "--map-output"),
        ]
        for given, target, option, partner in pairs:
            if (given is None) != (target is None):
                raise ConfigError(f"{option} and {partner} go together ({option} IN.csv {partner} OUT)")
        if self.station is not None and all(given is None for given, *_ in pairs):
            raise ConfigError(
                "--station alone does nothing: add --convert m.csv --converted w.csv "
                "or --map-tags tags.csv --map-output map_to_world.yaml"
            )
        sigma = self.sigma_m
        if sigma is not None and not (math.isfinite(sigma) and sigma > 0.0):
            raise ConfigError(f"--sigma must be a positive number of metres, got {sigma}")


@dataclass(frozen=True)
class ResectionDone:
    """The station used, and the conversion and calibration made with it (None where not asked)."""

    station: Resection
    conversion: Conversion | None
    calibration: MapCalibration | None


def run_resection(job: ResectionJob) -> ResectionDone:
    """Check ``job``, resect or read the station, then convert and calibrate as it asks; write each file."""
    job.check()
    if job.prisms is not None and job.output is not None:
        ids, measured, world = read_prisms(job.prisms)
        station = resect(measured, world, ids, DEFAULT_SIGMA_M if job.sigma_m is None else job.sigma_m)
        write_station(station, job.output)
    elif job.station is not None:
        station = read_station(job.station)
    else:  # check() refuses this already; said again for the type checker
        raise ConfigError("give PRISMS.csv (to resect the station) or --station station.yaml")
    conversion = calibration = None
    if job.convert is not None and job.converted is not None:
        measurements = read_measurements(job.convert)
        conversion = convert_measurements(station, measurements.station_xyz, job.sigma_m)
        write_converted(measurements, conversion, job.converted)
    if job.map_tags is not None and job.map_output is not None:
        tag_ids, tag_station, tag_map = read_map_tags(job.map_tags)
        calibration = calibrate_map(station, tag_station, tag_map, tag_ids, job.sigma_m)
        write_map_calibration(calibration, job.map_output)
    return ResectionDone(station, conversion, calibration)
