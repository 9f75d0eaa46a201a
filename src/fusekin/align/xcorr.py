"""The normalised cross-correlation of many signal pairs at once, behind :func:`fusekin.align.clock.estimate_lag`
and :func:`~fusekin.align.clock.estimate_lag_points`: the signals resampled onto one uniform grid and
standardised (:func:`on_grid`), Pearson r over the overlap for every grid lag by FFT, NaN-aware
(:func:`ncc_all_lags`), and the peak within the search range refined by a parabola (:func:`peak_of`).

Every function works row by row on (P, N) arrays, so that the P points of a skeleton share one spline and
one FFT call; each row's numbers are those of the row alone.
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy import fft as sfft

from fusekin.errors import AlignmentError
from fusekin.preprocess import resample_cubic


def on_grid(t, X, fs):
    """Cubic-spline resampling of the rows of X (P, N) onto a uniform grid starting at t[0], each row
    standardised (zero mean, unit SD): (P, n), and (P,) True for a row that is constant or empty."""
    n = int(np.floor((t[-1] - t[0]) * fs + 1e-9)) + 1
    # one spline for the rows that share a validity mask; row-wise statistics on contiguous rows keep
    # each row's pairwise sums exactly those of the row alone
    g = np.ascontiguousarray(resample_cubic(t, X.T, t[0] + np.arange(n) / fs).T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)         # an empty row: flagged below
        sd = np.nanstd(g, axis=1)
        mean = np.nanmean(g, axis=1)
    bad = ~np.isfinite(sd) | (sd == 0)
    # standardising first keeps the running sums below well conditioned
    return (g - mean[:, None]) / np.where(bad, 1.0, sd)[:, None], bad


def ncc_all_lags(a: np.ndarray, b: np.ndarray):
    """Pearson r between a[p, k] and b[p, k + m] over their overlap, for every m, NaN-aware, by FFT,
    for each row p of a (P, na) and b (P, nb).

    Returns (m, r, n): m (na + nb - 1,) from -(na - 1) to nb - 1, r (P, na + nb - 1) (NaN where
    undefined), overlap counts (P, na + nb - 1).
    """
    na, nb = a.shape[1], b.shape[1]
    wa, wb = np.isfinite(a), np.isfinite(b)
    a0, b0 = np.where(wa, a, 0.0), np.where(wb, b, 0.0)
    L = sfft.next_fast_len(na + nb - 1, real=True)
    # correlation sum_k u[k] v[k+m] = convolution of v with reversed u
    FA = sfft.rfft(np.stack([wa, a0, a0 * a0])[..., ::-1].astype(float), L, axis=-1)
    FB = sfft.rfft(np.stack([wb, b0, b0 * b0]).astype(float), L, axis=-1)
    pairs = ((0, 0), (1, 0), (0, 1), (1, 1), (2, 0), (0, 2))
    prods = np.stack([FA[i] * FB[j] for i, j in pairs])
    c = sfft.irfft(prods, L, axis=-1)[..., : na + nb - 1]
    n, sa, sb, sab, saa, sbb = c
    n = np.rint(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = sab - sa * sb / n
        va = saa - sa * sa / n
        vb = sbb - sb * sb / n
        r = cov / np.sqrt(va * vb)
    r[(n < 3) | ~(va > 0) | ~(vb > 0)] = np.nan
    m = np.arange(-(na - 1), nb)
    return m, np.clip(r, -1.0, 1.0), n.astype(int)



def peak_of(lag_grid, r, n, center_s, max_lag_s, fs, min_overlap, refine) -> tuple:
    """The correlation peak of one row within ``center_s +- max_lag_s``.

    Parameters
    ----------
    lag_grid : ndarray, shape (K,)
        The lag of each grid shift, s. ``r``, ``n`` : (K,) its correlation and overlap count.
    min_overlap : float
        Fewest overlapping grid samples a lag may have. ``refine``: parabolic sub-sample interpolation.

    Returns
    -------
    (k, delta, peak, second, confidence, at_edge)
        The grid shift's index and its sub-sample shift (grid steps), the peak and the second-highest
        correlation (see :class:`fusekin.align.clock.LagEstimate`).

    Raises
    ------
    AlignmentError
        No lag in the range with enough overlap.
    """
    idx = _lags_in_range(lag_grid, r, n, center_s, max_lag_s, fs, min_overlap)
    rr = np.full(r.shape, -np.inf)
    rr[idx] = r[idx]
    k = int(idx[np.argmax(r[idx])])
    at_edge = not (0 < k < r.size - 1 and np.isfinite(rr[k - 1]) and np.isfinite(rr[k + 1]))
    peak, delta = _refined_peak(rr, k) if refine and not at_edge else (float(r[k]), 0.0)
    second = _second_peak(rr, r, idx, k)
    conf = 0.0 if at_edge else float(np.clip(peak - max(0.0 if np.isnan(second) else second, 0.0), 0, 1))
    return k, delta, peak, second, conf, at_edge


def _lags_in_range(lag, r, n, center_s, max_lag_s, fs, min_overlap) -> np.ndarray:
    """Indices of the grid lags (s) within ``center_s +- max_lag_s`` that overlap enough and have a
    correlation; raises AlignmentError when there is none."""
    in_range = (np.abs(lag - center_s) <= max_lag_s + 0.5 / fs) & (n >= min_overlap) & np.isfinite(r)
    idx = np.nonzero(in_range)[0]
    if idx.size == 0:
        raise AlignmentError(f"no lag within {center_s:.3f} +- {max_lag_s} s overlaps the reference "
                             f"enough ({min_overlap / fs:.2f} s needed)")
    return idx


def _refined_peak(rr: np.ndarray, k: int) -> tuple[float, float]:
    """The peak correlation and its sub-sample shift (grid steps, in [-0.5, 0.5]) from the parabola
    through ``rr[k - 1 : k + 2]``; the grid peak itself where the parabola does not open downwards."""
    y0, y1, y2 = rr[k - 1], rr[k], rr[k + 1]
    den = y0 - 2 * y1 + y2
    if den < 0:
        delta = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
        return float(y1 - 0.25 * (y0 - y2) * delta), delta
    return float(y1), 0.0


def _second_peak(rr: np.ndarray, r: np.ndarray, idx: np.ndarray, k: int) -> float:
    """The highest correlation in range outside the peak's main lobe (NaN when the lobe fills it)."""
    # main lobe: from the peak down to the nearest local minimum (or the range's end) on each side
    fin = np.isfinite(rr)
    stop_lo = np.nonzero(~fin[:k] | (rr[:k] > rr[1:k + 1]))[0]
    lo = int(stop_lo[-1]) + 1 if stop_lo.size else 0
    stop_hi = np.nonzero(~fin[k + 1:] | (rr[k + 1:] > rr[k:-1]))[0]
    hi = k + int(stop_hi[0]) if stop_hi.size else rr.size - 1
    outside = idx[(idx < lo) | (idx > hi)]
    return float(np.max(r[outside])) if outside.size else float("nan")
