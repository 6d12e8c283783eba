"""What is inside a recording: topics, roles, rates, gaps, drop time, warnings."""

from __future__ import annotations

import warnings
from pathlib import Path

from slipviz.errors import RecordingWarning, warn
from slipviz.recordings.profile import HSR, TopicProfile
from slipviz.recordings.types import StreamInfo


def _ns_to_s(ns: int | None) -> float | None:
    return None if ns is None else round(ns / 1e9, 6)


def _stream_row(stream: StreamInfo) -> dict:
    return {
        "role": stream.role,
        "topic": stream.topic,
        "type": stream.msgtype,
        "count": int(stream.count),
        "rate_hz": round(float(stream.rate_hz), 3),
        "max_gap_s": round(float(stream.max_gap_s), 4),
    }


def inspect_recording(path: Path | str, profile: TopicProfile = HSR) -> dict:
    """A JSON-able summary of one recording; RecordingError when it cannot be read at all.

    Warnings are collected in the result (and still emitted as RecordingWarning).
    """
    from slipviz.recordings.bag import BagRecording
    from slipviz.recordings.source import kind_of, open_recording

    path = Path(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        if kind_of(path) == "bag":
            recording = BagRecording(path, profile, require_streams=False)
        else:
            recording = open_recording(path, profile)
    # re-emit so callers (the CLI) show them, but keep them in the result as well
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    try:
        meta = recording.meta
        topics = [_stream_row(recording.streams[role]) for role in recording.streams]
        listed = {row["topic"] for row in topics}
        for topic, (msgtype, count) in sorted(getattr(recording, "topics", {}).items()):
            if topic not in listed:
                topics.append({"role": "-", "topic": topic, "type": msgtype, "count": int(count), "rate_hz": None, "max_gap_s": None})
        result_warnings = list(recording.warnings)
        if not recording.streams:
            result_warnings.append(
                warn(path, f"no topic of profile {profile.name!r} found", "pass a --profile naming this bag's topics")
            )
        return {
            "path": str(path),
            "format": meta.format,
            "trial_id": meta.trial_id,
            "duration_s": round(meta.duration_s, 6),
            "start_s": _ns_to_s(meta.start_ns),
            "end_s": _ns_to_s(meta.end_ns),
            "object": meta.object,
            "pattern": meta.pattern,
            "condition": meta.condition,
            "drop_s": None if meta.drop_s is None else round(meta.drop_s, 6),
            "drop_source": meta.drop_source,
            "gripper_open_s": None if meta.gripper_open_ns is None else round((meta.gripper_open_ns - meta.start_ns) / 1e9, 6),
            "drop_detail": getattr(recording, "drop_detail", ""),
            "topics": topics,
            "warnings": result_warnings,
        }
    finally:
        close = getattr(recording, "close", None)
        if close is not None:
            close()


def render_inspection(summary: dict, console=None) -> None:
    """Print one summary as a rich table with a header line."""
    from rich.console import Console
    from rich.table import Table

    from rich.markup import escape

    console = console or Console()
    known = ", ".join(f"{k}={summary[k]}" for k in ("object", "pattern", "condition") if summary.get(k))
    drop = "none" if summary["drop_s"] is None else f"{summary['drop_s']:.3f} s ({summary['drop_source']})"
    title = (
        f"{summary['path']}  [{summary['format']}]  id {summary['trial_id']}  "
        f"{summary['duration_s']:.2f} s  drop {drop}" + (f"  {known}" if known else "")
    )
    table = Table(title=escape(title), title_justify="left", show_lines=False)
    for name, justify in (("role", "left"), ("topic", "left"), ("type", "left"), ("count", "right"), ("rate Hz", "right"), ("max gap s", "right")):
        table.add_column(name, justify=justify, overflow="fold")
    for row in summary["topics"]:
        table.add_row(
            row["role"],
            escape(str(row["topic"])),
            escape(str(row["type"])),
            str(row["count"]),
            "-" if row["rate_hz"] is None else f"{row['rate_hz']:.1f}",
            "-" if row["max_gap_s"] is None else f"{row['max_gap_s']:.3f}",
        )
    console.print(table)
