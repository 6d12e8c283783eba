"""CLI commands (view_cmd)."""
