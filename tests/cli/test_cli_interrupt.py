"""Ctrl-C while ``lamp`` loads its libraries ends it with one line and exit code 130, not a traceback."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from openlamp.cli.entry import INTERRUPTED


def _loading_gtsam(pid: int) -> bool:
    """Whether the process has mapped GTSAM's library (it is importing it, or has)."""
    try:
        return "gtsam" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux's /proc to see GTSAM load")
def test_ctrl_c_while_lamp_loads_its_libraries_ends_it_quietly(tmp_path: Path) -> None:
    """While GTSAM loads it was a traceback: the command's own handler was not there yet."""
    command = [sys.executable, "-m", "openlamp", "simulate", "--duration", "120", "-o", str(tmp_path / "m")]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while not _loading_gtsam(process.pid) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    if process.returncode == 0:
        pytest.skip("the command finished before the Ctrl-C")
    assert process.returncode == INTERRUPTED, (process.returncode, err[-2000:])
    assert "Traceback" not in out + err, err[-2000:]
    assert len([line for line in err.splitlines() if line.strip()]) <= 1, err
    assert not (tmp_path / "m").exists()  # nothing half-written at the target
