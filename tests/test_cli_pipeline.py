"""The detector commands end to end, on real generated bags: dataset build, train, score, ablate, evaluate, demo."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from slipviz.cli import run


@pytest.fixture(scope="module")
def built(tiny_bags, tmp_path_factory):
    work = tmp_path_factory.mktemp("pipeline")
    bags = work / "bags"
    bags.mkdir()
    for bag in tiny_bags:
        shutil.copytree(bag, bags / bag.name)
    assert run(["dataset", "build", str(bags), "-o", str(work / "ds.npz"), "--cache", str(work / "cache")]) == 0
    return work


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
    assert {"trial_id", "nap", "sap", "recon", "threshold", "alarm", "label"} <= set(rows[0])
    assert run(["score", str(model), str(work / "ds.npz"), "-o", str(work / "s.parquet")]) == 0
    assert pq.read_table(work / "s.parquet").num_rows == len(rows)
    capsys.readouterr()
    # bad input: one line, exit 2, no traceback
    assert run(["train", str(work / "missing.npz")]) == 2
    err = capsys.readouterr().err
    assert "dataset not found" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert run(["train", str(work / "ds.npz"), "--modalities", "thermal"]) == 2
    assert "unknown modalities" in capsys.readouterr().err
    assert run(["score", str(work / "s.csv"), str(work / "ds.npz")]) == 2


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
    from rerun.chunk import RrdReader

    work = built
    args = ["demo", "--recordings", str(work / "bags"), "--out", str(tmp_path / "out"), "--work-dir",
            str(tmp_path / "w"), "--epochs", "2", "--no-viewer"]
    assert run(args) == 0, capsys.readouterr().err
    first = capsys.readouterr().out
    assert "(trained)" in first and "AUROC" in first and "review:" in first
    rrd = tmp_path / "out" / "demo.rrd"
    ids = {entry.recording_id for entry in RrdReader(rrd).recordings()}
    assert len(ids) == 12
    assert run(args) == 0
    second = capsys.readouterr().out
    assert "(reused)" in second
    # the same numbers from the reused model
    pick = lambda text: [line for line in text.splitlines() if line.startswith("test frames")]  # noqa: E731
    assert pick(first) == pick(second)
