"""Screenshot of the review blueprint in a real headless viewer.

    python benchmarks/screenshot.py [OUT.png] [--rrd SAVED.rrd ...] [--at SECONDS] [--size 1366x768]

Without --rrd:
Writes a small trial as a bag, logs it (with a NAP lane), opens it in a
headless Rerun viewer (lavapipe), moves the cursor to 0.2 s after the drop on
`drop_time`, prints every view's reports and saves the PNG (default
out/screenshot.png). Exit 1 when a view reports an error.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from slipviz.recordings.source import open_recording  # noqa: E402
from slipviz.viz.log import ScoreTrack  # noqa: E402
from slipviz.viz.view import save_trial  # noqa: E402
from slipviz.viz.viewer import snapshot  # noqa: E402
from viz_trial import TrialShape, write_trial  # noqa: E402


def make_rrd(folder: Path, trial_id: str = "viztest-0001") -> Path:
    bag = write_trial(folder / "trial.bag", TrialShape(duration_s=3.0, drop_s=2.0, camera_hz=15, width=160, height=120,
                                                       trial_id=trial_id))
    recording = open_recording(bag)
    ticks = np.arange(recording.meta.start_ns, recording.meta.end_ns, 100_000_000)
    nap = np.where(ticks >= recording.meta.drop_ns + 100_000_000, 4.0, 0.5) + 0.1 * np.sin(np.arange(len(ticks)))
    save_trial(recording, folder / "trial.rrd", scores=[ScoreTrack("multimodal", ticks, nap, 1.0)])
    return folder / "trial.rrd"


def main() -> int:
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("out", nargs="?", type=Path, default=ROOT / "out" / "screenshot.png")
    parser.add_argument("--rrd", type=Path, nargs="*", help="saved trial .rrd (and .rbl) files to show instead of the built-in trial")
    parser.add_argument("--at", type=float, default=0.2, help="cursor on drop_time, seconds after the drop")
    parser.add_argument("--size", default="1920x1080", help="viewer window WIDTHxHEIGHT, e.g. 1366x768 (a laptop)")
    args = parser.parse_args()
    out = args.out
    with tempfile.TemporaryDirectory() as tmp:
        files = args.rrd or [make_rrd(Path(tmp))]
        width, height = (int(v) for v in args.size.lower().split("x"))
        shot = snapshot(files, timeline="drop_time", at=args.at, window_size=(width, height))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(shot.png)
    for view in shot.views:
        print(f"{view.name:28s} {view.origin:28s} {'; '.join(view.reports) or 'ok'}")
    print(f"cursor {shot.current_time} ns on drop_time; screenshot {out}")
    if shot.errors:
        print("errors:", *shot.errors, sep="\n  ")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
