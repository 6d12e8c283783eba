"""MFCCs per 0.1 s audio frame, computed the same way offline and online.

The paper resampled to 22,050 Hz and took one 2205-sample frame per 0.1 s with
128 mel bands and 13 coefficients. Here each tick t gets the audio window
[t - 0.1 s, t) at the recording's own rate, with mel filters limited to
11,025 Hz (the band a 22,050 Hz resample keeps): the same spectrum without a
resampler whose edge effects would differ between a whole clip and a rolling
buffer. The dB reference is fixed (1.0, full scale) instead of the trial's
maximum, which the authors used and which needs the future; min-max scaling on
the training split happens in the model.

The mel filters, dB conversion and DCT are librosa 0.11's (Slaney mel scale
and norm, `power_to_db`, `mfcc(S=...)`), written out here with numpy and
scipy.fft: importing librosa costs about 3 s of CPU, paid once per process, so
once per worker of a parallel build. tests/test_features.py checks them equal
to librosa's, bit for bit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

N_MFCC = 13
N_MELS = 128
WINDOW_S = 0.1
PAPER_NYQUIST_HZ = 11_025.0
#: power floor before the log: -100 dB below full scale (silence in a window)
AMIN = 1e-10


_F_SP = 200.0 / 3  # Slaney mel scale: linear below 1 kHz, logarithmic above
_MIN_LOG_HZ = 1000.0
_MIN_LOG_MEL = _MIN_LOG_HZ / _F_SP
_LOGSTEP = np.log(6.4) / 27.0


def _hz_to_mel(hz: float) -> float:
    mel = hz / _F_SP
    return _MIN_LOG_MEL + np.log(hz / _MIN_LOG_HZ) / _LOGSTEP if hz >= _MIN_LOG_HZ else mel


def _mel_to_hz(mels: np.ndarray) -> np.ndarray:
    hz = _F_SP * mels
    log = mels >= _MIN_LOG_MEL
    hz[log] = _MIN_LOG_HZ * np.exp(_LOGSTEP * (mels[log] - _MIN_LOG_MEL))
    return hz


def mel_filters(rate: int, n_fft: int, n_mels: int = N_MELS, fmax: float | None = None) -> np.ndarray:
    """librosa.filters.mel(sr=rate, n_fft=n_fft, n_mels=n_mels, fmax=fmax): Slaney-normalised triangles, float32."""
    import warnings

    fmax = float(rate) / 2 if fmax is None else fmax
    weights = np.zeros((n_mels, 1 + n_fft // 2), dtype=np.float32)
    fftfreqs = np.fft.rfftfreq(n=n_fft, d=1.0 / rate)
    mel_f = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(fmax), n_mels + 2))
    fdiff = np.diff(mel_f)
    ramps = np.subtract.outer(mel_f, fftfreqs)
    for i in range(n_mels):
        weights[i] = np.maximum(0, np.minimum(-ramps[i] / fdiff[i], ramps[i + 2] / fdiff[i + 1]))
    weights *= (2.0 / (mel_f[2 : n_mels + 2] - mel_f[:n_mels]))[:, np.newaxis]
    if not np.all((mel_f[:-2] == 0) | (weights.max(axis=1) > 0)):
        warnings.warn("Empty filters detected in mel frequency basis. Some channels will produce empty responses. "
                      "Try increasing your sampling rate (and fmax) or reducing n_mels.", stacklevel=2)
    return weights


def power_to_db(power: np.ndarray, amin: float = AMIN) -> np.ndarray:
    """librosa.power_to_db(power, ref=1.0, amin=amin, top_db=None)."""
    log_spec = 10.0 * np.log10(np.maximum(amin, power))
    log_spec -= 10.0 * np.log10(np.maximum(amin, 1.0))
    return log_spec


def mfcc_of_log_mel(log_mel: np.ndarray, n_mfcc: int = N_MFCC) -> np.ndarray:
    """librosa.feature.mfcc(S=log_mel, n_mfcc=n_mfcc): the orthonormal DCT-II over the mel axis (-2)."""
    import scipy.fft

    return scipy.fft.dct(log_mel, axis=-2, type=2, norm="ortho")[..., :n_mfcc, :]


@lru_cache(maxsize=8)
def _filters(rate: int) -> tuple[np.ndarray, np.ndarray]:
    n_fft = int(round(rate * WINDOW_S))
    mel = mel_filters(rate, n_fft, N_MELS, fmax=min(rate / 2, PAPER_NYQUIST_HZ))
    window = np.hanning(n_fft + 1)[:-1].astype(np.float32)  # periodic Hann, as librosa uses
    return mel.astype(np.float32), window


def window_length(rate: int) -> int:
    return int(round(rate * WINDOW_S))


def mfcc_windows(windows: np.ndarray, rate: int) -> np.ndarray:
    """MFCCs of audio windows (n, window_length(rate)) of mono float samples -> (n, 13) float32."""
    mel, window = _filters(check_rate(rate))
    if windows.ndim != 2 or windows.shape[1] != len(window):
        raise ValueError(f"expected windows of {len(window)} samples at {rate} Hz, got {windows.shape}")
    if len(windows) == 0:
        return np.zeros((0, N_MFCC), np.float32)
    if len(windows) > BLOCK:  # long recordings: a block at a time, so the spectra never all live at once
        return np.concatenate([mfcc_windows(windows[i : i + BLOCK], rate) for i in range(0, len(windows), BLOCK)])
    spectrum = np.fft.rfft(windows.astype(np.float32) * window, axis=1)
    power = (spectrum.real**2 + spectrum.imag**2).astype(np.float32)
    log_mel = power_to_db(power @ mel.T)
    return mfcc_of_log_mel(log_mel.T).T.astype(np.float32)


#: audio rates a window may be cut at (the recordings layer enforces the same bounds on audio_info)
MIN_RATE = 1_000
MAX_RATE = 768_000
#: windows per FFT block: bounds the memory of a long recording (results equal the one-block ones row by row)
BLOCK = 2048


def check_rate(rate) -> int:
    """The rate as an int, or ValueError when no microphone records at it (buffers are sized from it)."""
    if not isinstance(rate, (int, np.integer)) or not MIN_RATE <= int(rate) <= MAX_RATE:
        raise ValueError(f"audio rate {rate!r} Hz is outside {MIN_RATE}..{MAX_RATE} Hz")
    return int(rate)


def tick_windows(mono: np.ndarray, rate: int, start_ns: int, ticks_ns: np.ndarray):
    """Slice the window [t - 0.1 s, t) for each tick out of a mono clip.

    Returns (windows (n, L), stale (n,) bool): a window that reaches before
    the clip's first sample or past its last is zero-filled there and stale.
    """
    length = window_length(check_rate(rate))
    ticks_ns = np.asarray(ticks_ns, np.int64)
    mono = np.asarray(mono, np.float32).reshape(-1)
    end = np.floor((ticks_ns - start_ns) * rate / 1e9).astype(np.int64)  # exclusive sample index of t
    begin = end - length
    stale = (begin < 0) | (end > len(mono))
    # a zero-padded copy of the clip and a strided view over it: only the (n, L) output is allocated
    padded = np.zeros(len(mono) + 2 * length, np.float32)
    padded[length : length + len(mono)] = mono
    start = np.clip(begin + length, 0, len(mono) + length)  # fully outside: an all-zero window of the padding
    views = np.lib.stride_tricks.sliding_window_view(padded, length)
    windows = views[start] if len(ticks_ns) else np.zeros((0, length), np.float32)
    return np.ascontiguousarray(windows, dtype=np.float32), stale
