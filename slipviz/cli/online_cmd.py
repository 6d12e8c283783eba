"""`slipviz replay`: bags through the online detector in real time, live to Rerun."""

from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.app import ImageScaleOption, MemberThreadOption, ProfileOption, app, err, out, progress_bar, topic_profile
from slipviz.cli.detector_cmd import label_overrides
from slipviz.errors import SlipvizError


class ReplayOptionError(SlipvizError):
    pass


def _alarm_line(onset) -> str:
    score = f"score {onset.score:.3g}" + (f", fired by {onset.channel}" if onset.channel != "model" else "")
    if onset.after_drop_s is None:
        return f"{onset.trial_id}: ALARM ({score}), no drop known"
    if onset.after_drop_s >= 0:
        return f"{onset.trial_id}: ALARM {onset.after_drop_s * 1000:.0f} ms after the drop ({score})"
    return f"{onset.trial_id}: false alarm {-onset.after_drop_s:.2f} s before the drop ({score})"


def _ms(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.2f}"


@app.command("replay", rich_help_panel="4. On the robot")
def replay_command(
    paths: Annotated[list[Path], typer.Argument(help="Bags (ROS 1 .bag, ROS 2 folders / .mcap / .db3) or folders of them.")],
    model: Annotated[Path, typer.Option("--model", "-m", help="Trained detector file (from `slipviz train` or `slipviz demo`).")],
    speed: Annotated[Optional[float], typer.Option("--speed", help="Bag time per wall time: 1.0 (default) is real time, 2.0 twice as fast.", show_default=False)] = None,
    fast: Annotated[bool, typer.Option("--as-fast-as-possible", help="No pacing: play each bag as fast as it can be read and scored.")] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="Stream live to a native Rerun viewer (started if none runs).")] = False,
    save: Annotated[
        Optional[Path],
        typer.Option("--save", help="Write .rrd: a file for one trial, else a folder with one <trial_id>.rrd each and slipviz.rbl."),
    ] = None,
    connect: Annotated[Optional[str], typer.Option("--connect", help="Stream live to a viewer that already runs (rerun+http://HOST:PORT/proxy).")] = None,
    labels: Annotated[Optional[Path], typer.Option("--labels", help="Label store: labelled drops override the detected ones.")] = None,
    no_images: Annotated[bool, typer.Option("--no-images", help="Leave the camera streams out of the viewer.")] = False,
    image_scale: ImageScaleOption = 1.0,
    precision: Annotated[
        Optional[str],
        typer.Option("--precision", help="Scoring precision: float32 (exact), float16 or int8 (weight-only, faster per frame) "
                                         "or bfloat16; default: the model file's (float32 unless trained with --precision). "
                                         "Another precision than the model was trained at keeps statistics, threshold and "
                                         "alarm policy fitted on the other one's scores (a warning says so)."),
    ] = None,
    profile: ProfileOption = None,
    member_thread: MemberThreadOption = False,
) -> None:
    """Play bags through the online detector (no look-ahead) and stream sensors, NAP and alarms as they come."""
    from slipviz.model.contract import load_model
    from slipviz.online.replay import replay
    from slipviz.recordings.source import find_recordings

    if fast and speed is not None:  # both accepted, the one silently dropped
        raise ReplayOptionError(f"--speed {speed:g} and --as-fast-as-possible exclude each other; give one of them")
    speed = 1.0 if speed is None else speed
    if not fast and not (speed > 0 and math.isfinite(speed)):
        raise ReplayOptionError(f"--speed {speed} must be a number above 0; use --as-fast-as-possible for no pacing")
    if save is not None and save.suffix == ".rrd":
        from slipviz.atomic import check_output_file

        check_output_file(save, "replay recording", "replay.rrd")
    detector = load_model(model)
    if precision is not None:
        if detector.inference_dtypes == ("float32",):
            raise ReplayOptionError(f"--precision: {model} holds a {type(detector).__name__}, which scores in float32 only; "
                                    "leave --precision out")
        detector.set_inference_dtype(precision)  # a bad name: one ModelError line listing the choices
        fitted_at = detector.nap_precision_
        if fitted_at != precision:
            err.print(f"warning: {model}'s NAP statistics, threshold and alarm policy were fitted on {fitted_at} scores; "
                      f"{precision} scores them approximately (int8 loses up to 0.2 AUROC so). Train with "
                      f"`slipviz train --precision {precision}` for statistics of its own.", markup=False, soft_wrap=True)
    import torch

    # one row per tick: more intra-op threads only add synchronisation (tens of times slower on a busy machine)
    torch.set_num_threads(1)
    records = label_overrides(labels)
    found = find_recordings(paths)
    sink = None
    if spawn or save is not None or connect is not None:
        from slipviz.viz.live import LiveRerunSink
        from slipviz.viz.output import RerunOutput

        output = RerunOutput.choose(save=save, spawn=spawn, connect=connect, trials=len(found), allowed=LiveRerunSink.OUTPUTS)
        sink = LiveRerunSink(output, model_name=model.stem, images=not no_images, image_scale=image_scale)
    with progress_bar("Replaying", len(found)) as step:
        results = replay(
            found or paths, detector, None if fast else speed, sink, labels=records, profile=topic_profile(profile),
            on_alarm=lambda onset: out.print(_alarm_line(onset), markup=False, soft_wrap=True),
            on_trial=lambda result: step(result.trial_id), parallel_members=member_thread,
        )
    from slipviz.online.replay import replay_summary, verdict

    width = max(len(r.trial_id) for r in results)
    for r in results:
        lat = r.latency
        out.print(
            f"{r.trial_id:{width}}  {verdict(r):32} {_ms(r.false_alarms_per_min):>6} false alarms/min  "
            f"{len(r.ticks)} ticks ({r.counters.stale_ticks} stale)  "
            f"latency {_ms(lat['median_ms'])} / {_ms(lat['p99_ms'])} / {_ms(lat['max_ms'])} ms (median / p99 / max)",
            markup=False, soft_wrap=True,
        )
    summary = replay_summary(results)
    every = summary["latency"]
    out.print(
        f"{summary['detected']}/{summary['trials']} slips detected; {summary['false_alarms_per_min']:.2f} false alarms "
        f"per minute of normal operation ({summary['normal_min']:.1f} min); "
        f"latency median {_ms(every['median_ms'])} ms, p99 {_ms(every['p99_ms'])} ms, max {_ms(every['max_ms'])} ms "
        f"over {every['count']} ticks",
        markup=False, soft_wrap=True,
    )
    if sink is not None:
        for path in sink.files:
            out.print(f"wrote {path}", markup=False, soft_wrap=True)
    if summary["dropped_messages"]:
        err.print("some messages were dropped (stamps going back or undecodable); see the counters in the library result", markup=False)


@app.command("serve", rich_help_panel="4. On the robot")
def serve_command(
    paths: Annotated[list[Path], typer.Argument(help="Bags (ROS 1 .bag, ROS 2 folders / .mcap / .db3) or folders of them, played in order.")],
    speed: Annotated[float, typer.Option("--speed", help="Bag time per wall time: 1.0 is real time, 2.0 twice as fast.")] = 1.0,
    loop: Annotated[bool, typer.Option("--loop", help="Play the bags again and again until Ctrl-C.")] = False,
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="Port to listen on (foxglove_bridge's default is 8765; 0: any free one).")] = 8765,
    host: Annotated[str, typer.Option("--host", help="Address to listen on: 127.0.0.1 (this machine only, the default) or 0.0.0.0 (every interface).")] = "127.0.0.1",
    wait: Annotated[bool, typer.Option("--wait/--no-wait", help="Start playing when a client subscribes (default), or at once.")] = True,
) -> None:
    """Play bags as a Foxglove WebSocket server (the protocol foxglove_bridge serves on a robot), for `slipviz live` or the Foxglove app."""
    from slipviz.online.serve import serve

    def ready(url: str) -> None:
        out.print(f"serving at {url} (Foxglove WebSocket){'; playing when a client subscribes' if wait else ''}; Ctrl-C stops",
                  markup=False, soft_wrap=True)

    def heard(topic: str, encoding: str, data: bytes) -> None:
        text = data.decode("utf-8", "replace") if encoding == "json" else f"{len(data)} bytes ({encoding})"
        out.print(f"client published on {topic}: {text[:300]}", markup=False, soft_wrap=True)

    stats = serve(paths, speed=speed, loop=loop, host=host, port=port, wait=wait, on_ready=ready, on_client_message=heard)
    out.print(f"served {stats.messages} messages of {stats.bags} bags", markup=False, soft_wrap=True)


@app.command("live", rich_help_panel="4. On the robot")
def live_command(
    url: Annotated[str, typer.Argument(help="The robot's Foxglove WebSocket server: ws://HOST:8765 (foxglove_bridge, or `slipviz serve`).")],
    model: Annotated[Path, typer.Option("--model", "-m", help="Trained detector file (from `slipviz train` or `slipviz demo`).")],
    spawn: Annotated[bool, typer.Option("--spawn", help="Stream live to a native Rerun viewer (started if none runs).")] = False,
    connect: Annotated[Optional[str], typer.Option("--connect", help="Stream live to a viewer that already runs (rerun+http://HOST:PORT/proxy).")] = None,
    serve_web: Annotated[bool, typer.Option("--serve-web", help="Serve a web viewer (its address is printed) while live runs.")] = False,
    record: Annotated[
        Optional[Path],
        typer.Option("--record", help="Keep what arrived: OUT as a ROS 2 MCAP bag folder and OUT.rrd beside it, "
                                      "finished whole on Ctrl-C, on SIGTERM (systemd, docker stop) or when the server is gone (for `view` and `label review`); "
                                      "after each clock jump or new trial from the server a new bag OUT-2, OUT-3, ..., each its own trial."),
    ] = None,
    publish_alarm: Annotated[Optional[str], typer.Option("--publish-alarm", help="Send each alarm back through the bridge on this topic (std_msgs/String holding its JSON), so the robot can react.")] = None,
    give_up: Annotated[float, typer.Option("--give-up-after", min=0.0, help="Stop when no server answers for this many seconds (reconnecting until then).")] = 30.0,
    queue_size: Annotated[int, typer.Option("--queue", min=16, help="Messages held while the detector is busy; more are dropped (counted).")] = 4096,
    no_images: Annotated[bool, typer.Option("--no-images", help="Leave the camera streams out of the viewer.")] = False,
    image_scale: ImageScaleOption = 1.0,
    profile: ProfileOption = None,
    member_thread: MemberThreadOption = False,
    force: Annotated[bool, typer.Option("--force", help="Replace a recording already at --record OUT (OUT, OUT-2, ... and OUT.rrd).")] = False,
) -> None:
    """Run the detector on a live robot: subscribe over the Foxglove bridge, print each alarm, show it in Rerun, record it."""
    from slipviz.model.contract import load_model
    from slipviz.online.live import LiveSession, check_new_recording

    if record is not None:
        from slipviz.atomic import check_output_file

        if not force:
            check_new_recording(record, record.with_name(record.name + ".rrd"))
        check_output_file(record.with_name(record.name + ".rrd"), "live recording", "live")
    detector = load_model(model)
    import torch

    torch.set_num_threads(1)  # one row per tick (see replay)
    output = None
    if spawn or connect is not None or serve_web:
        from slipviz.viz.output import RerunOutput

        with _live_advice():
            output = RerunOutput.choose(spawn=spawn, connect=connect, serve_web=serve_web,
                                        allowed=("spawn", "connect", "serve_web"))
    sink = None
    if output is not None or record is not None:
        from slipviz.viz.live import live_sink

        with _live_advice():
            sink, lines = live_sink(output, record.with_name(record.name + ".rrd") if record is not None else None,
                                    model_name=model.stem, images=not no_images, image_scale=image_scale)
        for line in lines:
            out.print(line, markup=False, soft_wrap=True)

    def alarm(onset, latency_ns: int) -> None:
        by = f", fired by {onset.channel}" if onset.channel != "model" else ""
        out.print(f"ALARM at {onset.stamp_ns / 1e9:.3f} s (ros time), score {onset.score:.3g}{by} "
                  f"({latency_ns / 1e6:.1f} ms after its message arrived)", markup=False, soft_wrap=True)

    session = LiveSession(url, detector, profile=topic_profile(profile), sink=sink, record=record, on_alarm=alarm,
                          say=lambda line: err.print(line, markup=False, soft_wrap=True), queue_size=queue_size,
                          give_up_s=give_up, publish_alarm=publish_alarm, parallel_members=member_thread,
                          replace_record=force)
    with _live_advice():
        result = session.run()
    counters = result.counters
    if result.replay is None:
        from slipviz.online.live import LiveError

        raise LiveError(f"{url}: no message came ({result.stopped_by or 'stopped'}); start foxglove_bridge there "
                        "(or `slipviz serve BAG`), or check the URL and --profile")
    lat = result.replay.latency
    malformed = sum(counters.malformed.values())
    out.print(
        f"stopped ({result.stopped_by}): {counters.ticks} ticks, {len(result.replay.onsets)} alarm(s); "
        f"{counters.frames} messages, {counters.dropped} dropped (queue full), {malformed} malformed, "
        f"{counters.reconnects} reconnects{f', {counters.published} alarms published' if publish_alarm else ''}; tick latency median {_ms(lat['median_ms'])} / p99 {_ms(lat['p99_ms'])} ms",
        markup=False, soft_wrap=True,
    )
    for bag in result.records:
        out.print(f"wrote {bag}", markup=False, soft_wrap=True)
    if sink is not None:
        for path in sink.files:
            out.print(f"wrote {path}", markup=False, soft_wrap=True)


@contextmanager
def _live_advice():
    """The viewer's one-line errors advise `--save OUT`, which `live` calls `--record OUT`."""
    from slipviz.viz.output import OutputError

    try:
        yield
    except OutputError as exc:
        raise OutputError(str(exc).replace("--save OUT", "--record OUT")) from None
