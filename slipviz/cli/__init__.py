"""Command line: thin Typer commands over the library (one module per area)."""

from slipviz.cli.app import app, main, run

# Importing the modules registers their commands on `app`, in the order of a day's work (the help lists them so).
from slipviz.cli import (  # noqa: F401,E402,I001
    demo_cmd,
    recordings_cmd,
    synth_cmd,
    detector_cmd,
    threshold_cmd,
    view_cmd,
    triage_cmd,
    label_cmd,
    online_cmd,
)

__all__ = ["app", "main", "run"]
