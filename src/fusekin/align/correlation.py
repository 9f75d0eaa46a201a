"""The normalised cross-correlation of two signals at every lag, on a common uniform grid: what
:func:`fusekin.align.clock.estimate_lag` searches for its peak (the cost of the alignment)."""
from __future__ import annotations

import threading

import numpy as np
from scipy import fft as sfft

from fusekin.errors import AlignmentError
from fusekin.preprocess import resample_cubic


def _on_grid(t, x, fs):
    """Cubic-spline resampling onto a uniform grid starting at t[0]; standardised (zero mean, unit SD)."""
    n = int(np.floor((t[-1] - t[0]) * fs + 1e-9)) + 1
    g = resample_cubic(t, x, t[0] + np.arange(n) / fs)
    sd = np.nanstd(g)
    if not np.isfinite(sd) or sd == 0:
        raise AlignmentError("signal is constant or empty: no structure to align")
    # standardising first keeps the running sums below well conditioned
    return (g - np.nanmean(g)) / sd


def _ncc_all_lags(a: np.ndarray, b: np.ndarray):
    """Pearson r between a[k] and b[k + m] over their overlap, for every m, NaN-aware, by FFT.

    Returns (m, r, n): m from -(len(a) - 1) to len(b) - 1, r (NaN where undefined), overlap counts.
    """
    wa, wb = np.isfinite(a), np.isfinite(b)
    a0, b0 = np.where(wa, a, 0.0), np.where(wb, b, 0.0)
    L = sfft.next_fast_len(a.size + b.size - 1, real=True)
    # correlation sum_k u[k] v[k+m] = convolution of v with reversed u
    FA = sfft.rfft(np.stack([wa, a0, a0 * a0])[:, ::-1].astype(float), L, axis=1)
    FB = sfft.rfft(np.stack([wb, b0, b0 * b0]).astype(float), L, axis=1)
    pairs = ((0, 0), (1, 0), (0, 1), (1, 1), (2, 0), (0, 2))
    prods = np.stack([FA[i] * FB[j] for i, j in pairs])
    c = sfft.irfft(prods, L, axis=1)[:, : a.size + b.size - 1]
    n, sa, sb, sab, saa, sbb = c
    n = np.rint(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = sab - sa * sb / n
        va = saa - sa * sa / n
        vb = sbb - sb * sb / n
        r = cov / np.sqrt(va * vb)
    r[(n < 3) | ~(va > 0) | ~(vb > 0)] = np.nan
    m = np.arange(-(a.size - 1), b.size)
    return m, np.clip(r, -1.0, 1.0), n.astype(int)


_CORR: dict = {}                # the last signal pairs' grids and correlations (grid_correlation)
_CORR_SIZE = 64                 # a trial's points, twice over (about 14 per sensor)
_LOCK = threading.Lock()


def grid_correlation(t_a, a, t_b, b, fs: float):
    """Both signals on their grids of rate ``fs`` Hz and their correlation at every lag.

    Returns
    -------
    ga, gb : ndarray
        :func:`_on_grid` of ``(t_a, a)`` and ``(t_b, b)``.
    m, r, n : ndarray
        :func:`_ncc_all_lags` of ``ga`` and ``gb``.

    All read-only, and kept for the last signal pairs (keyed by their bytes):
    :func:`fusekin.align.clock.estimate_clock` repeats the whole-record lag its caller has just estimated
    on the same signals about another search centre, and only the search differs.
    """
    key = (float(fs), t_a.tobytes(), a.tobytes(), t_b.tobytes(), b.tobytes())
    with _LOCK:                                     # threads of one process (a Dask worker) share it
        hit = _CORR.get(key)
    if hit is None:
        ga, gb = _on_grid(t_a, a, fs), _on_grid(t_b, b, fs)
        hit = (ga, gb, *_ncc_all_lags(ga, gb))
        for x in hit:
            x.flags.writeable = False
        with _LOCK:
            if len(_CORR) >= _CORR_SIZE:
                _CORR.pop(next(iter(_CORR)))      # the oldest
            _CORR[key] = hit
    return hit
