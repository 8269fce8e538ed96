"""Frequency responses measured from time series: the H1 estimator and the -3 dB bandwidth.

H1 = S_uy / S_uu (Welch cross and auto spectra, Hann windows of ``H1_SEGMENT_S``, half overlap), with
its coherence; a bandwidth is read only where the coherence exceeds ``MIN_COHERENCE``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

H1_SEGMENT_S = 4.0
MIN_COHERENCE = 0.9


def h1_estimate(u: np.ndarray, y: np.ndarray, fs_Hz: float, segment_s: float = H1_SEGMENT_S):
    """(f [Hz], H1 complex, coherence) of y over u."""
    nper = int(round(segment_s * fs_Hz))
    u = np.asarray(u, float) - np.mean(u)
    y = np.asarray(y, float) - np.mean(y)
    f, Suu = signal.welch(u, fs_Hz, nperseg=nper)
    _, Suy = signal.csd(u, y, fs_Hz, nperseg=nper)
    _, coh = signal.coherence(u, y, fs_Hz, nperseg=nper)
    with np.errstate(divide="ignore", invalid="ignore"):
        H = Suy / Suu
    return f, H, coh


def measured_bandwidth_Hz(f, H, coh, f_min: float, f_max: float) -> float:
    """First -3 dB crossing of |H| in [f_min, f_max] where the coherence is high (log-interpolated)."""
    ok = (f >= f_min) & (f <= f_max) & (coh >= MIN_COHERENCE)
    fk, mk = f[ok], 20 * np.log10(np.abs(H[ok]))
    idx = np.nonzero((mk[:-1] >= -3.0) & (mk[1:] < -3.0))[0]
    if not len(idx):
        return math.nan
    i = idx[0]
    a = (-3.0 - mk[i]) / (mk[i + 1] - mk[i])
    return float(np.exp(np.log(fk[i]) + a * (np.log(fk[i + 1]) - np.log(fk[i]))))
