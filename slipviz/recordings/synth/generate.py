"""Trial specs, one trial's bag, and whole sets in parallel with a manifest.

`plan_trials` spreads N trials over objects x patterns x conditions so every
prefix stays balanced; `write_trial` renders one trial into a bag; `generate_set`
runs them on worker processes and writes `manifest.json` atomically. Each trial
draws only from its own seed (set seed + trial id), so results do not depend on
the worker count or the order.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import cv2
import numpy as np

from slipviz.errors import SlipvizError, parse_json_object
from slipviz.recordings.profile import GRIPPER_JOINT, HSR_TOPICS
from slipviz.recordings.synth import audio as audio_mod
from slipviz.recordings.synth import cameras, forcetorque, joints
from slipviz.recordings.synth.params import GENERATOR_VERSION, SynthParams, TrialSpec
from slipviz.recordings.synth.scene import OBJECT_MODELS, make_motion, make_timing
from slipviz.recordings.synth.writer import FORMATS, AtomicBag, Messages, bag_name
from slipviz.recordings.messages import COMPRESSED_IMAGE, KINDS, SYNTH_KINDS, SynthContext
from slipviz.recordings.typestore import TRIAL_INFO_TOPIC, TRIAL_INFO_TYPE
from slipviz.recordings.types import CONDITIONS, OBJECTS, PATTERNS
from slipviz.atomic import atomic_write_bytes, check_output_folder
from slipviz.engine import Engine, run_tasks

HAND_TOPIC = HSR_TOPICS["hand_rgb"][0]
HEAD_RGB_TOPIC = HSR_TOPICS["head_rgb"][0]
HEAD_DEPTH_TOPIC = HSR_TOPICS["head_depth"][0]
WRENCH_TOPIC = HSR_TOPICS["wrench"][0]
AUDIO_TOPIC = HSR_TOPICS["audio"][0]
AUDIO_INFO_TOPIC = HSR_TOPICS["audio_info"][0]
JOINTS_TOPIC = HSR_TOPICS["joint_states"][0]
GRIPPER_TOPIC = HSR_TOPICS["gripper_command"][0]

HAND_FRAME = "hand_camera_frame"
HEAD_RGB_FRAME = "head_rgbd_sensor_rgb_frame"
MB = 1024 * 1024


class SynthError(SlipvizError):
    """Bad generator settings (one line: what is wrong, what to do)."""


@dataclass(frozen=True)
class TrialResult:
    trial_id: str
    object: str
    pattern: str
    condition: str
    index: int
    seed: int
    format: str
    path: str  # relative to the output folder
    files: list  # [{path, bytes, sha256}] relative to the output folder
    truth: dict
    messages: int


def _check(values: Sequence[str], allowed: Sequence[str], what: str) -> None:
    bad = [v for v in values if v not in allowed]
    if bad or not values:
        raise SynthError(f"unknown {what} {', '.join(bad) or '(none given)'}; use some of: {', '.join(allowed)}")


def plan_trials(
    n_trials: int,
    objects: Sequence[str] = tuple(OBJECTS),
    patterns: Sequence[str] = PATTERNS,
    conditions: Sequence[str] = CONDITIONS,
    seed: int = 0,
    failed_fraction: float = 0.0,
    params: SynthParams | None = None,
) -> list[TrialSpec]:
    """N trial specs cycling over the combinations; greedy order keeps every factor balanced.

    With the full 8 x 4 x 3 grid, 24 trials cover each object 3 times, each
    pattern 6 times and each condition 8 times; 960 trials are 10 repeats of all 96.
    """
    _check(objects, tuple(OBJECTS), "object")
    _check(patterns, PATTERNS, "pattern")
    _check(conditions, CONDITIONS, "condition")
    if n_trials < 1:
        raise SynthError(f"--trials must be at least 1, got {n_trials}")
    if not 0.0 <= failed_fraction <= 1.0:
        raise SynthError(f"--failed-fraction must be within 0..1, got {failed_fraction}")
    params = params or SynthParams()
    combos = list(itertools.product(objects, patterns, conditions))
    order: list[tuple[str, str, str]] = []
    counts: dict[str, int] = {}
    remaining = list(combos)

    def keys(combo: tuple[str, str, str]) -> tuple[list[str], list[str]]:
        singles = [f"{i}:{v}" for i, v in enumerate(combo)]
        pairs = [f"{a}|{b}" for a, b in itertools.combinations(singles, 2)]
        return singles, pairs

    def cost(combo: tuple[str, str, str]) -> tuple[int, int, int]:
        singles, pairs = keys(combo)
        return (sum(counts.get(k, 0) for k in singles), sum(counts.get(k, 0) for k in pairs), remaining.index(combo))

    # greedy: the combination whose levels, then level pairs, are used least so far (ties: grid order)
    while remaining:
        best = min(remaining, key=cost)
        remaining.remove(best)
        order.append(best)
        for key in sum(keys(best), []):
            counts[key] = counts.get(key, 0) + 1
    n_failed = int(round(failed_fraction * n_trials))
    # failed trials spread evenly over the set, chosen from the seed
    failed_at = set(np.random.default_rng(seed).choice(n_trials, size=n_failed, replace=False).tolist()) if n_failed else set()
    specs = []
    repeats: dict[tuple, int] = {}
    for k in range(n_trials):
        combo = order[k % len(order)]
        index = repeats.get(combo, 0)
        repeats[combo] = index + 1
        specs.append(TrialSpec(*combo, index=index, seed=seed, ordinal=k, failed=k in failed_at, params=params))
    return specs


#: The committed demo set (recordings/README.md): 24 trials cover every object 3x, pattern 6x, condition 8x.
DEMO_FORMAT = "ros2-mcap"
DEMO_PARAMS = SynthParams(hand_rate_hz=15.0, head_rate_hz=10.0, jpeg_quality=55, depth_png_level=6)


def demo_plan() -> list[TrialSpec]:
    """The specs of `slipviz synth recordings/demo --demo`."""
    return plan_trials(24, seed=2021, failed_fraction=1 / 12, params=DEMO_PARAMS)


def _stamps(rate_hz: float, duration_s: float, rng: np.random.Generator, jitter_s: float) -> np.ndarray:
    """Sample times of a free-running stream: random phase, small jitter, strictly increasing."""
    period = 1.0 / rate_hz
    t = rng.uniform(0, period) + np.arange(int(duration_s * rate_hz) + 1) * period
    t = t + np.clip(rng.normal(0, jitter_s, len(t)), -0.3 * period, 0.3 * period)
    return t[(t >= 0) & (t < duration_s)]


def _drop_runs(stamps: np.ndarray, motion, p: SynthParams, rng: np.random.Generator, duration_s: float,
               rates_hz: tuple[float, float] | None = None) -> np.ndarray:
    """Remove runs of frames (a busy USB bus / CPU), more often while the motors work; the first frame stays.

    `rates_hz`: runs per second standing / at full activity (default: the hand camera's `freeze_rate_hz`)."""
    step = 0.05
    keep = np.ones(len(stamps), bool)
    lo, hi = rates_hz or p.freeze_rate_hz
    for t0 in np.arange(0.0, duration_s, step):
        activity = float(motion.at(np.array([t0]), "activity")[0]) if motion.moving else 0.0
        rate = lo + (hi - lo) * activity
        if rng.random() < rate * step:
            keep &= ~((stamps >= t0) & (stamps < t0 + rng.uniform(*p.freeze_s)))
    keep[0] = True
    return stamps[keep]


def _ns(start_ns: int, t_s: float) -> int:
    return start_ns + int(round(t_s * 1e9))


def _encode_depth_png(depth_mm: np.ndarray, level: int = 1) -> bytes:
    """compressed_depth_image_transport payload: 12-byte ConfigHeader (format, depthQuantA, depthQuantB) + PNG."""
    ok, png = cv2.imencode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    header = np.array([0], "<i4").tobytes() + np.array([0.0, 0.0], "<f4").tobytes()
    return header + png.tobytes()


def trial_info(spec: TrialSpec, timing) -> dict:
    truth = timing.truth()
    truth["weight_g"] = OBJECTS[spec.object]
    return {
        "trial_id": spec.trial_id,
        "object": spec.object,
        "pattern": spec.pattern,
        "condition": spec.condition,
        "index": spec.index,
        "seed": spec.seed,
        "generator": GENERATOR_VERSION,
        "start_ns": spec.start_ns,
        "truth": truth,
        "audio_stamp": "first_sample",  # chunk header stamps are the time of the chunk's first sample
    }


def _message_streams(spec: TrialSpec, msgs: Messages, extra: Sequence[str] = ()) -> tuple[list[tuple[str, str]], list[Iterator]]:
    """(topic, type) list and one time-ordered iterator of (receive_ns, topic_index, bytes) per topic; `extra`: the
    opt-in kinds of the message table whose synthetic sensors are added (each with a random stream of its own)."""
    p = spec.params
    obj = OBJECT_MODELS[spec.object]
    timing = make_timing(spec)
    motion = make_motion(spec, timing)
    start = spec.start_ns
    rng = spec.rng("clock")
    topics: list[tuple[str, str]] = []
    streams: list[Iterator] = []

    def add(topic: str, msgtype: str, gen: Iterable) -> None:
        topics.append((topic, msgtype))
        streams.append(gen)

    k_info = 0
    info = json.dumps(trial_info(spec, timing), sort_keys=True)
    add(TRIAL_INFO_TOPIC, TRIAL_INFO_TYPE, iter([(start, k_info, msgs.serialize(msgs.string(info), TRIAL_INFO_TYPE))]))

    # wrist wrench ~100 Hz
    ft_t = _stamps(p.ft_rate_hz, timing.duration_s, rng, p.rate_jitter_s)
    values = forcetorque.wrench(spec, obj, timing, motion, ft_t)
    k_ft = len(topics)

    def ft_gen():
        for t, v in zip(ft_t, values):
            stamp = _ns(start, t)
            yield stamp + 1_500_000, k_ft, msgs.serialize(msgs.wrench(WRENCH_TOPIC, stamp, forcetorque.FRAME_ID, v), KINDS["wrench"].synth_type)

    add(WRENCH_TOPIC, KINDS["wrench"].synth_type, ft_gen())

    # joints ~50 Hz and the gripper command
    js_t = _stamps(p.joint_rate_hz, timing.duration_s, rng, p.rate_jitter_s)
    pos, vel, eff = joints.joint_states(spec, obj, timing, motion, js_t)
    k_js = len(topics)

    def js_gen():
        for i, t in enumerate(js_t):
            stamp = _ns(start, t)
            msg = msgs.joint_state(JOINTS_TOPIC, stamp, joints.JOINT_NAMES, pos[i], vel[i], eff[i])
            yield stamp + 1_000_000, k_js, msgs.serialize(msg, KINDS["joints"].synth_type)

    add(JOINTS_TOPIC, KINDS["joints"].synth_type, js_gen())
    k_cmd = len(topics)
    cmd_stamp = _ns(start, timing.gripper_open_s)
    cmd = msgs.trajectory(GRIPPER_TOPIC, cmd_stamp, GRIPPER_JOINT, joints.OPEN_RAD, int(p.gripper_open_time_s * 1e9))
    add(GRIPPER_TOPIC, KINDS["gripper_command"].synth_type, iter([(cmd_stamp, k_cmd, msgs.serialize(cmd, KINDS["gripper_command"].synth_type))]))

    # microphone: info once, then chunks stamped with their first sample's time
    samples = audio_mod.microphone(spec, obj, timing, motion)
    chunks = audio_mod.encode_chunks(samples, p.audio_rate, p.audio_chunk_frames, p.audio_coding)
    k_ai = len(topics)
    bitrate = 128 if p.audio_coding == "mp3" else p.audio_rate * 16 * p.audio_channels // 1000
    ai = msgs.audio_info(p.audio_channels, p.audio_rate, p.audio_coding, bitrate)
    add(AUDIO_INFO_TOPIC, KINDS["audio_info"].synth_type, iter([(start + 500_000, k_ai, msgs.serialize(ai, KINDS["audio_info"].synth_type))]))
    k_au = len(topics)

    def audio_gen():
        for offset, payload in chunks:
            stamp = start + int(round(offset / p.audio_rate * 1e9))
            latency = int((p.audio_chunk_frames / p.audio_rate) * 1e9) + 2_000_000  # published once the chunk is full
            yield stamp + latency, k_au, msgs.serialize(msgs.audio_chunk(AUDIO_TOPIC, stamp, payload), KINDS["audio"].synth_type)

    add(AUDIO_TOPIC, KINDS["audio"].synth_type, audio_gen())

    # cameras
    rig = cameras.CameraRig(spec, obj, timing, motion)
    compressed = p.compressed
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, int(p.jpeg_quality)]
    hand_t = _stamps(p.hand_rate_hz, timing.duration_s, rng, p.rate_jitter_s)
    head_t = _stamps(p.head_rate_hz, timing.duration_s, rng, p.rate_jitter_s)
    usb = spec.rng("usb")
    hand_t = _drop_runs(hand_t, motion, p, usb, timing.duration_s)
    head_t = _drop_runs(head_t, motion, p, usb, timing.duration_s, p.head_freeze_rate_hz)
    latency = usb.uniform(*p.hand_latency_s)
    hand_topic = HAND_TOPIC + ("/compressed" if compressed else "")
    head_topic = HEAD_RGB_TOPIC + ("/compressed" if compressed else "")
    depth_topic = HEAD_DEPTH_TOPIC + ("/compressedDepth" if compressed else "")
    image_type = COMPRESSED_IMAGE if compressed else KINDS["color"].synth_type
    k_hand = len(topics)

    def hand_gen():
        for t in hand_t:
            stamp = _ns(start, t)
            rgb = rig.hand(max(float(t) - latency, 0.0))
            bgr = rgb[..., ::-1]  # the HSR hand camera publishes bgr8
            if compressed:
                msg = msgs.compressed(hand_topic, stamp, HAND_FRAME, cv2.imencode(".jpg", bgr, jpeg)[1].tobytes(), "bgr8; jpeg compressed bgr8")
            else:
                msg = msgs.image(hand_topic, stamp, HAND_FRAME, bgr, "bgr8")
            yield stamp + 25_000_000, k_hand, msgs.serialize(msg, image_type)

    add(hand_topic, image_type, hand_gen())
    k_head, k_depth = len(topics), len(topics) + 1
    topics.append((head_topic, image_type))
    topics.append((depth_topic, image_type))

    def head_gen():
        for t in head_t:
            stamp = _ns(start, t)
            rgb, depth = rig.head(float(t))
            if compressed:
                rgb_msg = msgs.compressed(head_topic, stamp, HEAD_RGB_FRAME, cv2.imencode(".jpg", rgb[..., ::-1], jpeg)[1].tobytes(), "rgb8; jpeg compressed bgr8")
                depth_msg = msgs.compressed(depth_topic, stamp, HEAD_RGB_FRAME, _encode_depth_png(depth, p.depth_png_level), "16UC1; compressedDepth png")
            else:
                rgb_msg = msgs.image(head_topic, stamp, HEAD_RGB_FRAME, rgb, "rgb8")
                depth_msg = msgs.image(depth_topic, stamp, HEAD_RGB_FRAME, depth, "16UC1")
            yield stamp + 33_000_000, k_head, msgs.serialize(rgb_msg, image_type)
            yield stamp + 34_000_000, k_depth, msgs.serialize(depth_msg, image_type)

    streams.append(head_gen())  # one generator feeds both head topics (rendered together)
    for name in extra:
        kind = KINDS[name]
        for role, candidates in kind.roles.items():
            context = SynthContext(msgs, candidates[0], start, start + int(timing.duration_s * 1e9),
                                   None if timing.failed else _ns(start, timing.release_s),
                                   None if timing.failed else _ns(start, timing.impact_s), spec.rng(f"kind/{role}"))
            add(candidates[0], kind.synth_type, _kind_stream(kind, context, len(topics)))
    return topics, streams


def _kind_stream(kind, context: SynthContext, k: int) -> Iterator:
    """An opt-in kind's synthetic messages as (receive_ns, topic_index, bytes): received 0.5 ms after their stamp."""
    for stamp, msg in kind.synth(context):
        yield stamp + 500_000, k, context.msgs.serialize(msg, kind.synth_type)


def check_extra(extra: Sequence[str]) -> tuple[str, ...]:
    """The opt-in kinds named, checked: a one-line SynthError for one the generator cannot write."""
    for name in extra:
        if name not in SYNTH_KINDS:
            raise SynthError(f"--with {name!r}: not a sensor the generator can add; choose from {', '.join(SYNTH_KINDS)}")
    return tuple(dict.fromkeys(extra))


def write_trial(spec: TrialSpec, out_dir: Path | str, fmt: str = "ros2-mcap", extra: Sequence[str] = ()) -> TrialResult:
    """Render one trial and write it as a bag in `out_dir` (with the opt-in sensors `extra`); returns what the
    manifest records."""
    out_dir = Path(out_dir)
    msgs = Messages(fmt)
    topics, streams = _message_streams(spec, msgs, check_extra(extra))
    count = 0
    with AtomicBag(out_dir, spec.trial_id, fmt) as bag:
        conns = [bag.connection(topic, msgtype) for topic, msgtype in topics]
        for t_ns, k, data in heapq.merge(*streams, key=lambda item: item[0]):
            bag.write(conns[k], t_ns, data)
            count += 1
    final = out_dir / bag_name(spec.trial_id, fmt)
    files = [final] if final.is_file() else sorted(p for p in final.rglob("*") if p.is_file())
    timing = make_timing(spec)
    truth = trial_info(spec, timing)["truth"]
    return TrialResult(
        trial_id=spec.trial_id,
        object=spec.object,
        pattern=spec.pattern,
        condition=spec.condition,
        index=spec.index,
        seed=spec.seed,
        format=fmt,
        path=final.name,
        files=[{"path": str(f.relative_to(out_dir)), "bytes": f.stat().st_size, "sha256": _sha256(f)} for f in files],
        truth=truth,
        messages=count,
    )


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(MB), b""):
            digest.update(block)
    return digest.hexdigest()


def _work(job: tuple[TrialSpec, str, str, tuple[str, ...]]) -> TrialResult:
    spec, out_dir, fmt, extra = job
    cv2.setNumThreads(1)  # one process per core already
    return write_trial(spec, out_dir, fmt, extra)


def write_json_atomic(path: Path, data: dict) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=1, sort_keys=False) + "\n").encode())


def generate_set(
    out_dir: Path | str,
    specs: Sequence[TrialSpec],
    fmt: str = "ros2-mcap",
    workers: int | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    command: str = "",
    engine: Engine | None = None,
    extra: Sequence[str] = (),
) -> dict:
    """Write every trial of `specs` into `out_dir` (in parallel: `workers` local processes, None = all cores, or
    `engine`, whose nodes must all see out_dir) and a manifest.json; returns the manifest (trials in spec order)."""
    if fmt not in FORMATS:
        raise SynthError(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}")
    out_dir = check_output_folder(out_dir, "generated bags")
    params = specs[0].params if specs else SynthParams()
    extra = check_extra(extra)
    settings = _as_json({"generator": GENERATOR_VERSION, "format": fmt, "params": asdict(params)})
    if extra:  # only then: the manifests of sets without them stay as they were
        settings["with"] = list(extra)
    earlier = earlier_manifest(out_dir)
    if earlier is not None:  # before any bag is written: a refused set changes nothing
        check_addition(out_dir / "manifest.json", earlier, specs, settings)
    out_dir.mkdir(parents=True, exist_ok=True)
    if earlier is None:
        # the settings first, with no trial yet: a run cut short leaves them, so a rerun with other settings is
        # refused (it mixed two resolutions under one id) and one with the same settings completes the set
        write_json_atomic(out_dir / "manifest.json", {
            "generator": GENERATOR_VERSION, "command": command, "format": fmt, "params": settings["params"],
            **({"with": settings["with"]} if extra else {}), "trials": [], "total_bytes": 0})
    jobs = [(spec, str(out_dir), fmt, extra) for spec in specs]
    done = []

    def step(i: int, result: TrialResult) -> None:
        done.append(i)
        if on_trial:
            on_trial(result)

    try:
        results: list[TrialResult] = run_tasks(_work, jobs, engine or Engine(workers=workers or 0), on_result=step)
    except BaseException:
        if earlier is None and not done:  # nothing written: the folder is not held to this run's settings
            (out_dir / "manifest.json").unlink(missing_ok=True)
        raise
    manifest = {"generator": GENERATOR_VERSION, "command": command, "format": fmt, "params": settings["params"],
                **({"with": settings["with"]} if extra else {}), "trials": _as_json([asdict(r) for r in results])}
    if earlier is not None:
        manifest = merged_manifest(earlier, manifest)
    manifest["total_bytes"] = sum(f["bytes"] for t in manifest["trials"] for f in t.get("files", []))
    write_json_atomic(out_dir / "manifest.json", manifest)
    return manifest


def _as_json(value):
    """`value` as it reads back from manifest.json (tuples become lists), so it compares with what was read."""
    return json.loads(json.dumps(value))


def earlier_manifest(out_dir: Path) -> dict | None:
    """The manifest.json an earlier run left in `out_dir`, or None; SynthError when it is no synth manifest."""
    path = Path(out_dir) / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = parse_json_object(path.read_bytes(), max_bytes=64 * MB)
    except (OSError, ValueError) as exc:
        raise SynthError(f"{path}: is not a readable synth manifest ({exc}); move it away or give another folder") from None
    trials = manifest.get("trials")
    if not isinstance(trials, list) or not all(isinstance(t, dict) and isinstance(t.get("trial_id"), str) for t in trials):
        raise SynthError(f"{path}: is not a synth manifest (no list of trials); move it away or give another folder")
    return manifest


def check_addition(path: Path, earlier: dict, specs: Sequence[TrialSpec], settings: dict) -> None:
    """SynthError unless `specs` can join the set of `earlier` (the manifest at `path`) without changing it:
    the same generator, format and parameters (the manifest states them once for all its trials), and no
    trial id of the set standing for another trial. The same trial again (same id, same ground truth) is
    regenerated in place: its bytes come out the same."""
    differ = [key for key in (*settings, *({"with"} & set(earlier) - set(settings))) if earlier.get(key) != settings.get(key)]
    if differ:
        named = []
        for key in differ:  # the parameters by name: "params" alone does not say what to change
            was, now = earlier.get(key), settings.get(key)
            named += ([k for k in {**was, **now} if was.get(k) != now.get(k)] if isinstance(was, dict) and isinstance(now, dict)
                      else [key])
        n = len(earlier["trials"])
        what = (f"its {n} trial(s) were generated with other settings" if n else
                "a run cut short began this set with other settings")
        raise SynthError(f"{path}: {what} ({', '.join(named)} {'differs' if len(named) == 1 else 'differ'}); give "
                         "another folder for this set, the same settings to add to it, or remove the folder to start over")
    known = {t["trial_id"]: t for t in earlier["trials"]}
    clash = [spec.trial_id for spec in specs
             if spec.trial_id in known and known[spec.trial_id].get("truth") != _as_json(_truth(spec))]
    if clash:
        raise SynthError(f"{path}: trial id {clash[0]} is already there as another trial (other ground truth, e.g. "
                         f"another --failed-fraction; {len(clash)} such ids); give another folder or another --seed")


def _truth(spec: TrialSpec) -> dict:
    return trial_info(spec, make_timing(spec))["truth"]


def merged_manifest(earlier: dict, manifest: dict) -> dict:
    """`manifest` with the earlier trials kept in their order (the ones generated again replaced in place)
    and the earlier commands kept, so the manifest still says how to regenerate every trial it lists."""
    new = {t["trial_id"]: t for t in manifest["trials"]}
    trials = [new.pop(t["trial_id"], t) for t in earlier["trials"]] + list(new.values())
    commands = [c for c in [*earlier.get("earlier_commands", []), earlier.get("command", "")]
                if c and c != manifest["command"]]
    return {**manifest, "trials": trials, **({"earlier_commands": list(dict.fromkeys(commands))} if commands else {})}
