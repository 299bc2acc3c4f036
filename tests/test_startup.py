"""Start-up: the command line imports nothing heavy that no command needs before it runs."""

from __future__ import annotations

import subprocess
import sys

import pytest
from scipy.stats import chi2

from openlamp.core.noise import chi2_quantile


def test_the_command_line_does_not_import_scipy_stats() -> None:
    # scipy.stats alone cost every `lamp` command half a second before it did anything.
    code = (
        "import sys, openlamp.cli.main, openlamp.runs.settings, openlamp.backend.robust; "
        "print('scipy.stats' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("dof", [1, 2, 3, 6, 12])
def test_chi2_quantile_is_scipy_stats_own_number(dof: int) -> None:
    for probability in (0.01, 0.5, 0.9, 0.95, 0.99, 0.999999):
        assert chi2_quantile(probability, dof) == float(chi2.ppf(probability, dof))
