"""Resampling by cubic splines through the valid samples (the Kinect's 30 Hz onto the reference's
100 Hz, or any other time base), without bridging long gaps and without extrapolating.

Columns that share a validity mask share one vectorised spline (:func:`columns_by_mask`).
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from fusekin.models import settings
from fusekin.preprocess.common import as_columns


def columns_by_mask(valid: np.ndarray):
    """Group the columns of a boolean (N, C) array by identical columns: yields (mask (N,), columns).

    The columns are packed into bytes and compared as opaque byte strings: ``np.unique(valid.T, axis=0)``
    gives the same groups but was the alignment's hot spot (a structured-dtype sort per call).
    """
    if valid.shape[1] == 0:
        return
    packed = np.ascontiguousarray(np.packbits(valid, axis=0).T)             # (C, ceil(N / 8))
    keys = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = np.ravel(inverse)
    for g, c0 in enumerate(first):
        yield valid[:, c0], np.flatnonzero(inverse == g)


#: Bytes of spline coefficients built at a time (:func:`_spline_by_mask`).
SPLINE_BYTES = 4 * 2**20


def _spline_by_mask(t, X, valid, t_eval, max_span=np.inf):
    """Cubic splines through the valid samples of each column of X (N, C), evaluated at t_eval (K,).

    Columns sharing a validity mask share one vectorised spline. A point of t_eval gets NaN when it lies
    outside the column's valid range or inside an interval between consecutive valid samples longer than
    ``max_span`` (no bridging of long gaps, no extrapolation).
    """
    out = np.full((t_eval.size, X.shape[1]), np.nan)
    for mask, cols in columns_by_mask(valid):
        tv = t[mask]
        if tv.size < 2:
            continue
        j = np.searchsorted(tv, t_eval, side="right")
        inside = (t_eval >= tv[0]) & (t_eval <= tv[-1])
        jj = np.clip(j, 1, tv.size - 1)
        span = tv[jj] - tv[jj - 1]
        on_knot = tv[np.maximum(j - 1, 0)] == t_eval        # t_eval is a valid sample time
        ok = inside & ((span <= max_span * (1 + 1e-9)) | on_knot)
        # a few columns per spline on long records: its coefficients (4 per sample and column) would
        # otherwise be the alignment's largest array (each column's spline is the same either way)
        per = max(1, SPLINE_BYTES // (32 * tv.size))
        for c0 in range(0, cols.size, per):
            cc = cols[c0:c0 + per]
            y = CubicSpline(tv, X[np.ix_(mask, cc)], axis=0)(t_eval)
            y[~ok] = np.nan
            out[:, cc] = y
    return out


def resample_cubic(t, x, t_new, max_gap_s: float | None = None) -> np.ndarray:
    """Resample by cubic splines through the valid samples (e.g. Kinect 30 Hz -> 100 Hz).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s, strictly increasing (need not be uniform: dropped frames are simply absent).
    x : array_like, shape (N, ...)
        Values, time on axis 0; NaN = missing.
    t_new : array_like, shape (K,)
        Times to evaluate at, s (same clock as t).
    max_gap_s : float, optional
        Longest time between two consecutive valid samples that the spline may bridge; output times
        inside a wider gap, or outside the valid range (no extrapolation), are NaN. Default:
        ``[resample] max_gap_s`` in preprocess.toml.

    Returns
    -------
    ndarray, shape (K, ...)

    Examples
    --------
    Five samples of a ramp at 30 Hz, evaluated between them and beyond the last (no extrapolation):

    >>> t = np.arange(5) / 30.0
    >>> resample_cubic(t, 2.0 * t, np.array([0.01, 0.1, 0.2]), max_gap_s=0.1).round(6).tolist()
    [0.02, 0.2, nan]
    """
    max_gap_s = float(settings()["resample"]["max_gap_s"]) if max_gap_s is None else max_gap_s
    t = np.asarray(t, dtype=float)
    t_new = np.asarray(t_new, dtype=float)
    X, shape = as_columns(x)
    if t.shape != (X.shape[0],):
        raise ValueError(f"t has shape {t.shape}, expected ({X.shape[0]},)")
    if np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
        raise ValueError("t must be finite and strictly increasing")
    out = _spline_by_mask(t, X, np.isfinite(X), t_new.ravel(), max_span=max_gap_s)
    return out.reshape(t_new.shape + shape[1:])
