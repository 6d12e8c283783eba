"""CLI commands (synth_cmd)."""
