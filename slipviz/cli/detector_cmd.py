"""CLI commands (detector_cmd)."""
