"""Command line: thin Typer commands over the library (one module per area)."""

from slipviz.cli.app import app, main, run

# Importing the modules registers their commands on `app`.
from slipviz.cli import (  # noqa: F401,E402
    demo_cmd,
    detector_cmd,
    label_cmd,
    online_cmd,
    recordings_cmd,
    synth_cmd,
    threshold_cmd,
    view_cmd,
)

__all__ = ["app", "main", "run"]
