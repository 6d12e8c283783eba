"""The robot's microphone: room tone, motors, gripper, disturbance and the impact.

Impacts are modal syntheses (damped sinusoids at object-specific frequencies)
layered with a real tap/friction clip for texture; the impact happens when the
object reaches the floor, sqrt(2h/g) after it leaves the fingers. The
disturbance condition mixes real speech and music clips (assets/).
"""

from __future__ import annotations

import io
from functools import lru_cache
from importlib import resources
from math import gcd

import numpy as np
import soundfile as sf
from scipy.signal import resample_poly

from slipviz.recordings.synth.params import TrialSpec
from slipviz.recordings.synth.scene import Motion, ObjectModel, TrialTiming

SPEECH_CLIPS = ("198-209-0000", "3436-172162-0000", "5703-47212-0000")
MUSIC_CLIPS = ("hungarian_dance_5", "lets_go_fishin", "vibe_ace")
HOUSEHOLD_CLIPS = ("cafe_short", "doing_the_dishes")


@lru_cache(maxsize=64)
def load_clip(name: str, rate: int) -> np.ndarray:
    """A mono float32 asset clip at `rate` (cached per process)."""
    folder, stem = name.split("/")
    ext = "flac" if folder == "impacts" else "ogg"
    ref = resources.files("slipviz.recordings.synth") / "assets" / folder / f"{stem}.{ext}"
    with resources.as_file(ref) as path:
        data, sr = sf.read(path, dtype="float32", always_2d=True)
    mono = data.mean(axis=1)
    if sr != rate:
        g = gcd(sr, rate)
        mono = resample_poly(mono, rate // g, sr // g).astype(np.float32)
    return mono


def _shaped_noise(rng: np.random.Generator, n: int, rate: int, slope: float, lo: float = 20.0, hi: float | None = None) -> np.ndarray:
    """Unit-RMS noise with a 1/f^slope spectrum in [lo, hi] Hz."""
    spec = np.fft.rfft(rng.standard_normal(n))
    freqs = np.fft.rfftfreq(n, 1 / rate)
    gain = np.where(freqs > 0, np.maximum(freqs, 1.0) ** (-slope / 2), 0.0)
    gain[freqs < lo] = 0.0
    if hi is not None:
        gain[freqs > hi] = 0.0
    out = np.fft.irfft(spec * gain, n=n)
    return out / max(float(out.std()), 1e-12)


def _place(track: np.ndarray, clip: np.ndarray, at: int) -> None:
    """Add `clip` into `track` starting at sample `at` (clipped at both ends)."""
    if at >= len(track) or at + len(clip) <= 0:
        return
    lo = max(at, 0)
    hi = min(at + len(clip), len(track))
    track[lo:hi] += clip[lo - at : hi - at]


def impact_sound(obj: ObjectModel, rate: int, rng: np.random.Generator, gain: float) -> np.ndarray:
    """One object's floor impact (with its bounces), peak about `obj.loudness * gain`."""
    length = int(rate * min(1.2, 0.12 + 5 * obj.decay_s))
    t = np.arange(length) / rate
    sound = np.zeros(length)
    for k, f0 in enumerate(obj.modes_hz):
        f = f0 * rng.uniform(0.95, 1.05)
        if f >= rate / 2:
            continue
        decay = obj.decay_s * rng.uniform(0.8, 1.2) / (1 + 0.3 * k)
        sound += rng.uniform(0.5, 1.0) / (1 + 0.5 * k) * np.exp(-t / decay) * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.28))
    burst = rng.standard_normal(length) * np.exp(-t / max(obj.decay_s * 0.4, 0.004))
    texture = load_clip(f"impacts/{obj.texture_clip}", rate)
    onset = int(np.argmax(np.abs(texture) > 0.3 * np.abs(texture).max()))
    texture = texture[onset : onset + length]
    sound = (1 - obj.noise_share) * sound / max(np.abs(sound).max(), 1e-9)
    sound += obj.noise_share * 0.5 * burst / max(np.abs(burst).max(), 1e-9)
    sound[: len(texture)] += obj.noise_share * 0.5 * texture / max(np.abs(texture).max(), 1e-9)
    sound *= np.minimum(1.0, t / 0.0015)  # 1.5 ms attack: no click artefact
    out = sound.copy()
    delay, level = 0.0, 1.0
    for _ in range(obj.bounces):  # each bounce sooner and softer
        delay += rng.uniform(0.04, 0.09) * level
        level *= rng.uniform(0.3, 0.5)
        _place(out, level * sound, int(delay * rate))
    peak = obj.loudness * gain * rng.uniform(0.7, 1.3)
    return (out / max(np.abs(out).max(), 1e-9) * peak).astype(np.float32)


#: the authors' MFCC layout (22,050 Hz, 128 mel bands) that `mic_cepstrum_db` is expressed in
CEPSTRUM_BANDS = 128
CEPSTRUM_TOP_HZ = 11_025.0


def cepstral_gain_db(freqs: np.ndarray, cepstrum: tuple[float, ...]) -> np.ndarray:
    """dB gain at `freqs` whose log-mel spectrum adds `cepstrum` (coefficients 1, 2, ...) to every MFCC frame.

    The inverse of the orthonormal DCT-II that turns a log-mel frame into MFCCs, evaluated at the fractional
    mel band of each frequency, so a response smooth over a band shifts the coefficients by exactly these numbers.
    """
    import librosa

    n = CEPSTRUM_BANDS
    band = (n + 1) * librosa.hz_to_mel(freqs) / librosa.hz_to_mel(CEPSTRUM_TOP_HZ) - 1.0
    gain = np.zeros_like(freqs, dtype=np.float64)
    for k, c in enumerate(cepstrum, start=1):
        gain += c * np.sqrt(2.0 / n) * np.cos(np.pi * k * (2 * band + 1) / (2 * n))
    return gain


def mic_response(mix: np.ndarray, rate: int, hz: tuple[float, ...], db: tuple[float, ...], cepstrum: tuple[float, ...] = ()) -> np.ndarray:
    """The microphone's (and room's) frequency response: gains in dB at `hz`, interpolated over log frequency,
    plus its fine shape over the mel scale (`cepstrum`, see `cepstral_gain_db`)."""
    if not any(db) and not any(cepstrum):
        return mix
    spec = np.fft.rfft(mix)
    freqs = np.maximum(np.fft.rfftfreq(len(mix), 1 / rate), 1.0)
    gain_db = np.interp(np.log(freqs), np.log(np.asarray(hz)), np.asarray(db))
    if any(cepstrum):
        gain_db = gain_db + cepstral_gain_db(freqs, cepstrum)
    return np.fft.irfft(spec * 10.0 ** (gain_db / 20.0), n=len(mix))


def microphone(spec: TrialSpec, obj: ObjectModel, timing: TrialTiming, motion: Motion) -> np.ndarray:
    """float32 (n, channels) in [-1, 1] at params.audio_rate, starting at the recording's start."""
    p, rng = spec.params, spec.rng("audio")
    rate = p.audio_rate
    n = int(timing.duration_s * rate)
    t = np.arange(n) / rate
    mix = _shaped_noise(rng, n, rate, 1.0) * p.room_tone_rms * rng.uniform(0.7, 1.3)

    activity = motion.at(t, "activity")
    if motion.moving:
        f0 = rng.uniform(85.0, 110.0) * (1 + 0.4 * activity)
        phase = 2 * np.pi * np.cumsum(f0) / rate
        hum = sum(np.sin(k * phase) / k for k in range(1, 6))
        wheels = _shaped_noise(rng, n, rate, 0.5, lo=150.0, hi=3000.0)
        mix += p.motor_hum_rms * activity * (0.6 * hum / 1.2 + 0.8 * wheels)
        # wheels crossing floor joints and cables, the arm's cable chain: knocks while driving
        bump_rng = spec.rng("audio/bumps")
        for at in np.flatnonzero(bump_rng.random(n // 160) < p.bump_rate_hz * activity[::160][: n // 160] * 0.01):
            length = int(rate * bump_rng.uniform(0.02, 0.08))
            tt = np.arange(length) / rate
            f = bump_rng.uniform(80.0, 900.0)
            knock = np.sin(2 * np.pi * f * tt) * 0.6 + bump_rng.standard_normal(length) * 0.4
            _place(mix, (bump_rng.uniform(*p.bump_level) * knock * np.exp(-tt / (length / rate / 4))).astype(mix.dtype), at * 160)
    mix += p.standing_hum_rms * np.sin(2 * np.pi * 100.0 * t + rng.uniform(0, 6.28))

    # the hand motor whirs while the fingers open (every trial, failed or not)
    since = t - timing.gripper_open_s
    window = (since > 0) & (since < spec.params.gripper_open_time_s)
    if window.any():
        whir_f = 220.0 + 300.0 * since[window] / spec.params.gripper_open_time_s
        whir = np.sign(np.sin(2 * np.pi * np.cumsum(whir_f) / rate)) * 0.5 + rng.standard_normal(window.sum()) * 0.5
        # the motor current steps on with the command: full whir within ~10 ms (not a slow swell), fading as the
        # fingers reach their stop; 0.75 keeps the energy of the earlier half-sine envelope the MFCC fit was made on
        ramp = np.minimum(since[window] / 0.01, 1.0) * np.minimum((spec.params.gripper_open_time_s - since[window]) / 0.05, 1.0)
        mix[window] += 0.75 * p.gripper_whir_rms * whir * ramp

    if spec.condition == "disturbance":
        speech = load_clip(f"speech/{SPEECH_CLIPS[rng.integers(len(SPEECH_CLIPS))]}", rate)
        music = load_clip(f"music/{MUSIC_CLIPS[rng.integers(len(MUSIC_CLIPS))]}", rate)
        house = load_clip(f"household/{HOUSEHOLD_CLIPS[rng.integers(len(HOUSEHOLD_CLIPS))]}", rate)
        for clip, level in ((speech, rng.uniform(*p.speech_rms)), (music, rng.uniform(*p.music_rms)), (house, p.household_rms)):
            offset = int(rng.integers(0, max(1, len(clip) - n)))
            piece = np.resize(clip[offset:], n)  # loops when the clip is shorter than the trial
            mix += level * piece / max(float(piece.std()), 1e-9)

    if not timing.failed:
        _place(mix, impact_sound(obj, rate, rng, p.impact_gain), int(round(timing.impact_s * rate)))

    mix = np.clip(mic_response(mix, rate, p.mic_eq_hz, p.mic_eq_db, p.mic_cepstrum_db), -1.0, 1.0).astype(np.float32)
    if p.audio_channels == 1:
        return mix[:, None]
    # a second capsule a few cm away: same scene, its own self-noise
    extra = [mix + (_shaped_noise(rng, n, rate, 1.0) * 0.3 * p.room_tone_rms).astype(np.float32) for _ in range(p.audio_channels - 1)]
    return np.clip(np.stack([mix, *extra], axis=1), -1.0, 1.0)


def encode_chunks(samples: np.ndarray, rate: int, chunk_frames: int, coding: str) -> list[tuple[int, bytes]]:
    """Split audio into published chunks: (first sample offset, payload) pairs.

    `wave`: raw S16LE PCM, interleaved. `mp3`: one MP3 stream (audio_capture's
    default) cut into byte chunks of about `chunk_frames` of audio each; the
    pieces concatenate back into a decodable stream.
    """
    if coding == "wave":
        pcm = np.clip(np.rint(samples * 32767.0), -32768, 32767).astype("<i2")
        return [(start, pcm[start : start + chunk_frames].tobytes()) for start in range(0, len(pcm), chunk_frames)]
    if coding == "mp3":
        buffer = io.BytesIO()
        sf.write(buffer, samples, rate, format="MP3", subtype="MPEG_LAYER_III")
        payload = buffer.getvalue()
        n_chunks = max(1, int(np.ceil(len(samples) / chunk_frames)))
        edges = np.linspace(0, len(payload), n_chunks + 1).astype(int)
        return [(i * chunk_frames, payload[edges[i] : edges[i + 1]]) for i in range(n_chunks) if edges[i + 1] > edges[i]]
    raise ValueError(f"unknown audio coding {coding!r}")
