"""Fusion calibrated on the session's own data (issue 10): each sensor's systematic error estimated and
removed (:mod:`.systematic`), each sensor's jitter measured, then the filter and smoother once more.

:func:`fuse_self_calibrated` is what ``--method ukf`` runs offline. Cost: ``1 + iterations`` filter
passes plus the estimates (``info["self_calibration_s"]`` reports the part beyond one pass).
"""
from __future__ import annotations

import time

import numpy as np

from fusekin.fusion.engine import fuse_streams
from fusekin.fusion.noise import lab_measurements
from fusekin.fusion.systematic import (
    SystematicModel,
    correct_stream,
    estimate_biases,
    hidden_frames,
    group_rms,
    informative_residuals,
    interpolate_in_time,
    load_systematic_model,
    local_mean_on_grid,
)
from fusekin.fusion.ukf import FusionParams, load_params
from fusekin.models import kinect_model
from fusekin.skeleton import Skeleton


def fast_residuals(stream, t_out, fused, noise, model: SystematicModel, hidden=None):
    """A (corrected) stream's residuals against the fused joints with their local mean removed: the
    sensor's jitter plus what the fused joints still carry of it. Returns ``(r, ok)``, (N, J, 3) m and
    (N, J), on the stream's frames (:func:`.systematic.informative_residuals`)."""
    r, ok = informative_residuals(stream, t_out, fused, noise, model.outlier_m, hidden)
    t = np.asarray(stream.t_ref, dtype=float)
    m, _ = local_mean_on_grid(t, r, ok, t_out, model.window_s)
    r = r - interpolate_in_time(t_out, m, np.where(np.isfinite(t), t, t_out[0]))
    return np.where(ok[..., None], r, 0.0), ok


def _binned(t_frames, r, ok, t_out):
    K = len(t_out)
    dt = float(np.median(np.diff(t_out))) if K > 1 else 1.0 / 30.0
    k = np.clip(np.round((np.where(np.isfinite(t_frames), t_frames, t_out[0]) - t_out[0]) / dt).astype(np.int64),
                0, K - 1)
    out = np.full((K,) + r.shape[1:], np.nan)
    keep = ok.copy()
    out[k[:, None].repeat(r.shape[1], 1)[keep], np.nonzero(keep)[1]] = r[keep]
    return out


def trimmed_ms(x: np.ndarray, cut: float = 4.0) -> float:
    """Mean square of the entries of ``x`` within ``cut`` robust sds (1.4826 x the median absolute
    value) of zero: the variance of the Gaussian core without the outliers a Kinect mixes in (single-frame
    jumps of 0.1-0.3 m, Wang et al. 2015), which would otherwise dominate a few-mm jitter. NaN if empty."""
    x = np.abs(np.asarray(x, dtype=float).ravel())
    x = x[np.isfinite(x)]
    if not len(x):
        return float("nan")
    s0 = 1.4826 * np.median(x)
    core = x[x <= cut * s0] if s0 > 0 else x
    return float(np.mean(core ** 2))


def second_differences(stream, r, ok, idx, rate_hz: float) -> np.ndarray:
    """Second differences (n, 3) of a stream's residuals at joints ``idx`` over runs of three
    consecutive frames (spacing within half a frame of ``1 / rate_hz``), all three informative, m."""
    t = np.asarray(stream.t_ref, dtype=float)
    regular = np.abs(np.diff(t) - 1.0 / rate_hz) < 0.5 / rate_hz
    trip = regular[:-1] & regular[1:]
    rr, oo = r[:, idx], ok[:, idx]
    d2 = rr[2:] - 2.0 * rr[1:-1] + rr[:-2]
    use = trip[:, None] & oo[2:] & oo[1:-1] & oo[:-2]
    return d2[use]


def jitter_estimates(streams, fast, t_out, rate_hz: float = 30.0) -> dict:
    """Each sensor's jitter, per joint group: 1-sd per lab axis (RMS over the three), m, from each
    stream's :func:`fast_residuals` ``fast`` (a list of ``(r, ok)``).

    Two sensors: the fused joints cancel in the difference of the two sensors' fast residuals at the
    same output (each frame binned to its nearest output), whose variance is ``J_1 + J_2`` exactly
    under the model. Which sensor holds how much of it the same instant cannot say; time can. The sum
    is split in the ratio of the sensors' roughness, the mean squared second difference of their
    residuals over consecutive frames (:func:`second_differences`), which is ``c J_s`` plus what the smooth
    fused joints leave, with the same ``c`` for both sensors when their jitter has the same time
    correlation (6 for white jitter) - an ASSUMPTION, labelled. Every mean square is taken over the
    Gaussian core (:func:`trimmed_ms`). One or more than two sensors: each
    sensor's own fast-residual RMS, a lower bound. ``{group: (S,) array}``, NaN where a group has no
    informative frame.
    """
    km = kinect_model()
    own = {g: np.array([np.sqrt(trimmed_ms(r[:, idx][ok[:, idx]])) for r, ok in fast])
           for g, idx in km.groups.items()}
    if len(streams) != 2:
        return own
    b = [_binned(np.asarray(s.t_ref, dtype=float), r, ok, t_out) for s, (r, ok) in zip(streams, fast)]
    out = {}
    for g, idx in km.groups.items():
        d = b[0][:, idx] - b[1][:, idx]
        w = np.array([trimmed_ms(second_differences(s, r, ok, idx, rate_hz)) for s, (r, ok) in zip(streams, fast)])
        total = trimmed_ms(d)                                   # J_1 + J_2, per axis
        if not (np.isfinite(total) and np.isfinite(w).all() and w.sum() > 0):
            out[g] = own[g]
            continue
        out[g] = np.sqrt(total * w / w.sum())
    return out


def modelled_sd(stream, ok, noise) -> dict:
    """The noise model's own sd per lab axis (RMS over the three) of a stream's informative frames, per
    joint group: ``{group: float}`` m (NaN where none)."""
    _, cov, _, _ = lab_measurements(stream.joints, stream.state, stream.pose.R, stream.pose.t, noise)
    var = np.trace(cov, axis1=-2, axis2=-1) / 3.0
    return {g: float(np.sqrt(var[:, idx][ok[:, idx]].mean())) if ok[:, idx].any() else float("nan")
            for g, idx in kinect_model().groups.items()}


def sensor_shares(jitter: dict, modelled: list) -> np.ndarray:
    """Per sensor and joint, the multiplier of the noise model's sd that gives each sensor its measured
    share of the jitter: ``rho_s = measured / modelled`` per group, divided by its geometric mean over
    the sensors. (S, 25); 1 where a group lacks an estimate.

    Only the SHARES come from the data: the level stays the noise model's, which also covers what the
    measured jitter does not (its time correlation, the errors the systematic estimate leaves; see
    ``models/noise/kinect_v2.toml``). A sensor three times noisier than its twin, at the same depth,
    gets three times the sd and a ninth of the weight.
    """
    km = kinect_model()
    S = len(modelled)
    out = np.ones((S, len(km.joints)))
    for g, idx in km.groups.items():
        rho = np.asarray(jitter[g], dtype=float) / np.array([m[g] for m in modelled])
        if S > 1 and np.isfinite(rho).all() and (rho > 0).all():
            out[:, idx] = (rho / np.exp(np.mean(np.log(rho))))[:, None]
    return out


def unresolved_variance(bias: np.ndarray) -> np.ndarray:
    """Per joint, the variance per axis of the systematic error the correction cannot resolve, m^2 (J,).

    The sensors' biases are seen only through their differences; what they have in common stays in the
    fused joint. With S independent biases of equal variance sigma^2 per axis and equal weights, the
    fused joint keeps their average, of variance sigma^2 / S, while each estimate ``b_hat_s = b_s -
    mean_s b_s`` has ``E|b_hat_s|^2 = 3 sigma^2 (S - 1) / S``; so the unresolved variance per axis is
    ``mean_s E|b_hat_s|^2 / (3 (S - 1))``, taken over the trial (an ASSUMPTION: equal, independent
    per-sensor biases; the shared error that no sensor pair can see is not in it). Added to the fused
    covariance as a consider term (Schmidt 1966): it widens the sd, it does not change the gains.
    """
    S = bias.shape[0]
    if S < 2:
        return np.zeros(bias.shape[2])
    return (bias ** 2).sum(axis=-1).mean(axis=(0, 1)) / (3.0 * (S - 1))


def fuse_self_calibrated(streams, t_out, bone_lengths=None, params: FusionParams | None = None,
                         systematic: SystematicModel | None = None) -> Skeleton:
    """Fuse Kinect streams with each sensor's systematic error estimated from the data and removed.

    Parameters
    ----------
    streams, t_out, bone_lengths, params
        As :func:`fusekin.fusion.engine.fuse_streams`.
    systematic : SystematicModel, optional
        Default :func:`.systematic.load_systematic_model` (``models/noise/kinect_v2.toml``
        ``[systematic]``). Disabled or ``iterations = 0``: the plain filter.

    Returns
    -------
    fusekin.skeleton.Skeleton
        As :func:`fuse_streams` (the last pass), with ``info`` also holding, per joint group
        (``models/kinect_v2.toml``) and sensor, ``systematic_rms_m`` (the RMS of the estimated
        systematic error removed, 3-D, m) and ``jitter_sd_m`` (the measured jitter, per axis, m;
        :func:`jitter_estimates`), ``sd_scale`` (S, 25) the sensors' shares of the noise
        (:func:`sensor_shares`; None when not used), ``unresolved_sd_m`` (25,) the consider term added
        to the covariance (:func:`unresolved_variance`) and ``self_calibration_s`` (seconds spent beyond
        one filter pass).
    """
    params = params or load_params()
    systematic = systematic or load_systematic_model()
    streams = list(streams)
    t_out = np.asarray(t_out, dtype=float).reshape(-1)
    fused = fuse_streams(streams, t_out, bone_lengths, params)
    rounds = systematic.iterations if systematic.enabled and len(streams) > 1 and len(t_out) > 1 else 0
    if rounds == 0:
        return fused
    tic = time.perf_counter()
    scale = None
    for _ in range(rounds):
        # the visibility on this round's reference, once per stream (the corrected frames keep their times)
        hidden = [hidden_frames(s, t_out, fused.joints, params.noise) for s in streams]
        bias, n_eff = estimate_biases(streams, t_out, fused.joints, params.noise, systematic, hidden)
        corrected = [correct_stream(s, t_out, b) for s, b in zip(streams, bias)]
        fast = [fast_residuals(s, t_out, fused.joints, params.noise, systematic, h) for s, h in zip(corrected, hidden)]
        jitter = jitter_estimates(corrected, fast, t_out)
        if systematic.sensor_shares:
            modelled = [modelled_sd(s, ok, params.noise) for s, (_, ok) in zip(corrected, fast)]
            scale = sensor_shares(jitter, modelled)
        fused = fuse_streams(corrected, t_out, bone_lengths, params, sd_scale=scale)
    elapsed = time.perf_counter() - tic
    consider = unresolved_variance(bias)
    cov = fused.cov + consider[None, :, None, None] * np.eye(3)
    info = {**fused.info, "systematic_rms_m": group_rms(bias, n_eff), "jitter_sd_m": jitter,
            "sd_scale": scale, "unresolved_sd_m": np.sqrt(consider), "self_calibration_s": elapsed}
    return Skeleton(fused.t, fused.joints, sd=np.sqrt(np.trace(cov, axis1=-2, axis2=-1) / 3.0), cov=cov,
                    flags=fused.flags, info=info)
