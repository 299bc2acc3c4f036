"""Surveyed landmarks and robot fixes (CSV): round trips, any column order, bad rows named by line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from openlamp.core.records import RobotFix, SurveyedLandmark
from openlamp.errors import DataError
from openlamp.io.anchors import read_fixes, read_landmarks, write_fixes, write_landmarks

LANDMARK_HEADER = "id,x,y,z,sigma_m"
FIX_HEADER = "robot,stamp,x,y,z,sigma_m"


def csv_file(tmp_path: Path, *lines: str, name: str = "survey.csv") -> Path:
    path = tmp_path / name
    path.write_text("".join(f"{line}\n" for line in lines))
    return path


def landmarks(sigmas: list[float | None]) -> list[SurveyedLandmark]:
    rng = np.random.default_rng(3)
    return [
        SurveyedLandmark(f"A{i}", np.round(rng.uniform(-200.0, 200.0, 3), 4), sigma)
        for i, sigma in enumerate(sigmas)
    ]


def fixes(sigmas: list[float | None]) -> list[RobotFix]:
    rng = np.random.default_rng(4)
    return [
        RobotFix(
            "husky1" if i % 2 else "spot2",
            round(1_700_000_000.0 + 0.5 * i + 1e-6 * i, 6),
            np.round(rng.uniform(-200.0, 200.0, 3), 4),
            sigma,
        )
        for i, sigma in enumerate(sigmas)
    ]


def assert_landmarks_equal(got: list[SurveyedLandmark], want: list[SurveyedLandmark]) -> None:
    assert [(g.id, g.sigma_m) for g in got] == [(w.id, w.sigma_m) for w in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.xyz, w.xyz)


def assert_fixes_equal(got: list[RobotFix], want: list[RobotFix]) -> None:
    assert [(g.robot, g.stamp, g.sigma_m) for g in got] == [(w.robot, w.stamp, w.sigma_m) for w in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.xyz, w.xyz)


def where(path: Path, line: int) -> str:
    return re.escape(f"{path}:{line}: ")


@pytest.mark.parametrize(
    "sigmas",
    [[0.01, 0.002, 0.5], [None, None], [0.01, None, 0.0001, None]],
    ids=["with-sigma", "without-sigma", "mixed"],
)
def test_landmarks_round_trip(tmp_path: Path, sigmas: list[float | None]) -> None:
    want = landmarks(sigmas)
    path = tmp_path / "out" / "landmarks.csv"
    write_landmarks(want, path)
    got = read_landmarks(path)
    assert_landmarks_equal(got, want)
    assert all(isinstance(g.xyz, np.ndarray) and g.xyz.shape == (3,) for g in got)


@pytest.mark.parametrize(
    "sigmas",
    [[0.01, 0.002, 0.5], [None, None], [0.01, None, 0.0001, None]],
    ids=["with-sigma", "without-sigma", "mixed"],
)
def test_fixes_round_trip(tmp_path: Path, sigmas: list[float | None]) -> None:
    want = fixes(sigmas)
    path = tmp_path / "out" / "fixes.csv"
    write_fixes(want, path)
    assert_fixes_equal(read_fixes(path), want)


def test_written_values_keep_a_tenth_of_a_millimetre_and_a_microsecond(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-100.0, 100.0, 3)
    write_landmarks([SurveyedLandmark("B7", xyz, 0.0123456)], tmp_path / "l.csv")
    write_fixes([RobotFix("spot2", 1_700_000_123.4567891, xyz, None)], tmp_path / "f.csv")
    (landmark,) = read_landmarks(tmp_path / "l.csv")
    (fix,) = read_fixes(tmp_path / "f.csv")
    np.testing.assert_allclose(landmark.xyz, xyz, rtol=0.0, atol=5e-5)
    assert landmark.sigma_m == pytest.approx(0.0123, abs=5e-5)
    assert fix.stamp == pytest.approx(1_700_000_123.4567891, abs=1e-6)
    np.testing.assert_allclose(fix.xyz, xyz, rtol=0.0, atol=5e-5)


def test_the_written_files_have_their_documented_headers(tmp_path: Path) -> None:
    write_landmarks(landmarks([None]), tmp_path / "l.csv")
    write_fixes(fixes([0.01]), tmp_path / "f.csv")
    assert (tmp_path / "l.csv").read_text().splitlines()[0] == LANDMARK_HEADER
    assert (tmp_path / "f.csv").read_text().splitlines()[0] == FIX_HEADER


def test_ids_are_stripped_and_may_hold_commas(tmp_path: Path) -> None:
    want = [SurveyedLandmark("gate, north", np.array([1.0, 2.0, 3.0]), None)]
    write_landmarks(want, tmp_path / "l.csv")
    assert_landmarks_equal(read_landmarks(tmp_path / "l.csv"), want)
    path = csv_file(tmp_path, "id,x,y,z", "  A3 ,1,2,3")
    assert read_landmarks(path)[0].id == "A3"


def test_extra_columns_are_ignored_and_column_order_does_not_matter(tmp_path: Path) -> None:
    path = csv_file(
        tmp_path,
        "note,z,sigma_m,y,id,x,operator",
        "backpack,3.5,0.01,-2.25,A0,10.125,jo",
        "survivor,0,,1,A1,2,jo",
    )
    got = read_landmarks(path)
    assert_landmarks_equal(
        got,
        [
            SurveyedLandmark("A0", np.array([10.125, -2.25, 3.5]), 0.01),
            SurveyedLandmark("A1", np.array([2.0, 1.0, 0.0]), None),
        ],
    )
    path = csv_file(tmp_path, "z,y,x,stamp,robot,prism", "3,2,1,100.5,spot2,7", name="fixes.csv")
    assert_fixes_equal(read_fixes(path), [RobotFix("spot2", 100.5, np.array([1.0, 2.0, 3.0]))])


def test_a_sigma_column_empty_in_some_rows_gives_none_for_those(tmp_path: Path) -> None:
    path = csv_file(tmp_path, FIX_HEADER, "a,1,0,0,0,0.02", "a,2,0,0,0,", "b,1,0,0,0,  ", "b,2,0,0,0")
    assert [f.sigma_m for f in read_fixes(path)] == [0.02, None, None, None]


def test_without_a_sigma_column_every_sigma_is_none(tmp_path: Path) -> None:
    path = csv_file(tmp_path, "id,x,y,z", "A0,1,2,3", "A1,4,5,6")
    assert [item.sigma_m for item in read_landmarks(path)] == [None, None]


def test_a_spreadsheet_byte_order_mark_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / "excel.csv"
    path.write_bytes("\ufeffid,x,y,z\r\nA0,1,2,3\r\n".encode())
    assert [item.id for item in read_landmarks(path)] == ["A0"]


@pytest.mark.parametrize(
    ("header", "missing"),
    [("id,x,y", "z"), ("x,y,z,sigma_m", "id"), ("name,east,north,up", "id,x,y,z"), ("", "id,x,y,z")],
)
def test_a_missing_landmark_column_lists_the_expected_ones(tmp_path: Path, header: str, missing: str) -> None:
    path = csv_file(tmp_path, header, "A0,1,2,3")
    expected = f"{path}: expected columns id,x,y,z[,sigma_m]; missing {missing}"
    with pytest.raises(DataError, match=re.escape(expected)):
        read_landmarks(path)


@pytest.mark.parametrize(("header", "missing"), [("robot,x,y,z", "stamp"), ("stamp,x,y,z", "robot")])
def test_a_missing_fix_column_lists_the_expected_ones(tmp_path: Path, header: str, missing: str) -> None:
    path = csv_file(tmp_path, header, "1,2,3,4")
    expected = f"{path}: expected columns robot,stamp,x,y,z[,sigma_m]; missing {missing}"
    with pytest.raises(DataError, match=re.escape(expected)):
        read_fixes(path)


def test_an_empty_file_lists_the_expected_columns(tmp_path: Path) -> None:
    path = tmp_path / "empty.csv"
    path.write_text("")
    with pytest.raises(DataError, match="expected columns robot,stamp,x,y,z"):
        read_fixes(path)


def test_a_missing_file_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"cannot read surveyed landmarks .*nowhere\.csv"):
        read_landmarks(tmp_path / "nowhere.csv")
    with pytest.raises(DataError, match=r"cannot read robot fixes .*nowhere\.csv"):
        read_fixes(tmp_path / "nowhere.csv")


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("A1,1,two,3,", "y is missing or not a number"),
        ("A1,1,2,,", "z is missing or not a number"),
        ("A1,1,2", "z is missing or not a number"),
        ("A1,nan,2,3,", "x is nan"),
        ("A1,1,inf,3,", "y is inf"),
        ("A1,1,2,-inf,", "z is -inf"),
        ("A1,1,2,3,-0.01", "sigma_m must be positive, got -0.01"),
        ("A1,1,2,3,0", "sigma_m must be positive, got 0.0"),
        ("A1,1,2,3,nan", "sigma_m is nan"),
        ("A1,1,2,3,one cm", "sigma_m is missing or not a number"),
        (",1,2,3,", "the id is empty"),
        ("   ,1,2,3,", "the id is empty"),
        ("A0,4,5,6,", "landmark 'A0' appears twice"),
    ],
)
def test_a_bad_landmark_row_names_the_file_and_line(tmp_path: Path, row: str, message: str) -> None:
    path = csv_file(tmp_path, LANDMARK_HEADER, "A0,1,2,3,0.01", row)
    with pytest.raises(DataError, match=where(path, 3) + re.escape(message)):
        read_landmarks(path)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("spot2,noon,1,2,3,", "stamp is missing or not a number"),
        ("spot2,nan,1,2,3,", "stamp is nan"),
        ("spot2,11,1,x,3,", "y is missing or not a number"),
        ("spot2,11,1,2,inf,", "z is inf"),
        ("spot2,11,1,2,3,-1", "sigma_m must be positive, got -1.0"),
        ("spot2,11,1,2,3,0.0", "sigma_m must be positive, got 0.0"),
        (",11,1,2,3,", "the robot name is empty"),
        (" ,11,1,2,3,", "the robot name is empty"),
        ("spot2,10.0,4,5,6,", "spot2 has two fixes at 10.0"),
        (" spot2 ,1e1,4,5,6,", "spot2 has two fixes at 10.0"),
    ],
)
def test_a_bad_fix_row_names_the_file_and_line(tmp_path: Path, row: str, message: str) -> None:
    path = csv_file(tmp_path, FIX_HEADER, "spot2,10,1,2,3,", row)
    with pytest.raises(DataError, match=where(path, 3) + re.escape(message)):
        read_fixes(path)


def test_the_same_stamp_for_two_robots_is_not_a_duplicate(tmp_path: Path) -> None:
    path = csv_file(tmp_path, FIX_HEADER, "spot2,10,1,2,3,", "husky1,10,1,2,3,")
    assert [(f.robot, f.stamp) for f in read_fixes(path)] == [("spot2", 10.0), ("husky1", 10.0)]


def test_line_numbers_count_blank_lines(tmp_path: Path) -> None:
    path = csv_file(tmp_path, "id,x,y,z", "A0,1,2,3", "", "A1,1,2,3", "", "", "A2,1,2,oops")
    with pytest.raises(DataError, match=where(path, 7)):
        read_landmarks(path)


def test_blank_lines_are_skipped(tmp_path: Path) -> None:
    path = csv_file(tmp_path, FIX_HEADER, "", "spot2,10,1,2,3,", "", "spot2,11,1,2,3,", "")
    assert [f.stamp for f in read_fixes(path)] == [10.0, 11.0]


def test_a_file_with_only_a_header_is_refused(tmp_path: Path) -> None:
    path = csv_file(tmp_path, LANDMARK_HEADER)
    with pytest.raises(DataError, match=re.escape(f"{path}: no landmarks")):
        read_landmarks(path)
    path = csv_file(tmp_path, FIX_HEADER, "", name="fixes.csv")
    with pytest.raises(DataError, match=re.escape(f"{path}: no fixes")):
        read_fixes(path)
