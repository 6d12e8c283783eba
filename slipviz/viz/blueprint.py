"""THE review blueprint: cameras and MFCC on the left, time series stacked on the right.

Declared here only; `view`, the report and the screenshot script all use it.
The NAP plot and the label lanes sit next to each other so a reviewer sees
the score cross the threshold against the slip window. Every time series
shows a window that follows the time cursor (default 3 s back, 1 s ahead)
on both timelines, so scrubbing keeps the drop in view.
"""

from __future__ import annotations

from typing import Sequence

import rerun.blueprint as rrb

from slipviz.viz import entities as E
from slipviz.viz.log import DEPTH_RANGE_M, LOAD_CHANGE, MEMBER_COLOR_NAMES, MODEL_COLOR_NAMES

#: the colour scales' ends said in the titles, short enough for a 1366x768 panel (the bars beside the images
#: carry no text: a 2D view clips a label outside the image); low is purple, high yellow
MFCC_TITLE = "MFCC 3 s, row min-max"
DEPTH_TITLE = f"head depth {DEPTH_RANGE_M[0]:g}-{DEPTH_RANGE_M[1]:g} m"
#: the y axis of a score panel: a NAP (a whitened reconstruction error) or a learned score has no unit; a fused
#: model's surprise is -log of the tail probability under normal operation (4.6: p = 0.01)
SCORE_UNIT = "no unit"
SURPRISE_UNIT = "-log p"
LOAD_CHANGE_TITLE = f"{LOAD_CHANGE}, rises on a fall"
GRIPPER_TITLE = "gripper: joint [rad] blue · effort grey · command orange"
FORCE_TITLE = "force [N]: fx red · fy green · fz blue"
TORQUE_TITLE = "torque [N m]: tx red · ty green · tz blue"
LABELS_TITLE = "labels: drop, then holding / slip window / after"

DEFAULT_WINDOW_S: tuple[float, float] = (-3.0, 1.0)


def cursor_range(window_s: tuple[float, float] = DEFAULT_WINDOW_S) -> rrb.TimeRange:
    """`window_s` seconds around the time cursor (before < 0 < after), following it as it moves."""
    before, after = window_s
    return rrb.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=before),
                         end=rrb.TimeRangeBoundary.cursor_relative(seconds=after))


def cursor_window(window_s: tuple[float, float] = DEFAULT_WINDOW_S) -> list[rrb.VisibleTimeRange]:
    """The data a view queries: the window around the time cursor, on both timelines."""
    return [rrb.VisibleTimeRange(timeline, range=cursor_range(window_s)) for timeline in (E.ROS_TIME, E.DROP_TIME)]


def cursor_axis(window_s: tuple[float, float] = DEFAULT_WINDOW_S) -> rrb.TimeAxis:
    """The same x window around the cursor for every plot and the label lanes, so their time axes line up.

    Without it each view fits its own data (the label lanes showed the whole trial under a 4 s plot).
    """
    return rrb.TimeAxis(view_range=cursor_range(window_s))


def review_blueprint(
    *,
    timeline: str = E.DROP_TIME,
    window_s: tuple[float, float] = DEFAULT_WINDOW_S,
    audio: bool = True,
    models: Sequence[str] = (),
    collapse_panels: bool = False,
    rules: Sequence[str] = (),
    members: Sequence[Sequence[str]] = (),
) -> rrb.Blueprint:
    """The one blueprint for reviewing trials (one recording or several compared on `drop_time`).

    Legends are off everywhere: at 1366x768 they covered a third of each plot (a fused model's six member
    names covered its whole panel), so each view's title carries its colour key instead. `members`, per
    model: a fused or hybrid model's member names; its members' surprises get a panel of their own under its
    score, keyed in that panel's title. The time panel starts collapsed to its play bar, which gives the plots
    and the label lanes the height they need on a laptop screen.
    """
    window, axis = cursor_window(window_s), cursor_axis(window_s)
    no_legend = rrb.PlotLegend(visible=False)

    def series(origin: str, name: str, contents=None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=window, axis_x=axis, plot_legend=no_legend,
                                  **({} if contents is None else {"contents": contents}))

    cameras = rrb.Vertical(
        rrb.TextDocumentView(origin=E.TRIAL, name="trial"),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=E.HAND_CAMERA, name="hand camera"),
            rrb.Spatial2DView(origin=E.HEAD_RGB, name="head RGB"),
        ),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=E.HEAD_DEPTH, name=DEPTH_TITLE),
            rrb.Spatial2DView(origin=E.MFCC, name=MFCC_TITLE),
        ),
        *([rrb.AudioView(origin=E.AUDIO, name="microphone")] if audio else []),
        rrb.TextLogView(origin=E.EVENTS, name="events"),
        row_shares=[0.9, 2, 2, 1, 1.5] if audio else [0.9, 2, 2, 1.5],
        name="sensors",
    )
    names = [list(m) for m in members] + [[] for _ in range(len(models) - len(members))]
    if len(models) > 1 or any(names):
        # one panel per model: a NAP (tens to hundreds) and a hybrid's surprises (a few units) share no y scale;
        # a fused model's members go under its score, in a panel of their own
        panels = []
        for i, m in enumerate(models):
            origin = f"{E.DETECTOR}/{E.safe_name(m)}"
            panels.append(series(origin, nap_title([m], rules[i : i + 1], index=i, fused=bool(names[i])),
                                 contents=["+ $origin/**", "- $origin/members/**"] if names[i] else None))
            if names[i]:
                panels.append(series(f"{origin}/members", members_title(m, names[i])))
        scores = rrb.Vertical(*panels, name="detectors")
    else:
        scores = series(E.DETECTOR, nap_title(models, rules))
    n_score_panels = len(scores.contents) if isinstance(scores, rrb.Vertical) else 1
    plots = rrb.Vertical(
        rrb.Horizontal(series(E.FORCE, FORCE_TITLE), series(E.TORQUE, TORQUE_TITLE)),
        rrb.Horizontal(series(E.WEIGHT, LOAD_CHANGE_TITLE), series(E.MIC_LEVEL, "mic level [dBFS]")),
        series(E.GRIPPER, GRIPPER_TITLE),
        scores,
        rrb.StateTimelineView(origin=E.LABELS, name=LABELS_TITLE, time_ranges=window, time_view=axis),
        row_shares=[1, 1, 0.8, 0.8 * max(2, n_score_panels), 1.3],
        name="time series",
    )
    return rrb.Blueprint(
        rrb.Horizontal(cameras, plots, column_shares=[1, 1.3]),
        # opens replaying the drop window in a loop: the blueprint cannot place the cursor itself, and
        # paused it would sit at the first tick, playing at the end of the trial
        rrb.TimePanel(timeline=timeline, state="collapsed", play_state="playing", loop_mode="selection",
                      time_selection=rrb.components.AbsoluteTimeRange(*(int((w + E.DROP_TIME_OFFSET_S) * 1e9) for w in window_s))
                      if timeline == E.DROP_TIME else None),
        # the side panels would take a third of the screen from the views
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=collapse_panels,
    )


def nap_title(models: Sequence[str], rules: Sequence[str] = (), index: int = 0, fused: bool = False) -> str:
    """A score view's title with its colour key (``index``: the model's place, which gives its colour); the grey
    line is the level the model's alarm policy raises alarms over, and with one model the title says its rule.
    `fused`: the score is a rule over members' surprises (-log p), not a NAP."""
    level = f"alarm level grey ({rules[0]})" if len(models) == 1 and rules and rules[0] else "alarm level grey"
    unit = SURPRISE_UNIT if fused else SCORE_UNIT
    if len(models) == 1:
        return f"score of {models[0]} ({MODEL_COLOR_NAMES[index % len(MODEL_COLOR_NAMES)]}) [{unit}] · {level} · alarm red x"
    return f"scores [{unit}] · {level} · alarm red x"


def members_title(model: str, members: Sequence[str]) -> str:
    """A fused model's members panel: each member's surprise, keyed by colour (the order they are logged in)."""
    key = " · ".join(f"{m} {MEMBER_COLOR_NAMES[j % len(MEMBER_COLOR_NAMES)]}" for j, m in enumerate(members))
    return f"{model}'s members [{SURPRISE_UNIT}]: {key}"


def compare_blueprint() -> rrb.Blueprint:
    """The `--compare` recording: every trial's weight, NAP and labels overlaid on the drop timeline.

    Each trial has one colour in every panel; the key is a panel beside the plots (a legend covered them).
    """
    window, axis = cursor_window((-3.0, 1.0)), cursor_axis((-3.0, 1.0))
    no_legend = rrb.PlotLegend(visible=False)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/compare/weight", name=f"{LOAD_CHANGE} by trial", time_ranges=window,
                                   axis_x=axis, plot_legend=no_legend),
                rrb.TimeSeriesView(origin="/compare/nap", name=f"NAP by trial [{SCORE_UNIT}] · alarm level grey",
                                   time_ranges=window, axis_x=axis, plot_legend=no_legend),
                rrb.StateTimelineView(origin="/compare/labels", name="labels by trial", time_ranges=window,
                                      time_view=axis),
            ),
            rrb.TextDocumentView(origin=COMPARE_KEY, name="trials by colour"),
            column_shares=[4, 1],
        ),
        # as the review: replaying the window around the drops in a loop, the side panels out of the way
        rrb.TimePanel(timeline=E.DROP_TIME, state="collapsed", play_state="playing", loop_mode="selection",
                      time_selection=rrb.components.AbsoluteTimeRange(*(int((w + E.DROP_TIME_OFFSET_S) * 1e9)
                                                                        for w in DEFAULT_WINDOW_S))),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


#: the --compare recording's colour key: which trial each colour is
COMPARE_KEY = "/compare/key"
