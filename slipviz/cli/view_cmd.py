"""Rerun commands: `view` (log trials for review) and `open` (saved trials, on a chosen one)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.app import (AddressOption, EngineOption, ImageScaleOption, ProfileOption, WorkersOption, app, engine_of,
                             err, out, progress_bar, topic_profile)


@app.command("view", rich_help_panel="3. Review and labels")
def view_command(
    paths: Annotated[list[Path], typer.Argument(help="Recordings: bags, ROS 2 bag folders, trial folders, or folders of them.")],
    model: Annotated[
        Optional[list[Path]],
        typer.Option("--model", "-m", help="Trained detector (model file from `slipviz train`); repeat for several (e.g. one per unimodal model). Adds NAP lanes."),
    ] = None,
    labels: Annotated[Optional[Path], typer.Option("--labels", help="Label store: drop times and exclusions override the detected ones.")] = None,
    save: Annotated[
        Optional[Path],
        typer.Option("--save", help="Write .rrd: a file for one trial, else a folder with one <trial_id>.rrd each and slipviz.rbl (open with `slipviz open DIR/*.rrd DIR/slipviz.rbl`: the viewer loads the trials shown only, so memory stays bounded for any number)."),
    ] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Stream to a native Rerun viewer (started if none runs).")] = False,
    serve_web: Annotated[bool, typer.Option("--serve-web", help="Serve a web viewer and keep serving until Ctrl-C; the data's gRPC server (port 9876) listens on this machine only (127.0.0.1) unless --bind says otherwise. The viewer page (port 9090: Rerun's static HTML/JS, no data) is served by Rerun 0.41 on every interface: its Python API takes no address for it.")] = False,
    bind: Annotated[Optional[str], typer.Option("--bind", metavar="ADDRESS", help="With --serve-web: the IP address its gRPC server listens on (default 127.0.0.1, this machine only; 0.0.0.0: every interface, anyone on the network can read the trials).")] = None,
    connect: Annotated[Optional[str], typer.Option("--connect", help="Stream to a viewer that already runs (rerun+http://HOST:PORT/proxy).")] = None,
    compare: Annotated[
        bool, typer.Option("--compare", help="Line trials up on the drop: drop_time timeline, plus a 'compare' recording overlaying every trial.")
    ] = False,
    no_images: Annotated[bool, typer.Option("--no-images", help="Leave the camera streams out (smaller, faster).")] = False,
    no_audio: Annotated[bool, typer.Option("--no-audio", help="Leave audio playback and MFCC out.")] = False,
    image_scale: ImageScaleOption = 1.0,
    profile: ProfileOption = None,
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
) -> None:
    """Review trials in Rerun: cameras, F/T, gripper, MFCC, NAP scores with threshold and alarms, label lanes."""
    from slipviz.viz.view import plan_view, run_view

    runner = engine_of(workers, engine, address)  # --save FOLDER: the trials are logged in parallel
    plan = plan_view(paths, model or (), labels=labels, save=save, spawn=spawn, serve_web=serve_web, connect=connect,
                     profile=topic_profile(profile), bind=bind)
    with progress_bar("Logging trials", len(plan.found)) as step:
        result = run_view(plan, compare=compare, images=not no_images, audio=not no_audio, progress=step,
                          engine=runner, image_scale=image_scale)
    for summary in result.summaries:
        drop = "no drop" if summary.drop_ns is None else "drop known"
        out.print(f"{summary.trial_id}: {sum(summary.rows.values())} rows in {len(summary.rows)} entities, {drop}, {summary.seconds:.2f} s", markup=False, soft_wrap=True)
    for path in result.files:
        out.print(f"wrote {path}", markup=False, soft_wrap=True)
    if result.skipped:
        err.print(f"{len(result.skipped)} recording(s) skipped", markup=False)
    if serve_web:
        # the line inside the try: a Ctrl-C that comes as soon as it is read (a script waiting for the URL) still
        # ends the server cleanly, with exit 0 (CI saw 130 when it landed while the line was being printed)
        try:
            out.print(f"web viewer: open {result.web_url} in a browser (over SSH: forward ports 9090 and "
                      f"{result.url.rsplit(':', 1)[-1].split('/')[0]}); Ctrl-C stops", markup=False, soft_wrap=True)
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


@app.command("open", rich_help_panel="3. Review and labels")
def open_command(
    files: Annotated[list[Path], typer.Argument(help="Saved .rrd (and .rbl) files: out/demo.rrd, or what `view --save` wrote.", metavar="RRD...")],
    trial: Annotated[Optional[str], typer.Option("--trial", "-t", help="Trial to show first (default: a triage queue's worst, else the first in the files).")] = None,
    at: Annotated[float, typer.Option("--at", help="Cursor on drop_time, seconds from the drop.")] = -2.0,
    memory_limit: Annotated[str, typer.Option(
        "--memory-limit", metavar="SIZE",
        help="The viewer's memory bound, e.g. 4GiB or 50% (of this machine's RAM). The viewer loads only the trials "
             "shown (measured: 2 of out/demo.rrd's 24, 277 MiB) and drops the least recently seen data past this "
             "bound, so any number of saved trials opens in bounded memory.")] = "75%",
) -> None:
    """Open saved trials in the Rerun viewer on one trial, paused just before its drop.

    `rerun FILE.rrd` opens a many-trial file on whichever trial loaded last; this names it.
    """
    from slipviz.viz.viewer import open_review

    client = open_review(files, trial=trial, at=at, memory_limit=memory_limit)
    shown = str(client.get_state().active_recording).rsplit(":", 1)[-1]
    out.print(f"viewer: trial {shown}, {at:+.1f} s from its drop (the others are in the viewer's recording list)",
              markup=False, soft_wrap=True)
