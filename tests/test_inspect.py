"""inspect_recording and `slipviz inspect` on generated bags, bad paths and profiles."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from slipviz.cli import run
from slipviz.recordings.inspect import inspect_recording, render_inspection
from test_bag_reader import INFO, T0, WRENCH, trial_messages, write_bag


@pytest.fixture
def trial(tmp_path) -> Path:
    return write_bag(tmp_path / "trial.bag", trial_messages(info=INFO))


def test_summary_of_a_trial(trial):
    s = inspect_recording(trial)
    json.dumps(s)  # JSON-able as it is
    assert (s["format"], s["trial_id"], s["object"], s["pattern"], s["condition"]) == ("ros1", "book-forward-007", "book", "forward", "moving")
    assert s["drop_s"] == pytest.approx(1.2) and s["drop_source"] == "gripper_command" and s["gripper_open_s"] == pytest.approx(1.2)
    assert s["start_s"] == pytest.approx(T0 / 1e9) and s["duration_s"] == pytest.approx(1.99, abs=0.01)
    rows = {r["topic"]: r for r in s["topics"]}
    assert rows[WRENCH]["role"] == "wrench" and rows[WRENCH]["count"] == 200
    assert rows[WRENCH]["rate_hz"] == pytest.approx(100.0) and rows[WRENCH]["max_gap_s"] == pytest.approx(0.01)
    assert rows["/slipviz/trial_info"]["role"] == "-"  # topics outside the profile are listed too
    assert s["warnings"] == []


def test_render(trial):
    from rich.console import Console

    console = Console(record=True, width=200)
    render_inspection(inspect_recording(trial), console)
    text = console.export_text()
    assert "book-forward-007" in text and "/hsrb/wrist_wrench/raw" in text and "gripper_command" in text


def test_cli_table_and_json(trial, capsys):
    assert run(["inspect", str(trial)]) == 0
    assert "book-forward-007" in capsys.readouterr().out
    assert run(["inspect", str(trial), "--json"]) == 0
    (summary,) = json.loads(capsys.readouterr().out)
    assert summary["drop_source"] == "gripper_command"


def test_cli_bad_paths_exit_2_but_report_the_rest(trial, tmp_path, capsys):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"\x00not a bag at all" * 50)
    code = run(["inspect", str(tmp_path / "missing.bag"), str(junk), str(trial), "--json"])
    captured = capsys.readouterr()
    assert code == 2
    summaries = json.loads(captured.out)
    assert [("error" in s) for s in summaries] == [True, True, False]
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert len(errors) == 2 and "Traceback" not in captured.err
    assert "does not exist" in errors[0] and "cannot open as a bag" in errors[1]


def test_cli_folder_expands(tmp_path, capsys):
    (tmp_path / "set").mkdir()
    write_bag(tmp_path / "set" / "a.bag", trial_messages(duration_s=1, drop_s=0.5, audio=False))
    write_bag(tmp_path / "set" / "b_mcap", trial_messages(duration_s=1, drop_s=0.5, audio=False), "mcap")
    assert run(["inspect", str(tmp_path / "set"), "--json"]) == 0
    assert [Path(s["path"]).name for s in json.loads(capsys.readouterr().out)] == ["a.bag", "b_mcap"]


def test_cli_profile_file(tmp_path, capsys):
    ms = [("/ft", *m[1:]) for m in trial_messages(audio=False) if m[0] == WRENCH]
    bag = write_bag(tmp_path / "ft.bag", ms)
    profile = tmp_path / "ft.toml"
    profile.write_text('name = "ft-only"\n[topics]\nwrench = "/ft"\n')
    assert run(["inspect", str(bag), "--json", "--profile", str(profile)]) == 0
    (s,) = json.loads(capsys.readouterr().out)
    assert s["topics"][0]["role"] == "wrench" and s["drop_source"] == "ft_weight"
    bad = tmp_path / "bad.toml"
    bad.write_text("[topics]\nnot_a_role = '/x'\n")
    assert run(["inspect", str(bag), "--profile", str(bad)]) == 2
    assert "unknown role 'not_a_role'" in capsys.readouterr().err


def test_cli_warnings_on_stderr_subprocess(tmp_path):
    ms = [m for m in trial_messages(audio=False)]
    ms.append(("/hsrb/hand_camera/image_raw", "sensor_msgs/msg/Image", T0 + 5, _broken_image))
    bag = write_bag(tmp_path / "w.bag", ms)
    proc = subprocess.run([sys.executable, "-m", "slipviz", "inspect", str(bag), "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "warning:" in proc.stderr and "carries 30 bytes" in proc.stderr and "Traceback" not in proc.stderr
    (s,) = json.loads(proc.stdout)
    assert any("carries 30 bytes" in w for w in s["warnings"])


def _broken_image(ts):
    import numpy as np

    from test_bag_reader import header

    return ts.types["sensor_msgs/msg/Image"](header=header(ts, T0 + 5), height=6, width=8, encoding="rgb8", is_bigendian=0, step=24, data=np.zeros(30, np.uint8))
