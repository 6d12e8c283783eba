"""Issue 26 item 5: `slipviz triage` ranks the trials worth a look, and `label review --queue` walks them."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import build_dataset, write_bags
from slipviz.evaluation.triage import LABEL_FAR_S, WEIGHTS, read_queue, triage, TriageError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    return write_bags(tmp_path_factory.mktemp("triage_bags"), 6, ["book", "eraser"], seed=11)


@pytest.fixture(scope="module")
def table(bags):
    from slipviz.features.dataset import assemble, load_trials

    return assemble(load_trials(bags))


def _forged_scores(table, alarms: dict[str, list[float]], surprises: dict[str, dict[str, float]]) -> dict:
    """score_table's columns with policy alarm onsets at the given seconds from the drop (or from the start)."""
    n = len(table)
    policy_alarm = np.zeros(n, np.int8)
    columns = {"a": np.zeros(n), "b": np.zeros(n)}
    for tid in table.trials():
        rows = np.flatnonzero(table.trial_id == tid)
        t = table.t_drop_s[rows] if np.isfinite(table.t_drop_s[rows]).any() else table.t_s[rows]
        for at in alarms.get(tid, []):
            policy_alarm[rows[np.argmin(np.abs(t - at))]] = 1
        for member, value in surprises.get(tid, {}).items():
            columns[member][rows] = value
    return {"trial_id": table.trial_id, "split": np.full(n, "test"), "policy_alarm": policy_alarm,
            **{f"surprise_{m}": v for m, v in columns.items()}}


def test_each_finding_ranks_its_trial_and_a_clean_trial_comes_last(table):
    ids = [t for t in table.trials() if np.isfinite(table.t_drop_s[table.trial_id == t]).any()]
    assert len(ids) >= 5, ids
    missed, false_alarm, far, stale, disagree, *clean = ids
    fresh = table.stale.copy()
    fresh[:] = False  # the tiny cameras' own gaps out of the way: only the staleness set below counts
    rows = np.flatnonzero(table.trial_id == stale)
    fresh[rows, table.modalities.index("ft")] = True  # F/T never fresh in that trial: missing
    forged = dataclasses.replace(table, stale=fresh)
    detected_alarm = [0.1]  # an alarm 0.1 s after the drop: detected
    alarms = {t: detected_alarm for t in ids}
    alarms[missed] = []
    alarms[false_alarm] = [-1.5, -0.8, 0.1]
    scores = _forged_scores(forged, alarms, {disagree: {"a": 9.0, "b": 0.1}})
    drops = {}
    for tid in forged.trials():
        r = forged.trial_id == tid
        i = np.flatnonzero(np.isfinite(forged.t_drop_s[r]))[0]
        drops[tid] = (int(forged.stamp_ns[r][i] - forged.t_drop_s[r][i] * 1e9), "gripper_command")
    drops[far] = (drops[far][0] - int((LABEL_FAR_S + 0.5) * 1e9), "gripper_command")  # detected 0.8 s earlier

    ranked = triage(forged, scores, tick_s=0.1, detected_drops=drops, paths={t: f"/bags/{t}" for t in ids})
    by_id = {t.trial_id: t for t in ranked}
    assert [f.kind for f in by_id[missed].findings] == ["missed"]
    assert by_id[false_alarm].false_alarms == 2 and [f.kind for f in by_id[false_alarm].findings] == ["false_alarm"]
    assert "2 false alarms before the drop" in by_id[false_alarm].why
    assert [f.kind for f in by_id[far].findings] == ["label_far"] and by_id[far].label_offset_s == pytest.approx(0.8, abs=0.01)
    assert "+0.80 s from the drop detected by gripper_command" in by_id[far].why
    assert [f.kind for f in by_id[stale].findings] == ["missing"] and by_id[stale].stale["ft"] == 1.0
    assert [f.kind for f in by_id[disagree].findings] == ["disagree"] and "a surprise 9.0, b 0.1" in by_id[disagree].why
    for tid in clean:
        assert by_id[tid].findings == [] and by_id[tid].detected
    order = [t.trial_id for t in ranked]
    # by weight: missed 100, a missing sensor 60, a label 0.8 s off 30 x 1.8 = 54, two false alarms 40 + 10,
    # disagreeing members 20; then the clean trials by id
    assert order[:5] == [missed, stale, far, false_alarm, disagree], [(t.trial_id, t.score) for t in ranked]
    assert by_id[missed].score == WEIGHTS["missed"] and ranked[0].path == f"/bags/{missed}"
    assert order[5:] == sorted(clean)


def test_scores_of_another_dataset_are_refused(table):
    scores = _forged_scores(table.select(table.trial_id != table.trials()[0]), {}, {})
    with pytest.raises(TriageError, match="not the dataset's rows"):
        triage(table, scores, tick_s=0.1)


def test_a_bad_queue_file_is_one_line(tmp_path):
    with pytest.raises(TriageError, match="queue not found"):
        read_queue(tmp_path / "none.json")
    (tmp_path / "q.json").write_text('{"trials": []}')
    with pytest.raises(TriageError, match="not a triage queue"):
        read_queue(tmp_path / "q.json")
    (tmp_path / "q.json").write_text("not json")
    with pytest.raises(TriageError, match="not a triage queue"):
        read_queue(tmp_path / "q.json")


@pytest.fixture(scope="module")
def work(bags, tmp_path_factory):
    """The bags' dataset and a late-fusion model (members: per-sensor surprises) trained for one epoch."""
    from slipviz.cli import run

    folder = build_dataset(bags, tmp_path_factory.mktemp("triage_work"))
    model = folder / "late.slipviz"
    assert run(["train", str(folder / "ds.npz"), "-o", str(model), "--fusion", "late", "--epochs", "1",
                "--bottleneck", "8"]) == 0
    return folder, model


@pytest.mark.timeout(240)
def test_cli_json_save_and_review_walk_one_queue(work, capsys, monkeypatch):
    from slipviz.cli import run
    from slipviz.viz.viewer import queue_order, trial_ids

    folder, model = work
    ds, bags = folder / "ds.npz", folder / "bags"
    capsys.readouterr()
    assert run(["triage", str(ds), "-m", str(model), "-r", str(bags), "--json", "--top", "0"]) == 0
    printed = json.loads(capsys.readouterr().out)
    trials = printed["trials"]
    assert printed["kind"] == "slipviz-triage-queue" and printed["policy"].startswith(("1 of", "2 of", "3 of"))
    assert trials and all(t["findings"] for t in trials)  # only trials with something to look at
    assert [t["score"] for t in trials] == sorted((t["score"] for t in trials), reverse=True)
    assert all(Path(t["path"]).parent == bags for t in trials)
    assert all(t["label_offset_s"] == 0.0 for t in trials if t["has_drop"])  # labels are the detected drops here

    queue_rrd = folder / "out" / "queue.rrd"
    monkeypatch.chdir(folder)  # the recordings given relative to here, the review run from elsewhere (below)
    assert run(["triage", str(ds), "-m", str(model), "-r", "bags", "--top", "3", "--save", str(queue_rrd)]) == 0
    shown = capsys.readouterr().out
    top = [t["trial_id"] for t in trials[:3]]
    assert "worst first" in shown and top[0] in shown
    assert sorted(trial_ids([queue_rrd])) == sorted(top)  # the file holds the queued trials ...
    assert queue_order([queue_rrd]) == top  # ... and their ranks: `slipviz open` starts at the worst
    queue_json = queue_rrd.with_suffix(".json")
    assert [t["trial_id"] for t in read_queue(queue_json)] == top
    assert all(Path(t["path"]).is_absolute() for t in read_queue(queue_json))  # they held only where triage ran
    monkeypatch.chdir(folder / "out")

    # the review walks the queue in its order, saying why each trial is there
    import io
    import sys

    store = folder / "labels.toml"
    stdin = sys.stdin
    sys.stdin = io.StringIO("n\nn\nq\n")
    try:
        assert run(["label", "review", "--queue", str(queue_json), "--no-viewer", "--store", str(store)]) == 0
    finally:
        sys.stdin = stdin
    said = [line for line in capsys.readouterr().err.splitlines() if line.lstrip("> ").startswith("trial ")]
    assert [line.lstrip("> ").split()[2].rstrip(":") for line in said] == top, said
    assert all("(triage: " in line for line in said)


def test_cli_bad_input_is_one_line_before_any_work(work, tmp_path, capsys):
    from slipviz.cli import run

    folder, model = work
    ds = folder / "ds.npz"
    cases = [
        (["triage", str(ds), "-m", str(model), "--save", str(tmp_path / "q.rrd")], "add --recordings"),
        (["triage", str(ds), "-m", str(model), "-r", str(folder / "bags"), "--save", str(tmp_path / "q.txt")],
         "ending in .rrd"),
        (["triage", str(tmp_path / "none.npz"), "-m", str(model)], "none.npz"),
        (["triage", str(ds), "-m", str(model), "-r", str(tmp_path)], "no recordings found under"),  # an empty folder
        (["triage", str(ds), "-m", str(model), "-r", str(tmp_path / "bgas")], "opened (" + str(tmp_path / "bgas") +
         ": path does not exist"),  # a typo: why none opened
        (["label", "review", "--queue", str(tmp_path / "none.json"), "--no-viewer"], "queue not found"),
        (["label", "review", "--no-viewer"], "--queue"),
    ]
    for argv, words in cases:
        capsys.readouterr()
        code = run(argv)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1 and words in lines[0] and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "q.rrd").exists() and not (tmp_path / "q.json").exists()
