"""The ``lamp`` command: every command registered on the app, in the order ``lamp --help`` lists them.

The only place that prints, configures logging or exits is ``openlamp.cli``; each command lives in a
module of its own and calls the library (``openlamp.runs`` for what a command writes).
"""

from __future__ import annotations

from openlamp.cli.app import app, version
from openlamp.cli.evaluate_cmd import evaluate
from openlamp.cli.inspect_cmd import inspect
from openlamp.cli.live_cmd import base, robot
from openlamp.cli.live_ops_cmd import operator, status
from openlamp.cli.metrics_cmd import metrics_app
from openlamp.cli.optimize_cmd import optimize
from openlamp.cli.resection_cmd import resection
from openlamp.cli.run_cmd import demo, run
from openlamp.cli.settings_cmd import settings_command
from openlamp.cli.simulate_cmd import simulate
from openlamp.cli.survey_cmd import survey
from openlamp.cli.view_cmd import view

app.command()(version)
app.command()(optimize)
app.command()(simulate)
app.add_typer(metrics_app, name="metrics")
app.command()(inspect)
app.command()(run)
app.command()(demo)
app.command("settings")(settings_command)
app.command()(survey)
app.command()(evaluate)
app.command()(resection)
app.command()(view)
app.command()(base)
app.command()(robot)
app.command()(status)
app.command()(operator)

__all__ = ["app"]

if __name__ == "__main__":  # pragma: no cover
    app()
