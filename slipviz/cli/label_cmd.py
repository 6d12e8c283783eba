"""CLI commands (label_cmd)."""
