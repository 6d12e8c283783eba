"""Fuzz the slipviz commands with damaged bags, model files, datasets, profiles, label stores and paths.

    PYTHONPATH=. python benchmarks/fuzz.py [--cases 1000] [--seed 0] [--timeout 60] [--json report.json]

A small corpus (one generated trial as ROS 1, ROS 2 MCAP and ROS 2 sqlite3, its
dataset and a small model) is built once in a subprocess; then every case
copies an input, damages it (truncation, byte flips, zeroed regions, broken
metadata.yaml, edited sqlite3 rows, symlink loops, semantic edits of stamps /
rates / ids / image sizes, hostile model and dataset headers, bad profiles,
label stamps, output paths) and runs one command on it in a forked child with
its address space capped (RLIMIT_AS: the parent's size + --mem-cap-gib). The
parent imported everything first, so a case costs its work, not the imports.

A case passes when the command exits 0 or 2, writes no "Traceback", keeps
every stderr line under --max-line characters, finishes within --timeout
seconds, and grows by less than 1 GiB (peak RSS of the child minus that of a
child that only prints --help). Printed: counts of clean error / success /
traceback / bad exit / hang / long line / memory, the peak memory, and the
failing cases.
Exit status 1 when any case failed (tests/test_fuzz.py runs a small slice).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GIB = 2**30

# ---------------------------------------------------------------------------------------------- corpus


def build_corpus(work: Path) -> None:
    """One short generated trial in the three formats, its dataset and a small model (run in a subprocess)."""
    from slipviz.cli import run
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from slipviz.recordings.synth.params import SynthParams

    params = SynthParams(width=32, height=24, duration_s=2.0, hand_rate_hz=10.0, head_rate_hz=10.0)
    spec = plan_trials(1, objects=["book"], seed=3, params=params)[0]
    for fmt in ("ros1", "ros2-mcap", "ros2-sqlite3"):
        out = work / fmt
        out.mkdir(parents=True, exist_ok=True)
        result = write_trial(spec, out, fmt)
        (work / f"{fmt}.path").write_text(str(out / result.path))
    bag = Path((work / "ros1.path").read_text())
    from slipviz.recordings.authors_export import write_recording_as_trial_folder
    from slipviz.recordings.source import open_recording

    folder = write_recording_as_trial_folder(open_recording(bag), work / "authors")
    (work / "authors.path").write_text(str(folder))
    assert run(["dataset", "build", str(bag), "-o", str(work / "ds.npz"), "--cache", str(work / "cache")]) == 0
    assert run(["train", str(work / "ds.npz"), "-o", str(work / "m.slipviz"), "--epochs", "1", "--modalities", "ft,mic", "--protocol", "paper"]) == 0


@dataclass
class Corpus:
    work: Path
    ros1: Path
    mcap: Path
    sqlite: Path
    dataset: Path
    model: Path
    authors: Path

    @classmethod
    def at(cls, work: Path) -> "Corpus":
        read = lambda fmt: Path((work / f"{fmt}.path").read_text())  # noqa: E731
        return cls(work, read("ros1"), read("ros2-mcap"), read("ros2-sqlite3"), work / "ds.npz", work / "m.slipviz",
                   read("authors"))


# ---------------------------------------------------------------------------------------------- damage

HOSTILE_VALUES = [
    None, True, -1, 0, 2**31 - 1, 2**32 - 1, 2**63, 2**70, -(2**63) - 1, 1e308, float("inf"), float("-inf"), float("nan"),
    "", "x" * 300, "a\nb\x1b[31mred", "../../etc", [], [1, 2], {}, {"a": {"b": {}}}, "[" * 3, 10**30,
]


def hostile_value(rng: random.Random):
    if rng.random() < 0.05:
        depth = rng.choice([40, 5000])
        return json.loads("[" * depth + "]" * depth) if depth < 900 else "__DEEP__"
    return rng.choice(HOSTILE_VALUES)


def _bytes_damage(rng: random.Random, path: Path) -> str:
    data = bytearray(path.read_bytes())
    if not data:
        return "empty"
    how = rng.choice(["truncate", "flip", "zero", "flip-head"])
    if how == "truncate":
        cut = rng.randrange(len(data))
        del data[cut:]
        what = f"truncate at {cut}/{len(path.read_bytes())}"
    elif how == "zero":
        start = rng.randrange(len(data))
        length = rng.choice([1, 16, 256, 4096, 65536])
        data[start : start + length] = bytes(min(length, len(data) - start))
        what = f"zero {length} at {start}"
    else:
        span = min(len(data), 512) if how == "flip-head" else len(data)
        flips = rng.choice([1, 4, 32])
        for _ in range(flips):
            i = rng.randrange(span)
            data[i] ^= 1 << rng.randrange(8)
        what = f"{how} {flips} bits"
    path.write_bytes(bytes(data))
    return f"{path.name}: {what}"


def _copy_bag(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copy(src, dst)
    return dst


def _storage_file(bag: Path) -> Path:
    return bag if bag.is_file() else next(p for p in sorted(bag.iterdir()) if p.suffix in (".mcap", ".db3"))


def damage_bag_bytes(rng, corpus: Corpus, case: Path):
    bag = _copy_bag(rng.choice([corpus.ros1, corpus.mcap, corpus.sqlite]), case)
    return bag, _bytes_damage(rng, _storage_file(bag))


def damage_metadata(rng, corpus: Corpus, case: Path):
    bag = _copy_bag(rng.choice([corpus.mcap, corpus.sqlite]), case)
    meta = bag / "metadata.yaml"
    lines = meta.read_text().splitlines()
    how = rng.choice(["delete-line", "junk-value", "truncate", "no-files", "serialization", "numbers", "binary", "empty"])
    if how == "delete-line" and lines:
        i = rng.randrange(len(lines))
        del lines[i]
        how += f" {i}"
    elif how == "junk-value" and lines:
        i = rng.randrange(len(lines))
        if ":" in lines[i]:
            key = lines[i].split(":", 1)[0]
            lines[i] = f"{key}: {rng.choice(['[', '{a: [', '!!python/object:os.system x', '-1', '1e400', '~', 'x' * 2000, '*anchor'])}"
        how += f" {i}"
    elif how == "truncate":
        lines = lines[: rng.randrange(len(lines) + 1)]
    elif how == "no-files":
        text = re.sub(r"  relative_file_paths:\n  - .*\n", "  relative_file_paths: []\n", "\n".join(lines) + "\n")
        lines = text.splitlines()
    elif how == "serialization":
        lines = [re.sub(r"(offered_qos_profiles|serialization_format): .*", r"\1: " + rng.choice(["json", "''", "cdr2", "[]"]), ln) for ln in lines]
    elif how == "numbers":
        lines = [re.sub(r"(message_count|nanoseconds|version): .*", lambda m: f"{m.group(1)}: {rng.choice(['-5', '99999999999999999999', '0', 'x'])}", ln) for ln in lines]
    elif how == "binary":
        meta.write_bytes(os.urandom(rng.randrange(1, 2000)))
        return bag, "metadata.yaml: random bytes"
    elif how == "empty":
        lines = []
    meta.write_text("\n".join(lines) + ("\n" if lines else ""))
    return bag, f"metadata.yaml: {how}"


SQL_EDITS = [
    "delete from messages",
    "update messages set timestamp='abc' where id % 7 = 3",
    "update messages set timestamp = 9223372036854775807 where id = 5",
    "update messages set timestamp = -1 where id = 9",
    "update messages set timestamp = 1.5 where id = 11",
    "update messages set data = randomblob(16) where id % 5 = 0",
    "update messages set data = zeroblob(100000) where id = 3",
    "update messages set data = NULL where id = 4",
    "update messages set topic_id = 999 where id % 3 = 0",
    "update topics set serialization_format = 'json'",
    "update topics set type = 'sensor_msgs/msg/NoSuchType' where id = 2",
    "update topics set type = 'geometry_msgs/msg/WrenchStamped'",
    "update topics set name = 'chatter' where id = 1",
    "update topics set name = '/hsrb/wrist_wrench/raw'",
    "delete from topics where id = 1",
    "drop table topics",
    "drop table messages",
    "update messages set data = substr(data, 1, length(data) / 2) where id % 2 = 0",
]


def damage_sqlite(rng, corpus: Corpus, case: Path):
    bag = _copy_bag(corpus.sqlite, case)
    edits = rng.sample(SQL_EDITS, rng.choice([1, 1, 2]))
    with sqlite3.connect(_storage_file(bag)) as db:
        for edit in edits:
            try:
                db.execute(edit)
            except sqlite3.Error:
                pass
    return bag, "sqlite: " + "; ".join(edits)


def damage_semantic(rng, corpus: Corpus, case: Path):
    """Rewrite the ROS 1 bag with one field of one kind of message changed to a hostile value."""
    from dataclasses import replace

    from rosbags.rosbag1 import Reader, Writer

    from slipviz.recordings.typestore import ros1_typestore

    ts = ros1_typestore()
    kind = rng.choice(["stamp", "audio_info", "image", "trial_info", "wrench", "joints", "command", "compressed"])
    dst = case / "semantic.bag"
    value = hostile_value(rng)
    with Reader(corpus.ros1) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        writer = Writer(dst)
        writer.open()
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        target_topic = rng.choice(sorted(counts))
        target_i = rng.randrange(max(1, counts[target_topic]))
        every = rng.random() < 0.3
        seen: dict[str, int] = {}
        for conn, t, raw in reader.messages():
            i = seen[conn.topic] = seen.get(conn.topic, -1) + 1
            msg = ts.deserialize_ros1(raw, conn.msgtype)
            try:
                msg = _edit(rng, kind, conn, msg, value, hit=(every or (conn.topic == target_topic and i == target_i)))
                data = ts.serialize_ros1(msg, conn.msgtype)
            except Exception:  # the value does not fit the field's wire type: keep the message
                data = raw
            writer.write(conns[conn.id], t, data)
        writer.close()
    shown = "<deep>" if value == "__DEEP__" else repr(value)[:40]
    return dst, f"semantic {kind} = {shown} ({'every' if every else target_topic})"


def _edit(rng, kind, conn, msg, value, hit):
    from dataclasses import replace

    import numpy as np

    if kind == "stamp" and hit and hasattr(msg, "header"):
        field_name = rng.choice(["sec", "nanosec"])
        v = value if isinstance(value, int) and not isinstance(value, bool) else rng.choice([2147483000, 4294967295, 0, 1999999999])
        return replace(msg, header=replace(msg.header, stamp=replace(msg.header.stamp, **{field_name: v % 2**32})))
    if kind == "audio_info" and conn.topic.endswith("audio_info"):
        name = rng.choice(["sample_rate", "channels", "sample_format", "coding_format", "bitrate"])
        if name in ("sample_format", "coding_format"):
            return replace(msg, **{name: str(value)[:300]})
        bits = 8 if name == "channels" else 32
        v = value if isinstance(value, int) and not isinstance(value, bool) else rng.choice([0, 1, 4_000_000_000, 7])
        return replace(msg, **{name: v % 2**bits})
    if kind == "image" and hit and conn.msgtype.endswith("/Image"):
        name = rng.choice(["width", "height", "step", "encoding"])
        if name == "encoding":
            return replace(msg, encoding=str(value)[:300])
        v = value if isinstance(value, int) and not isinstance(value, bool) else rng.choice([0, 1, 2**31, 2**32 - 1])
        return replace(msg, **{name: v % 2**32})
    if kind == "compressed" and hit and conn.msgtype.endswith("CompressedImage"):
        data = bytearray(np.asarray(msg.data).tobytes())
        if data:
            for _ in range(rng.choice([1, 8, 64])):
                data[rng.randrange(len(data))] = rng.randrange(256)
        if rng.random() < 0.3:
            data = data[: rng.randrange(len(data) + 1)]
        return replace(msg, data=np.frombuffer(bytes(data), np.uint8), format=rng.choice([msg.format, "png", "jpeg", str(value)[:100]]))
    if kind == "trial_info" and conn.topic.endswith("trial_info"):
        try:
            info = json.loads(msg.data)
        except ValueError:
            info = {}
        key = rng.choice(["trial_id", "object", "pattern", "condition", "truth", "x"])
        if value == "__DEEP__":
            return replace(msg, data="[" * 100000 + "]" * 100000)
        info[key] = value
        return replace(msg, data=json.dumps(info) if rng.random() < 0.9 else "{not json")
    if kind == "wrench" and hit and "wrench" in conn.topic:
        v = value if isinstance(value, float) else rng.choice([float("nan"), float("inf"), 1e308, -1e308])
        return replace(msg, wrench=replace(msg.wrench, force=replace(msg.wrench.force, z=v)))
    if kind == "joints" and hit and conn.msgtype.endswith("JointState"):
        how = rng.choice(["names", "positions", "nan"])
        if how == "names":
            return replace(msg, name=list(msg.name)[:1] + [str(value)[:50]] * rng.choice([0, 1, 50]))
        if how == "positions":
            return replace(msg, position=np.zeros(rng.choice([0, 1, 1000])))
        return replace(msg, position=np.full(len(msg.position), float("nan")))
    if kind == "command" and conn.msgtype.endswith("JointTrajectory"):
        how = rng.choice(["no-points", "names", "nan"])
        if how == "no-points":
            return replace(msg, points=[])
        if how == "names":
            return replace(msg, joint_names=[str(value)[:50]])
        return replace(msg, points=[replace(p, positions=np.full(len(p.positions), float("nan"))) for p in msg.points])
    return msg


def _header_of(path: Path):
    from safetensors import safe_open

    with safe_open(str(path), "np") as h:
        return json.loads(h.metadata()["slipviz"]), {k: h.get_tensor(k) for k in h.keys()}


def _paths_in(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,)
            yield from _paths_in(v, prefix + (k,))


def damage_model(rng, corpus: Corpus, case: Path):
    from safetensors.numpy import save_file

    import numpy as np

    dst = case / "m.slipviz"
    how = rng.choice(["header-field", "header-field", "header-delete", "header-whole", "tensor", "bytes"])
    if how == "bytes":
        shutil.copy(corpus.model, dst)
        return dst, "model " + _bytes_damage(rng, dst)
    header, tensors = _header_of(corpus.model)
    what = how
    text = None
    if how in ("header-field", "header-delete"):
        path = rng.choice(list(_paths_in(header)))
        node = header
        for k in path[:-1]:
            node = node[k]
        if how == "header-delete":
            del node[path[-1]]
            what += " " + ".".join(path)
        else:
            value = hostile_value(rng)
            node[path[-1]] = "__DEEP__" if value == "__DEEP__" else value
            what += f" {'.'.join(path)} = {repr(value)[:40]}"
    elif how == "header-whole":
        text = rng.choice(["[1, 2]", '"model"', "5", "null", "{", "[" * 100000 + "]" * 100000, "{" * 50000, "x" * (5 * 2**20)])
        what += f" {text[:20]!r}"
    else:
        name = rng.choice(sorted(tensors))
        t = tensors[name]
        edit = rng.choice(["nan", "shape", "drop", "huge-claim"])
        if edit == "nan" and t.dtype.kind == "f" and t.size:
            t = t.copy()
            t.reshape(-1)[rng.randrange(t.size)] = np.nan
            tensors[name] = t
        elif edit == "shape":
            tensors[name] = t.reshape(-1)[: max(1, t.size // 2)].copy()
        elif edit == "drop":
            del tensors[name]
        else:
            header["n_features_in"] = 18000
            if isinstance(header.get("detector"), dict):
                header["detector"]["n_features_in"] = 18000
        what += f" {name} {edit}"
    if text is None:
        text = json.dumps(header).replace('"__DEEP__"', "[" * 5000 + "]" * 5000)
    save_file(tensors, str(dst), metadata={"slipviz": text})
    return dst, f"model {what}"


def damage_dataset(rng, corpus: Corpus, case: Path):
    import io
    import zipfile

    import numpy as np

    dst = case / "ds.npz"
    how = rng.choice(["bytes", "header", "array", "array", "claim"])
    if how == "bytes":
        shutil.copy(corpus.dataset, dst)
        return dst, "dataset " + _bytes_damage(rng, dst)
    with np.load(corpus.dataset, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    what = how
    if how == "header":
        key = rng.choice(["modalities", "ft_mode", "excluded", "version", "__whole__"])
        value = hostile_value(rng)
        if key == "__whole__":
            raw = rng.choice([b"[1]", b"1e999", b"\xff\xfe", b"[" * 20000, b"{}"])
        else:
            header[key] = value
            raw = json.dumps(header).replace('"__DEEP__"', "[" * 5000 + "]" * 5000).encode()
        arrays["__header__"] = np.frombuffer(raw, np.uint8)
        what += f" {key} = {repr(value)[:40]}"
    elif how == "array":
        name = rng.choice(sorted(k for k in arrays if k != "__header__"))
        a = arrays[name]
        edit = rng.choice(["short", "nan", "dtype", "drop", "2d"])
        if edit == "short":
            arrays[name] = a[: max(0, len(a) - rng.randrange(1, 5))]
        elif edit == "nan" and a.dtype.kind == "f":
            arrays[name] = np.full_like(a, np.nan)
        elif edit == "dtype":
            arrays[name] = a.astype(object).astype(str) if a.dtype.kind != "U" else np.zeros(len(a))
        elif edit == "drop":
            del arrays[name]
        else:
            arrays[name] = np.zeros((len(a), 0)) if a.ndim == 1 else a.reshape(len(a), -1)[:, :1]
        what += f" {name} {edit}"
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    dst.write_bytes(buf.getvalue())
    if how == "claim":  # a member whose .npy header claims far more than the file holds
        raw = io.BytesIO()
        np.lib.format.write_array_header_1_0(raw, {"descr": "<f4", "fortran_order": False, "shape": (rng.choice([10**9, 18000 * 50000]), 1)})
        with zipfile.ZipFile(dst, "a") as z:
            z.writestr("feature__bomb.npy", raw.getvalue() + bytes(128))
        what += " feature__bomb claims GBs"
    return dst, f"dataset {what}"


PROFILE_TEXTS = [
    "topics = 5\n", "[topics]\nwrench = 5\n", "[topics]\nwrench = [1, 2]\n", "[topics]\nwrench = []\n",
    "[topics]\nwrench = ''\n", "[topics]\nnot_a_role = '/x'\n", "name = 3\n", "gripper_joint = []\n",
    "[topics]\nwrench = 'chatter'\n", "[topics]\nwrench = '/a\\u001b[31m'\n", "[[topics]]\nx = 1\n",
    "[topics]\nwrench = {a = 1}\n", "x = [" + "[" * 5000 + "]" * 5000 + "]\n", "\x00\xff\xfe", "[topics\n",
    "[topics]\nwrench = '" + "a" * 5000 + "'\n",
]


def damage_profile(rng, corpus: Corpus, case: Path):
    kind = rng.choice(["text"] * 6 + ["dir", "dev", "missing", "huge"])
    path = case / "p.toml"
    if kind == "text":
        text = rng.choice(PROFILE_TEXTS)
        path.write_bytes(text.encode("utf-8", "surrogateescape") if not text.startswith("\x00") else b"\x00\xff\xfe")
        what = repr(text[:30])
    elif kind == "dir":
        path.mkdir()
        what = "a directory"
    elif kind == "dev":
        path = Path(rng.choice(["/dev/zero", "/dev/null", "/dev/urandom"]))
        what = str(path)
    elif kind == "missing":
        path = case / "missing.toml"
        what = "missing"
    else:
        path.write_bytes(b"# " + b"x" * (3 * 2**20) + b"\n")
        what = "3 MB of comment"
    return path, f"profile {what}"


CSV_VALUES = ["", "nan", "inf", "-1", "1e400", "99999999999999999999999", "abc", "2021-13-45 99:99:99", "\x00", "1,2,3", '"']


def damage_authors(rng, corpus: Corpus, case: Path):
    """An authors' trial folder with one CSV cell, line or file (or a PNG / the WAV) damaged."""
    folder = case / corpus.authors.name
    shutil.copytree(corpus.authors, folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    csvs = [p for p in files if p.suffix == ".csv"]
    target = rng.choice(csvs if rng.random() < 0.7 else files)
    if target.suffix != ".csv":
        return folder, "authors " + _bytes_damage(rng, target)
    lines = target.read_text().splitlines()
    how = rng.choice(["cell", "cell", "line", "header", "empty", "long"])
    if how == "cell" and len(lines) > 1:
        i = rng.randrange(1, len(lines))
        cells = lines[i].split(",")
        j = rng.randrange(len(cells))
        cells[j] = rng.choice(CSV_VALUES)
        lines[i] = ",".join(cells)
    elif how == "line" and lines:
        del lines[rng.randrange(len(lines))]
    elif how == "header" and lines:
        lines[0] = rng.choice(["", "a,b", lines[0] + ",extra", lines[0].replace(",", ";")])
    elif how == "empty":
        lines = []
    elif how == "long":
        lines.append(",".join(["1"] * 100000))
    target.write_text("\n".join(lines) + "\n")
    return folder, f"authors {target.relative_to(folder)}: {how}"


def make_loop_folder(rng, corpus: Corpus, case: Path):
    folder = case / "loops"
    folder.mkdir()
    for i in range(rng.choice([2, 3, 6])):
        os.symlink(".", folder / f"self{i}")
    os.symlink("..", folder / "up")
    os.symlink(folder / "b1", folder / "b2")
    os.symlink(folder / "b2", folder / "b1")
    if rng.random() < 0.5:
        os.symlink(corpus.ros1, folder / "trial.bag")
    if rng.random() < 0.3:
        os.symlink(folder / "nested" / "deeper", folder / "dangling")
    return folder, "symlink loops"


# ---------------------------------------------------------------------------------------------- cases


@dataclass
class Case:
    index: int
    family: str
    what: str
    argv: list[str]
    cwd: Path


def _bag_command(rng, corpus: Corpus, bag: Path, case: Path) -> list[str]:
    choice = rng.choices(["inspect", "build", "view", "replay"], weights=[4, 3, 2, 1])[0]
    if choice == "inspect":
        return ["inspect", str(bag)] + (["--json"] if rng.random() < 0.3 else [])
    if choice == "build":
        return ["dataset", "build", str(bag), "-o", str(case / "out.npz"), "--cache", str(case / "cache")]
    if choice == "view":
        return ["view", str(bag), "--save", str(case / "v.rrd"), "--no-audio"] + (["--no-images"] if rng.random() < 0.5 else [])
    return ["replay", str(bag), "-m", str(corpus.model), "--as-fast-as-possible", "--no-images"]


def make_case(rng: random.Random, corpus: Corpus, index: int, root: Path) -> Case:
    case = root / f"case{index:05d}"
    case.mkdir(parents=True)
    family = rng.choices(
        ["bag-bytes", "metadata", "sqlite", "semantic", "model", "dataset", "profile", "loops", "paths", "labels", "authors"],
        weights=[5, 2, 3, 4, 3, 2, 1, 1, 1, 1, 2],
    )[0]
    if family in ("bag-bytes", "metadata", "sqlite", "semantic", "loops", "authors"):
        maker = {"bag-bytes": damage_bag_bytes, "metadata": damage_metadata, "sqlite": damage_sqlite,
                 "semantic": damage_semantic, "loops": make_loop_folder, "authors": damage_authors}[family]
        bag, what = maker(rng, corpus, case)
        return Case(index, family, what, _bag_command(rng, corpus, bag, case), case)
    if family == "model":
        model, what = damage_model(rng, corpus, case)
        argv = rng.choice([
            ["score", str(model), str(corpus.dataset), "-o", str(case / "s.csv")],
            ["replay", str(corpus.ros1), "-m", str(model), "--as-fast-as-possible", "--no-images"],
            ["view", str(corpus.ros1), "-m", str(model), "--save", str(case / "v.rrd"), "--no-audio", "--no-images"],
        ])
        return Case(index, family, what, argv, case)
    if family == "dataset":
        ds, what = damage_dataset(rng, corpus, case)
        argv = rng.choice([
            ["score", str(corpus.model), str(ds), "-o", str(case / "s.csv")],
            ["train", str(ds), "-o", str(case / "m.slipviz"), "--epochs", "1", "--modalities", "ft,mic", "--protocol", "paper"],
        ])
        return Case(index, family, what, argv, case)
    if family == "profile":
        profile, what = damage_profile(rng, corpus, case)
        argv = rng.choice([["inspect", "--profile", str(profile), str(corpus.ros1)]])
        return Case(index, family, what, argv, case)
    if family == "paths":
        (case / "adir").mkdir()
        (case / "afile").write_text("precious")
        target = rng.choice([".", "adir", str(case / "adir"), "afile/x.npz", "x" * 300 + ".npz", "adir/"])
        argv = rng.choice([
            ["dataset", "build", str(corpus.ros1), "-o", target, "--cache", "cache"],
            ["train", str(corpus.dataset), "-o", target, "--epochs", "1", "--modalities", "ft,mic", "--protocol", "paper"],
            ["score", str(corpus.model), str(corpus.dataset), "-o", target],
            ["view", str(corpus.ros1), "--save", target + (".rrd" if rng.random() < 0.5 else ""), "--no-audio", "--no-images"],
            ["replay", str(corpus.ros1), "-m", str(corpus.model), "--as-fast-as-possible", "--save", target + ".rrd"],
        ])
        return Case(index, family, f"output {target[:40]!r}", argv, case)
    # labels
    store = case / "labels.toml"
    how = rng.choice(["stamp", "drop-at", "store"])
    if how == "store":
        store.write_text(rng.choice([
            f"[trials.t1]\ndrop_ns = {2**63}\n", "[trials.t1]\ndrop_s = nan\n", "[trials]\nt1 = 5\n", "trials = []\n",
            "[trials.t1]\ndrop_s = 1e308\nstart_ns = 5\n", "\x00\x01", "[trials.'a\\u001b[31m']\ndrop_s = 1.0\n",
        ]))
        argv = rng.choice([["label", "list", "--store", str(store)],
                           ["dataset", "build", str(corpus.ros1), "-o", str(case / "o.npz"), "--labels", str(store), "--cache", "c"]])
        return Case(index, family, f"label store {store.read_text()[:30]!r}", argv, case)
    value = rng.choice(["1e308", "-1", "nan", "inf", "1e12", str(2**70), str(2**63), "-9223372036854775809", "1e-300"])
    flag = "--stamp" if how == "stamp" else "--drop-at"
    argv = ["label", "set", "book-rotation-standing-000-s3", "--store", str(store), flag, value]
    if rng.random() < 0.5:
        argv += ["--recording", str(corpus.ros1)]
    return Case(index, family, f"label {flag} {value}", argv, case)


# ---------------------------------------------------------------------------------------------- running


@dataclass
class Outcome:
    case: Case
    verdict: str  # error | success | traceback | exit | hang | long-line | memory
    rc: int | None
    seconds: float
    peak_mib: float
    growth_mib: float
    stderr_tail: str = ""


def _vm_size_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def _rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


#: peak RSS (KiB) of a child that only prints --help: what a case starts from (set by main)
BASELINE_KIB = 0


def run_case(case: Case, timeout: float, mem_cap: int, max_line: int) -> Outcome:
    import resource

    sys.stdout.flush()
    sys.stderr.flush()
    started = time.monotonic()
    pid = os.fork()
    if pid == 0:  # the child: run the command as the CLI would, exit with its code
        code = 1
        try:
            os.chdir(case.cwd)
            out = os.open(case.cwd / "stdout.txt", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            err = os.open(case.cwd / "stderr.txt", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(out, 1)
            os.dup2(err, 2)
            os.setsid()
            resource.setrlimit(resource.RLIMIT_AS, (mem_cap, mem_cap))
            from slipviz.cli import run

            code = run(case.argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            import traceback

            traceback.print_exc()
            code = 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            except BaseException:
                pass
            os._exit(code if isinstance(code, int) else 1)
    rc = None
    usage = None
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            rc = os.waitstatus_to_exitcode(status)
            break
        if time.monotonic() - started > timeout:
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                os.kill(pid, signal.SIGKILL)
            _, status, usage = os.wait4(pid, 0)
            break
        time.sleep(0.01)
    seconds = time.monotonic() - started
    peak = usage.ru_maxrss / 1024 if usage else 0.0
    # the child's RSS counts only the inherited pages it touches: growth is measured from a child doing nothing
    growth = max(0.0, (usage.ru_maxrss - BASELINE_KIB) / 1024) if usage else 0.0
    try:
        stderr = (case.cwd / "stderr.txt").read_text(errors="replace")
    except OSError:
        stderr = ""
    lines = [ln for ln in stderr.splitlines() if "━" not in ln]
    if rc is None:
        verdict = "hang"
    elif "Traceback" in stderr:
        verdict = "traceback"
    elif rc not in (0, 2):
        verdict = "exit"
    elif any(len(ln) > max_line for ln in lines):
        verdict = "long-line"
    elif growth > 1024:
        verdict = "memory"
    else:
        verdict = "success" if rc == 0 else "error"
    return Outcome(case, verdict, rc, seconds, peak, growth, "\n".join(lines[-6:])[-1500:])


def prepare_parent() -> None:
    """Import and warm everything a command uses, so each forked case pays only for its work."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("COLUMNS", "120")
    import numpy as np
    import rerun  # noqa: F401
    import rosbags.highlevel  # noqa: F401
    import rosbags.rosbag1  # noqa: F401
    import rosbags.rosbag2  # noqa: F401
    import torch

    torch.set_num_threads(1)
    import slipviz.cli  # noqa: F401
    import slipviz.evaluation.experiment  # noqa: F401
    import slipviz.features.dataset  # noqa: F401
    import slipviz.model.contract  # noqa: F401
    import slipviz.online.replay  # noqa: F401
    import slipviz.viz.view  # noqa: F401
    from slipviz.features import mfcc

    mfcc.mfcc_windows(np.zeros((2, mfcc.window_length(16000)), np.float32), 16000)  # numba compiles here, once


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds a case may run before it counts as a hang")
    parser.add_argument("--mem-cap-gib", type=float, default=2.0, help="address space a case may add (RLIMIT_AS)")
    parser.add_argument("--max-line", type=int, default=420, help="longest stderr line that passes")
    parser.add_argument("--work", type=Path, default=None, help="folder for the corpus and cases (default: a temp folder)")
    parser.add_argument("--keep", action="store_true", help="keep the case folders (default: only failing ones)")
    parser.add_argument("--json", type=Path, default=None, help="also write the counts and failures as JSON")
    parser.add_argument("--build-corpus", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.build_corpus is not None:
        import warnings

        warnings.simplefilter("ignore")
        build_corpus(args.build_corpus)
        return 0

    import tempfile

    work = args.work or Path(tempfile.mkdtemp(prefix="slipviz-fuzz-"))
    corpus_dir = work / "corpus"
    if not (corpus_dir / "authors.path").exists():
        corpus_dir.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}
        started = time.monotonic()
        subprocess.run([sys.executable, __file__, "--build-corpus", str(corpus_dir)], check=True, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(f"corpus built in {time.monotonic() - started:.1f} s: {corpus_dir}", flush=True)
    corpus = Corpus.at(corpus_dir)
    prepare_parent()
    mem_cap = _vm_size_bytes() + int(args.mem_cap_gib * GIB)
    rng = random.Random(args.seed)
    cases_root = work / f"cases-{args.seed}"
    shutil.rmtree(cases_root, ignore_errors=True)
    (cases_root / "baseline").mkdir(parents=True)
    global BASELINE_KIB
    baseline = run_case(Case(-1, "baseline", "--help", ["--help"], cases_root / "baseline"), args.timeout, mem_cap, 10**6)
    BASELINE_KIB = int(baseline.peak_mib * 1024)
    outcomes: list[Outcome] = []
    counts: dict[str, int] = {}
    started = time.monotonic()
    for i in range(args.cases):
        case = make_case(rng, corpus, i, cases_root)
        outcome = run_case(case, args.timeout, mem_cap, args.max_line)
        outcomes.append(outcome)
        counts[outcome.verdict] = counts.get(outcome.verdict, 0) + 1
        if outcome.verdict in ("error", "success") and not args.keep:
            shutil.rmtree(case.cwd, ignore_errors=True)
        else:
            (case.cwd / "case.json").write_text(json.dumps({"argv": case.argv, "what": case.what, "verdict": outcome.verdict}))
        if (i + 1) % 50 == 0:
            print(f"{i + 1}/{args.cases} cases, {time.monotonic() - started:.0f} s: {counts}", flush=True)
    failures = [o for o in outcomes if o.verdict not in ("error", "success")]
    total_s = time.monotonic() - started
    order = ["error", "success", "traceback", "exit", "hang", "long-line", "memory"]
    print(f"\n{len(outcomes)} cases in {total_s:.0f} s (seed {args.seed})")
    for verdict in order:
        label = {"error": "clean error (exit 2)", "success": "success (exit 0)", "exit": "other exit code",
                 "long-line": "stderr line too long", "memory": "grew over 1 GiB"}.get(verdict, verdict)
        print(f"  {label:24} {counts.get(verdict, 0)}")
    peak = max(outcomes, key=lambda o: o.peak_mib) if outcomes else None
    growth = max(outcomes, key=lambda o: o.growth_mib) if outcomes else None
    if peak is not None:
        print(f"  peak RSS {peak.peak_mib:.0f} MiB ({peak.case.family}: {peak.case.what[:60]}); "
              f"largest growth over a --help child {growth.growth_mib:.0f} MiB ({growth.case.family}: {growth.case.what[:60]})")
        slowest = max(outcomes, key=lambda o: o.seconds)
        print(f"  slowest case {slowest.seconds:.1f} s ({slowest.case.family}: {' '.join(slowest.case.argv[:2])})")
    by_family: dict[str, dict[str, int]] = {}
    for o in outcomes:
        by_family.setdefault(o.case.family, {}).setdefault(o.verdict, 0)
        by_family[o.case.family][o.verdict] += 1
    print("  by family: " + "; ".join(f"{f} {d}" for f, d in sorted(by_family.items())))
    for o in failures[:20]:
        print(f"\nFAIL {o.verdict} rc={o.rc} [{o.case.family}] {o.case.what}\n  slipviz {' '.join(o.case.argv)}\n  "
              + o.stderr_tail.replace("\n", "\n  "))
    if args.json:
        args.json.write_text(json.dumps({
            "cases": len(outcomes), "seed": args.seed, "seconds": total_s, "counts": counts,
            "peak_rss_mib": peak.peak_mib if peak else 0, "max_growth_mib": growth.growth_mib if growth else 0,
            "failures": [{"verdict": o.verdict, "rc": o.rc, "family": o.case.family, "what": o.case.what,
                          "argv": o.case.argv, "stderr": o.stderr_tail} for o in failures],
        }, indent=1))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
