"""CLI commands (online_cmd)."""
