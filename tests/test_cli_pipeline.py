"""The detector commands end to end, on real generated bags: dataset build, train, score, ablate, evaluate, demo."""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import build_dataset
from slipviz.cli import run


@pytest.fixture(scope="module")
def built(tiny_bags, tmp_path_factory):
    return build_dataset(tiny_bags, tmp_path_factory.mktemp("pipeline"))


def test_train_score_and_errors(built, capsys):
    work = built
    model = work / "m.slipviz"
    code = run(["train", str(work / "ds.npz"), "-o", str(model), "--epochs", "2", "--modalities", "ft,mic",
                "--result", str(work / "r.npz")])
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "force-torque" not in text and "ft+mic" in text and "AUROC" in text
    assert run(["score", str(model), str(work / "ds.npz"), "-o", str(work / "s.csv")]) == 0
    rows = list(csv.DictReader(open(work / "s.csv")))
    assert {"trial_id", "split", "nap", "sap", "recon", "threshold", "alarm", "label"} <= set(rows[0])
    splits = {r["split"] for r in rows}
    assert {"train", "test"} <= splits <= {"train", "validation", "test"}  # split by trial: no row left "unused"
    part = {}
    for r in rows:  # each trial's rows, slip rows too, in one part (they were "unused" in training trials, a sweep saw)
        part.setdefault(r["trial_id"], set()).add(r["split"])
    assert all(len(parts) == 1 for parts in part.values()), part
    assert any(r["label"] == "1" and r["split"] == "train" for r in rows)
    assert run(["score", str(model), str(work / "ds.npz"), "-o", str(work / "s.parquet")]) == 0
    assert pq.read_table(work / "s.parquet").num_rows == len(rows)
    capsys.readouterr()
    # bad input: one line, exit 2, no traceback
    assert run(["train", str(work / "missing.npz")]) == 2
    err = capsys.readouterr().err
    assert "dataset not found" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert run(["train", str(work / "ds.npz"), "--modalities", "thermal"]) == 2
    assert "unknown modality" in capsys.readouterr().err
    assert run(["score", str(work / "s.csv"), str(work / "ds.npz")]) == 2
    capsys.readouterr()
    assert run(["score", str(work / "ds.npz"), str(model)]) == 2  # the two swapped: said so, not "SafetensorError"
    err = capsys.readouterr().err
    assert "ds.npz: is a .npz (a dataset or a result), not a model file" in err and "slipviz score MODEL DATASET" in err
    assert len(err.strip().splitlines()) == 1


def test_train_at_a_precision_saves_it_with_statistics_of_its_own(built, capsys):
    from slipviz.model import SlipDetector

    work = built
    path = work / "m8.slipviz"
    code = run(["train", str(work / "ds.npz"), "-o", str(path), "--epochs", "2", "--modalities", "ft,mic", "--precision", "int8"])
    assert code == 0, capsys.readouterr().err
    model = SlipDetector.load(path)
    assert model.detector_.inference_dtype == "int8" and model.nap_precision_ == "int8"
    assert "(int8)" in model.threshold_history_[0]["source"]


def test_ablate_then_evaluate(built, capsys):
    work = built
    out = work / "abl"
    code = run(["ablate", str(work / "ds.npz"), "-o", str(out), "--protocols", "trial,paper", "--conditions", "all",
                "--epochs", "1"])
    assert code == 0, capsys.readouterr().err
    assert len(list(out.glob("*.npz"))) == 10  # 5 sensor sets x 2 protocols
    capsys.readouterr()
    assert run(["evaluate", str(out), "-o", str(work / "rep")]) == 0
    md = capsys.readouterr().out
    for name in ("multimodal", "force-torque", "RGB", "depth", "microphone"):
        assert f"| {name} | slipviz, split by trial |" in md and f"| {name} | slipviz, paper protocol |" in md
    data = json.loads((work / "rep" / "report.json").read_text())
    assert len(data["results"]) == 10
    assert run(["evaluate", str(work / "nothing")]) == 2


def test_demo_trains_then_reuses_its_model(built, tmp_path, capsys):
    """The summary: what it trained on, one count per detector at its policy with the normal time, the verdict,
    and the command that opens the worst held-out trial, which is where `slipviz open out/demo.rrd` starts."""
    from rerun.chunk import RrdReader

    from slipviz.viz.viewer import queue_order

    work = built
    args = ["demo", "--recordings", str(work / "bags"), "--out", str(tmp_path / "out"), "--work-dir",
            str(tmp_path / "w"), "--epochs", "2", "--no-viewer"]
    assert run(args) == 0, capsys.readouterr().err
    first = capsys.readouterr().out
    assert "(trained)" in first and first.startswith("trained on: ") and "review:" in first  # progress: stderr
    assert "AUROC" not in first.replace("frame AUROC and the ceiling: `slipviz demo --details`", "")
    rrd = tmp_path / "out" / "demo.rrd"
    ids = {entry.recording_id for entry in RrdReader(rrd).recordings()}
    assert len(ids) == 12
    review = next(line for line in first.splitlines() if line.startswith("review:"))
    worst = queue_order([rrd])
    assert worst and f"worst held-out trial: {worst[0]} (" in review and f"`slipviz open {rrd}`" in review
    assert run(args + ["--details"]) == 0
    second = capsys.readouterr().out
    assert "(reused)" in second and "test frames: AUROC" in second
    # the same numbers from the reused model, one count per detector
    pick = lambda text: [line for line in text.splitlines() if "held-out trials at its alarm policy" in line]  # noqa: E731
    assert len(pick(first)) == 2 and pick(first) == pick(second)  # the hybrid first, then the paper detector
    assert "of normal carrying" in pick(first)[0]
    assert [line.split(" detector")[0] for line in first.splitlines() if " detector (" in line] == ["hybrid", "paper"]


def test_authors_synchronised_table_is_a_dataset_source(tmp_path, capsys):
    from test_authors import _table_arrays, _write

    from slipviz.features.dataset import FeatureTable
    from slipviz.recordings.authors_export import write_synced_table

    # with frames: the trial folder that exists gives images, the missing one's rows are left out
    _write(tmp_path / "book_forward_3")
    csv_path = write_synced_table(tmp_path / "t.csv", **_table_arrays())
    assert run(["dataset", "build", str(csv_path), "--frames", str(tmp_path), "-o", str(tmp_path / "a.npz")]) == 0
    table = FeatureTable.load(tmp_path / "a.npz")
    assert table.modalities == ("hand_rgb", "head_depth", "ft", "mic")
    # rows 0-1 kept; row 2 has an empty weight cell, row 3 a missing frame, rows 4-5 a missing trial folder
    assert len(table) == 2 and set(table.trial_id) == {"book_forward_3"} and set(table.object) == {"book"}
    assert "left out" in capsys.readouterr().err
    # without frames, a table large enough to train on: F/T + MFCC
    rng = np.random.default_rng(0)
    n_trials, per = 30, 12
    label = np.tile([0] * (per - 3) + [1, 1, 1], n_trials)
    big = write_synced_table(
        tmp_path / "big.csv",
        mfcc=rng.normal(size=(n_trials * per, 13)) + 3 * label[:, None],
        depth_id=np.tile(np.arange(per), n_trials),
        hand_id=np.tile(np.arange(per), n_trials),
        weight=np.where(label == 1, 5.0, 200.0) + rng.normal(size=n_trials * per),
        data_dir=np.repeat([f"book_forward_{i}" for i in range(n_trials)], per),
        t_s=np.tile(np.arange(per) * 0.1, n_trials),
        label=label,
    )
    assert run(["dataset", "build", str(big), "-o", str(tmp_path / "b.npz")]) == 0
    table = FeatureTable.load(tmp_path / "b.npz")
    assert table.modalities == ("ft", "mic") and int(table.label.sum()) == 3 * n_trials
    np.testing.assert_allclose(table.t_drop_s[table.label == 1][:3], [0.0, 0.1, 0.2])
    capsys.readouterr()
    assert run(["train", str(tmp_path / "b.npz"), "-o", str(tmp_path / "m.slipviz"), "--epochs", "2"]) == 0
    assert "AUROC" in capsys.readouterr().out
    # the ablation runs the sets F/T + MFCC allow, their fusion included, and the report shows each of them
    assert run(["ablate", str(tmp_path / "b.npz"), "-o", str(tmp_path / "abl"), "--epochs", "1", "--protocols", "trial"]) == 0
    assert run(["evaluate", str(tmp_path / "abl"), "-o", str(tmp_path / "report")]) == 0
    md, table_csv = (tmp_path / "report" / "report.md").read_text(), (tmp_path / "report" / "report.csv").read_text()
    for name in ("force-torque", "microphone", "ft+mic"):
        assert f"| {name} | slipviz, split by trial |" in md and f"trial,{name}," in table_csv, (name, md)
        assert re.search(rf"^\| {re.escape(name)} \| \w+ \| [.0-9]+ \| [.0-9]+ \| \d+ of \d+ over .* \| \d+/\d+ \(", md, re.M), md


def test_bad_requests_fail_before_any_training(built, capsys, tmp_path):
    from slipviz.evaluation.report import Result, save_result

    work = built
    ds = str(work / "ds.npz")
    # a result file of its own (the training test writes one too, but this test must not depend on running after it)
    one = np.zeros(2)
    result = tmp_path / "r.npz"
    save_result(Result(modalities=("ft",), condition="all", protocol="trial", threshold=0.0, score=one, label=one,
                       trial_id=np.array(["a", "b"]), object=np.array(["a", "b"]), pattern=np.array(["a", "b"]),
                       row_condition=np.array(["standing"] * 2), t_drop_s=one), result)
    for args, expected in (
        (["train", ds, "--protocol", "bogus"], "unknown split protocol 'bogus'"),
        (["ablate", ds, "-o", str(work / "x"), "--protocols", "trial,bogus"], "unknown split protocol 'bogus'"),
        (["ablate", ds, "-o", str(work / "x"), "--conditions", "standnig"], "no rows of condition 'standnig'"),
        (["evaluate", ds], "is a dataset, not a result file"),  # an .npz, but a dataset: --model forgotten
        (["train", str(result)], "not a slipviz dataset file"),  # an .npz, but a result
        (["train", ds, "--precision", "int4"], "--precision 'int4' is not one of float32, bfloat16, float16, int8"),
        (["train", ds, "--fusion", "lat"], "--fusion 'lat': use one of early, late"),
        (["ablate", ds, "-o", str(work / "x"), "--fusion", "lat"], "--fusion 'lat': use one of early, late, both"),
    ):
        assert run(args) == 2, args
        err = capsys.readouterr().err
        assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (work / "x").exists() or not list((work / "x").glob("*.npz"))


def test_several_author_tables_with_labels_and_a_condition(tmp_path, capsys):
    """Several table CSVs make one dataset; --labels excludes and relabels their trials; --condition fills the column."""
    from slipviz.features.dataset import FeatureTable
    from slipviz.labels.store import LabelStore
    from slipviz.recordings.authors_export import write_synced_table

    rng = np.random.default_rng(1)
    per = 12
    label = np.array([0] * (per - 3) + [1, 1, 1])

    def table(path, ids):
        n = len(ids) * per
        return write_synced_table(
            path, mfcc=rng.normal(size=(n, 13)), depth_id=np.tile(np.arange(per), len(ids)),
            hand_id=np.tile(np.arange(per), len(ids)), weight=rng.normal(size=n) + 200,
            data_dir=np.repeat(ids, per), t_s=np.tile(np.arange(per) * 0.1, len(ids)), label=np.tile(label, len(ids)))

    a = table(tmp_path / "a.csv", ["05_21_01", "05_21_02"])
    b = table(tmp_path / "b.csv", ["05_22_01", "05_22_02"])
    store = LabelStore(tmp_path / "labels.toml")
    store.exclude("05_21_02", reason="object caught")
    store.set_drop("05_22_01", drop_s=0.3)
    assert run(["dataset", "build", str(a), str(b), "--labels", str(tmp_path / "labels.toml"), "--condition", "moving",
                "-o", str(tmp_path / "ab.npz")]) == 0
    ds = FeatureTable.load(tmp_path / "ab.npz")
    assert ds.trials() == ["05_21_01", "05_22_01", "05_22_02"] and set(ds.condition) == {"moving"}
    assert ds.excluded == {"05_21_02": "object caught"}
    relabelled = ds.trial_id == "05_22_01"
    # 1 in [0.3 s, 0.8 s]; the rows after the slip window are not used
    np.testing.assert_array_equal(ds.label[relabelled], [0, 0, 0, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(ds.label[ds.trial_id == "05_22_02"], label)
    # one episode in two files, a typo in the condition, --condition on recordings: one line each, nothing written
    for args, expected in [([str(a), str(a)], "is also in"), ([str(a), "--condition", "movng"], "not one of"),
                           ([str(tmp_path), "--condition", "moving"], "recordings carry their own condition")]:
        capsys.readouterr()
        assert run(["dataset", "build", *args, "-o", str(tmp_path / "bad.npz")]) == 2
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad.npz").exists()
