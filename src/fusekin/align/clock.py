"""Putting devices on one clock: how a Kinect's clock is mapped onto the reference's. The lag between
two signals by normalised cross-correlation (:func:`estimate_lag`; from many tracked points by a
weighted median, :func:`estimate_lag_points`), the clock's offset and rate from lags in sliding windows
(:func:`estimate_clock`), their results (:class:`LagEstimate`, :class:`ClockModel`) and the clocks that
are assumed rather than estimated (:meth:`ClockModel.identity`, :meth:`ClockModel.start_aligned`,
:meth:`LagEstimate.zero`).

Conventions. A lag maps a device's clock onto the reference clock: ``t_ref = t_dev + lag_s``, so the
event seen by the device at ``t_dev`` happens at ``t_dev + lag_s`` on the reference. A clock model is
``t_ref = offset_s + rate * t_dev``. Default parameters come from the ``[sync]`` section of
``models/preprocess.toml``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusekin.align.correlation import grid_correlation
from fusekin.errors import AlignmentError
from fusekin.models import settings
from fusekin.preprocess import fill_linear

@dataclass(frozen=True)
class LagEstimate:
    """The offset that best aligns a device signal with the reference.

    Attributes
    ----------
    lag_s : float
        ``t_ref = t_dev + lag_s``, seconds.
    confidence : float
        In [0, 1]: ``peak_corr - max(second_corr, 0)``, the margin by which the best alignment beats the
        best alternative outside its main lobe; 0 when the peak lies at the edge of the search range.
        A periodic movement (several repetitions) gives several near-equal peaks and a low confidence.
    peak_corr : float
        Normalised cross-correlation (Pearson r over the overlap) at the peak, parabola-interpolated.
    second_corr : float
        The highest correlation outside the main lobe of the peak (NaN when the lobe fills the range).
    n_overlap : int
        Grid samples that overlap at the peak.
    fs : float
        Rate of the common grid, Hz.
    at_edge : bool
        The peak is at a boundary of the search range (the true lag may lie outside it).
    """

    lag_s: float
    confidence: float
    peak_corr: float
    second_corr: float
    n_overlap: int
    fs: float
    at_edge: bool

    @classmethod
    def zero(cls, confidence: float = 1.0) -> "LagEstimate":
        """No estimate: a lag of 0 assumed, with the given confidence (1 for a device that is its own
        reference, 0 for a guess)."""
        return cls(0.0, confidence, 1.0, float("nan"), 0, 0.0, False)


@dataclass(frozen=True)
class ClockModel:
    """Linear map from a device clock to the reference clock, ``t_ref = offset_s + rate * t_dev``.

    Attributes
    ----------
    offset_s : float
        Reference time at device time 0, s.
    rate : float
        Reference seconds per device second (1 + rate error; 1e-4 = 100 ppm).
    residual_s : float
        RMS residual of the window lags about the fitted line, s (NaN when fewer than 3 windows).
    n_windows : int
        Windows used in the fit.
    window_t_s, window_lag_s, window_used : ndarray, shape (W,)
        Centre (device clock), lag and use of every window tried, for diagnostics.
    """

    offset_s: float
    rate: float
    residual_s: float
    n_windows: int
    window_t_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    window_lag_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    window_used: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=bool))

    def to_reference(self, t_dev):
        """Device times (s, any shape) -> reference times (s)."""
        return self.offset_s + self.rate * np.asarray(t_dev, dtype=float)

    def to_device(self, t_ref):
        """Reference times (s, any shape) -> device times (s)."""
        return (np.asarray(t_ref, dtype=float) - self.offset_s) / self.rate

    @classmethod
    def identity(cls) -> "ClockModel":
        """The reference's own clock (the anchor Kinect without a marker reference)."""
        return cls(0.0, 1.0, 0.0, 0)

    @classmethod
    def start_aligned(cls, t_dev0: float, t_ref0: float) -> "ClockModel":
        """The assumption that the device and the reference started together (at device time
        ``t_dev0`` and reference time ``t_ref0``, s), for a trial with no motion to synchronise on."""
        return cls(float(t_ref0 - t_dev0), 1.0, float("nan"), 0)


def _median_rate(t: np.ndarray) -> float:
    dt = np.median(np.diff(t))
    return 1.0 / dt


def estimate_lag(t_a, a, t_b, b, max_lag_s: float | None = None, fs: float | None = None,
                 center_s: float | None = None, refine: bool = True,
                 min_overlap_s: float | None = None) -> LagEstimate:
    """Clock offset between a device signal and the reference by normalised cross-correlation.

    Both signals are resampled by cubic splines onto uniform grids of rate ``fs`` and standardised; the
    Pearson correlation over the overlap is computed for every grid lag (by FFT, NaN-aware), the peak
    is searched within ``center_s +- max_lag_s`` and refined to a fraction of a grid step by fitting a
    parabola through the peak and its two neighbours. Pearson r ignores scale and offset, so a Kinect
    joint's height in camera space (m) aligns with a marker's height in the lab (m, another origin).

    Parameters
    ----------
    t_a, a : array_like, shape (N,)
        Device times (s, its own clock, strictly increasing) and signal, e.g. a joint's vertical
        position. NaN = missing.
    t_b, b : array_like, shape (M,)
        The reference's times and signal, e.g. the matching marker's vertical position.
    max_lag_s : float, optional
        Half-width of the search range, s. Default ``[sync] max_lag_s``.
    fs : float, optional
        Rate of the common grid, Hz; default: the higher of the two median sampling rates.
    center_s : float, optional
        Centre of the search range, s; default ``t_b[0] - t_a[0]`` (the two recordings started together).
    refine : bool
        Parabolic sub-sample interpolation of the peak.
    min_overlap_s : float, optional
        Lags whose overlap is shorter are not considered; default half the shorter recording.

    Returns
    -------
    LagEstimate

    Raises
    ------
    AlignmentError
        A constant signal, or no lag in the range with enough overlap.
    """
    t_a, a, t_b, b = (np.asarray(v, dtype=float) for v in (t_a, a, t_b, b))
    for name, t, x in (("a", t_a, a), ("b", t_b, b)):
        if t.ndim != 1 or x.shape != t.shape or t.size < 4:
            raise ValueError(f"t_{name} and {name} must be 1-D of equal length (>= 4 samples)")
    if max_lag_s is None:
        max_lag_s = float(settings()["sync"]["max_lag_s"])
    if fs is None:
        fs = max(_median_rate(t_a), _median_rate(t_b))
    ga, gb, m, r, n = grid_correlation(t_a, a, t_b, b, fs)
    base = t_b[0] - t_a[0]                      # lag of grid shift m = 0
    if center_s is None:
        center_s = base
    if min_overlap_s is None:
        min_overlap = 0.5 * min(np.isfinite(ga).sum(), np.isfinite(gb).sum())
    else:
        min_overlap = min_overlap_s * fs
    idx = _lags_in_range(base + m / fs, r, n, center_s, max_lag_s, fs, min_overlap)
    rr = np.full(r.shape, -np.inf)
    rr[idx] = r[idx]
    k = int(idx[np.argmax(r[idx])])
    at_edge = not (0 < k < r.size - 1 and np.isfinite(rr[k - 1]) and np.isfinite(rr[k + 1]))
    peak, delta = _refined_peak(rr, k) if refine and not at_edge else (float(r[k]), 0.0)
    second = _second_peak(rr, r, idx, k)
    conf = 0.0 if at_edge else float(np.clip(peak - max(0.0 if np.isnan(second) else second, 0.0), 0, 1))
    return LagEstimate(float(base + (m[k] + delta) / fs), conf, min(peak, 1.0), second, int(n[k]),
                       float(fs), bool(at_edge))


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


def estimate_lag_points(t_a, a, t_b, b, max_lag_s: float | None = None, fs: float | None = None,
                        center_s: float | None = None, min_overlap_s: float | None = None,
                        min_valid: float = 0.9, agree_s: float = 0.02,
                        max_bridge_s: float = 0.5) -> LagEstimate:
    """Clock offset from many tracked points (e.g. a skeleton's joints): one lag per point, combined by
    a weighted median.

    Each point seen in at least ``min_valid`` of both systems' frames gives a 1-D signal, its centred
    trajectory projected on the reference trajectory's first principal direction (short gaps bridged
    linearly), and a lag from :func:`estimate_lag`; the weight is the point's RMS motion along that
    direction times its peak correlation, so the moving limb decides. The median resists the points
    whose device trajectory is distorted (a Kinect joint pulled by occlusion, a pose-dependent bias),
    which shift a single pooled correlation peak.

    Parameters
    ----------
    t_a : ndarray, shape (N,)
        Device times, s (its own clock).
    a : ndarray, shape (N, P, 3)
        Device points in the reference's space (a rough pose is enough), NaN allowed.
    t_b : ndarray, shape (M,)
    b : ndarray, shape (M, P, 3)
        Reference points, same order.
    max_lag_s, fs, center_s, min_overlap_s
        As :func:`estimate_lag` (``max_lag_s`` default ``[sync] max_lag_s``).
    min_valid : float
        Fraction of frames in which a point must be seen by both systems (for the device: of the frames
        in which it saw any point, :func:`_seen_points`).
    max_bridge_s : float
        Longer device outages (no point seen) stay missing instead of being bridged.
    agree_s : float
        Points whose lag lies within this of the median count as agreeing (for the confidence).

    Returns
    -------
    LagEstimate
        ``lag_s`` the weighted median; ``confidence`` the weight fraction of points that agree, times the
        weighted mean confidence of their individual estimates; ``peak_corr`` the weighted mean peak
        correlation; ``n_overlap`` the number of points used.

    Raises
    ------
    AlignmentError
        No point is seen well enough by both systems, or none gives a lag.
    """
    if max_lag_s is None:
        max_lag_s = float(settings()["sync"]["max_lag_s"])
    t_a, t_b, a, b = (np.asarray(v, float) for v in (t_a, t_b, a, b))
    seen, outage = _seen_points(t_a, a, b, min_valid, max_bridge_s)
    lags, w, conf, peak, edge = [], [], [], [], []
    for p in np.flatnonzero(seen):
        g = fill_linear(b[:, p])
        g = g - g.mean(0)
        _, sv, vt = np.linalg.svd(g, full_matrices=False)
        d = fill_linear(a[:, p])
        d[outage] = np.nan                      # the correlation uses the frames that exist
        d = d - np.nanmean(d, axis=0)
        try:
            e = estimate_lag(t_a, d @ vt[0], t_b, g @ vt[0], max_lag_s, fs, center_s,
                             min_overlap_s=min_overlap_s)
        except AlignmentError:
            continue
        lags.append(e.lag_s)
        w.append(sv[0] / np.sqrt(g.shape[0]) * max(e.peak_corr, 0.0))
        conf.append(e.confidence)
        peak.append(e.peak_corr)
        edge.append(e.at_edge)
    if not lags or sum(w) <= 0:
        raise AlignmentError("no point is tracked well enough by both systems to estimate a lag")
    lags, w, conf, peak = map(np.asarray, (lags, w, conf, peak))
    order = np.argsort(lags)
    cw = np.cumsum(w[order])
    lag = float(lags[order][np.searchsorted(cw, 0.5 * cw[-1])])
    agree = np.abs(lags - lag) <= agree_s
    confidence = float(w[agree].sum() / w.sum() * np.sum(w * conf) / w.sum())
    e_fs = fs if fs is not None else max(_median_rate(t_a), _median_rate(t_b))
    return LagEstimate(lag, confidence, float(np.sum(w * peak) / w.sum()), float("nan"), int(len(lags)),
                       float(e_fs), bool(np.asarray(edge)[agree].any()))


def _seen_points(t_a, a, b, min_valid: float, max_bridge_s: float):
    """The points (P,) seen well enough by both systems, and the device frames (N,) inside an outage.

    A frame in which the device saw no point at all (the subject lost, the sensor out) says nothing
    about any one point: the fraction seen counts the frames that exist, and such an outage, when
    longer than ``max_bridge_s``, stays missing instead of being bridged by a straight line."""
    fin = np.isfinite(a).all(-1)
    body = fin.any(-1)
    outage = _long_gaps(t_a, np.where(body, 0.0, np.nan), max_bridge_s)
    seen = (fin[body].mean(0) >= min_valid if body.any() else np.zeros(a.shape[1], bool)) \
        & (np.isfinite(b).all(-1).mean(0) >= min_valid)
    return seen, outage


def _long_gaps(t: np.ndarray, x: np.ndarray, max_bridge_s: float) -> np.ndarray:
    """(N,) bool: the samples of ``x`` (N, ...) inside a run of missing samples that spans more than
    ``max_bridge_s`` seconds between the valid samples around it (runs at the ends count too)."""
    ok = np.isfinite(x.reshape(len(x), -1)).all(-1)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return ~ok
    # time from the previous valid sample to the next, for every missing sample
    prev = np.maximum.accumulate(np.where(ok, np.arange(len(x)), 0))
    nxt = np.minimum.accumulate(np.where(ok, np.arange(len(x)), len(x) - 1)[::-1])[::-1]
    t_prev = np.where(np.arange(len(x)) < idx[0], -np.inf, t[prev])
    t_next = np.where(np.arange(len(x)) > idx[-1], np.inf, t[nxt])
    return ~ok & (t_next - t_prev > max_bridge_s)


def estimate_clock(t_a, a, t_b, b, window_s: float | None = None, step_s: float | None = None,
                   max_lag_s: float | None = None, window_max_lag_s: float | None = None,
                   min_confidence: float | None = None, fs: float | None = None,
                   center_s: float | None = None, lag_fn=None, reject_k: float | None = None) -> ClockModel:
    """Clock offset and rate of a device relative to the reference, ``t_ref = offset + rate * t_dev``.

    A whole-record lag (:func:`estimate_lag`) locates the overlap; the lag is then estimated in sliding
    windows of the device signal, each searched near the whole-record lag, and a line
    ``t_dev_centre + lag = offset + rate * t_dev_centre`` is fitted through the windows by least squares
    weighted by their confidence. Windows below ``min_confidence`` (e.g. the subject at rest) are
    dropped, then those whose residual exceeds ``reject_k`` robust SDs, and the line is refitted.
    With fewer than 2 usable windows the rate cannot be observed: it is set to 1 and the offset is the
    whole-record lag (over a 10 s trial a 100 ppm rate error shifts the clock by 1 ms).

    Parameters
    ----------
    t_a, a, t_b, b : array_like
        As in :func:`estimate_lag` (device, then reference).
    window_s, step_s, max_lag_s, window_max_lag_s, min_confidence, reject_k : float, optional
        Defaults: ``[sync]`` in preprocess.toml.
    fs, center_s : float, optional
        As in :func:`estimate_lag`.
    lag_fn : callable, optional
        The lag estimator, :func:`estimate_lag` (1-D signals, the default) or :func:`estimate_lag_points`
        (point trajectories (N, P, 3)); any function with their signature.

    Returns
    -------
    ClockModel
    """
    cfg = settings()["sync"]
    window_s = float(cfg["window_s"] if window_s is None else window_s)
    step_s = float(cfg["step_s"] if step_s is None else step_s)
    max_lag_s = float(cfg["max_lag_s"] if max_lag_s is None else max_lag_s)
    wml = float(cfg["window_max_lag_s"] if window_max_lag_s is None else window_max_lag_s)
    min_conf = float(cfg["min_confidence"] if min_confidence is None else min_confidence)
    reject_k = float(cfg["reject_k"] if reject_k is None else reject_k)
    t_a, a, t_b, b = (np.asarray(v, dtype=float) for v in (t_a, a, t_b, b))
    if fs is None:
        fs = max(_median_rate(t_a), _median_rate(t_b))
    lag_fn = estimate_lag if lag_fn is None else lag_fn
    whole = lag_fn(t_a, a, t_b, b, max_lag_s, fs, center_s)
    starts = np.arange(t_a[0], t_a[-1] - window_s + 1e-9, step_s)
    tc, lags, conf = [], [], []
    margin = wml + 2.0 / fs
    for w0 in starts:
        sa = (t_a >= w0) & (t_a <= w0 + window_s)
        sb = (t_b >= w0 + whole.lag_s - margin) & (t_b <= w0 + window_s + whole.lag_s + margin)
        if sa.sum() < 4 or sb.sum() < 4:
            continue
        try:
            e = lag_fn(t_a[sa], a[sa], t_b[sb], b[sb], wml, fs, center_s=whole.lag_s,
                       min_overlap_s=0.9 * window_s)
        except AlignmentError:
            continue
        tc.append(w0 + 0.5 * window_s)
        lags.append(e.lag_s)
        conf.append(e.confidence)
    tc, lags, conf = np.array(tc), np.array(lags), np.array(conf)
    used = conf >= min_conf
    if used.sum() < 2:
        return ClockModel(whole.lag_s, 1.0, float("nan"), int(used.sum()), tc, lags, used)
    y = tc + lags
    for _ in range(5):
        offset, rate = _weighted_line(tc[used], y[used], conf[used])
        res = y - (offset + rate * tc)
        mad = 1.4826 * np.median(np.abs(res[used] - np.median(res[used])))
        keep = (conf >= min_conf) & (np.abs(res) <= reject_k * max(mad, 1e-6 / fs))
        if keep.sum() < 2 or np.array_equal(keep, used):
            break
        used = keep
    offset, rate = _weighted_line(tc[used], y[used], conf[used])
    res = y[used] - (offset + rate * tc[used])
    resid = float(np.sqrt(np.mean(res ** 2))) if used.sum() >= 3 else float("nan")
    return ClockModel(float(offset), float(rate), resid, int(used.sum()), tc, lags, used)


def clock_jump(t_a, a, t_b, b, lag_s: float, min_gap_s: float = 0.5, min_side_s: float = 2.0,
               max_lag_s: float | None = None, min_confidence: float = 0.15, tol_s: float = 0.1):
    """A forward jump of the device clock hidden in a gap of its stamps: the lag estimated on each
    side of the longest gap (:func:`estimate_lag_points`, searched within ``max_lag_s`` of ``lag_s``)
    disagrees.

    A gap in ``t_a`` is either frames that are missing (a dropout: the lag is the same on both
    sides) or a clock that jumped forward while the frames went on (the lag changes by the jump). Only
    gaps longer than ``min_gap_s`` with at least ``min_side_s`` of frames on each side are tested, and
    only estimates of confidence ``min_confidence`` or more count (half the windows' ``[sync]
    min_confidence``: a side is a few seconds, shorter than a window, and a wrong refusal costs one
    Kinect of one trial, with its reason given, where a missed jump shifts its frames by seconds).

    Returns
    -------
    (t_gap_s, jump_s) or None
        Device time of the frame after the gap and the change of the lag, s (positive: the stamps
        jumped forward), when the two sides disagree by more than ``tol_s``.
    """
    t_a = np.asarray(t_a, float)
    if t_a.size < 8:
        return None
    d = np.diff(t_a)
    g = int(np.argmax(d))
    if d[g] <= min_gap_s or t_a[g] - t_a[0] < min_side_s or t_a[-1] - t_a[g + 1] < min_side_s:
        return None
    # a forward jump of J s leaves a gap of J s plus a frame: no side's lag lies farther from the
    # whole-record lag than the gap (a wider search lets a short side lock onto another repetition)
    search = float(d[g]) + 0.5 if max_lag_s is None else min(max_lag_s, float(d[g]) + 0.5)
    sides = []
    for sl in (slice(0, g + 1), slice(g + 1, None)):
        try:
            e = estimate_lag_points(t_a[sl], a[sl], t_b, b, search, center_s=lag_s,
                                    min_overlap_s=0.5 * (t_a[sl][-1] - t_a[sl][0]))
        except AlignmentError:
            return None
        if e.confidence < min_confidence:
            return None
        sides.append(e.lag_s)
    jump = sides[0] - sides[1]
    return (float(t_a[g + 1]), float(jump)) if abs(jump) > tol_s else None


def _weighted_line(x, y, w):
    """Weighted least-squares y = c0 + c1 x (centred for conditioning: device clocks have large origins)."""
    xm = np.sum(w * x) / np.sum(w)
    ym = np.sum(w * y) / np.sum(w)
    c1 = np.sum(w * (x - xm) * (y - ym)) / np.sum(w * (x - xm) ** 2)
    return ym - c1 * xm, c1


__all__ = ["ClockModel", "LagEstimate", "clock_jump", "estimate_clock", "estimate_lag", "estimate_lag_points"]
