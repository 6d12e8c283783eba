"""Commands over recordings: inspect."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from slipviz.cli.app import ProfileOption, topic_profile as load_profile, app, err, out
from slipviz.errors import SlipvizError, one_line


@app.command(rich_help_panel="1. Recordings")
def inspect(
    paths: Annotated[list[Path], typer.Argument(help="Bags (.bag, .mcap, .db3, ROS 2 bag folders), authors' trial folders, or folders holding them.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document (a list of summaries) instead of tables.")] = False,
    profile: ProfileOption = None,
) -> None:
    """Show topics, roles, rates, gaps, drop time and problems of recordings.

    Exit code 2 when any path cannot be read; the others are still reported.
    """
    from slipviz.recordings.inspect import inspect_recording, render_inspection
    from slipviz.recordings.source import find_recordings, no_recordings

    topic_profile = load_profile(profile)
    summaries: list[dict] = []
    failed = 0
    found = find_recordings(paths)
    if not found:
        raise no_recordings(paths)
    for path in found:
        try:
            summary = inspect_recording(path, topic_profile)
        except SlipvizError as exc:
            failed += 1
            err.print(f"error: {one_line(exc)}", markup=False, soft_wrap=True)
            summaries.append({"path": str(path), "error": str(exc)})
            continue
        summaries.append(summary)
        if not as_json:
            render_inspection(summary, out)
    if as_json:
        print(json.dumps(summaries, indent=2))  # plain print: rich would wrap long lines
    if failed:
        raise typer.Exit(2)
