"""Ctrl-C (SIGINT) always works: a clean exit 130 with one line, no traceback, nothing half-written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import write_bags


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from slipviz.features.dataset import assemble, load_trials
    from slipviz.model import SlipDetector

    folder = tmp_path_factory.mktemp("interrupt")
    bags = write_bags(folder, 2, ["book"], seed=4)
    table = assemble(load_trials(bags))
    model = folder / "model.slipviz"
    SlipDetector(bottleneck=8, max_epochs=1, patience=1).fit(table.features, table.features).save(model)
    return folder, bags, model


def _interrupt(args: list[str], wait_for: str, cwd: Path, timeout_s: float = 60.0, after_s: float = 0.5,
               **popen) -> tuple[int, str]:
    """Start `slipviz ARGS`, send SIGINT `after_s` after `wait_for` is on stderr (the work has begun); (code, stderr)."""
    env = {**os.environ, "COLUMNS": "200"}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", *args], cwd=cwd, env=env, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, **popen)
    chunks: list[str] = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: proc.stderr.read(1), "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + timeout_s
    while wait_for not in "".join(chunks) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, f"finished before it could be interrupted: {''.join(chunks)}"
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"ignored Ctrl-C: {''.join(chunks)}")
    reader.join(timeout=5)
    return proc.returncode, "".join(chunks)


def _assert_clean(code: int, err: str) -> None:
    assert code == 130, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if "interrupted (Ctrl-C)" in line]  # after a "> " prompt too
    assert len(lines) == 1 and "nothing half-written" in lines[0], err


@pytest.mark.timeout(120)
def test_replay_at_real_time_stops_on_ctrl_c_and_writes_nothing(setup):
    folder, bags, model = setup
    out = folder / "replay.rrd"
    # 2.5 s of recording at a tenth of real time: 25 s of replay, interrupted 6 s in (imports take ~3 s)
    code, err = _interrupt(["replay", str(bags[0]), "--model", str(model), "--speed", "0.1", "--save", str(out)],
                           "", folder, after_s=6.0)
    _assert_clean(code, err)
    assert not out.exists() and not list(folder.glob("replay.rrd*")), list(folder.iterdir())


@pytest.mark.timeout(120)
def test_label_review_waiting_for_a_key_stops_on_ctrl_c_and_keeps_the_store(setup):
    folder, bags, _ = setup
    store = folder / "labels.toml"
    code, err = _interrupt(["label", "review", str(bags[0]), "--store", str(store)], "trial 1/1", folder,
                           stdin=subprocess.PIPE)
    _assert_clean(code, err)
    assert not list(folder.glob("labels.toml.*tmp*"))
