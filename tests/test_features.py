"""10 Hz synchronisation, MFCC, per-trial features and cached datasets, on real generated bags."""

from __future__ import annotations

import os

import numpy as np
import pytest

from slipviz.features import dataset as ds
from slipviz.features.extract import extract_trial
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.features.mfcc import N_MFCC, WINDOW_S, mfcc_windows, tick_windows, window_length
from slipviz.features.sync import TICK_NS, grid, latest_at, slip_labels
from slipviz.recordings.source import open_recording
from slipviz.recordings.types import TrialLabel

MS = 1_000_000


def test_grid_and_causal_nearest_rule():
    ticks = grid(0, 500 * MS)
    assert ticks.tolist() == [i * TICK_NS for i in range(6)]
    stamps = np.array([0, 50, 120, 400]) * MS
    index, stale = latest_at(stamps, ticks)
    # the latest sample at or before each tick, never one from the future
    assert index.tolist() == [0, 1, 2, 2, 3, 3]
    # stale once the latest sample is 150 ms old or older
    assert stale.tolist() == [False, False, False, True, False, False]
    assert latest_at(stamps, ticks, tolerance_ns=100 * MS)[1].tolist() == [False, False, False, True, False, True]
    index, stale = latest_at(np.array([150 * MS]), ticks)
    assert index[:2].tolist() == [-1, -1] and stale[:2].all()


def test_slip_labels_cover_drop_to_half_a_second_after():
    ticks = grid(0, 2000 * MS)
    labels = slip_labels(ticks, 1000 * MS)
    assert ticks[labels == 1].tolist() == [t * MS for t in (1000, 1100, 1200, 1300, 1400, 1500)]
    assert slip_labels(ticks, None).sum() == 0


def test_mfcc_is_per_window_and_aligned_by_time():
    rate = 16_000
    rng = np.random.default_rng(0)
    mono = rng.normal(0, 0.01, rate * 2).astype(np.float32)
    mono[int(1.25 * rate) : int(1.26 * rate)] += 0.8  # a click at 1.25 s
    ticks = grid(0, 2000 * MS)
    windows, stale = tick_windows(mono, rate, 0, ticks)
    assert windows.shape == (len(ticks), window_length(rate))
    assert stale[0] and not stale[1:].any()  # the first window reaches before the clip
    batch = mfcc_windows(windows, rate)
    assert batch.shape == (len(ticks), N_MFCC)
    # streaming-safe: one window alone gives what the batch gave (no per-clip reference)
    for k in (3, 13, 17):
        np.testing.assert_allclose(mfcc_windows(windows[k : k + 1], rate)[0], batch[k], rtol=1e-5, atol=1e-4)
    # the click shows in the window [1.2, 1.3) i.e. the tick at 1.3 s, and only there
    energy = batch[:, 0]
    assert int(np.argmax(energy)) == 13
    # louder audio elsewhere does not change a window's coefficients (fixed dB reference)
    louder = mono.copy()
    louder[: rate // 2] *= 10
    w2, _ = tick_windows(louder, rate, 0, ticks)
    np.testing.assert_allclose(mfcc_windows(w2, rate)[15], batch[15], rtol=1e-5, atol=1e-4)


def test_extract_trial_shapes_and_grid(tiny_bags):
    recording = open_recording(tiny_bags[0])
    trial = extract_trial(recording)
    n = len(trial.ticks_ns)
    assert n >= 20
    assert np.all(np.diff(trial.ticks_ns) == TICK_NS)
    starts = [recording.stamps(r)[0] for r in ("hand_rgb", "head_depth", "wrench", "head_rgb")]
    audio_whole = recording.stamps("audio")[0] + int(WINDOW_S * 1e9)  # the first whole MFCC window ends here
    # the latest stream start, the microphone's once its first window has arrived
    assert trial.ticks_ns[0] == max(starts + [audio_whole])
    assert not trial.stale["mic"][0]  # no zero-filled first window (it stretched mfcc00's min-max range)
    assert trial.arrays["hand_rgb"].shape == (n, 3, 32, 32) and trial.arrays["hand_rgb"].dtype == np.uint8
    assert trial.arrays["head_depth"].shape == (n, 1, 32, 32)
    assert trial.arrays["weight"].shape == (n, 1) and trial.arrays["wrench"].shape == (n, 6)
    assert trial.arrays["mic"].shape == (n, N_MFCC)
    assert set(PAPER_MODALITIES) <= set(trial.modalities)
    # the weight of a held book is about 214 g before the drop and near 0 g after
    w = trial.arrays["weight"][:, 0]
    assert w.max() < 1000


def test_dataset_cache_is_used_and_invalidated(tiny_bags, tmp_path, monkeypatch):
    opened = []
    import slipviz.recordings.source as source

    real_open = source.open_recording

    def counting_open(path, **kw):
        opened.append(path)
        return real_open(path, **kw)

    monkeypatch.setattr(source, "open_recording", counting_open)
    paths = tiny_bags[:2]
    first = ds.load_trials(paths, cache_dir=tmp_path)
    assert len(opened) == 2
    second = ds.load_trials(paths, cache_dir=tmp_path)
    assert len(opened) == 2  # served from the cache
    for a, b in zip(first, second):
        assert a.meta == b.meta
        for key in a.arrays:
            np.testing.assert_array_equal(a.arrays[key], b.arrays[key])
    # a changed recording is decoded again
    bag_file = next(p for p in paths[0].rglob("*") if p.is_file())
    st = bag_file.stat()
    os.utime(bag_file, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    ds.load_trials(paths, cache_dir=tmp_path)
    assert len(opened) == 3


def test_a_damaged_cache_entry_is_a_miss(tiny_bags, tmp_path):
    ds.load_trials(tiny_bags[:1], cache_dir=tmp_path)
    (entry,) = tmp_path.glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:100])
    (trial,) = ds.load_trials(tiny_bags[:1], cache_dir=tmp_path)
    assert trial.arrays["hand_rgb"].shape[1:] == (3, 32, 32)


def test_assemble_applies_labels_without_decoding(tiny_trials):
    table = ds.assemble(tiny_trials)
    trial = tiny_trials[0]
    tid, meta = trial.meta.trial_id, trial.meta
    rows = table.trial_id == tid
    assert table.label[rows].sum() in (5, 6)  # 0.5 s at 10 Hz (the paper: 5 per trial), as far as the recording goes
    assert table.stamp_ns[rows].max() <= meta.drop_ns + 500 * MS
    # images in [0, 1], depth scaled
    assert 0.0 <= table.features["hand_rgb"].min() and table.features["hand_rgb"].max() <= 1.0
    # a manual drop 0.3 s later moves the slip window
    moved = ds.assemble(tiny_trials, {tid: TrialLabel(tid, drop_ns=meta.drop_ns + 300 * MS)})
    r2 = moved.trial_id == tid
    assert moved.stamp_ns[r2][moved.label[r2] == 1].min() >= meta.drop_ns + 300 * MS
    # a drop in seconds from the start works too
    in_s = ds.assemble(tiny_trials, {tid: TrialLabel(tid, drop_s=(meta.drop_ns - meta.start_ns) / 1e9 + 0.3)})
    np.testing.assert_array_equal(in_s.label[in_s.trial_id == tid], moved.label[r2])
    # an excluded trial is gone and listed
    excl = ds.assemble(tiny_trials, {tid: TrialLabel(tid, excluded=True, reason="toy caught")})
    assert tid not in set(excl.trial_id) and excl.excluded == {tid: "toy caught"}


def test_feature_table_round_trip(tiny_table, tmp_path):
    path = tmp_path / "ds.npz"
    tiny_table.save(path)
    back = ds.FeatureTable.load(path)
    assert back.modalities == tiny_table.modalities
    np.testing.assert_array_equal(back.label, tiny_table.label)
    np.testing.assert_array_equal(back.trial_id, tiny_table.trial_id)
    np.testing.assert_array_equal(back.features["mic"], tiny_table.features["mic"])
    sub = back.with_modalities(["ft"])
    assert list(sub.features) == ["ft"] and sub.stale.shape == (len(back), 1)
    with pytest.raises(ds.DatasetError, match="not in this dataset"):
        back.with_modalities(["thermal"])
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ds.DatasetError, match="not a slipviz dataset"):
        ds.FeatureTable.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("rate", [8000, 16000, 22050, 44100, 48000])
def test_mel_filters_db_and_dct_are_librosas_bit_for_bit(rate):
    """features/mfcc.py writes librosa's mel / dB / DCT steps out (librosa's import costs each worker ~3 s)."""
    import librosa

    from slipviz.features import mfcc as M

    n_fft = M.window_length(rate)
    fmax = min(rate / 2, M.PAPER_NYQUIST_HZ)
    ours = M.mel_filters(rate, n_fft, M.N_MELS, fmax=fmax)
    theirs = librosa.filters.mel(sr=rate, n_fft=n_fft, n_mels=M.N_MELS, fmax=fmax)
    assert ours.dtype == theirs.dtype and np.array_equal(ours, theirs)
    power = np.random.default_rng(rate).random((40, n_fft // 2 + 1), dtype=np.float32) ** 4
    db = M.power_to_db(power @ ours.T)
    assert np.array_equal(db, librosa.power_to_db(power @ theirs.T, ref=1.0, amin=M.AMIN, top_db=None))
    assert np.array_equal(M.mfcc_of_log_mel(db.T), librosa.feature.mfcc(S=db.T, n_mfcc=M.N_MFCC))
