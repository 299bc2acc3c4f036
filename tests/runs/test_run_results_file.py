"""A run's results.mcap that cannot be written is a warning: the run's other files still stand."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from openlamp.io.results_mcap import Results
from openlamp.runs import run_outputs


def test_results_it_cannot_hold_are_one_warning_and_no_file(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    bad = Results(end_s=1.0, map_xyz=np.full((2, 3), np.nan), map_robot=np.zeros(2, np.uint8))
    with caplog.at_level(logging.WARNING):
        run_outputs._write_viewer_file(tmp_path / "results.mcap", bad)
    assert [r.getMessage() for r in caplog.records] == [
        "results.mcap not written: the results hold a non-finite stamp or map point"
    ]
    assert not list(tmp_path.iterdir())
