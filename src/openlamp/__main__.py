"""Run the lamp command as ``python -m openlamp``."""

from openlamp.cli.main import app

app()
