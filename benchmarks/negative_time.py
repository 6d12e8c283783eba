"""Which camera archetypes the headless Rerun viewer draws at a negative time of a duration timeline.

    python benchmarks/negative_time.py [OUT_DIR]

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
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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


def _av1_mp4(frames: list[np.ndarray]) -> bytes | None:
    """The frames as one AV1 MP4 (PyAV's SVT-AV1), or None without PyAV."""
    try:
        import av
    except ImportError:
        return None
    buffer = io.BytesIO()
    with av.open(buffer, "w", format="mp4") as mp4:
        stream = mp4.add_stream("libsvtav1", rate=10)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for frame in frames:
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


def main() -> int:
    import rerun as rr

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
