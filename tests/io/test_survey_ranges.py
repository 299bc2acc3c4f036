"""Survey CSVs: a polar measurement's range and angles must make physical sense, checked where read."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.errors import DataError
from openlamp.io.survey import read_measurements, read_prisms

HEADER = "id,x,y,z,range_m,horizontal_deg,vertical_deg\n"
# Four prisms around a station at the origin, each as the station saw it (range, bearing, elevation).
ROWS = ["p0,10,0,0,10,0,0", "p1,0,10,0,10,90,0", "p2,-10,0,1,10.05,180,5.71", "p3,0,-10,2,10.2,-90,11.3"]


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("p0,10,0,0,-10,0,0", "prisms.csv:2: range_m = -10 m is out of range (allowed: 0 to 10000 m)"),
        ("p0,10,0,0,1e7,0,0", "prisms.csv:2: range_m = 1e+07 m is out of range"),
        (
            "p0,10,0,0,10,720,0",
            "prisms.csv:2: horizontal_deg = 720 deg is out of range (allowed: -360 to 360",
        ),
        ("p0,10,0,0,10,0,-400", "prisms.csv:2: vertical_deg = -400 deg is out of range"),
    ],
)
def test_an_absurd_polar_measurement_is_refused_naming_its_line(
    tmp_path: Path, row: str, message: str
) -> None:
    prisms = tmp_path / "prisms.csv"
    prisms.write_text(HEADER + "\n".join([row, *ROWS[1:]]) + "\n")
    with pytest.raises(DataError, match=re.escape(message)):
        read_prisms(prisms)
    measurements = tmp_path / "measurements.csv"
    measurements.write_text(
        "id,range_m,horizontal_deg,vertical_deg\nm0," + ",".join(row.split(",")[4:]) + "\n"
    )
    with pytest.raises(DataError, match=r"measurements\.csv:2: "):
        read_measurements(measurements)


def test_lamp_resection_refuses_a_negative_range_instead_of_giving_a_station(tmp_path: Path) -> None:
    prisms = tmp_path / "prisms.csv"
    prisms.write_text(HEADER + "\n".join(["p0,10,0,0,-10,180,0", *ROWS[1:]]) + "\n")
    out = tmp_path / "station.yaml"
    result = CliRunner().invoke(app, ["resection", str(prisms), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 1 and "range_m = -10 m is out of range" in result.output, result.output
    assert not out.exists()
