"""`slipviz synth`: generate realistic synthetic HSR slip trials as bags."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.app import AddressOption, EngineOption, WorkersOption, app, engine_of, out, progress_bar

def _names(values: Optional[list[str]]) -> list[str] | None:
    """Accept `--objects a,b` as well as `--objects a --objects b`."""
    if not values:
        return None
    return [name.strip() for value in values for name in value.split(",") if name.strip()]


@app.command(rich_help_panel="1. Recordings")
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder for the generated bags and manifest.json (created when missing). A folder with a manifest keeps its trials: the new ones are added to it; other settings or a trial id standing for another trial are refused.")],
    trials: Annotated[int, typer.Option("--trials", "-n", help="Number of trials, spread evenly over objects x patterns x conditions.")] = 24,
    objects: Annotated[Optional[list[str]], typer.Option("--objects", help="Objects (comma-separated or repeated); default all 8.")] = None,
    patterns: Annotated[Optional[list[str]], typer.Option("--patterns", help="Motion patterns: forward, backward, sideways, rotation; default all.")] = None,
    conditions: Annotated[Optional[list[str]], typer.Option("--conditions", help="Conditions: standing, moving, disturbance; default all.")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Bag format: ros1, ros2-mcap or ros2-sqlite3.")] = "ros2-mcap",
    seed: Annotated[int, typer.Option("--seed", help="Set seed: the same seed gives the same messages.")] = 0,
    resolution: Annotated[str, typer.Option("--resolution", help="Camera resolution WxH (hand and head).")] = "160x120",
    failed_fraction: Annotated[float, typer.Option("--failed-fraction", help="Share of failed trials (the object stays caught in the gripper).")] = 0.0,
    compressed: Annotated[bool, typer.Option("--compressed/--raw", help="JPEG colour + compressedDepth PNG depth, or raw Image messages.")] = True,
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
    duration: Annotated[float, typer.Option("--duration", help="Trial length in seconds; the gripper opens 0.5 s before the end.")] = 5.5,
    camera_rate: Annotated[float, typer.Option("--camera-rate", help="Hand camera rate in Hz (and head RGB-D unless --head-rate).")] = 30.0,
    head_rate: Annotated[Optional[float], typer.Option("--head-rate", help="Head RGB-D rate in Hz (default: --camera-rate).")] = None,
    audio_rate: Annotated[int, typer.Option("--audio-rate", help="Microphone sample rate in Hz (16000, or 44100 like the authors).")] = 16000,
    audio_channels: Annotated[int, typer.Option("--audio-channels", help="Microphone channels (the authors recorded 2).")] = 1,
    audio_coding: Annotated[str, typer.Option("--audio-coding", help="wave (S16LE PCM) or mp3 (audio_capture's default).")] = "wave",
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="JPEG quality of compressed colour images.")] = 85,
    demo: Annotated[bool, typer.Option("--demo", help="The committed demo set's settings (recordings/README.md); overrides the options above.")] = False,
    extra: Annotated[Optional[list[str]], typer.Option("--with", help="Opt-in sensors to add (comma-separated or repeated): imu (base IMU), laser_scan (base laser scan).")] = None,
) -> None:
    """Generate synthetic HSR slip trials (hold, move, open the gripper at ~5 s, stop 0.5 s later).

    Every trial carries the wrist wrench, joint states, gripper command, microphone,
    hand camera and head RGB-D, plus a trial-info JSON with the ground truth.
    """
    from slipviz.recordings.synth.request import SynthRequest, synthesize

    request = SynthRequest(
        trials=trials, objects=_names(objects), patterns=_names(patterns), conditions=_names(conditions), format=fmt,
        seed=seed, resolution=resolution, failed_fraction=failed_fraction, compressed=compressed, duration_s=duration,
        camera_rate_hz=camera_rate, head_rate_hz=head_rate, audio_rate=audio_rate, audio_channels=audio_channels,
        audio_coding=audio_coding, jpeg_quality=jpeg_quality, demo=demo, extra=tuple(_names(extra) or ()),
    )
    request.plan()  # every option checked before the bar appears
    runner = engine_of(workers, engine, address)
    command = "slipviz synth " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["synth"] else ""
    made: list = []
    with progress_bar("synth") as step:
        manifest = synthesize(out_dir, request, command=command, engine=runner,
                              on_trial=lambda result, total: (made.append(result), step(result.trial_id, total)))
    fmt = manifest.get("format", fmt)
    failed = sum(1 for t in made if t.truth["failed"])
    listed = len(manifest["trials"])
    merged = f" (it lists {listed} trials: the folder's earlier ones are kept)" if listed != len(made) else ""
    out.print(
        f"{len(made)} trials ({failed} failed) in {out_dir} as {fmt}, "
        f"{manifest['total_bytes'] / 1e6:.1f} MB; manifest: {Path(out_dir) / 'manifest.json'}{merged}"
    )
