"""The local engine: results in input order, warnings and errors as a serial run gives them, every command
with --workers 2 equal to --workers 1, Ctrl-C that stops cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from slipviz.cli import run
from slipviz.engine import Engine, EngineError, TaskError, run_tasks, shared
from slipviz.errors import RecordingWarning, SlipvizError


def _square_slowly(x: int) -> int:
    time.sleep(0.02 * (5 - x % 5))  # later items finish first
    if x % 5 == 3:
        warnings.warn("a one-line warning", RecordingWarning)
    return x * x


def _fail_on(x: int) -> int:
    if x == 2:
        raise SlipvizError(f"item {x}: bad; fix it")
    return x


class _Unpicklable(Exception):
    def __init__(self, a, b):  # pickling re-calls __init__ with args=(message,): fails
        super().__init__(f"{a}/{b}")


def _fail_unpicklable(x: int) -> int:
    raise _Unpicklable(x, "b")


def _with_state(state: dict, x: int) -> tuple[int, int]:
    return state["offset"] + x, os.getpid()


def test_results_in_input_order_with_warnings_forwarded():
    arrived = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = run_tasks(_square_slowly, range(10), Engine(workers=2), on_result=lambda i, r: arrived.append(i))
    assert out == [x * x for x in range(10)]
    assert sorted(arrived) == list(range(10))
    assert [str(w.message) for w in caught if w.category is RecordingWarning] == ["a one-line warning"] * 2


def test_errors_reach_the_caller_as_they_were_raised():
    with pytest.raises(SlipvizError, match="item 2: bad; fix it"):
        run_tasks(_fail_on, range(6), Engine(workers=2))
    with pytest.raises(TaskError, match="_Unpicklable: 1/b"):
        run_tasks(_fail_unpicklable, [1, 1], Engine(workers=2))


def test_setup_runs_once_per_worker():
    out = run_tasks(_with_state, range(8), Engine(workers=2), setup=shared({"offset": 100}))
    assert [v for v, _ in out] == [100 + x for x in range(8)]
    assert len({pid for _, pid in out}) <= 2 and os.getpid() not in {pid for _, pid in out}
    serial = run_tasks(_with_state, range(3), Engine(workers=1), setup=shared({"offset": 1}))
    assert serial == [(1 + x, os.getpid()) for x in range(3)]


def test_bad_engine_requests_are_one_line():
    with pytest.raises(EngineError, match="unknown engine 'spark'"):
        Engine("spark")
    with pytest.raises(EngineError, match="needs --engine ray"):
        Engine(address="auto")
    assert run(["dataset", "build", "x", "--engine", "spark"]) == 2


def test_engine_ray_without_ray_installed_says_what_to_install(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"  # as if Ray were not installed
            "from slipviz.cli import run\n"
            f"sys.exit(run(['dataset', 'build', {str(tmp_path)!r}, '--engine', 'ray']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'slipviz[ray]'" in lines[0] and "Traceback" not in proc.stderr


# ---------------------------------------------------------------- every command: --workers 2 == --workers 1


@pytest.fixture(scope="module")
def work(tiny_bags, tmp_path_factory):
    work = tmp_path_factory.mktemp("engine")
    bags = work / "bags"
    bags.mkdir()
    for bag in tiny_bags[:6]:
        (bags / bag.name).symlink_to(bag)
    assert run(["dataset", "build", str(bags), "-o", str(work / "ds.npz"), "--cache", str(work / "cache"), "-j", "1"]) == 0
    assert run(["train", str(work / "ds.npz"), "-o", str(work / "m.slipviz"), "--epochs", "2", "--modalities", "ft,mic"]) == 0
    return work


def test_score_on_two_workers_equals_one(work):
    for w in ("1", "2"):
        assert run(["score", str(work / "m.slipviz"), str(work / "ds.npz"), "-o", str(work / f"s{w}.csv"), "-j", w]) == 0
    assert (work / "s1.csv").read_bytes() == (work / "s2.csv").read_bytes()
    # a folder: Parquet partitions that read back as the one-file table
    import pyarrow.parquet as pq

    assert run(["score", str(work / "m.slipviz"), str(work / "ds.npz"), "-o", f"{work / 'parts'}/", "-j", "2"]) == 0
    assert run(["score", str(work / "m.slipviz"), str(work / "ds.npz"), "-o", str(work / "s.parquet"), "-j", "1"]) == 0
    assert sorted(p.name for p in (work / "parts").iterdir()) == ["part-00000.parquet"]
    assert pq.read_table(work / "parts").equals(pq.read_table(work / "s.parquet"))


def _result_content(path: Path) -> dict:
    import json

    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "__header__"}
        header = json.loads(data["__header__"].tobytes())
    header["extra"]["training"].pop("seconds")  # wall time, the one thing that differs
    return {"arrays": arrays, "header": json.dumps(header, sort_keys=True)}


def test_ablate_on_two_workers_equals_one(work):
    for w in ("1", "2"):
        assert run(["ablate", str(work / "ds.npz"), "-o", str(work / f"ab{w}"), "--protocols", "trial", "--conditions",
                    "all", "--epochs", "1", "-j", w]) == 0
    names = sorted(p.name for p in (work / "ab1").iterdir())
    assert names == sorted(p.name for p in (work / "ab2").iterdir()) and len(names) >= 2
    for name in names:
        one, two = _result_content(work / "ab1" / name), _result_content(work / "ab2" / name)
        assert one["header"] == two["header"], name
        assert one["arrays"].keys() == two["arrays"].keys()
        for key, value in one["arrays"].items():
            assert np.array_equal(value, two["arrays"][key], equal_nan=value.dtype.kind == "f"), (name, key)


def rrd_content(path: Path) -> list[str]:
    """Every logged row of an .rrd but its row ids and log times, in a stable order."""
    from rerun.chunk import RrdReader

    import pyarrow as pa

    def exact(column):  # nanosecond times as int64: pyarrow turns them into Python objects only through pandas
        return column.cast(pa.int64()) if pa.types.is_duration(column.type) or pa.types.is_timestamp(column.type) else column

    rows = []
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        keep = [n for n in batch.schema.names if "RowId" not in n and n not in ("log_time", "log_tick") and "start_time" not in n]
        if keep:
            exact_batch = pa.record_batch([exact(batch.column(n)) for n in keep], names=keep)
            rows += [repr((str(chunk.entity_path), chunk.is_static, sorted(row.items()))) for row in exact_batch.to_pylist()]
    return sorted(rows)


def test_view_save_folder_on_two_workers_equals_one(work):
    bags = sorted((work / "bags").iterdir())[:3]
    for w in ("1", "2"):
        assert run(["view", *map(str, bags), "-m", str(work / "m.slipviz"), "--save", str(work / f"v{w}"), "-j", w]) == 0
    names = sorted(p.name for p in (work / "v1").iterdir())
    assert names == sorted(p.name for p in (work / "v2").iterdir()) and len(names) == 4  # 3 trials + slipviz.rbl
    for name in names:
        if name.endswith(".rrd"):
            assert rrd_content(work / "v1" / name) == rrd_content(work / "v2" / name), name
    assert not list((work / "v2").glob(".*"))  # no provisional file left


def test_label_auto_on_two_workers_equals_one(work, capsys):
    outputs = []
    for w in ("1", "2"):
        capsys.readouterr()
        assert run(["label", "auto", str(work / "bags"), "--json", "--store", str(work / f"l{w}.toml"), "-j", w]) == 0
        outputs.append(capsys.readouterr().out)
    assert outputs[0] == outputs[1] and outputs[0].count('"trial"') == 6


def test_ctrl_c_stops_a_parallel_build_cleanly(tiny_bags, tmp_path):
    """SIGINT to the process group (what a terminal's Ctrl-C does) during a 2-worker build: exit 130, one
    line, no traceback, no dataset and no half-written cache entry."""
    for k in range(4):  # 48 recordings (copies under 4 names): a build that takes a few seconds
        folder = tmp_path / "bags" / f"copy{k}"
        folder.mkdir(parents=True)
        for bag in tiny_bags:
            (folder / bag.name).symlink_to(bag)
    cache = tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", "dataset", "build", str(tmp_path / "bags"), "-o",
                             str(tmp_path / "ds.npz"), "--cache", str(cache), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (cache.exists() and list(cache.glob("*.npz"))):
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted")
    assert not (tmp_path / "ds.npz").exists()
    entries = list(cache.iterdir())
    assert entries and all(not p.name.startswith(".") for p in entries), entries  # no temp file left
    from slipviz.features.dataset import FeatureCache

    assert all(FeatureCache(cache).get(p.stem) is not None for p in entries)  # every entry whole


def test_a_ray_address_nothing_listens_at_is_one_line_at_once(tmp_path, capsys):
    pytest.importorskip("ray")
    start = time.monotonic()
    assert run(["dataset", "build", str(tmp_path), "--engine", "ray", "--address", "127.0.0.1:1"]) == 2
    assert time.monotonic() - start < 30  # Ray itself would wait minutes
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in capsys.readouterr().err
    assert run(["dataset", "build", str(tmp_path), "--engine", "ray", "--address", "nonsense"]) == 2
    assert "is not HOST:PORT" in capsys.readouterr().err
