"""Sidecar .rrd: new label lanes and a new threshold merged into a saved trial without rewriting it."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from slipviz.cli import run
from slipviz.labels.store import LabelStore
from slipviz.recordings.source import open_recording
from slipviz.viz import entities as E
from slipviz.viz.log import ScoreTrack
from slipviz.viz.sidecar import LaneLabel, SidecarError, lane_points, read_saved, state_at, trial_sidecar, write_sidecar
from slipviz.viz.view import save_trial

sys.path.insert(0, str(Path(__file__).parent))
from viz_trial import TrialShape, write_trial  # noqa: E402


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)
    yield


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    rr.set_strict_mode(True)
    root = tmp_path_factory.mktemp("sidecar")
    bag = write_trial(root / "t.bag", TrialShape(trial_id="side-1", width=16, height=12))
    recording = open_recording(bag)
    ticks = np.arange(recording.meta.start_ns, recording.meta.end_ns, 100_000_000)
    nap = np.where(ticks >= recording.meta.drop_ns + 200_000_000, 5.0, 0.5)
    nap[3] = 2.0
    save_trial(recording, root / "big.rrd", scores=[ScoreTrack("mm", ticks, nap, 1.0)], images=False, audio=False)
    return bag, root / "big.rrd", recording.meta, ticks, nap


def _rows(path: Path, entity: str) -> list[tuple[int, bytes, object]]:
    """(ros_time ns, row id, value) of every temporal row at `entity`."""
    rows = []
    for chunk in RrdReader(path).stream().filter(content=entity, is_static=False).to_chunks():
        batch = chunk.to_record_batch()
        if batch.schema.metadata[b"rerun:entity_path"].decode() != entity:
            continue
        stamps = batch.column(E.ROS_TIME).cast(pa.int64()).to_pylist()
        ids = batch.column("rerun.controls.RowId").to_pylist()
        value_col = next(n for n in batch.schema.names if n.split(":")[-1] in ("state", "scalars", "text"))
        for t, rid, value in zip(stamps, ids, batch.column(value_col).to_pylist()):
            rows.append((t, rid, value[0] if value else None))
    return rows


def _resolved(path: Path, entity: str) -> list[tuple[int, object]]:
    """What the viewer shows: at each stamp, the newest row."""
    newest: dict[int, tuple[bytes, object]] = {}
    for t, rid, value in _rows(path, entity):
        if t not in newest or rid > newest[t][0]:
            newest[t] = (rid, value)
    return [(t, newest[t][1]) for t in sorted(newest)]


def _merge(big: Path, side: Path, out: Path) -> Path:
    subprocess.run(["rerun", "rrd", "merge", str(big), str(side), "-o", str(out)], check=True, capture_output=True)
    return out


def test_sidecar_replaces_label_lanes_and_threshold_when_merged(saved, tmp_path):
    _, big, meta, ticks, nap = saved
    before = hashlib.sha256(big.read_bytes()).hexdigest()
    new_drop = meta.drop_ns + 300_000_000
    label = LaneLabel(meta.start_ns, new_drop, "manual")
    result = write_sidecar(big, tmp_path / "side.rrd", label=label, thresholds={"mm": 3.0}, who="tester")
    assert hashlib.sha256(big.read_bytes()).hexdigest() == before  # the big file is never rewritten
    assert (tmp_path / "side.rrd").stat().st_size < big.stat().st_size / 5
    merged = _merge(big, tmp_path / "side.rrd", tmp_path / "merged.rrd")

    stores = list(RrdReader(merged).recordings())
    assert [(s.application_id, s.recording_id) for s in stores] == [("slipviz", "side-1")]
    expected = lane_points(label)
    state = _resolved(merged, E.LABEL_STATE)
    assert [s for _, s in state] == [state_at(expected[E.LABEL_STATE], t) for t, _ in state]
    assert state_at(state, new_drop - 1) == "holding" and state_at(state, new_drop) == "slip window"
    assert state_at(state, meta.drop_ns) == "holding"  # the old slip window is gone
    drop = _resolved(merged, E.LABEL_DROP)
    assert state_at(drop, new_drop) == "drop (manual)"
    assert state_at(drop, meta.drop_ns) is None  # the old drop mark is cleared
    threshold = _resolved(merged, E.detector_entity("mm", "threshold"))
    assert len(threshold) == len(ticks) and {v for _, v in threshold} == {3.0}
    alarms = [(t, v) for t, v in _resolved(merged, E.detector_entity("mm", "alarm")) if v == v]  # NaN = no alarm
    assert [t for t, _ in alarms] == ticks[nap > 3.0].tolist()  # the 2.0 false alarm is gone at 3.0
    events = [v for _, _, v in _rows(merged, E.EVENTS)]
    assert any("label by tester: drop at" in str(e) for e in events) and any("threshold now 3" in str(e) for e in events)
    assert result.lanes[E.LABEL_STATE] == 5 and result.thresholds["mm"] == (3.0, int((nap > 3.0).sum()))

    # drop_time stays relative to the saved file's reference, so the lanes line up with the rest
    saved_trial = read_saved(merged)
    assert saved_trial.reference_ns == meta.drop_ns - E.DROP_TIME_OFFSET_NS  # drop_time 0, 1000 s before the drop


def test_sidecar_cli_from_the_label_store(saved, tmp_path, capsys):
    bag, big, meta, _, _ = saved
    store = tmp_path / "labels.toml"
    LabelStore(store).exclude(meta.trial_id, "object caught in the gripper")
    side = tmp_path / "side.rrd"
    assert run(["label", "sidecar", str(bag), "--rrd", str(big), "--out", str(side), "--store", str(store)]) == 0
    assert "sidecar of recording side-1" in capsys.readouterr().out
    state = _resolved(_merge(big, side, tmp_path / "m.rrd"), E.LABEL_STATE)
    assert {s for _, s in state} == {"excluded"}
    # by trial id alone, the same
    assert run(["label", "sidecar", meta.trial_id, "--rrd", str(big), "--out", str(tmp_path / "s2.rrd"), "--store", str(store)]) == 0


def test_sidecar_bad_input_is_one_line(saved, tmp_path, capsys):
    bag, big, meta, _, _ = saved
    store = tmp_path / "labels.toml"
    LabelStore(store).set_drop(meta.trial_id, drop_s=1.0, meta=meta)
    other = tmp_path / "other.toml"  # a store that labels another trial only
    LabelStore(other).set_drop("another-trial", drop_s=1.0)
    cases = [
        (["label", "sidecar", "other-trial", "--rrd", str(big), "--out", str(tmp_path / "s.rrd"), "--store", str(store)], "not trial"),
        (["label", "sidecar", meta.trial_id, "--rrd", str(tmp_path / "nope.rrd"), "--out", str(tmp_path / "s.rrd"), "--store", str(store)], "no such .rrd"),
        (["label", "sidecar", meta.trial_id, "--rrd", str(big), "--out", str(big), "--store", str(store)], "saved recording itself"),
        # a store that is not there is said as such (it read "nothing to write"), one without the trial's label names
        # the trial, and a folder for the output is said before anything is written
        (["label", "sidecar", meta.trial_id, "--rrd", str(big), "--out", str(tmp_path / "s.rrd"), "--store", str(tmp_path / "empty.toml")], "no label store there"),
        (["label", "sidecar", meta.trial_id, "--rrd", str(big), "--out", str(tmp_path / "s.rrd"), "--store", str(other)], "has no drop time or exclusion"),
        (["label", "sidecar", meta.trial_id, "--rrd", str(big), "--out", str(tmp_path), "--store", str(store)], "is a directory"),
    ]
    for argv, needle in cases:
        code = run(argv)
        errors = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(errors) == 1 and errors[0].startswith("error:") and needle in errors[0], (argv, errors)
    with pytest.raises(SidecarError, match="no NAP lane of model 'other'"):
        write_sidecar(big, tmp_path / "s.rrd", thresholds={"other": 1.0})
    with pytest.raises(SidecarError, match="has no drop time"):
        trial_sidecar(meta.trial_id, big, tmp_path / "s.rrd", store=tmp_path / "none.toml")
