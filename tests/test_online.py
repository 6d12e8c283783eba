"""Online detection on real generated bags: equal to offline, robust to stalls, gaps, lag and clock jumps."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from slipviz.features.dataset import assemble, load_trials
from slipviz.model.pipeline import SlipDetector
from slipviz.online import STAGES, AudioChunk, OnlineDetector, replay, replay_recording
from slipviz.online.replay import AudioStreamDecoder, _audio_format, decoded_messages
from slipviz.recordings import decoders as dec
from slipviz.recordings.bag import BagRecording
from slipviz.recordings.synth.generate import plan_trials, write_trial
from slipviz.recordings.synth.params import SynthParams
from conftest import write_bags

#: 64x48 cameras, 2.5 s: about 24 ticks a trial
PARAMS = SynthParams(width=64, height=48, duration_s=2.5, hand_rate_hz=15.0, head_rate_hz=10.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    return write_bags(tmp_path_factory.mktemp("online_bags"), 3, ["book", "metal_cup"], seed=3)


@pytest.fixture(scope="module")
def trials(bags):
    return load_trials(bags)


@pytest.fixture(scope="module")
def model(trials) -> SlipDetector:
    table = assemble(trials)
    return SlipDetector(bottleneck=8, max_epochs=2, patience=2).fit(table.features, table.features)


def _offline(trial, model):
    table = assemble([replace(trial, meta=replace(trial.meta, drop_ns=None))], None, model.modalities)
    return table, model.score_samples(table.features)


def _messages(path: Path, model) -> list:
    """Every feature message of a bag in arrival order, decoded as the replay does."""
    recording = BagRecording(path)
    try:
        roles = [r for r in ("head_rgb", "head_depth", "hand_rgb", "wrench", "audio") if recording.has(r)]
        fmt = _audio_format(recording)
        return [m for m in decoded_messages(recording, roles, AudioStreamDecoder(fmt)) if not m.empty]
    finally:
        recording.close()


def _feed(online: OnlineDetector, messages) -> list:
    ticks = []
    for m in messages:
        ticks += online.push(m.role, m.stamp_ns, m.data)
    return ticks + online.flush()


def test_online_scores_equal_offline_on_every_tick(bags, trials, model):
    result = replay_recording(bags[0], model, speed=None, keep_features=True)
    table, offline = _offline(trials[0], model)
    assert np.array_equal(result.stamps_ns, table.stamp_ns)
    np.testing.assert_allclose(result.scores, offline, rtol=1e-4, atol=1e-6)
    assert np.array_equal(result.stale, table.stale)
    for m in model.modalities:
        online = np.concatenate([t.features[m] for t in result.ticks])
        online = online.astype(np.float32) / 255.0 if online.dtype == np.uint8 else online
        np.testing.assert_allclose(online, table.features[m], rtol=1e-5, atol=1e-4)
    assert result.counters.backwards == result.counters.invalid == 0
    lat = result.latency
    assert lat["count"] == len(result.ticks) and 0 < lat["median_ms"] <= lat["p99_ms"] <= lat["max_ms"]
    assert result.alarms.dtype == bool and result.event.trial_id == result.trial_id


def test_replay_of_several_trials_and_real_time_pacing(bags, model):
    results = replay(bags[:2], model, speed=None)
    assert [len(r.ticks) for r in results] == [len(r.ticks) for r in results if r.ticks] and len(results) == 2
    # paced at 20x: a 2.5 s trial takes at least 2.4 s / 20 of wall time
    paced = replay_recording(bags[1], model, speed=20.0)
    assert paced.wall_s >= paced.bag_s / 20.0 * 0.95
    np.testing.assert_allclose(paced.scores, results[1].scores, rtol=1e-6)


def test_stalled_camera_and_audio_gap_give_scores_and_stale_flags(bags, model):
    messages = _messages(bags[0], model)
    t0 = messages[0].stamp_ns
    stall = lambda m: m.role == "hand_rgb" and t0 + 0.8e9 <= m.stamp_ns < t0 + 1.8e9  # noqa: E731
    gap = lambda m: m.role == "audio" and t0 + 0.6e9 <= m.stamp_ns < t0 + 1.0e9  # noqa: E731
    full = _feed(OnlineDetector(model, start_roles=["head_rgb"]), messages)
    online = OnlineDetector(model, start_roles=["head_rgb"])
    ticks = _feed(online, [m for m in messages if not stall(m) and not gap(m)])
    assert [t.stamp_ns for t in ticks] == [t.stamp_ns for t in full]
    assert all(np.isfinite(t.score) for t in ticks)
    stamps = np.array([t.stamp_ns for t in ticks])
    hand_stale = np.array([t.stale["hand_rgb"] for t in ticks])
    mic_stale = np.array([t.stale["mic"] for t in ticks])
    inside = (stamps >= t0 + 0.95e9) & (stamps < t0 + 1.8e9)
    assert hand_stale[inside].all() and not hand_stale[stamps >= t0 + 2.0e9].any()
    assert mic_stale[(stamps >= t0 + 0.7e9) & (stamps < t0 + 1.0e9)].all()
    assert online.counters.audio_gaps == 1
    assert not mic_stale[stamps >= t0 + 1.3e9][:-1].any()  # fresh again once the audio is back (the last tick runs past the clip)


def test_wrench_lag_is_waited_for_then_forced(bags, model):
    messages = _messages(bags[0], model)
    # the wrench arrives 150 ms late: within max_wait the ticks wait for it and stay exact
    lagged = sorted(messages, key=lambda m: m.bag_ns + (150_000_000 if m.role == "wrench" else 0))
    base = _feed(OnlineDetector(model, start_roles=["head_rgb"]), messages)
    waited = _feed(OnlineDetector(model, start_roles=["head_rgb"]), lagged)
    np.testing.assert_allclose([t.score for t in waited], [t.score for t in base], rtol=1e-6)
    # with a short max_wait the detector does not wait: ticks are forced, ft marked stale
    impatient = OnlineDetector(model, max_wait_ns=50_000_000, start_roles=["head_rgb"])
    forced = _feed(impatient, lagged)
    assert len(forced) == len(base) and impatient.counters.forced_ticks > 0
    assert any(t.forced and t.stale["ft"] for t in forced)


def test_clock_jumps_nan_and_bad_payloads_do_not_crash(bags, model):
    messages = _messages(bags[0], model)
    t0 = messages[0].stamp_ns
    online = OnlineDetector(model, start_roles=["head_rgb"])
    ticks = []
    injected = False
    for m in messages:
        ticks += online.push(m.role, m.stamp_ns, m.data)
        if not injected and m.role == "wrench" and m.stamp_ns > t0 + 1.0e9:
            injected = True
            ticks += online.push("wrench", m.stamp_ns - 300_000_000, m.data)  # backwards: dropped
            ticks += online.push("wrench", m.stamp_ns + 1_000_000, np.full(6, np.nan))  # NaN: dropped
            ticks += online.push("hand_rgb", m.stamp_ns, np.zeros((4, 4)))  # wrong shape: dropped
            ticks += online.push("wrench", m.stamp_ns + 30_000_000_000, m.data)  # one stamp 30 s ahead
    ticks += online.flush()
    c = online.counters
    assert c.backwards >= 1 and c.invalid >= 2
    # the 30 s stamp is one stream's outlier: nothing is forced or skipped, and once the
    # wrench's stamps keep coming from the old clock the stream adopts it again
    assert c.resyncs == 1 and c.skipped_ticks == 0
    assert all(np.isfinite(t.score) for t in ticks)
    stamps = np.array([t.stamp_ns for t in ticks])
    assert stamps.max() < t0 + 5e9  # the outlier did not drag the grid 30 s ahead for good
    assert len(ticks) >= 20


def test_a_whole_clock_jump_forward_reanchors(model):
    online = OnlineDetector(model, max_wait_ns=100_000_000)
    rate, t = 16_000, 1_000_000_000
    ticks = []
    image = np.zeros((48, 64, 3), np.uint8)
    depth = np.ones((48, 64), np.float32)
    for k in range(40):
        if k == 20:
            t += 60_000_000_000  # every stream jumps 60 s
        stamp = t + k * 50_000_000
        ticks += online.push("hand_rgb", stamp, image)
        ticks += online.push("head_depth", stamp, depth)
        ticks += online.push("wrench", stamp, np.arange(6.0))
        ticks += online.push("audio", stamp, AudioChunk(np.zeros((800, 1), np.float32), rate))
    ticks += online.flush()
    stamps = np.array([t.stamp_ns for t in ticks])
    assert online.counters.skipped_ticks > 500 and len(ticks) < 40
    assert np.all(np.diff(stamps) > 0) and np.all((np.diff(stamps) % 100_000_000) == 0)


def test_a_stream_that_never_starts_does_not_block(model):
    online = OnlineDetector(model, start_wait_ns=500_000_000)
    ticks = []
    for k in range(30):  # no camera at all
        stamp = 1_000_000_000 + k * 50_000_000
        ticks += online.push("wrench", stamp, np.zeros(6))
        ticks += online.push("audio", stamp, AudioChunk(np.zeros(800, np.float32), 16_000))
        ticks += online.push("head_depth", stamp, np.full((8, 8), np.nan, np.float32))  # NaN depth is "no return"
    ticks += online.flush()
    assert ticks and all(t.stale["hand_rgb"] for t in ticks)
    assert online.counters.started_without == ["hand_rgb"]


def test_pcm_stream_decoder_matches_whole_clip_decoding():
    fmt = dec.AudioFormat(channels=2, sample_rate=8000)
    pcm = (np.arange(2 * 1001, dtype=np.int16) * 7).tobytes()
    decoder = AudioStreamDecoder(fmt)
    parts = [decoder.feed(pcm[i : i + 333], 0)[1] for i in range(0, len(pcm), 333)]  # cuts through frames
    np.testing.assert_array_equal(np.concatenate(parts), dec.decode_audio([pcm], fmt))


def test_cli_replay_saves_an_rrd_with_nap_rows(bags, model, tmp_path, capsys):
    import rerun as rr
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.viz import entities as E

    rr.set_strict_mode(True)
    model_path = tmp_path / "m.slipviz"
    model.save(model_path)
    target = tmp_path / "live.rrd"
    code = run(["replay", str(bags[0]), "--model", str(model_path), "--as-fast-as-possible", "--save", str(target)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert target.exists() and "latency median" in captured.out and "false alarms per minute" in captured.out
    nap = E.detector_entity("m", "nap")
    chunks = RrdReader(target).stream().filter(content=nap, is_static=False).to_chunks()
    rows = sum(c.to_record_batch().num_rows for c in chunks)
    assert rows == len(replay_recording(bags[0], model, speed=None).ticks)
    # the live path logs what a saved review holds: one compressed frame per camera message, no decoded pixels
    from slipviz.recordings.source import open_recording

    recording = open_recording(bags[0])
    for role, blob in (("hand_rgb", "EncodedImage:blob"), ("head_depth", "EncodedDepthImage:blob")):
        batches = [c.to_record_batch() for c in
                   RrdReader(target).stream().filter(content=E.IMAGE_ENTITIES[role], is_static=False).to_chunks()]
        assert not {n for b in batches for n in b.schema.names} & {"Image:buffer", "DepthImage:buffer"}, role
        assert sum(sum(1 for v in b.column(blob).to_pylist() if v) for b in batches) == len(recording.stamps(role)), role
    # --image-scale 0.5: the live path's frames half size, still one compressed blob each
    import cv2

    half = tmp_path / "half.rrd"
    assert run(["replay", str(bags[0]), "--model", str(model_path), "--as-fast-as-possible", "--save", str(half),
                "--image-scale", "0.5"]) == 0
    full = next(recording.images("hand_rgb")).image.shape[:2]
    for role, blob in (("hand_rgb", "EncodedImage:blob"), ("head_depth", "EncodedDepthImage:blob")):
        values = [v for c in RrdReader(half).stream().filter(content=E.IMAGE_ENTITIES[role], is_static=False).to_chunks()
                  for v in c.to_record_batch().column(blob).to_pylist() if v]
        assert len(values) == len(recording.stamps(role)), role
        shapes = {cv2.imdecode(np.asarray(v[0] if isinstance(v[0], list) else v, np.uint8), cv2.IMREAD_UNCHANGED).shape[:2]
                  for v in values}
        assert shapes == {(round(full[0] / 2), round(full[1] / 2))}, (role, shapes)


def test_cli_replay_says_once_when_its_trials_run_longer_than_any_the_model_was_tuned_on(bags, model, tmp_path, capsys):
    """Three 2.5 s bags against a model whose trials ran 1.0 s: one warning line for the replay, naming the bag
    and what to do; the same model with no record of its trials' length says nothing."""
    import copy

    from slipviz.cli import run

    short = copy.deepcopy(model)
    short.training_context_ = {**(model.training_context_ or {}), "longest_trial_s": 1.0}
    short.save(tmp_path / "short.slipviz")
    model.save(tmp_path / "m.slipviz")
    assert run(["replay", *map(str, bags), "--model", str(tmp_path / "short.slipviz"), "--as-fast-as-possible"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if "never tuned on carrying that long" in line]
    assert len(lines) == 1, lines
    assert str(bags[0]) in lines[0] and re.search(r"runs 2\.\d s, longer than any trial the model was fitted and tuned "
                                                  r"on \(1\.0 s\)", lines[0]), lines[0]
    assert "train on trials as long as the robot carries" in lines[0]
    assert run(["replay", *map(str, bags), "--model", str(tmp_path / "m.slipviz"), "--as-fast-as-possible"]) == 0
    assert "never tuned" not in capsys.readouterr().err


def test_cli_bad_input_is_one_line(bags, tmp_path, capsys):
    from slipviz.cli import run

    code = run(["replay", str(bags[0]), "--model", str(tmp_path / "missing.slipviz"), "--as-fast-as-possible"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    code = run(["replay", str(bags[0]), "--model", "x", "--speed", "0"])
    assert code == 2
    capsys.readouterr()
    # both pacings given: refused, not one silently dropped (a new user's sweep); inf is no pacing of a bag either
    for args, needle in ((["--speed", "3", "--as-fast-as-possible"], "exclude each other"),
                         (["--speed", "inf"], "must be a number above 0")):
        code = run(["replay", str(bags[0]), "--model", "x", *args])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and err.count("\n") == 1 and "Traceback" not in err, err
    from slipviz.online.serve import ServeError, serve

    with pytest.raises(ServeError, match="must be a number above 0"):
        serve([bags[0]], speed=float("inf"))


def test_online_alarms_follow_the_models_policy_exactly_as_offline(bags, trials, model):
    from slipviz.model.policy import AlarmPolicy

    policy = AlarmPolicy(float(np.quantile(_offline(trials[0], model)[1], 0.5)), k=2, n=3, refractory_ticks=4)
    model.set_alarm_policy(policy, "test")
    try:
        result = replay_recording(bags[0], model, speed=None)
        table, offline = _offline(trials[0], model)
        np.testing.assert_array_equal(result.alarms, policy.alarms(result.scores))
        # the rule on the same scores gives the same pulses; scores themselves match offline to float rounding
        # (test_online_scores_equal_offline_on_every_tick), so alarms match wherever no score sits within it
        close = np.abs(offline - policy.threshold) < 1e-4
        if not close.any():
            np.testing.assert_array_equal(result.alarms, model.alarms(table.features))
        assert result.alarms.any()
    finally:
        model.set_alarm_policy(None)


def test_cli_replay_precision_float16_and_a_bad_name(bags, model, tmp_path, capsys):
    from slipviz.cli import run

    model_path = tmp_path / "m.slipviz"
    model.save(model_path)
    code = run(["replay", str(bags[0]), "--model", str(model_path), "--as-fast-as-possible", "--precision", "float16"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "latency median" in captured.out
    # a float32-trained model run at float16: said once, with what to do
    warning = [line for line in captured.err.splitlines() if "fitted on float32 scores" in line]
    assert len(warning) == 1 and "--precision float16" in warning[0], captured.err
    code = run(["replay", str(bags[0]), "--model", str(model_path), "--as-fast-as-possible", "--precision", "fp8"])
    captured = capsys.readouterr()
    assert code != 0 and "Traceback" not in captured.err
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and "fp8" in lines[0] and "int8" in lines[0], captured.err
    assert model.detector_.inference_dtype == "float32"  # the file's model, not the fixture, was switched


def test_online_causal_context_member_equals_offline(bags, trials, tmp_path):
    """A fused model with an F/T-relative-to-its-last-ticks member: saved, loaded, replayed = scored offline by trial."""
    from slipviz.features.context import relative
    from slipviz.model.contract import load_model
    from slipviz.model.fusion import FusedDetector

    # F/T alone (its features online are bit-identical to offline; MFCCs differ by float rounding): members ft, ft_rel
    table = assemble(trials, None, ("ft",))
    det = FusedDetector(("ft",), context_lag=5, context_modality="ft", seed=0, bottleneck=None, max_epochs=2,
                        patience=1, batch_size=256)
    det.fit(table.features, table.features, trial_id=table.trial_id, val_trial_id=table.trial_id)
    det.save(tmp_path / "ctx.slipviz")
    det = load_model(tmp_path / "ctx.slipviz")
    result = replay_recording(bags[0], det, speed=None)
    assert list(det.detectors_) == ["ft", "ft_rel"]
    offline = assemble([replace(trials[0], meta=replace(trials[0].meta, drop_ns=None))], None, ("ft",))
    assert np.array_equal(result.stamps_ns, offline.stamp_ns)
    rel = relative(offline.features["ft"], offline.trial_id, 5)
    assert rel[0, 0] == 0 and np.abs(rel).max() > 1.0  # the member sees F/T's change: 0 at the first tick
    # offline by trial, each row scored alone as online does (a batch differs by float rounding, which the tiny
    # members' calibration amplifies; test_fusion_product bounds that on a trained model)
    by_row = [det.member_surprises({k: v[i : i + 1] for k, v in offline.features.items()}, relative_rows=rel[i : i + 1])
              for i in range(len(rel))]
    for name in det.detectors_:
        np.testing.assert_allclose([t.members[name] for t in result.ticks], [s[name][0] for s in by_row],
                                   rtol=1e-5, atol=1e-5, err_msg=name)
    offline_scores = np.array([det.fuse(s)[0] for s in by_row])
    np.testing.assert_allclose(result.scores, offline_scores, rtol=1e-5, atol=1e-5)
    assert det.alarm_policy_ is None  # the paper's rule: every tick over the threshold
    np.testing.assert_array_equal(result.alarms, offline_scores > det.threshold_)
    # the batch path agrees on every tick that float rounding cannot flip: farther from the threshold than the batch
    # scores are from the row-by-row ones (a validation row's batch score can be the threshold itself, its quantile)
    batch = det.score_samples(offline.features, trial_id=offline.trial_id)
    far = np.abs(offline_scores - det.threshold_) > np.abs(batch - offline_scores).max()
    assert far.sum() >= len(far) - 2
    np.testing.assert_array_equal(result.alarms[far], det.alarms(offline.features, offline.trial_id)[far])
    # and the offline batch path agrees on the context member's input, the part this detector adds
    stream = det.history_stream()
    pushed = [stream.push({m: v[i : i + 1] for m, v in offline.features.items()})["relative_rows"] for i in range(len(rel))]
    np.testing.assert_allclose(np.concatenate(pushed), rel, rtol=1e-6, atol=1e-5)


def test_mfcc_computed_ahead_equals_the_one_computed_at_its_tick():
    """AudioStream.prepare: rows computed as soon as a window arrives, then gaps and NaN after it: the same rows."""
    from slipviz.features.modalities import MODALITIES, OnlineContext

    rate, t0, tick = 16_000, 1_000_000_000, 100_000_000
    ahead, plain = (MODALITIES["mic"].online_stream(OnlineContext(), 150_000_000) for _ in range(2))
    rng = np.random.default_rng(0)
    chunk = rate // 20  # 50 ms chunks
    stamps = [t0 + i * 50_000_000 for i in range(30)]
    stamps[12:] = [s + 200_000_000 for s in stamps[12:]]  # a 200 ms gap: zero-filled, stale windows
    rows, taken, used = [], t0 + tick, 0
    for i, stamp in enumerate(stamps):
        samples = rng.uniform(-0.5, 0.5, chunk).astype(np.float32)
        if i == 20:
            samples[100:200] = np.nan
        for stream in (ahead, plain):
            assert stream.accept(stamp, AudioChunk(samples, rate))
        while plain.ready(taken) and i % 3 == 0:  # the ticks are emitted every third chunk, late
            rows.append((ahead.row(taken), plain.row(taken)))
            taken += tick
            for stream in (ahead, plain):
                stream.prune(taken)
        ahead.prepare(taken)
        used += len(ahead.ahead)
    assert used > 0 and len(rows) > 10
    for (a, a_stale), (p, p_stale) in rows:
        assert np.array_equal(a, p) and a_stale == p_stale
    assert any(stale for (_, stale), _ in rows) and not all(stale for (_, stale), _ in rows)


def test_ticks_one_push_completes_are_scored_together_as_one_by_one(bags, model):
    """A stalled camera's waiting ticks come out of one push: scored in one call, the same ticks, scores and alarms."""
    messages = _messages(bags[0], model)
    t0 = messages[0].stamp_ns
    stalled = [m for m in messages if not (m.role == "hand_rgb" and t0 + 0.8e9 <= m.stamp_ns < t0 + 1.05e9)]
    together = OnlineDetector(model, start_roles=["head_rgb"])
    apart = OnlineDetector(model, start_roles=["head_rgb"], batch_ticks=False)
    batches, ticks, alone = [], [], []
    for m in stalled:
        out = together.push(m.role, m.stamp_ns, m.data)
        batches.append(len(out))
        ticks += out
        alone += apart.push(m.role, m.stamp_ns, m.data)
    ticks += together.flush()
    alone += apart.flush()
    assert max(batches) >= 2  # the stall made one push complete several ticks
    assert [t.stamp_ns for t in ticks] == [t.stamp_ns for t in alone]
    np.testing.assert_allclose([t.score for t in ticks], [t.score for t in alone], rtol=1e-5, atol=1e-6)
    assert [t.alarm for t in ticks] == [t.alarm for t in alone] and [t.stale for t in ticks] == [t.stale for t in alone]
    assert together.counters == apart.counters
    for t in ticks:  # every tick's latency is split into the stages, which add up to it
        assert list(t.stages) == list(STAGES) and all(v >= 0 for v in t.stages.values())
        assert sum(t.stages.values()) == t.latency_ns


def test_frames_decoded_after_the_ticks_they_complete_give_the_same_ticks(bags, model):
    """LazyPayload frames: ticks before a frame's stamp come out first, a tick at its stamp still takes it."""
    from slipviz.online.detector import LazyPayload
    from slipviz.recordings.profile import IMAGE_ROLES

    messages = _messages(bags[0], model)
    first = {}
    for m in messages:
        first.setdefault(m.role, m.stamp_ns)
    from slipviz.features.modalities import GRID_LEAD_NS

    t0 = max(first[r] + GRID_LEAD_NS.get(r, 0) for r in ("head_rgb", "head_depth", "hand_rgb", "wrench", "audio"))
    # one hand frame stamped exactly on a tick: that tick takes it, so it must be decoded before that tick
    hands = [i for i, m in enumerate(messages) if m.role == "hand_rgb"]
    k = next(j for j in range(1, len(hands) - 1) if messages[hands[j]].stamp_ns > t0 + 1_000_000_000)
    on_tick = t0 + -(-(messages[hands[k - 1]].stamp_ns + 1 - t0) // 100_000_000) * 100_000_000
    assert on_tick < messages[hands[k + 1]].stamp_ns
    frame = replace(messages[hands[k]], stamp_ns=on_tick)
    # the hand camera stalls for 250 ms before it and that frame comes late, after every other stream has passed
    # its stamp: it completes the ticks waiting for it, the last of them its own
    stalled = {i for i in hands if on_tick - 250_000_000 < messages[i].stamp_ns < on_tick} | {hands[k]}
    kept = [m for i, m in enumerate(messages[: hands[k + 1]]) if i not in stalled]
    messages = kept + [frame] + messages[hands[k + 1] :]
    bad = next(i for i, m in enumerate(messages) if m.role == "hand_rgb" and m.stamp_ns > on_tick + 200_000_000)

    def lazy(i, m):
        if m.role not in IMAGE_ROLES:
            return m.data
        return LazyPayload(lambda: None) if i == bad else LazyPayload(lambda data=m.data: data)

    eager = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True)
    late = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True)
    a, b = [], []
    for i, m in enumerate(messages):
        a += eager.push(m.role, m.stamp_ns, None if i == bad else m.data)
        out = late.push(m.role, m.stamp_ns, lazy(i, m))
        if m is frame:
            assert len(out) >= 2 and out[-1].stamp_ns == on_tick  # ticks before its stamp, then its own
        b += out
    a, b = a + eager.flush(), b + late.flush()
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b] and on_tick in [t.stamp_ns for t in b]
    # scored in other batches ([..., on_tick] at once when eager): float rounding, the tolerance of online vs offline
    np.testing.assert_allclose([t.score for t in b], [t.score for t in a], rtol=1e-4, atol=1e-6)
    for x, y in zip(a, b):
        assert x.alarm == y.alarm and x.stale == y.stale and x.forced == y.forced
        for m in model.modalities:
            assert np.array_equal(x.features[m], y.features[m]), (x.stamp_ns, m)
    # which push scores a stalled tick or integrates a frame ahead differs (the undecodable frame's push emits ticks when lazy), not what
    ahead = lambda c: replace(c, speculated_ticks=0, speculations_used=0, blocks_ahead=0, blocks_used=0, blocks_at_tick=0)  # noqa: E731
    assert ahead(late.counters) == ahead(eager.counters) and late.counters.invalid == 1


def _ticks_with_and_without_scoring_ahead(model, messages):
    ahead = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True)
    plain = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True, speculate_after_ns=None)
    a, b = _feed(ahead, messages), _feed(plain, messages)
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b]
    np.testing.assert_allclose([t.score for t in a], [t.score for t in b], rtol=1e-5, atol=1e-6)
    assert [(t.stale, t.forced) for t in a] == [(t.stale, t.forced) for t in b]
    # every tick over the threshold is an alarm (no policy), in both. Not compared tick by tick: this small model's
    # quantile threshold equals many ticks' scores, so float rounding decides those
    assert getattr(model, "alarm_policy_", None) is None
    for ticks in (a, b):
        assert [t.alarm for t in ticks] == [t.score > model.threshold_ for t in ticks]
    assert plain.counters.speculated_ticks == 0
    return ahead.counters


def test_ticks_waiting_on_a_stalled_camera_are_scored_ahead_and_equal(bags, model):
    """Dropped frames (never delivered): the waiting ticks are scored while the camera is overdue, and those scores are
    the ones emitted; frames that come late instead (stamped before a waiting tick) make it be scored afresh."""
    messages = _messages(bags[0], model)
    t0 = messages[0].stamp_ns
    in_stall = lambda m: m.role == "hand_rgb" and t0 + 0.8e9 <= m.stamp_ns < t0 + 1.05e9  # noqa: E731
    dropped = _ticks_with_and_without_scoring_ahead(model, [m for m in messages if not in_stall(m)])
    assert dropped.speculated_ticks >= 1 and dropped.speculations_used == dropped.speculated_ticks
    # the same frames held back and delivered in a burst just before the first one after them (a transport stall,
    # within max_wait): every tick scored ahead on the frame before them finds a newer frame at completion
    resume = next(m.bag_ns for m in messages if m.role == "hand_rgb" and m.stamp_ns >= t0 + 1.05e9)
    late = sorted(messages, key=lambda m: resume - 1 if in_stall(m) else m.bag_ns)
    delayed = _ticks_with_and_without_scoring_ahead(model, late)
    assert delayed.speculated_ticks >= 1 and delayed.speculations_used < delayed.speculated_ticks
    # a healthy recording: no stream is ever overdue, nothing is scored ahead
    assert _ticks_with_and_without_scoring_ahead(model, messages).speculated_ticks == 0


def test_camera_frames_integrated_ahead_give_the_same_ticks(bags, model):
    """Each camera's conv branch runs once a frame has arrived (not at the tick that takes it): same ticks and scores."""
    messages = _messages(bags[0], model)
    ahead = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True)
    plain = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True, integrate_ahead=False)
    a, b = _feed(ahead, messages), _feed(plain, messages)
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b]
    np.testing.assert_allclose([t.score for t in a], [t.score for t in b], rtol=1e-5, atol=1e-6)
    assert [t.stale for t in a] == [t.stale for t in b]
    # most ticks find both camera blocks ready; the 15 Hz hand / 10 Hz head cameras skip few frames a tick
    assert ahead.counters.blocks_used >= len(a) and ahead.counters.blocks_ahead >= ahead.counters.blocks_used // 2
    assert plain.counters.blocks_ahead == plain.counters.blocks_used == 0
    # the blocks are the model's own: scoring a tick's rows with them equals scoring the rows
    rows = {m: np.concatenate([t.features[m] for t in a]) for m in model.modalities}
    blocks = {m: model.integrated_block(m, rows[m]) for m in model.image_modalities_}
    np.testing.assert_allclose(model.score_samples(rows, integrated=blocks), model.score_samples(rows), rtol=1e-6)


def test_frames_are_integrated_ahead_for_every_tick_a_lagging_microphone_holds_back(bags, model):
    """The microphone's chunks arrive 0.35 s late (a chunked stream holds the grid back): each camera frame is still
    integrated when it arrives, for whichever pending tick will take it, not at the tick its chunk completes."""
    messages = _messages(bags[0], model)
    late = sorted(messages, key=lambda m: m.bag_ns + (350_000_000 if m.role == "audio" else 0))
    ahead = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True)
    plain = OnlineDetector(model, start_roles=["head_rgb"], keep_features=True, integrate_ahead=False)
    a, b = _feed(ahead, late), _feed(plain, late)
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b] and len(a) > 20
    np.testing.assert_allclose([t.score for t in a], [t.score for t in b], rtol=1e-5, atol=1e-6)
    # integrated for the next tick only, most of them were worked inside a tick's score (42 of 48 here)
    assert ahead.counters.blocks_at_tick <= 0.1 * ahead.counters.blocks_ahead, ahead.counters
    assert ahead.counters.blocks_ahead > 0 and plain.counters.blocks_ahead == 0


@pytest.fixture(scope="module")
def camera_hybrid(trials):
    from slipviz.engine import one_thread
    from slipviz.model.fusion import FusedDetector

    mods = ("hand_rgb", "ft")
    table = assemble(trials, None, mods)
    normal = table.label == 0
    with one_thread():
        return FusedDetector(mods, seed=0, learned=dict(max_iter=20, min_samples_leaf=5), bottleneck=None, max_epochs=2,
                             patience=1, batch_size=256).fit(
            {m: v[normal] for m, v in table.features.items()}, {m: v[normal] for m, v in table.features.items()},
            trial_id=table.trial_id[normal], val_trial_id=table.trial_id[normal],
            labelled_features=table.features, labelled_label=table.label, labelled_trial_id=table.trial_id)


def test_a_camera_hybrids_frames_are_worked_ahead_with_the_same_scores(bags, trials, camera_hybrid):
    """A hybrid's camera frames: the hand_rgb member's whole score, early's branch and the learned member's branch
    means computed when the frame arrives; every tick's score and member surprises equal those of the same ticks
    with everything computed at the tick, and the tick runs neither the hand_rgb member nor a conv branch."""
    from slipviz.engine import one_thread

    det = camera_hybrid
    with one_thread():
        assert det.kind_ == "hybrid" and det.image_modalities_ == ("hand_rgb",)
        block = det.integrated_block("hand_rgb", assemble(trials, None, det.modalities).features["hand_rgb"][:3])
        assert set(block) == {"hand_rgb", "early", "learned"} and block["hand_rgb"].shape == (3,)
        messages = _messages(bags[0], det)
        ahead = OnlineDetector(det, start_roles=["head_rgb"], batch_ticks=False)
        plain = OnlineDetector(det, start_roles=["head_rgb"], batch_ticks=False, integrate_ahead=False)
        hand = det.detectors_["hand_rgb"]
        calls = []
        real_score = hand.score_samples
        hand.score_samples = lambda *a, **k: calls.append(1) or real_score(*a, **k)
        try:
            a = _feed(ahead, messages)
            at_ticks = len(calls)
            b = _feed(plain, messages)
        finally:
            del hand.score_samples
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b] and len(a) > 20
    np.testing.assert_array_equal([t.score for t in a], [t.score for t in b])
    for x, y in zip(a, b):
        assert x.members == y.members and set(x.members) == set(det.detectors_)
    # the hand member ran once per frame a tick took (as it arrived), the plain detector once per tick
    assert ahead.counters.blocks_ahead >= ahead.counters.blocks_used // 2 and at_ticks <= ahead.counters.blocks_ahead + 3
    assert len(calls) - at_ticks == len(b) and plain.counters.blocks_ahead == 0


def test_a_hybrids_widest_member_scores_on_the_worker_thread_with_the_same_scores(bags, camera_hybrid):
    """With `parallel_members` (opt-in) the member with the widest input (early: camera + F/T) scores on the shared
    worker thread at each tick while the others score on the caller's; every score and member surprise equals the
    one-thread detector's (the default)."""
    import threading

    from slipviz.engine import one_thread

    det = camera_hybrid
    widest = max((n for n in det.detectors_ if n != "learned"), key=lambda n: det.detectors_[n].n_features_in_)
    assert widest == "early"
    threads: dict[str, set[str]] = {name: set() for name in det.detectors_}
    for name, member in det.detectors_.items():
        member.score_samples = (lambda real, name: lambda *a, **k: threads[name].add(threading.current_thread().name)
                                or real(*a, **k))(member.score_samples, name)
    try:
        with one_thread():
            messages = _messages(bags[0], det)
            a = _feed(OnlineDetector(det, start_roles=["head_rgb"], parallel_members=True), messages)
            seen = {name: set(v) for name, v in threads.items()}
            b = _feed(OnlineDetector(det, start_roles=["head_rgb"]), messages)  # the default: one thread
    finally:
        for member in det.detectors_.values():
            del member.score_samples
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b] and len(a) > 20
    np.testing.assert_array_equal([t.score for t in a], [t.score for t in b])
    assert [t.members for t in a] == [t.members for t in b] and [t.alarm for t in a] == [t.alarm for t in b]
    main = threading.current_thread().name
    assert seen["early"] == {"slipviz-member_0"} and seen["ft"] == seen["learned"] == {main}, seen
    assert threads["early"] == {"slipviz-member_0", main}  # the one-thread detector: early on the caller's too


def test_a_learned_detectors_camera_means_are_worked_ahead_with_the_same_scores(bags, trials):
    """A learned detector alone on a camera: each frame's branch means computed as it arrives feed its windows;
    the scores equal those with the means computed at the tick."""
    from slipviz.engine import one_thread
    from slipviz.model.learned import LearnedDetector

    mods = ("hand_rgb", "ft")
    table = assemble(trials, None, mods)
    normal = table.label == 0
    with one_thread():
        det = LearnedDetector(mods, max_iter=20, min_samples_leaf=5).fit(
            table.features, table.label, trial_id=table.trial_id,
            val_features={m: v[normal] for m, v in table.features.items()}, val_trial_id=table.trial_id[normal])
        assert det.image_modalities_ == ("hand_rgb",)
        messages = _messages(bags[0], det)
        ahead = OnlineDetector(det, start_roles=["head_rgb"], batch_ticks=False)
        plain = OnlineDetector(det, start_roles=["head_rgb"], batch_ticks=False, integrate_ahead=False)
        a, b = _feed(ahead, messages), _feed(plain, messages)
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b] and len(a) > 20
    np.testing.assert_array_equal([t.score for t in a], [t.score for t in b])
    assert ahead.counters.blocks_ahead >= ahead.counters.blocks_used // 2 > 0 and plain.counters.blocks_used == 0


def test_a_hybrids_stalled_ticks_are_scored_ahead_on_a_fork_of_its_history(bags, camera_hybrid):
    """A model with history (the learned member's windows) scores a tick waiting on a stalled camera ahead, on a fork
    of the trial's history: dropped frames -> those scores are emitted; frames that come late -> the ticks scored
    ahead on the older frame, and every later one (their history moved), are scored afresh. Equal either way."""
    from slipviz.engine import one_thread

    messages = _messages(bags[0], camera_hybrid)
    t0 = messages[0].stamp_ns
    in_stall = lambda m: m.role == "hand_rgb" and t0 + 0.8e9 <= m.stamp_ns < t0 + 1.05e9  # noqa: E731
    resume = next(m.bag_ns for m in messages if m.role == "hand_rgb" and m.stamp_ns >= t0 + 1.05e9)
    late = sorted(messages, key=lambda m: resume - 1 if in_stall(m) else m.bag_ns)
    for case, feed in (("dropped", [m for m in messages if not in_stall(m)]), ("late", late)):
        with one_thread():
            ahead = OnlineDetector(camera_hybrid, start_roles=["head_rgb"], batch_ticks=False)
            plain = OnlineDetector(camera_hybrid, start_roles=["head_rgb"], batch_ticks=False, speculate_after_ns=None)
            a, b = _feed(ahead, feed), _feed(plain, feed)
        assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b], case
        np.testing.assert_array_equal([t.score for t in a], [t.score for t in b], err_msg=case)
        assert [t.members for t in a] == [t.members for t in b] and [t.alarm for t in a] == [t.alarm for t in b]
        assert ahead.counters.speculated_ticks >= 1 and plain.counters.speculated_ticks == 0, case
        if case == "dropped":
            assert ahead.counters.speculations_used == ahead.counters.speculated_ticks
        else:
            assert ahead.counters.speculations_used < ahead.counters.speculated_ticks


def test_an_integrated_block_of_the_wrong_shape_is_one_line(model):
    from slipviz.features.modalities import modality
    from slipviz.model.errors import ModelError

    rows = {m: np.zeros((2, *modality(m).row_shape()), np.float32) for m in model.modalities}
    with pytest.raises(ModelError, match=r"integrated block of 'hand_rgb' has shape \(2, 5\), expected \(2, 1024\)"):
        model.score_samples(rows, integrated={"hand_rgb": np.zeros((2, 5), np.float32)})


def test_a_fused_models_stalled_ticks_scored_ahead_keep_every_members_surprise(bags, trials):
    """Late fusion (no context): a tick scored ahead carries its members' surprises to the emitted tick."""
    from slipviz.model.fusion import FusedDetector

    table = assemble(trials, None, ("hand_rgb", "ft"))
    det = FusedDetector(("hand_rgb", "ft"), seed=0, bottleneck=None, max_epochs=2, patience=1, batch_size=256)
    det.fit(table.features, table.features)
    messages = _messages(bags[0], det)
    t0 = messages[0].stamp_ns
    stalled = [m for m in messages if not (m.role == "hand_rgb" and t0 + 0.8e9 <= m.stamp_ns < t0 + 1.05e9)]
    ahead = OnlineDetector(det, start_roles=["head_rgb"])
    # against ticks scored one by one, as a tick scored ahead is: a batch rounds otherwise, which the tiny members'
    # tail calibration amplifies to ~1e-4 of the fused score
    plain = OnlineDetector(det, start_roles=["head_rgb"], speculate_after_ns=None, batch_ticks=False)
    a, b = _feed(ahead, stalled), _feed(plain, stalled)
    # fused: each frame's members' part (the hand_rgb member's whole score, early's branch) computed as it arrives
    assert ahead.counters.speculations_used >= 1 and ahead.counters.blocks_ahead >= 1
    assert [t.stamp_ns for t in a] == [t.stamp_ns for t in b]
    np.testing.assert_allclose([t.score for t in a], [t.score for t in b], rtol=1e-5, atol=1e-6)
    for x, y in zip(a, b):
        assert list(x.members) == list(y.members) == list(det.detectors_)
        np.testing.assert_allclose(list(x.members.values()), list(y.members.values()), rtol=1e-5, atol=1e-6)
