"""Compare generated F/T weight and MFCC statistics with the authors' real tables.

The authors published synchronised 10 Hz tables of real HSR drops (see
../shared/real/README.md): per row the weight scalar |F - F0| * 1000 / 9.81 and
13 MFCCs computed their way (22,050 Hz mono, n_fft = hop = 2205, 128 mel
bands, power_to_db with ref = the trial's maximum, rows joined by position).
To compare like with like, generated trials are rendered here without cameras
(wrench and microphone only) and turned into the same table columns the same
way: the same 0.1 s grid, the first sample inside [t, t + 0.1], F0 = the first
reading, MFCC with the per-trial maximum as dB reference. slipviz's own
features use a fixed dB reference instead; that only shifts the coefficients
per trial, so the detector is unaffected by this choice of comparison.

Features (distributions over episodes or rows, compared with a two-sample
Kolmogorov-Smirnov distance):

- ``weight_floor``: weight rows before the drop (0.5 s after the start to 0.2 s before it)
- ``weight_early``: the first row's weight (F0 noise)
- ``weight_pre_std``: per episode, std of the last 1 s before the drop (noise + sway)
- ``weight_drift``: per episode, weight just before the drop minus weight at 0.5 s
- ``weight_step``: per episode, mean of the 5 labelled rows minus the last 1 s before
- ``weight_rise``: per episode, first labelled row minus the last 1 s before (how soon the load leaves)
- ``weight_post_std``: per episode, std of the labelled rows (settling, ringing)
- ``mfccNN_pre`` / ``mfccNN_post``: every row before the drop / every labelled row

Nothing here stores real rows: the real tables are read where they lie and only
the distances are reported.
"""

from __future__ import annotations

import csv
import itertools
from dataclasses import dataclass
from math import gcd
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from slipviz.recordings.synth import audio as audio_mod
from slipviz.recordings.synth import forcetorque
from slipviz.recordings.synth.params import TrialSpec
from slipviz.recordings.synth.scene import OBJECT_MODELS, make_motion, make_timing

AUTHORS_RATE = 22_050
AUTHORS_HOP = 2205
N_MFCC = 13
GRID_S = 0.1
LABEL_S = 0.5


@dataclass
class Episode:
    weight: np.ndarray  # (n,) grams on the 0.1 s grid
    mfcc: np.ndarray  # (n, 13) authors' way
    label: np.ndarray  # (n,) 0/1


def read_real_table(path: Path | str) -> list[Episode]:
    """Episodes of one authors' table (data_sum*.csv), in file order."""
    episodes: dict[str, list[list[float]]] = {}
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        cols = [f"mfcc{j:02d}" for j in range(N_MFCC)]
        for row in reader:
            episodes.setdefault(row["data_dir"], []).append(
                [float(row["cur_hand_weight"]), float(row["label"])] + [float(row[c]) for c in cols]
            )
    out = []
    for rows in episodes.values():
        a = np.asarray(rows, np.float64)
        out.append(Episode(a[:, 0], a[:, 2:], a[:, 1].astype(int)))
    return out


def authors_mfcc(mono: np.ndarray, rate: int) -> np.ndarray:
    """(frames, 13): resample to 22,050 Hz, n_fft = hop = 2205, 128 mels, dB relative to the clip's maximum."""
    import librosa
    from scipy.signal import resample_poly

    if rate != AUTHORS_RATE:
        g = gcd(rate, AUTHORS_RATE)
        mono = resample_poly(mono.astype(np.float64), AUTHORS_RATE // g, rate // g)
    mel = librosa.feature.melspectrogram(y=np.asarray(mono, np.float32), sr=AUTHORS_RATE, n_fft=AUTHORS_HOP,
                                         hop_length=AUTHORS_HOP, n_mels=128)
    db = librosa.power_to_db(mel, ref=np.max)
    return librosa.feature.mfcc(S=db, n_mfcc=N_MFCC).T


def synth_episode(spec: TrialSpec, with_audio: bool = True) -> Episode:
    """One generated trial as an authors' table episode (no cameras rendered; no MFCC columns without audio)."""
    obj = OBJECT_MODELS[spec.object]
    timing = make_timing(spec)
    motion = make_motion(spec, timing)
    p = spec.params
    rng = spec.rng("clock")
    ft_t = rng.uniform(0, 1 / p.ft_rate_hz) + np.arange(int(timing.duration_s * p.ft_rate_hz)) / p.ft_rate_hz
    force = forcetorque.wrench(spec, obj, timing, motion, ft_t)[:, :3]
    grams = np.linalg.norm(force - force[0], axis=1) * 1000.0 / 9.81
    drop = timing.gripper_open_s
    # the authors' grid starts at the latest first stamp of the streams (F/T here; the two cameras' first frames
    # fall within one 30 Hz period of the start), and MFCC frames join it by row position: frame k (centred on
    # k * 0.1 s of the audio) belongs to tick t0 + k * 0.1 s
    t0 = max(float(ft_t[0]), *rng.uniform(0.0, 1.0 / p.hand_rate_hz, 2))
    ticks = t0 + GRID_S * np.arange(0, int((drop + LABEL_S - t0) / GRID_S + 1e-9) + 1)
    first = np.searchsorted(ft_t, ticks)  # first reading at or after t (inside [t, t + 0.1])
    first = np.minimum(first, len(ft_t) - 1)
    weight = grams[first]
    label = ((ticks >= drop - 1e-9) & (ticks <= drop + LABEL_S + 1e-9)).astype(int)
    if not with_audio:
        return Episode(weight, np.zeros((len(ticks), 0)), label)
    mono = audio_mod.microphone(spec, obj, timing, motion)[:, 0]
    mfcc = authors_mfcc(mono, p.audio_rate)
    rows = min(len(ticks), len(mfcc))  # joined by row position, as the authors did
    return Episode(weight[:rows], mfcc[:rows], label[:rows])


def episode_features(episodes: Iterable[Episode]) -> dict[str, np.ndarray]:
    """Feature name -> pooled values (per episode or per row, see the module doc)."""
    acc: dict[str, list] = {}

    def add(name, values):
        acc.setdefault(name, []).extend(np.atleast_1d(values).tolist())

    for ep in episodes:
        if ep.label.sum() == 0:
            continue
        d = int(np.argmax(ep.label))
        if d < 12:
            continue
        w, post = ep.weight, ep.weight[d : d + 5]
        last = w[d - 10 : d]
        add("weight_floor", w[5 : d - 2])
        add("weight_early", w[0])
        add("weight_pre_std", last.std())
        add("weight_drift", w[d - 1] - w[5])
        add("weight_step", post.mean() - last.mean())
        add("weight_rise", post[0] - last.mean())
        add("weight_post_std", post.std())
        for j in range(ep.mfcc.shape[1]):
            add(f"mfcc{j:02d}_pre", ep.mfcc[:d, j])
            add(f"mfcc{j:02d}_post", ep.mfcc[d : d + 5, j])
    return {k: np.asarray(v) for k, v in acc.items()}


def weight_auroc(episodes: Iterable[Episode]) -> float:
    """Per-row AUROC of the bare weight scalar (labelled rows against the rest): how much the F/T evidence says
    on its own, before any detector. The real tables' figure shows what their sway and steps allow."""
    from sklearn.metrics import roc_auc_score

    episodes = list(episodes)
    return float(roc_auc_score(np.concatenate([e.label for e in episodes]), np.concatenate([e.weight for e in episodes])))


def ks(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic (sup distance of the empirical CDFs)."""
    a, b = np.sort(a), np.sort(b)
    grid = np.concatenate([a, b])
    return float(np.max(np.abs(np.searchsorted(a, grid, "right") / len(a) - np.searchsorted(b, grid, "right") / len(b))))


def ks_to_real(values: np.ndarray, real: Sequence[dict[str, np.ndarray]], name: str) -> float:
    """Mean KS distance of generated `values` of feature `name` to each real file's."""
    return float(np.mean([ks(values, r[name]) for r in real]))


def file_to_file(real: Sequence[dict[str, np.ndarray]], name: str) -> list[float]:
    """KS distance of feature `name` between every pair of real files (their mean is the floor)."""
    return [ks(a[name], b[name]) for a, b in itertools.combinations(real, 2)]


def compare(real: Sequence[dict[str, np.ndarray]], generated: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per feature: mean KS of generated vs each real file, and the real files' mean pairwise KS (the floor)."""
    out = {}
    for name in generated:
        gen = ks_to_real(generated[name], real, name)
        pairs = file_to_file(real, name)
        out[name] = {"generated": gen, "floor": float(np.mean(pairs)) if pairs else float("nan"),
                     "floor_max": float(np.max(pairs)) if pairs else float("nan")}
    return out


def mfcc_shifts(real: Sequence[dict[str, np.ndarray]], generated: Sequence[dict[str, np.ndarray]],
                limit: float = 1.5, grid: np.ndarray | None = None) -> list[float]:
    """Per MFCC 1-12: the constant to add to the generated coefficient (every row, before and after the drop)
    that best brings its KS ratios to the real floor, i.e. minimises the summed excess of the pre and post
    ratios over `limit`, averaged over the generated sets (several seeds, so one draw is not fitted).
    A microphone response can add exactly such constants (`audio.cepstral_gain_db`); spreads it cannot change."""
    grid = np.arange(-8.0, 8.01, 0.25) if grid is None else grid
    floors = {}

    def ratio(gen, name, shift):
        if name not in floors:  # the floor does not move with the shift: once per feature
            floors[name] = float(np.mean(file_to_file(real, name)))
        return ks_to_real(gen[name] + shift, real, name) / max(floors[name], 1e-9)

    shifts = []
    for k in range(1, N_MFCC):
        names = (f"mfcc{k:02d}_pre", f"mfcc{k:02d}_post")

        def cost(shift):
            ratios = [np.mean([ratio(g, n, shift) for g in generated]) for n in names]
            return sum(max(r - limit, 0.0) for r in ratios) + 0.01 * sum(ratios)  # then the nearer, among equals

        shifts.append(float(grid[int(np.argmin([cost(x) for x in grid]))]))
    return shifts
