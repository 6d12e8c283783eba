"""Command line: thin Typer commands over the library (one module per area)."""

from slipviz.cli.app import app, main, run

# Importing the modules registers their commands on `app`.
from slipviz.cli import recordings_cmd  # noqa: F401,E402

__all__ = ["app", "main", "run"]
