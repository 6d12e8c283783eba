"""--engine ray on a real two-node Ray cluster on this machine (no mocks): equal to serial, a killed worker
retried, a corrupt bag skipped with the serial run's warning. Skipped without the extra (pip install 'slipviz[ray]')."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from slipviz.cli import run  # noqa: E402
from slipviz.engine import Engine, run_tasks  # noqa: E402
from slipviz.errors import RecordingWarning  # noqa: E402
from slipviz.features import dataset as ds  # noqa: E402

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def cluster():
    """Head plus one more node, one CPU and a small object store each; this process is the driver."""
    from ray.cluster_utils import Cluster

    before = os.environ.get("PYTHONPATH")
    # the nodes' workers import slipviz and this test module (its kill-once tasks) from the same places
    os.environ["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), *sys.path])
    node = dict(num_cpus=1, object_store_memory=100 * 2**20)
    cluster = Cluster(initialize_head=True, head_node_args={**node, "include_dashboard": False})
    cluster.add_node(**node)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, log_to_driver=False, logging_level="error")
    try:
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()
        if before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = before


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}


@pytest.fixture(scope="module")
def engine(cluster) -> Engine:
    return Engine("ray", address=cluster.address)


def _recorded(call):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = call()
    return value, [str(w.message) for w in caught if issubclass(w.category, RecordingWarning)]


def test_both_nodes_work(engine):
    nodes = run_tasks(_node_of, range(8), engine)
    assert len(ray.nodes()) == 2 and len(set(nodes)) == 2  # tasks ran on both nodes


def _node_of(_):
    import time

    time.sleep(0.2)
    return ray.get_runtime_context().get_node_id()


def test_dataset_build_and_score_equal_serial(engine, cluster, tiny_bags, tmp_path):
    bags = tmp_path / "bags"
    bags.mkdir()
    for bag in tiny_bags:
        (bags / bag.name).symlink_to(bag)
    assert run(["dataset", "build", str(bags), "-o", str(tmp_path / "serial.npz"), "--cache", str(tmp_path / "c1"), "-j", "1"]) == 0
    assert run(["dataset", "build", str(bags), "-o", str(tmp_path / "ray.npz"), "--cache", str(tmp_path / "shared"),
                "--engine", "ray", "--address", cluster.address]) == 0
    assert (tmp_path / "serial.npz").read_bytes() == (tmp_path / "ray.npz").read_bytes()
    assert sorted(p.name for p in (tmp_path / "c1").iterdir()) == sorted(p.name for p in (tmp_path / "shared").iterdir())

    model = tmp_path / "m.slipviz"
    assert run(["train", str(tmp_path / "serial.npz"), "-o", str(model), "--epochs", "1", "--modalities", "ft,mic"]) == 0
    # the serial reference in a fresh process: in the whole suite, earlier tests leave this process's torch
    # rounding its last bits otherwise (Ray's workers, like any fresh process, do not inherit that)
    subprocess.run([sys.executable, "-m", "slipviz", "score", str(model), str(tmp_path / "serial.npz"), "-o",
                    str(tmp_path / "s1.csv"), "-j", "1"], check=True, capture_output=True, env=_env())
    assert run(["score", str(model), str(tmp_path / "serial.npz"), "-o", str(tmp_path / "sr.csv"), "--engine", "ray",
                "--address", cluster.address]) == 0
    assert (tmp_path / "s1.csv").read_bytes() == (tmp_path / "sr.csv").read_bytes()
    assert run(["score", str(model), str(tmp_path / "serial.npz"), "-o", f"{tmp_path / 'parts'}/", "--engine", "ray",
                "--address", cluster.address]) == 0
    import pyarrow.csv
    import pyarrow.parquet as pq

    parts = pq.read_table(tmp_path / "parts")
    assert parts.num_rows == pyarrow.csv.read_csv(tmp_path / "s1.csv").num_rows
    assert parts.column("nap").to_pylist() == pyarrow.csv.read_csv(tmp_path / "s1.csv").column("nap").to_pylist()


def _kill_once(marker: Path, fn, job):
    """The first call of the run kills its own worker process (as the OOM killer or a lost node would)."""
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return fn(job)
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


def _killing_extract(job):
    return _kill_once(Path(job[2]) / "killed.marker", ds._extract_one, job)


def test_a_worker_killed_mid_task_is_retried_and_the_result_is_complete(engine, tiny_bags, tmp_path):
    jobs = [(path, None, str(tmp_path), ds.recording_fingerprint(path)) for path in tiny_bags[:6]]
    serial = run_tasks(ds._extract_one, [(p, None, None, None) for p, *_ in jobs], Engine(workers=1))
    retried = run_tasks(_killing_extract, jobs, engine)
    assert (tmp_path / "killed.marker").exists()  # a worker did die
    assert len(retried) == len(serial)
    for (a, _), (b, _) in zip(serial, retried):
        assert a.meta == b.meta and np.array_equal(a.ticks_ns, b.ticks_ns)
        assert all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)


def _killing_score(state, item):
    from slipviz.evaluation.scores import _score_trials

    marker, trials = item
    return _kill_once(Path(marker), lambda t: _score_trials(state, t), trials)


def test_an_actor_killed_mid_score_restarts_and_the_scores_are_identical(engine, tiny_table, tmp_path):
    """score's workers are Ray actors holding the model; one dies in its first call, restarts, the call runs again."""
    from functools import partial

    from slipviz.evaluation.experiment import TrainConfig, run as train
    from slipviz.evaluation.scores import _score_trials
    from slipviz.model.contract import load_model

    detector, _, _ = train(tiny_table, TrainConfig(max_epochs=1, max_false_alarms_per_min=None), ("ft", "mic"))
    model = tmp_path / "m.slipviz"
    detector.save(model)
    sub = tiny_table.with_modalities(("ft", "mic"))
    items = [[{m: v[i : i + 40] for m, v in sub.features.items()}] for i in range(0, 160, 40)]
    # the reference in fresh local processes (see test_dataset_build_and_score_equal_serial)
    serial = run_tasks(_score_trials, items, Engine(workers=2), setup=partial(load_model, str(model)))
    marker = str(tmp_path / "actor.marker")
    retried = run_tasks(_killing_score, [(marker, item) for item in items], engine, setup=partial(load_model, str(model)))
    assert Path(marker).exists()  # an actor did die
    for a, b in zip(serial, retried):
        assert all(np.array_equal(a[0][k], b[0][k]) for k in a[0])


def test_two_nodes_writing_one_cache_entry_leave_it_whole(engine, tiny_bags, tmp_path):
    path = tiny_bags[0]
    key = ds.recording_fingerprint(path)
    job = (path, None, str(tmp_path), key)
    run_tasks(ds._extract_one, [job, job, job, job], engine)  # the same entry written by several workers at once
    assert [p.name for p in tmp_path.iterdir()] == [f"{key}.npz"]  # no temp file left beside it
    entry = ds.FeatureCache(tmp_path).get(key)
    (alone, _), = run_tasks(ds._extract_one, [(path, None, None, None)], Engine(workers=1))
    assert entry is not None and all(np.array_equal(entry.arrays[k], alone.arrays[k]) for k in alone.arrays)


def test_a_corrupt_bag_among_good_ones_is_skipped_with_the_serial_warning(engine, tiny_bags, tmp_path):
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    paths = [*tiny_bags[:3], bad]
    serial, serial_warnings = _recorded(lambda: ds.load_trials(paths, workers=1))
    on_ray, ray_warnings = _recorded(lambda: ds.load_trials(paths, cache_dir=tmp_path / "cache", engine=engine))
    assert [t.meta.trial_id for t in on_ray] == [t.meta.trial_id for t in serial] and len(serial) == 3
    assert ray_warnings == serial_warnings and any("broken.mcap" in w and "skipped" in w for w in ray_warnings)
    assert all(len(w.splitlines()) == 1 for w in ray_warnings)
