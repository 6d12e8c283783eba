"""Which camera archetypes the headless Rerun viewer draws at a negative time of a duration timeline.

    python benchmarks/negative_time.py [OUT_DIR]
    python benchmarks/negative_time.py --layout 640x480   (needs PyAV: pip install av)

The reason `drop_time` puts the drop at 1000 s (viz.entities.DROP_TIME_OFFSET_S),
measured again: one 160x120 frame every 0.1 s from -3 s to +1 s on `drop_time` as
JPEG (EncodedImage), 16-bit PNG depth (EncodedDepthImage), decoded pixels (Image,
DepthImage) and, when PyAV is installed, an AV1 AssetVideo with one
VideoFrameReference per frame. The real headless viewer screenshots each panel at
-5 s (before any frame: the blank reference), -2 s and +0.2 s; a panel shows its
frame when it differs from the blank one. Prints one row per archetype and saves
the screenshots (default out/negative_time).

Measured with rerun-sdk 0.41.0, 0.42.0, 0.43.2, 0.44.0, 0.45.0, 0.46.1 and 0.47.0:
EncodedImage and EncodedDepthImage are blank at -2 s and shown at +0.2 s; decoded
pixels and AssetVideo + VideoFrameReference are shown at both. The viewer's
video-stream visualizer (EncodedImage, EncodedDepthImage and VideoStream all play
through it) draws nothing while the cursor time is below 0; a VideoFrameReference
carries its own time into the video. A figure, not a test (tests/test_viewer_headless.py
pins the first row).

--layout WxH sizes the one layout that is drawn at negative times with the drop at 0:
the colour cameras of a synthetic trial (bench_rrd's) as AV1 AssetVideo, its depth
decoded before the drop and the bag's PNG from it on; cameras only, one core, median of 3,
against the bag and `save_trial` (the drop at 1000 s, the bag's bytes) without audio.
"""

from __future__ import annotations

import io
import itertools
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from slipviz.viz import entities as E  # noqa: E402
from slipviz.viz.viewer import view_shots  # noqa: E402

WIDTH, HEIGHT = 160, 120
FRAME_TIMES_S = np.round(np.arange(-3.0, 1.0001, 0.1), 3)
BLANK_S = -5.0  # before the first frame: every panel shows Rerun's "no data"
TIMES_S = (BLANK_S, -2.0, 0.2)
#: view name -> what it holds (AssetVideo only with PyAV)
KINDS = {
    "EncodedImage": "JPEG blob per frame",
    "EncodedDepthImage": "16-bit PNG blob per frame",
    "Image": "decoded RGB pixels",
    "DepthImage": "decoded depth pixels",
    "AssetVideo": "AV1 MP4 + VideoFrameReference per frame",
}


def _rgb(i: int) -> np.ndarray:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[..., 0] = 220
    image[..., 1] = np.arange(WIDTH, dtype=np.uint32)[None, :] * 255 // WIDTH
    image[..., 2] = (i * 20) % 255
    return image


def _depth_mm(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    return (500 + xx * 10 + yy * 5 + i).astype(np.uint16)


def _av1_mp4(frames, rate: int = 10, options: dict | None = None) -> bytes | None:
    """RGB frames (an iterable of HxWx3 uint8) as one AV1 MP4 (PyAV's SVT-AV1), or None without PyAV."""
    try:
        import av
    except ImportError:
        return None
    frames = iter(frames)
    first = next(frames)
    buffer = io.BytesIO()
    with av.open(buffer, "w", format="mp4") as mp4:
        stream = mp4.add_stream("libsvtav1", rate=rate, options=options or {})
        stream.height, stream.width = first.shape[:2]
        stream.pix_fmt = "yuv420p"
        for frame in itertools.chain([first], frames):
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                mp4.mux(packet)
        for packet in stream.encode():
            mp4.mux(packet)
    return buffer.getvalue()


def write_rrd(path: Path, kinds=tuple(KINDS)) -> list[str]:
    """The test recording: each kind on its own entity and 2D view (named by the kind); returns the kinds written."""
    import cv2
    import rerun as rr
    import rerun.blueprint as rrb

    mp4 = _av1_mp4([_rgb(i) for i in range(len(FRAME_TIMES_S))]) if "AssetVideo" in kinds else None
    kinds = [k for k in kinds if k != "AssetVideo" or mp4 is not None]
    rec = rr.RecordingStream("slipviz-negative-time", recording_id="negative-time")
    rec.save(str(path))
    rec.send_blueprint(rrb.Blueprint(rrb.Grid(*(rrb.Spatial2DView(origin=f"/{k}", name=k) for k in kinds)),
                                     collapse_panels=True))
    timeline = [rr.TimeColumn(E.DROP_TIME, duration=FRAME_TIMES_S)]
    frames = range(len(FRAME_TIMES_S))
    if "EncodedImage" in kinds:
        jpegs = [cv2.imencode(".jpg", _rgb(i)[..., ::-1])[1].tobytes() for i in frames]
        rec.send_columns("/EncodedImage", indexes=timeline,
                         columns=rr.EncodedImage.columns(blob=jpegs, media_type=["image/jpeg"] * len(jpegs)))
    if "EncodedDepthImage" in kinds:
        pngs = [cv2.imencode(".png", _depth_mm(i))[1].tobytes() for i in frames]
        rec.send_columns("/EncodedDepthImage", indexes=timeline, columns=rr.EncodedDepthImage.columns(
            blob=pngs, media_type=["image/png"] * len(pngs), meter=[1000.0] * len(pngs)))
    for i, t in enumerate(FRAME_TIMES_S):
        rec.set_time(E.DROP_TIME, duration=float(t))
        if "Image" in kinds:
            rec.log("/Image", rr.Image(_rgb(i), color_model="RGB"))
        if "DepthImage" in kinds:
            rec.log("/DepthImage", rr.DepthImage(_depth_mm(i), meter=1000.0))
    if mp4 is not None:
        asset = rr.AssetVideo(contents=mp4, media_type="video/mp4")
        rec.log("/AssetVideo", asset, static=True)
        rec.send_columns("/AssetVideo", indexes=timeline,
                         columns=rr.VideoFrameReference.columns_nanos(asset.read_frame_timestamps_nanos()[: len(FRAME_TIMES_S)]))
    rec.flush()
    rec.disconnect()
    return kinds


def shows_frame(png: bytes, blank: bytes) -> tuple[bool, float]:
    """Whether a panel's screenshot shows a frame: it differs from the same panel before any frame (mean |diff|)."""
    import cv2

    image, reference = (cv2.imdecode(np.frombuffer(p, np.uint8), cv2.IMREAD_COLOR).astype(float) for p in (png, blank))
    diff = float(np.abs(image - reference).mean()) if image.shape == reference.shape else float("inf")
    return diff > 10.0, diff


def measure(folder: Path, kinds=tuple(KINDS), port: int = 9881) -> dict[tuple[str, float], tuple[bool, float]]:
    """(kind, seconds from the drop) -> (frame shown, mean |diff| from the blank panel); screenshots saved in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "negative_time.rrd"
    kinds = write_rrd(path, kinds)
    shots = view_shots([path], kinds, TIMES_S, port=port, window_size=(1366, 768))
    for (at, kind), png in shots.items():
        (folder / f"{kind}_{at:+g}s.png").write_bytes(png)
    return {(kind, at): shows_frame(shots[(at, kind)], shots[(BLANK_S, kind)]) for kind in kinds for at in TIMES_S[1:]}


def save_layout(bag: Path, out: Path) -> dict[str, str]:
    """The trial's cameras with the drop at 0 on drop_time: AV1 AssetVideo colour, depth decoded before the drop."""
    import cv2
    import rerun as rr

    from slipviz.recordings.profile import IMAGE_ROLES
    from slipviz.recordings.source import open_recording
    from slipviz.viz.log import frame_pixels

    recording = open_recording(bag)
    drop = recording.meta.drop_ns
    rec = rr.RecordingStream("slipviz-negative-time-layout", recording_id="layout")
    rec.save(str(out))
    held = {}
    for role in (r for r in IMAGE_ROLES if recording.has(r)):
        entity = E.IMAGE_ENTITIES[role]
        frames = list(recording.images(role, pixels=False))
        since_drop = np.array([f.stamp_ns - drop for f in frames], np.int64) / 1e9
        if frames[0].png_depth is not None:
            before = [f for f in frames if f.stamp_ns < drop]
            for f, t in zip(before, since_drop):
                rec.set_time(E.DROP_TIME, duration=float(t))
                rec.log(entity, rr.DepthImage(cv2.imdecode(np.frombuffer(f.png_depth, np.uint8), cv2.IMREAD_UNCHANGED),
                                              meter=1000.0))
            after = frames[len(before):]
            rec.send_columns(entity, indexes=[rr.TimeColumn(E.DROP_TIME, duration=since_drop[len(before):])],
                             columns=rr.EncodedDepthImage.columns(blob=[f.png_depth for f in after],
                                                                  media_type=["image/png"] * len(after),
                                                                  meter=[1000.0] * len(after)))
            held[role] = f"{len(before)} decoded + {len(after)} PNG"
            continue
        mp4 = _av1_mp4((frame_pixels(f) for f in frames), rate=30, options={"preset": "12", "crf": "35"})
        if mp4 is None:
            raise SystemExit("--layout needs PyAV: pip install av")
        asset = rr.AssetVideo(contents=mp4, media_type="video/mp4")
        rec.log(entity, asset, static=True)
        rec.send_columns(entity, indexes=[rr.TimeColumn(E.DROP_TIME, duration=since_drop)],
                         columns=rr.VideoFrameReference.columns_nanos(asset.read_frame_timestamps_nanos()[: len(frames)]))
        held[role] = f"AV1 {len(mp4) / 1e6:.2f} MB"
    rec.flush()
    rec.disconnect()
    return held


def layout(size: str) -> None:
    import statistics
    import tempfile
    import time

    from bench_rrd import folder_bytes, one_core

    from slipviz.recordings.source import open_recording
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from slipviz.recordings.synth.params import SynthParams
    from slipviz.viz.view import save_trial

    one_core()
    width, height = (int(v) for v in size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        spec = plan_trials(1, objects=["cracker_box"], conditions=["standing"], seed=0,
                           params=SynthParams(width=width, height=height))[0]
        bag = folder / write_trial(spec, folder, "ros2-mcap").path
        meta = open_recording(bag).meta
        duration = (meta.end_ns - meta.start_ns) / 1e9
        rows = []
        for name, write in (("drop at 1000 s (save_trial, no audio)", lambda out: save_trial(open_recording(bag), out, audio=False)),
                            ("drop at 0 (AV1 colour, depth decoded)", lambda out: save_layout(bag, out))):
            seconds = []
            for _ in range(3):  # median of 3: the first run also pays the imports
                started = time.perf_counter()
                held = write(folder / "out.rrd")
                seconds.append(time.perf_counter() - started)
            rows.append((name, (folder / "out.rrd").stat().st_size, statistics.median(seconds), held))
        bag_bytes = folder_bytes(bag)
    print(f"{size} trial {duration:.2f} s, drop {(meta.drop_ns - meta.start_ns) / 1e9:.2f} s in; bag {bag_bytes / 1e6:.2f} MB; one core")
    for name, size_bytes, seconds, held in rows:
        print(f"  {name:40s} {size_bytes / 1e6:7.2f} MB {size_bytes / bag_bytes:5.2f}x  {seconds:5.2f} s "
              f"({seconds / duration:.2f}x the trial)  {held if isinstance(held, dict) else ''}")


def main() -> int:
    import rerun as rr

    if len(sys.argv) > 2 and sys.argv[1] == "--layout":
        layout(sys.argv[2])
        return 0
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "out" / "negative_time"
    result = measure(out)
    print(f"rerun-sdk {rr.__version__}, duration timeline {E.DROP_TIME}, headless viewer; screenshots in {out}")
    print(f"{'archetype':18s} {'what':40s} {'at -2 s':>10s} {'at +0.2 s':>10s}")
    for kind in dict.fromkeys(k for k, _ in result):
        cells = [f"{'shown' if result[(kind, at)][0] else 'BLANK'} {result[(kind, at)][1]:3.0f}" for at in TIMES_S[1:]]
        print(f"{kind:18s} {KINDS[kind]:40s} {cells[0]:>10s} {cells[1]:>10s}")
    print("(the number: mean |difference| from the panel before any frame, 0-255)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
