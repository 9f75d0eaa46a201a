"""Marker gaps: finding the runs of missing samples, filling the short interior ones by cubic splines
(the study's gap filling: Matias 2016, as recorded in the project brief), and the linear bridge that
lets a transform which cannot take NaN (filters, cross-correlation) run over a gappy signal.

NaN marks a missing sample on input and on output; time is on axis 0.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from fusekin.models import settings
from fusekin.preprocess.common import mask_runs

#: dtype of the gap report of :func:`fill_gaps`.
GAP_DTYPE = np.dtype([("marker", np.int64), ("start", np.int64), ("length", np.int64),
                      ("filled", np.bool_), ("edge", np.bool_)])


def _point_missing(x: np.ndarray) -> np.ndarray:
    """(N, C) missing mask: columns of a 1-D/2-D array, or points (last axis = coordinates) for 3-D+."""
    if x.ndim <= 2:
        return ~np.isfinite(x.reshape(x.shape[0], -1))
    return ~np.all(np.isfinite(x), axis=-1).reshape(x.shape[0], -1)


def fill_linear(X: np.ndarray) -> np.ndarray:
    """Fill NaN in each column of (N, C) by linear interpolation between the neighbouring valid samples
    (sample index as abscissa), holding the first/last valid value at the ends; all-NaN columns -> 0.
    Used only to feed transforms that cannot take NaN; callers restore the NaN afterwards."""
    valid = np.isfinite(X)
    if valid.all():
        return X.copy()
    n = X.shape[0]
    i = np.arange(n)[:, None]
    prev = np.maximum.accumulate(np.where(valid, i, -1), axis=0)
    nxt = np.minimum.accumulate(np.where(valid, i, n)[::-1], axis=0)[::-1]
    # only the missing samples are interpolated (gathering every sample made this the alignment's
    # hot spot); the arithmetic is the same for each
    r, c = np.nonzero(~valid)
    p, q = prev[r, c], nxt[r, c]
    p, q = np.where(p >= 0, p, q), np.where(q < n, q, p)
    empty = ~valid.any(axis=0)
    p[empty[c]] = 0
    q[empty[c]] = 0
    x0, x1 = X[p, c], X[q, c]
    span = q - p
    w = np.where(span > 0, (r - p) / np.where(span > 0, span, 1), 0.0)
    out = X.copy()
    out[r, c] = x0 + w * (x1 - x0)
    out[:, empty] = 0.0
    return out


def find_gaps(x) -> list[np.ndarray]:
    """Runs of missing samples in each channel.

    Parameters
    ----------
    x : array_like, shape (N,), (N, C) or (N, M, D)
        Time on axis 0. For 1-D and 2-D input each column is a channel; for 3-D input each point
        ``x[:, m]`` is a channel (e.g. a marker, D = 3 coordinates) and is missing when any of its
        coordinates is NaN.

    Returns
    -------
    list of ndarray of int, one per channel, each of shape (G, 2)
        ``(start, stop)`` frame indices of each gap, ``stop`` exclusive (length = stop - start).

    Examples
    --------
    >>> find_gaps(np.array([0.0, np.nan, np.nan, 3.0, np.nan]))[0].tolist()
    [[1, 3], [4, 5]]
    """
    x = np.asarray(x, dtype=float)
    miss = _point_missing(x)
    ch, start, stop = mask_runs(miss)
    counts = np.bincount(ch, minlength=miss.shape[1])
    pairs = np.stack([start, stop], axis=1)
    return np.split(pairs, np.cumsum(counts)[:-1])


def fill_gaps(x, max_gap_frames: int | None = None, t=None) -> tuple[np.ndarray, np.ndarray]:
    """Fill short interior gaps of marker trajectories by cubic-spline interpolation.

    For each marker, one cubic spline (``scipy.interpolate.CubicSpline``, not-a-knot ends) runs through
    all its valid samples, all coordinates at once, and fills the interior gaps of at most
    ``max_gap_frames`` missing frames. Longer gaps and gaps touching the first or last frame (edge gaps:
    a spline there would extrapolate) stay NaN. A marker with fewer than 4 valid samples is not filled.
    The study filled its marker gaps by cubic splines (Matias 2016, as recorded in the project brief).

    Parameters
    ----------
    x : array_like, shape (N, M, D)
        Marker positions (any unit), time on axis 0; a marker sample is missing when any coordinate is
        NaN (all its coordinates are NaN in the output then).
    max_gap_frames : int, optional
        Longest gap filled, in frames. Default: ``[gap_fill] max_gap_frames`` in preprocess.toml.
    t : array_like, shape (N,), optional
        Sample times (strictly increasing) for unevenly sampled data; default: the frame index.

    Returns
    -------
    filled : ndarray, shape (N, M, D)
    report : structured ndarray, dtype :data:`GAP_DTYPE`, shape (G,)
        Every gap found: ``marker`` (index), ``start`` (frame), ``length`` (frames), ``filled``,
        ``edge`` (touches the first or last frame). Unfilled gaps: ``report[~report["filled"]]``.

    Examples
    --------
    One marker moving along x at 1 unit a frame, hidden for frames 4 and 5:

    >>> x = np.zeros((10, 1, 3))
    >>> x[:, 0, 0] = np.arange(10.0)
    >>> x[4:6] = np.nan
    >>> filled, report = fill_gaps(x, max_gap_frames=3)
    >>> filled[3:7, 0, 0].round(6).tolist()
    [3.0, 4.0, 5.0, 6.0]
    >>> [(int(g["start"]), int(g["length"]), bool(g["filled"])) for g in report]
    [(4, 2, True)]
    """
    max_gap_frames = int(settings()["gap_fill"]["max_gap_frames"]) if max_gap_frames is None else max_gap_frames
    x = np.asarray(x, dtype=float)
    if x.ndim != 3:
        raise ValueError(f"fill_gaps expects (N, M, D) marker data, got shape {x.shape}")
    n = x.shape[0]
    s = np.arange(n, dtype=float) if t is None else np.asarray(t, dtype=float)
    if s.shape != (n,) or np.any(np.diff(s) <= 0):
        raise ValueError("t must be strictly increasing with one time per frame")
    miss = _point_missing(x)
    out = x.copy()
    out[miss] = np.nan
    ch, start, stop = mask_runs(miss)
    length = stop - start
    edge = (start == 0) | (stop == n)
    n_valid = (~miss).sum(axis=0)
    fill = ~edge & (length <= max_gap_frames) & (n_valid[ch] >= 4)
    for m in np.unique(ch[fill]):
        sel = fill & (ch == m)
        frames = np.concatenate([np.arange(a, b) for a, b in zip(start[sel], stop[sel])])
        ok = ~miss[:, m]
        out[frames, m] = CubicSpline(s[ok], x[ok, m], axis=0)(s[frames])
    report = np.empty(ch.size, dtype=GAP_DTYPE)
    report["marker"], report["start"], report["length"] = ch, start, length
    report["filled"], report["edge"] = fill, edge
    return out, report
