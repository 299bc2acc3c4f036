"""The ``lamp`` command's entry point: a Ctrl-C at any moment, while the libraries load too, ends it quietly.

Python turns Ctrl-C into ``KeyboardInterrupt`` wherever it lands; during the second ``lamp`` spends
importing GTSAM and numpy that was a traceback. The command's own modules are imported here, inside
the handler, so the interrupt always ends ``lamp`` with one line and the shell's exit code for it.
"""

from __future__ import annotations

import sys

INTERRUPTED = 130
"""The exit code of a command ended by Ctrl-C (128 + SIGINT), as shells report it."""


def main() -> None:
    """Run ``lamp``; a Ctrl-C prints ``interrupted`` and exits with ``INTERRUPTED``."""
    try:
        from openlamp.cli.main import app

        app()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        raise SystemExit(INTERRUPTED) from None
