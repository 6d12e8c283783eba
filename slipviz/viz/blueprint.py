"""THE review blueprint: cameras and MFCC on the left, time series stacked on the right.

Declared here only; `view`, the report and the screenshot script all use it.
The NAP plot and the label lanes sit next to each other so a reviewer sees
the score cross the threshold against the slip window. Every time series
shows a window that follows the time cursor (default 3 s back, 1 s ahead)
on both timelines, so scrubbing keeps the drop in view.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from slipviz.viz import entities as E

DEFAULT_WINDOW_S: tuple[float, float] = (-3.0, 1.0)


def cursor_window(window_s: tuple[float, float] = DEFAULT_WINDOW_S) -> list[rrb.VisibleTimeRange]:
    """A window around the time cursor, on both timelines."""
    before, after = window_s
    return [
        rrb.VisibleTimeRange(
            timeline,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=before),
            end=rrb.TimeRangeBoundary.cursor_relative(seconds=after),
        )
        for timeline in (E.ROS_TIME, E.DROP_TIME)
    ]


def review_blueprint(
    *,
    timeline: str = E.DROP_TIME,
    window_s: tuple[float, float] = DEFAULT_WINDOW_S,
    audio: bool = True,
    collapse_panels: bool = False,
) -> rrb.Blueprint:
    """The one blueprint for reviewing trials (one recording or several compared on `drop_time`)."""
    window = cursor_window(window_s)

    def series(origin: str, name: str, **kwargs) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=window, **kwargs)

    cameras = rrb.Vertical(
        rrb.TextDocumentView(origin=E.TRIAL, name="trial"),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=E.HAND_CAMERA, name="hand camera"),
            rrb.Spatial2DView(origin=E.HEAD_RGB, name="head RGB"),
        ),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=E.HEAD_DEPTH, name="head depth"),
            rrb.Spatial2DView(origin=E.MFCC, name="MFCC (last 3 s)"),
        ),
        *([rrb.AudioView(origin=E.AUDIO, name="microphone")] if audio else []),
        rrb.TextLogView(origin=E.EVENTS, name="events"),
        row_shares=[0.9, 2, 2, 1, 1.5] if audio else [0.9, 2, 2, 1.5],
        name="sensors",
    )
    plots = rrb.Vertical(
        series(E.FORCE, "force [N]"),
        series(E.TORQUE, "torque [N m]"),
        rrb.Horizontal(series(E.WEIGHT, "load change |F-F0| [g] (rises when the object falls)"),
                       series(E.MIC_LEVEL, "mic level [dBFS]")),
        series(E.GRIPPER, "gripper"),
        series(E.DETECTOR, "NAP score vs threshold"),
        rrb.StateTimelineView(origin=E.LABELS, name="labels", time_ranges=window),
        row_shares=[1, 1, 1, 1, 1.5, 1.2],
        name="time series",
    )
    return rrb.Blueprint(
        rrb.Horizontal(cameras, plots, column_shares=[1, 1.3]),
        rrb.TimePanel(timeline=timeline, expanded=True),
        # the side panels would take a third of the screen from the views
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=collapse_panels,
    )


def compare_blueprint() -> rrb.Blueprint:
    """The `--compare` recording: every trial's weight, NAP and labels overlaid on the drop timeline."""
    window = cursor_window((-3.0, 1.0))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/compare/weight", name="load change |F-F0| [g] by trial", time_ranges=window),
            rrb.TimeSeriesView(origin="/compare/nap", name="NAP by trial", time_ranges=window),
            rrb.StateTimelineView(origin="/compare/labels", name="labels by trial", time_ranges=window),
        ),
        rrb.TimePanel(timeline=E.DROP_TIME, expanded=True),
    )
