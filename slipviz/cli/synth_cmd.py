"""`slipviz synth`: generate realistic synthetic HSR slip trials as bags."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.app import app, out

def _names(values: Optional[list[str]]) -> list[str] | None:
    """Accept `--objects a,b` as well as `--objects a --objects b`."""
    if not values:
        return None
    return [name.strip() for value in values for name in value.split(",") if name.strip()]


def _resolution(text: str) -> tuple[int, int]:
    from slipviz.recordings.synth.generate import SynthError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SynthError(f"--resolution {text!r} is not WxH; give e.g. 160x120") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise SynthError(f"--resolution {text} is out of range; use 16..4096 pixels per side")
    return w, h


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder for the generated bags and manifest.json (created when missing).")],
    trials: Annotated[int, typer.Option("--trials", "-n", help="Number of trials, spread evenly over objects x patterns x conditions.")] = 24,
    objects: Annotated[Optional[list[str]], typer.Option("--objects", help="Objects (comma-separated or repeated); default all 8.")] = None,
    patterns: Annotated[Optional[list[str]], typer.Option("--patterns", help="Motion patterns: forward, backward, sideways, rotation; default all.")] = None,
    conditions: Annotated[Optional[list[str]], typer.Option("--conditions", help="Conditions: standing, moving, disturbance; default all.")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Bag format: ros1, ros2-mcap or ros2-sqlite3.")] = "ros2-mcap",
    seed: Annotated[int, typer.Option("--seed", help="Set seed: the same seed gives the same messages.")] = 0,
    resolution: Annotated[str, typer.Option("--resolution", help="Camera resolution WxH (hand and head).")] = "160x120",
    failed_fraction: Annotated[float, typer.Option("--failed-fraction", help="Share of failed trials (the object stays caught in the gripper).")] = 0.0,
    compressed: Annotated[bool, typer.Option("--compressed/--raw", help="JPEG colour + compressedDepth PNG depth, or raw Image messages.")] = True,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes (0 = one per CPU core).")] = 0,
    duration: Annotated[float, typer.Option("--duration", help="Trial length in seconds; the gripper opens 0.5 s before the end.")] = 5.5,
    camera_rate: Annotated[float, typer.Option("--camera-rate", help="Hand camera rate in Hz (and head RGB-D unless --head-rate).")] = 30.0,
    head_rate: Annotated[Optional[float], typer.Option("--head-rate", help="Head RGB-D rate in Hz (default: --camera-rate).")] = None,
    audio_rate: Annotated[int, typer.Option("--audio-rate", help="Microphone sample rate in Hz (16000, or 44100 like the authors).")] = 16000,
    audio_channels: Annotated[int, typer.Option("--audio-channels", help="Microphone channels (the authors recorded 2).")] = 1,
    audio_coding: Annotated[str, typer.Option("--audio-coding", help="wave (S16LE PCM) or mp3 (audio_capture's default).")] = "wave",
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="JPEG quality of compressed colour images.")] = 85,
    demo: Annotated[bool, typer.Option("--demo", help="The committed demo set's settings (recordings/README.md); overrides the options above.")] = False,
) -> None:
    """Generate synthetic HSR slip trials (hold, move, open the gripper at ~5 s, stop 0.5 s later).

    Every trial carries the wrist wrench, joint states, gripper command, microphone,
    hand camera and head RGB-D, plus a trial-info JSON with the ground truth.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from slipviz.recordings.synth.generate import DEMO_FORMAT, FORMATS, SynthError, demo_plan, generate_set, plan_trials
    from slipviz.recordings.synth.params import SynthParams
    from slipviz.recordings.types import CONDITIONS, OBJECTS, PATTERNS

    if fmt not in FORMATS:
        raise SynthError(f"unknown --format {fmt!r}; use one of {', '.join(FORMATS)}")
    if audio_coding not in ("wave", "mp3"):
        raise SynthError(f"unknown --audio-coding {audio_coding!r}; use wave or mp3")
    if not 1.5 <= duration <= 60:
        raise SynthError(f"--duration {duration} is out of range; use 1.5..60 s")
    head_rate = camera_rate if head_rate is None else head_rate
    if not (1 <= camera_rate <= 60 and 1 <= head_rate <= 60):
        raise SynthError(f"--camera-rate {camera_rate} / --head-rate {head_rate} is out of range; use 1..60 Hz")
    if audio_rate not in (8000, 16000, 22050, 32000, 44100, 48000) or not 1 <= audio_channels <= 2:
        raise SynthError("--audio-rate must be one of 8000, 16000, 22050, 32000, 44100, 48000 and --audio-channels 1 or 2")
    width, height = _resolution(resolution)
    params = SynthParams(
        duration_s=duration,
        width=width,
        height=height,
        hand_rate_hz=camera_rate,
        head_rate_hz=head_rate,
        compressed=compressed,
        jpeg_quality=max(10, min(100, jpeg_quality)),
        audio_rate=audio_rate,
        audio_channels=audio_channels,
        audio_coding=audio_coding,
    )
    if demo:
        specs, fmt = demo_plan(), DEMO_FORMAT
    else:
        specs = plan_trials(
            trials,
            _names(objects) or tuple(OBJECTS),
            _names(patterns) or PATTERNS,
            _names(conditions) or CONDITIONS,
            seed=seed,
            failed_fraction=failed_fraction,
            params=params,
        )
    command = "slipviz synth " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["synth"] else ""
    with Progress(
        TextColumn("[bold]synth[/]"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), TextColumn("{task.description}"),
        console=out, transient=False,
    ) as progress:
        task = progress.add_task("", total=len(specs))
        manifest = generate_set(
            out_dir, specs, fmt, workers=workers or None,
            on_trial=lambda r: progress.update(task, advance=1, description=r.trial_id), command=command,
        )
    failed = sum(1 for t in manifest["trials"] if t["truth"]["failed"])
    out.print(
        f"{len(manifest['trials'])} trials ({failed} failed) in {out_dir} as {fmt}, "
        f"{manifest['total_bytes'] / 1e6:.1f} MB; manifest: {Path(out_dir) / 'manifest.json'}"
    )
