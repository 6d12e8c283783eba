"""The synthetic trial generator: real bags written with rosbags, read back with AnyReader and the project reader."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from slipviz.cli import run
from slipviz.recordings.synth import audio, cameras, forcetorque
from slipviz.recordings.synth.generate import SynthError, generate_set, plan_trials, write_trial
from slipviz.recordings.synth.params import SynthParams, TrialSpec
from slipviz.recordings.synth.scene import OBJECT_MODELS, make_motion, make_timing
from slipviz.recordings.synth.writer import AtomicBag, bag_name
from slipviz.recordings.typestore import TRIAL_INFO_TOPIC, ros2_typestore
from slipviz.recordings.types import CONDITIONS, OBJECTS, PATTERNS

TINY = SynthParams(width=64, height=48, duration_s=2.0)


def _spec(obj="book", pattern="forward", condition="standing", index=0, seed=7, failed=False, params=TINY) -> TrialSpec:
    return TrialSpec(obj, pattern, condition, index=index, seed=seed, failed=failed, params=params)


def _bag_paths(out: Path, trial_id: str, fmt: str) -> list[Path]:
    return [out / bag_name(trial_id, fmt)]


def _read_all(paths: list[Path]) -> list[tuple[str, str, int, bytes]]:
    with AnyReader(paths, default_typestore=ros2_typestore()) as reader:
        return [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]


def test_plan_is_balanced_and_ids_are_stable():
    specs = plan_trials(24, seed=3, failed_fraction=1 / 12)
    assert len({s.trial_id for s in specs}) == 24
    assert set(Counter(s.object for s in specs).values()) == {3}
    assert set(Counter(s.pattern for s in specs).values()) == {6}
    assert set(Counter(s.condition for s in specs).values()) == {8}
    assert sum(s.failed for s in specs) == 2
    assert specs[0].trial_id == f"{specs[0].object}-{specs[0].pattern}-{specs[0].condition}-000-s3"
    full = plan_trials(960)
    assert len(set((s.object, s.pattern, s.condition) for s in full)) == 96
    assert max(s.index for s in full) == 9
    with pytest.raises(SynthError, match="unknown object"):
        plan_trials(2, objects=["teapot"])


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "ros2-sqlite3"])
def test_formats_open_with_anyreader_with_expected_topics_and_rates(tmp_path, fmt):
    spec = _spec(condition="disturbance")
    result = write_trial(spec, tmp_path, fmt)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    messages = _read_all(_bag_paths(tmp_path, spec.trial_id, fmt))
    assert len(messages) == result.messages
    types = {topic: msgtype for topic, msgtype, _, _ in messages}
    assert types == {
        TRIAL_INFO_TOPIC: "std_msgs/msg/String",
        "/hsrb/wrist_wrench/raw": "geometry_msgs/msg/WrenchStamped",
        "/hsrb/joint_states": "sensor_msgs/msg/JointState",
        "/hsrb/gripper_controller/command": "trajectory_msgs/msg/JointTrajectory",
        "/audio/audio_info": "audio_common_msgs/msg/AudioInfo",
        "/audio/audio_stamped": "audio_common_msgs/msg/AudioDataStamped",
        "/hsrb/hand_camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/hsrb/head_rgbd_sensor/rgb/image_rect_color/compressed": "sensor_msgs/msg/CompressedImage",
        "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw/compressedDepth": "sensor_msgs/msg/CompressedImage",
    }
    stamps = defaultdict(list)
    for topic, _, t, _ in messages:
        stamps[topic].append(t)
    duration = make_timing(spec).duration_s
    for topic, rate in (("/hsrb/wrist_wrench/raw", 100), ("/hsrb/joint_states", 50)):
        assert abs(len(stamps[topic]) / duration - rate) < 0.1 * rate, topic
    # the USB cameras drop runs of frames while the base drives: fewer, never more
    assert 0.4 * 30 < len(stamps["/hsrb/hand_camera/image_raw/compressed"]) / duration < 1.1 * 30
    ts = [t for _, _, t, _ in messages]
    assert ts == sorted(ts) and ts[0] >= spec.start_ns
    assert 1_577_836_800 < spec.start_ns / 1e9 < 1_640_995_200  # a 2020-ish clock


def test_same_seed_gives_byte_identical_bags_other_seed_differs(tmp_path):
    spec = _spec(condition="moving")
    a = write_trial(spec, tmp_path / "a", "ros2-mcap")
    b = write_trial(spec, tmp_path / "b", "ros2-mcap")
    assert [f["sha256"] for f in a.files] == [f["sha256"] for f in b.files]
    c = write_trial(_spec(condition="moving", seed=8), tmp_path / "c", "ros2-mcap")
    assert a.files[0]["sha256"] != c.files[0]["sha256"]
    # and worker count does not matter
    specs = plan_trials(2, seed=1, params=TINY)
    m1 = generate_set(tmp_path / "w1", specs, "ros1", workers=1)
    m2 = generate_set(tmp_path / "w2", specs, "ros1", workers=2)
    assert [t["files"] for t in m1["trials"]] == [t["files"] for t in m2["trials"]]


def _weight_step(obj: str, failed=False, condition="standing") -> tuple[float, float]:
    """(mean drop of fx, the gravity axis of the hand frame, after release in N; pre-release std of fx)."""
    spec = _spec(obj, condition=condition, failed=failed, params=SynthParams())
    timing, motion = make_timing(spec), make_motion(spec, make_timing(spec))
    t = np.arange(0.0, timing.duration_s, 0.01)
    values = forcetorque.wrench(spec, OBJECT_MODELS[obj], timing, motion, t)
    norm = values[:, 0]
    before = norm[(t > timing.release_s - 1.0) & (t < timing.release_s)]
    after = norm[t > timing.release_s + 0.15]
    return float(before.mean() - after.mean()), float(before.std())


def test_ft_step_on_release_scales_with_weight():
    steps = {obj: _weight_step(obj)[0] for obj in ("eraser", "book", "plastic_bottle")}
    for obj, step in steps.items():  # the load's weight leaves the sensor (within sensor tilt and noise)
        assert step == pytest.approx(OBJECTS[obj] / 1000 * 9.81, abs=0.12), obj
    step, noise = _weight_step("eraser")
    assert step < 2 * noise + 0.05  # a 10 g eraser is nearly invisible
    _, noise_moving = _weight_step("book", condition="moving")
    assert noise_moving > 2 * _weight_step("book")[1]  # motion inertia masks the step


def test_failed_trial_keeps_most_of_the_load():
    step, _ = _weight_step("plastic_bottle", failed=True)
    assert step < 0.25 * OBJECTS["plastic_bottle"] / 1000 * 9.81


def _mic(spec):
    timing = make_timing(spec)
    samples = audio.microphone(spec, OBJECT_MODELS[spec.object], timing, make_motion(spec, timing))
    return samples[:, 0], spec.params.audio_rate, timing


def test_audio_impact_is_after_release_and_scales_by_object():
    loudness = {}
    for obj in ("book", "furry_toy"):
        mono, rate, timing = _mic(_spec(obj))
        hop = rate // 100
        energy = np.array([np.sqrt(np.mean(mono[i : i + hop] ** 2)) for i in range(0, len(mono) - hop, hop)])
        peak_s = int(np.argmax(energy)) * hop / rate
        if obj == "book":
            assert timing.release_s < peak_s and abs(peak_s - timing.impact_s) < 0.03
            assert 0.3 < timing.impact_s - timing.release_s < 0.45  # sqrt(2h/g) from ~0.7 m
            assert timing.impact_s < timing.duration_s
        loudness[obj] = energy[int(timing.impact_s * 100) : int(timing.impact_s * 100) + 5].max()
    assert loudness["book"] > 10 * loudness["furry_toy"]
    mono, rate, timing = _mic(_spec("book", failed=True))
    late = mono[int((timing.gripper_open_s + 0.35) * rate) :]
    assert np.abs(late).max() < 0.1  # no impact when the object stays in the gripper


def test_images_change_when_the_object_falls():
    spec = _spec("book", condition="standing", params=SynthParams(width=64, height=48))
    timing = make_timing(spec)
    rig = cameras.CameraRig(spec, OBJECT_MODELS["book"], timing, make_motion(spec, timing))
    t0, t1, t2 = timing.release_s - 0.5, timing.release_s - 0.1, timing.release_s + 0.25
    hand = [rig.hand(t).astype(float) for t in (t0, t1, t2)]
    heads = [rig.head(t) for t in (t0, t1, timing.impact_s + 0.02)]
    assert np.abs(hand[2] - hand[1]).mean() > 5 * np.abs(hand[1] - hand[0]).mean()
    rgb = [h[0].astype(float) for h in heads]
    assert np.abs(rgb[2] - rgb[1]).mean() > 3 * np.abs(rgb[1] - rgb[0]).mean()
    depth = heads[2][1]
    assert depth.dtype == np.uint16 and (depth == 0).any() and 500 < np.median(depth[depth > 0]) < 4000


def test_round_trip_through_the_project_reader(tmp_path):
    from slipviz.recordings.source import open_recording

    spec = _spec("metal_cup", condition="disturbance", failed=False)
    write_trial(spec, tmp_path, "ros1")
    rec = open_recording(tmp_path / bag_name(spec.trial_id, "ros1"))
    timing = make_timing(spec)
    assert rec.meta.trial_id == spec.trial_id and rec.meta.object == "metal_cup"
    assert rec.meta.truth["release_s"] == pytest.approx(timing.release_s, abs=1e-5)
    assert rec.meta.drop_ns == pytest.approx(spec.start_ns + timing.gripper_open_s * 1e9, abs=2e6)
    assert {"head_rgb", "head_depth", "hand_rgb", "wrench", "audio", "joint_states", "gripper_command"} <= set(rec.streams)
    assert rec.warnings == []
    clip = rec.audio()
    assert clip.rate == 16000 and abs(clip.duration_s - timing.duration_s) < 0.1
    frame = next(rec.images("hand_rgb"))
    assert frame.image.shape == (48, 64, 3)


def test_raw_images_and_mp3_audio(tmp_path):
    from slipviz.recordings.source import open_recording

    params = SynthParams(width=64, height=48, duration_s=2.0, compressed=False, audio_coding="mp3")
    spec = _spec(params=params)
    write_trial(spec, tmp_path, "ros2-sqlite3")
    rec = open_recording(tmp_path / spec.trial_id)
    assert rec.streams["hand_rgb"].topic == "/hsrb/hand_camera/image_raw"
    depth = next(rec.images("head_depth"))
    assert depth.encoding == "16UC1" and depth.image.dtype == np.float32
    clip = rec.audio()
    assert abs(clip.duration_s - make_timing(spec).duration_s) < 0.2


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with AtomicBag(tmp_path, "broken", "ros2-mcap") as bag:
            bag.connection("/x", "std_msgs/msg/String")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_cli_writes_bags_and_manifest(tmp_path, capsys):
    out = tmp_path / "set"
    code = run(["synth", str(out), "--trials", "2", "--resolution", "64x48", "--duration", "2", "--workers", "1", "--format", "ros1", "--seed", "4"])
    assert code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["trials"]) == 2 and manifest["format"] == "ros1"
    for trial in manifest["trials"]:
        for f in trial["files"]:
            assert (out / f["path"]).stat().st_size == f["bytes"]
    assert run(["synth", str(out), "--format", "ros3"]) == 2
    assert run(["synth", str(out), "--resolution", "big"]) == 2
    assert run(["synth", str(out), "--conditions", "raining"]) == 2
    assert "Traceback" not in capsys.readouterr().err


#: the float environment recordings/demo was generated in (recordings/README.md): numpy's AVX2 kernels on x86
GENERATOR_FLOAT_ENV = ({"NPY_DISABLE_CPU_FEATURES": "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"}
                       if platform.machine().lower() in ("x86_64", "amd64") else {})

def test_committed_demo_set_matches_the_generator(tmp_path):
    from slipviz.recordings.synth.generate import DEMO_FORMAT, demo_plan

    manifest_path = Path(__file__).resolve().parents[1] / "recordings" / "demo" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    specs = demo_plan()
    assert [t["trial_id"] for t in manifest["trials"]] == [s.trial_id for s in specs]
    assert {t["object"] for t in manifest["trials"]} == set(OBJECTS)
    assert {t["pattern"] for t in manifest["trials"]} == set(PATTERNS)
    assert {t["condition"] for t in manifest["trials"]} == set(CONDITIONS)
    assert manifest["total_bytes"] < 26e6
    # in a fresh process pinned to the float kernels the set was generated with (numpy's AVX-512 kernels of
    # exp, power, log ... differ in the last bit from its AVX2 ones, and those bits reach F/T, joints, audio, depth)
    script = ("import json, sys; from slipviz.recordings.synth.generate import DEMO_FORMAT, demo_plan, write_trial; "
              "print(json.dumps(write_trial(demo_plan()[0], sys.argv[1], DEMO_FORMAT).files))")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True,
                          env={**os.environ, **GENERATOR_FLOAT_ENV}, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == manifest["trials"][0]["files"]  # byte-identical bags


def test_one_lab_per_set_small_per_trial_changes():
    """Trials of a set share the room (the paper recorded in one lab); another seed is another room."""
    params = SynthParams(width=64, height=48)

    def head(obj, index, seed):
        spec = _spec(obj, condition="standing", index=index, seed=seed, params=params)
        timing = make_timing(spec)
        rig = cameras.CameraRig(spec, OBJECT_MODELS[obj], timing, make_motion(spec, timing))
        return rig.head(1.0)[0][:14].astype(float)  # the wall band above the arm and object

    same_set = np.abs(head("book", 0, 7) - head("cookies", 1, 7)).mean()
    other_set = np.abs(head("book", 0, 7) - head("book", 0, 8)).mean()
    assert other_set > 3 * same_set


def test_light_objects_cling_and_fall_slower():
    from slipviz.recordings.synth.scene import fall_time

    delays = {obj: np.mean([(lambda t: t.release_s - t.gripper_open_s)(make_timing(_spec(obj, index=i))) for i in range(8)])
              for obj in ("eraser", "plastic_plate", "book")}
    assert delays["eraser"] > delays["plastic_plate"] > delays["book"] + 0.05  # no weight to pull them off the pads
    assert fall_time(OBJECT_MODELS["plastic_plate"], 0.72) > fall_time(OBJECT_MODELS["book"], 0.72) + 0.02  # air drag
    assert fall_time(OBJECT_MODELS["book"], 0.72) == pytest.approx(np.sqrt(2 * 0.72 / 9.81), abs=0.01)


def test_people_stand_on_the_floor_in_depth():
    spec = _spec("book", condition="disturbance", params=SynthParams(width=64, height=48, people=(3, 3), people_depth_m=(1.0, 1.0), people_heading_rad=0.0))
    timing = make_timing(spec)
    rig = cameras.CameraRig(spec, OBJECT_MODELS["book"], timing, make_motion(spec, timing))
    # somebody 1 m away covers the lower image rows (the floor where objects land) at some time
    low = [rig.head(t)[1][40:44] for t in np.arange(0.2, 2.0, 0.1)]
    assert any(((d > 900) & (d < 1100)).mean() > 0.05 for d in low)


# --- calibrated behaviour (issue 12): generated trials behave like the real robot -------------------------------


def _episode(obj, condition="standing", index=0, **changes):
    from slipviz.recordings.synth import calibration

    return calibration.synth_episode(_spec(obj, condition=condition, index=index, params=SynthParams(**changes)))


def test_weight_step_grows_with_mass_and_shows_in_the_first_labelled_rows():
    """The authors' weight |F - F0| * 1000 / 9.81 steps by about the object's mass, within ~0.1 s of the command."""
    steps, rises = {}, {}
    for obj in ("eraser", "furry_toy", "book", "plastic_bottle"):
        s, r = [], []
        for index in range(3):
            ep = _episode(obj, index=index)
            d = int(np.argmax(ep.label))
            before = ep.weight[d - 10 : d].mean()
            s.append(ep.weight[d + 1 : d + 5].mean() - before)
            r.append(ep.weight[d + 1] - before)
        steps[obj], rises[obj] = np.mean(s), np.mean(r)
    assert steps["eraser"] < steps["furry_toy"] < steps["book"] < steps["plastic_bottle"]
    assert steps["book"] == pytest.approx(OBJECTS["book"], rel=0.35)
    assert rises["book"] > 0.6 * OBJECTS["book"]  # gone by the second labelled row, as on the real tables


def test_weight_noise_floor_grows_with_motion():
    def floor(condition):
        return np.median([np.std(_episode("book", condition, index=i).weight[10:40]) for i in range(3)])

    assert floor("standing") < 25.0  # grams: the real standing floor is a few tens of grams
    assert floor("moving") > 2 * floor("standing")


def test_authors_mfcc_uses_the_trial_maximum_as_reference():
    from slipviz.recordings.synth import calibration

    rng = np.random.default_rng(0)
    clip = rng.standard_normal(22_050).astype(np.float32) * 0.01
    a, b = calibration.authors_mfcc(clip, 22_050), calibration.authors_mfcc(clip * 10, 22_050)
    assert a.shape[1] == 13 and np.allclose(a, b, atol=1e-2)  # level-free: relative to the clip's maximum


def test_ks_distance():
    from slipviz.recordings.synth.calibration import ks

    rng = np.random.default_rng(1)
    x, y = rng.normal(0, 1, 500), rng.normal(0, 1, 400)
    assert ks(x, x) == 0.0 and ks(x, y) < 0.12 and ks(x, y + 3) > 0.8


def test_bare_weight_auroc_falls_when_the_base_drives_and_needs_no_audio():
    """The calibration's F/T yardstick: the weight scalar alone separates a book's drop standing better than
    while driving (sway masks the step); rendering without audio gives the same weights, without MFCC columns."""
    from slipviz.recordings.synth import calibration

    def episodes(condition):
        return [calibration.synth_episode(_spec("book", condition=condition, index=i, params=SynthParams()), with_audio=False)
                for i in range(4)]

    standing, moving = episodes("standing"), episodes("moving")
    assert standing[0].mfcc.shape == (len(standing[0].weight), 0)
    full = calibration.synth_episode(_spec("book", condition="moving", index=0, params=SynthParams()))
    np.testing.assert_array_equal(full.weight, moving[0].weight[: len(full.weight)])
    assert calibration.weight_auroc(standing) > 0.95 > calibration.weight_auroc(moving) + 0.05


def test_mic_response_is_a_gentle_filter():
    rate = 16_000
    noise = np.random.default_rng(2).standard_normal(rate)
    flat = audio.mic_response(noise, rate, (100.0, 1000.0), (0.0, 0.0))
    assert flat is noise
    p = SynthParams()
    shaped = audio.mic_response(noise, rate, p.mic_eq_hz, p.mic_eq_db, p.mic_cepstrum_db)
    assert 0.7 < shaped.std() / noise.std() < 1.4
    # the fine shape is a ripple of about a dB, no more
    freqs = np.linspace(20.0, 8000.0, 400)
    assert 0.2 < np.abs(audio.cepstral_gain_db(freqs, p.mic_cepstrum_db)).max() < 3.0


def test_mic_cepstrum_shifts_each_authors_mfcc_by_its_number():
    """`mic_cepstrum_db` is the shift it gives the authors' MFCCs 1-12 in every frame (the knob the calibration
    fits to the real tables' medians): the inverse DCT over the mel bands, so the shift is exact for any sound."""
    from slipviz.recordings.synth import calibration

    rate = 22_050
    noise = np.random.default_rng(3).standard_normal(2 * rate) * 0.05
    cepstrum = (4.0, -3.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.5, 0.5)
    flat = calibration.authors_mfcc(audio.mic_response(noise, rate, (100.0, 1000.0), (0.0, 0.0)), rate)
    shaped = calibration.authors_mfcc(audio.mic_response(noise, rate, (100.0, 1000.0), (0.0, 0.0), cepstrum), rate)
    np.testing.assert_allclose((shaped - flat).mean(axis=0)[1:], cepstrum, atol=0.05)


def _rig(condition, obj="book", index=0, **changes):
    spec = _spec(obj, condition=condition, index=index, params=SynthParams(width=160, height=120, **changes))
    timing = make_timing(spec)
    return cameras.CameraRig(spec, OBJECT_MODELS[obj], timing, make_motion(spec, timing)), timing


def _sharpness(img):
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_32F).var())


def test_blur_and_depth_dropouts_grow_with_base_speed():
    still, _ = _rig("standing")
    slow, _ = _rig("moving", speed_mps=(0.1, 0.1), yaw_rate_rps=(0.2, 0.2))
    fast, _ = _rig("moving", speed_mps=(0.5, 0.5), yaw_rate_rps=(0.8, 0.8))
    times = np.arange(2.0, 4.0, 0.25)
    # the head view's wall and floor (above the arm): sharp standing, smeared while driving
    sharp = {k: np.mean([_sharpness(r.head(t)[0][: r.H // 3]) for t in times]) for k, r in (("still", still), ("slow", slow), ("fast", fast))}
    assert sharp["still"] > sharp["slow"] > sharp["fast"]
    holes = {k: np.mean([(r.head(t)[1] == 0).mean() for t in times]) for k, r in (("still", still), ("fast", fast))}
    assert holes["fast"] > holes["still"] + 0.02


def test_exposure_hunts_while_moving():
    still, _ = _rig("standing")
    moving, _ = _rig("moving")
    times = np.arange(1.5, 4.5, 0.1)
    assert np.std([moving._exposure(t) for t in times]) > 5 * np.std([still._exposure(t) for t in times])


def test_hand_camera_does_not_see_every_drop_the_same_way():
    """Some objects tumble out sideways, the palm hides part of the view, light objects cling before they fall."""
    rigs = [_rig("standing", index=i)[0] for i in range(12)]
    assert any(abs(r.hand_fall_dir[0]) > 0.5 for r in rigs) and any(abs(r.hand_fall_dir[0]) < 0.3 for r in rigs)
    assert np.ptp([r.hand_occlusion for r in rigs]) > 0.15

    def visible_change(obj):
        rig, timing = _rig("standing", obj=obj)
        a = rig.hand(timing.gripper_open_s - 0.05).astype(float)
        b = rig.hand(timing.gripper_open_s + 0.1).astype(float)
        return np.abs(b - a).mean()

    assert visible_change("eraser") < 0.5 * visible_change("book")  # still clinging to the pads 0.1 s after the command


def test_people_cross_the_head_camera_in_disturbance():
    rig, _ = _rig("disturbance")
    depths = [rig.head(t)[1].astype(float) for t in np.arange(0.5, 4.5, 0.1)]
    changes = [np.abs(b - a).mean() for a, b in zip(depths, depths[1:])]
    still, _ = _rig("standing")
    quiet = [still.head(t)[1].astype(float) for t in np.arange(0.5, 4.5, 0.1)]
    quiet_changes = [np.abs(b - a).mean() for a, b in zip(quiet, quiet[1:])]
    assert np.mean(changes) > 3 * np.mean(quiet_changes)


def test_camera_frame_drops_grow_while_driving():
    from slipviz.recordings.synth.generate import _drop_runs, _stamps

    def kept(condition):
        counts = []
        for index in range(6):
            spec = _spec(condition=condition, index=index, params=SynthParams())
            timing = make_timing(spec)
            motion = make_motion(spec, timing)
            stamps = _stamps(30.0, timing.duration_s, spec.rng("clock"), 0.0015)
            counts.append(len(_drop_runs(stamps, motion, spec.params, spec.rng("usb"), timing.duration_s)) / len(stamps))
        return np.mean(counts)

    assert kept("standing") > 0.85  # now and then at rest
    assert kept("moving") < kept("standing") - 0.08  # the navigation load while driving


def test_a_person_nearer_than_the_arm_hides_it_and_too_near_reads_nothing():
    """Depth is z-ordered: a person walking between the head and the hand covers the arm; inside the Xtion's
    minimum range they read 0 (no depth), farther than the arm they stay behind it."""
    def arm_depth_while_crossing(distance):
        rig, _ = _rig("disturbance", people=(1, 1), people_depth_m=(distance, distance), people_heading_rad=0.0)
        gx, gy = int(rig.grip_xy[0]), int(rig.grip_xy[1])
        person = rig.people[0]
        seen = []
        for t in np.arange(0.0, 5.0, 0.02):
            if abs(rig._person_x(person, t, rig._shifts(t, rig.p.head_background_px_per_m * rig.W)[0]) - gx) < 3:
                seen.append(float(np.median(rig.head(t)[1][gy - 8 : gy - 4, gx + 10 : gx + 20])))
        return seen

    behind, between, touching = arm_depth_while_crossing(1.2), arm_depth_while_crossing(0.6), arm_depth_while_crossing(0.45)
    assert behind and between and touching
    assert all(600 < d < 900 for d in behind)  # the arm (~0.75 m) in front of the person
    assert all(550 < d < 650 for d in between)  # the person in front of the arm
    assert all(d == 0 for d in touching)  # closer than 0.5 m: no reading


def test_gripper_motor_is_heard_from_the_command_on():
    """The hand motor's current steps on with the command: the first 20 ms after it are already loud."""
    spec = _spec("eraser", params=SynthParams(audio_rate=16_000, room_tone_rms=0.0005, standing_hum_rms=0.0))
    timing = make_timing(spec)
    mono = audio.microphone(spec, OBJECT_MODELS["eraser"], timing, make_motion(spec, timing))[:, 0]
    at = int(timing.gripper_open_s * 16_000)
    before, onset = mono[at - 800 : at].std(), mono[at + 16 : at + 320].std()
    assert onset > 10 * before


def test_hand_and_head_cameras_drop_frames_at_their_own_rates():
    from slipviz.recordings.synth.generate import _drop_runs, _stamps

    p = SynthParams(freeze_rate_hz=(0.0, 0.0), head_freeze_rate_hz=(2.0, 2.0))
    spec = _spec(params=p)
    timing = make_timing(spec)
    motion = make_motion(spec, timing)
    stamps = _stamps(30.0, timing.duration_s, spec.rng("clock"), 0.0015)
    assert len(_drop_runs(stamps, motion, p, spec.rng("usb"), timing.duration_s)) == len(stamps)
    assert len(_drop_runs(stamps, motion, p, spec.rng("usb"), timing.duration_s, p.head_freeze_rate_hz)) < 0.8 * len(stamps)


def test_near_people_cross_the_view_faster_and_shade_the_hand():
    near, _ = _rig("disturbance", people=(1, 1), people_depth_m=(0.45, 0.45), people_speed_mps=(0.5, 0.5), people_heading_rad=0.0)
    far, _ = _rig("disturbance", people=(1, 1), people_depth_m=(0.9, 0.9), people_speed_mps=(0.5, 0.5), people_heading_rad=0.0)
    assert abs(near.people[0].speed) == pytest.approx(2 * abs(far.people[0].speed))  # same walk, half the distance
    lit, _ = _rig("disturbance", people=(1, 1), people_depth_m=(0.45, 0.45), people_shadow=0.0, monitor_on=False, people_heading_rad=0.0)
    shaded, _ = _rig("disturbance", people=(1, 1), people_depth_m=(0.45, 0.45), people_shadow=0.6, monitor_on=False, people_heading_rad=0.0)
    # somewhere along the walk the shadow darkens the held object's region
    cx, cy = (int(v) for v in lit.hand_obj_xy)
    ratios = [shaded.hand(t)[cy - 3 : cy + 3, cx - 3 : cx + 3].mean() / max(lit.hand(t)[cy - 3 : cy + 3, cx - 3 : cx + 3].mean(), 1)
              for t in np.arange(0.0, 5.0, 0.05)]
    assert min(ratios) < 0.7 and max(ratios) - min(ratios) > 0.3  # comes and goes as they pass


def test_people_walk_nearer_or_farther_and_swing_their_legs():
    """People are not cut-outs sliding at one distance: their path is at an angle to the view (their distance,
    hence their size in the image, changes as they cross) and their legs scissor with the stride."""
    rig, _ = _rig("disturbance", people=(4, 4))
    assert max(abs(p.depth_at(3.0) - p.depth_at(0.0)) for p in rig.people) > 0.1
    assert all(0.3 <= p.depth_at(t) <= 3.0 for p in rig.people for t in np.arange(-1.0, 6.0, 0.5))

    def leg_widths(gait):
        walker, _ = _rig("disturbance", people=(1, 1), people_depth_m=(1.2, 1.2), people_speed_mps=(0.4, 0.4),
                         people_heading_rad=0.0, people_gait=gait)
        person, widths = walker.people[0], []
        for t in np.arange(0.0, 5.0, 0.02):
            px = walker._person_x(person, t, walker._shifts(t, walker.p.head_background_px_per_m * walker.W)[0])
            if 40 < px < 120:  # wholly in view
                frame = np.zeros((walker.H, walker.W, 3), np.uint8)
                depth = np.full((walker.H, walker.W), 5.0, np.float32)
                walker._draw_person(frame, depth, person, px, t)
                ankle = int(walker.horizon + (walker.H - walker.horizon) * (0.9 / person.depth_at(t)) ** (1 / 0.9)) - 2
                widths.append(int((depth[ankle] == person.depth_at(t)).sum()))  # the legs just above the feet
        return np.asarray(widths)

    walking, sliding = leg_widths(True), leg_widths(False)
    assert len(walking) > 10 and len(sliding) > 10
    assert walking.max() > 1.5 * walking.min()  # feet apart, then passing each other
    assert sliding.max() - sliding.min() <= 1  # synth 4's rigid legs


def test_a_set_cut_short_keeps_its_settings_so_other_settings_are_refused(tmp_path, monkeypatch, capsys):
    """Interrupted before its manifest, a rerun with another resolution and format was accepted into the same folder:
    one trial id as an MCAP folder and a ROS 1 bag at two resolutions (a new user's sweep)."""
    import slipviz.recordings.synth.generate as generate

    def cut_short_after_one(fn, items, engine=None, *, on_result=None, **options):
        on_result(0, fn(list(items)[0]))  # the first trial written, then Ctrl-C
        raise KeyboardInterrupt

    def cut_short_before_any(*args, **options):
        raise KeyboardInterrupt

    specs = plan_trials(2, seed=5, params=SynthParams(width=32, height=24))
    out = tmp_path / "set"
    monkeypatch.setattr(generate, "run_tasks", cut_short_before_any)
    with pytest.raises(KeyboardInterrupt):
        generate_set(out, specs)
    assert list(out.iterdir()) == []  # nothing written: the folder is not held to those settings
    monkeypatch.setattr(generate, "run_tasks", cut_short_after_one)
    with pytest.raises(KeyboardInterrupt):
        generate_set(out, specs)
    monkeypatch.undo()
    assert json.loads((out / "manifest.json").read_text())["trials"] == []
    written = sorted(p.name for p in out.iterdir())
    assert len(written) == 2  # the manifest and the first trial's bag
    code = run(["synth", str(out), "-n", "2", "--seed", "5", "--resolution", "64x48", "-j", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "a run cut short began this set with other settings (width, height differ)" in err, err
    assert sorted(p.name for p in out.iterdir()) == written
    # the same settings complete the set
    manifest = generate_set(out, specs, workers=1)
    assert len(manifest["trials"]) == 2 and manifest["total_bytes"] > 0


def test_the_demo_completes_a_generated_set_that_was_cut_short(tmp_path, monkeypatch):
    """The settings go into manifest.json before the first trial: a demo stopped while it generated its set left a
    manifest, and every later demo took the set as there (a review caught it)."""
    import slipviz.demo as demo
    import slipviz.recordings.synth.generate as generate

    monkeypatch.setattr(demo, "DEMO_RECORDINGS", tmp_path / "no-checkout-here")
    target = tmp_path / "work" / "demo-recordings"
    target.mkdir(parents=True)
    (target / "manifest.json").write_text(json.dumps({"trials": []}))  # what a cut-short run leaves
    calls = []
    monkeypatch.setattr(generate, "generate_set", lambda out, plan, *a, **k: calls.append((out, len(plan))))
    notes: list[str] = []
    assert demo.ensure_recordings(None, tmp_path / "work", notes) == target
    assert calls == [(target, len(generate.demo_plan()))] and "generated the demo set" in notes[0]
