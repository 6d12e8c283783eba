"""What `slipviz synth` asks for, as a Python call: options checked once, then the set generated.

    from slipviz.recordings.synth.request import SynthRequest, synthesize
    manifest = synthesize("out/bags", SynthRequest(trials=48, objects=["book"], seed=7))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from slipviz.recordings.synth.generate import DEMO_FORMAT, FORMATS, SynthError, check_extra, demo_plan, generate_set, plan_trials
from slipviz.recordings.synth.params import SynthParams
from slipviz.recordings.types import CONDITIONS, OBJECTS, PATTERNS

AUDIO_RATES = (8000, 16000, 22050, 32000, 44100, 48000)
AUDIO_CODINGS = ("wave", "mp3")


def parse_resolution(text: str) -> tuple[int, int]:
    """'160x120' -> (160, 120); a one-line SynthError otherwise."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise SynthError(f"--resolution {text!r} is not WxH; give e.g. 160x120") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise SynthError(f"--resolution {text} is out of range; use 16..4096 pixels per side")
    return w, h


@dataclass
class SynthRequest:
    """A generated set: how many trials of what, in which format, recorded how (the `slipviz synth` options)."""

    trials: int = 24
    objects: Sequence[str] | None = None  # default: all 8
    patterns: Sequence[str] | None = None
    conditions: Sequence[str] | None = None
    format: str = "ros2-mcap"
    seed: int = 0
    resolution: str = "160x120"
    failed_fraction: float = 0.0
    compressed: bool = True
    duration_s: float = 5.5
    camera_rate_hz: float = 30.0
    head_rate_hz: float | None = None  # default: camera_rate_hz
    audio_rate: int = 16000
    audio_channels: int = 1
    audio_coding: str = "wave"
    jpeg_quality: int = 85
    demo: bool = False  # the committed demo set's plan and format; overrides the rest
    extra: Sequence[str] = ()  # opt-in sensors of the message table added to every trial (imu, laser_scan)

    def params(self) -> SynthParams:
        if self.audio_coding not in AUDIO_CODINGS:
            raise SynthError(f"unknown --audio-coding {self.audio_coding!r}; use wave or mp3")
        if not 1.5 <= self.duration_s <= 60:
            raise SynthError(f"--duration {self.duration_s} is out of range; use 1.5..60 s")
        head = self.camera_rate_hz if self.head_rate_hz is None else self.head_rate_hz
        if not (1 <= self.camera_rate_hz <= 60 and 1 <= head <= 60):
            raise SynthError(f"--camera-rate {self.camera_rate_hz} / --head-rate {head} is out of range; use 1..60 Hz")
        if self.audio_rate not in AUDIO_RATES or not 1 <= self.audio_channels <= 2:
            raise SynthError(f"--audio-rate must be one of {', '.join(map(str, AUDIO_RATES))} and --audio-channels 1 or 2")
        width, height = parse_resolution(self.resolution)
        return SynthParams(
            duration_s=self.duration_s, width=width, height=height, hand_rate_hz=self.camera_rate_hz, head_rate_hz=head,
            compressed=self.compressed, jpeg_quality=max(10, min(100, self.jpeg_quality)), audio_rate=self.audio_rate,
            audio_channels=self.audio_channels, audio_coding=self.audio_coding,
        )

    def plan(self):
        """(trial specs, bag format), every option checked first (one-line SynthError)."""
        if self.format not in FORMATS:
            raise SynthError(f"unknown --format {self.format!r}; use one of {', '.join(FORMATS)}")
        params = self.params()
        check_extra(self.extra)
        if self.demo:
            return demo_plan(), DEMO_FORMAT
        specs = plan_trials(
            self.trials, list(self.objects or OBJECTS), list(self.patterns or PATTERNS), list(self.conditions or CONDITIONS),
            seed=self.seed, failed_fraction=self.failed_fraction, params=params,
        )
        return specs, self.format


def synthesize(
    out_dir: Path | str,
    request: SynthRequest,
    *,
    workers: int | None = None,
    on_trial: Callable[[object, int], None] | None = None,
    command: str = "",
    engine=None,
) -> dict:
    """Generate the set into out_dir (bags + manifest.json); returns the manifest.

    `on_trial(result, total)` after each trial; `workers` None = one per core;
    `engine` (slipviz.engine.Engine) instead: a Ray cluster whose nodes all see out_dir.
    """
    specs, fmt = request.plan()
    step = (lambda result: on_trial(result, len(specs))) if on_trial else None
    return generate_set(out_dir, specs, fmt, workers=workers or None, on_trial=step, command=command, engine=engine,
                        extra=() if request.demo else request.extra)
