"""Run the lamp command as ``python -m openlamp``."""

from openlamp.cli.entry import main

main()
