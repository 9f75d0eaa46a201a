"""Each sensor's slowly varying systematic error, estimated from the session's own data and removed
before the final filter pass (issue 10).

Why. A Kinect's dominant error is not its frame-to-frame jitter but a bias that stays nearly constant
over seconds: where the SDK puts the joint, the body surface it sees, a pose or joint offset the
alignment got slightly wrong. A filter that models only white noise weighs the sensors by their jitter,
so its effective weight on each sensor wanders with depth, visibility and gating, and the fused
joint inherits a varying mix of the sensors' biases; where the biases differ by more than the gate,
it rejects one sensor's correct frames altogether. Measured on ``scenarios/stress/`` (README
"Generalisation"), that made the filter 15-18 % worse than the plain average of the two sensors on
the samples where neither view is occluded.

The model (separate-bias estimation: Friedland 1969, "Treatment of bias in recursive filtering",
IEEE Trans. Autom. Control 14(4):359-367, where the bias of an augmented-state Kalman filter is
estimated by a second filter on the residuals and its estimate removed from the measurements). Sensor
s measures ``z_s(t) = x(t) + b_s(t) + v_s(t)``: the true joint x, a systematic error b_s that varies
slowly, and jitter v_s. The biases of different sensors are independent a priori,
``b_s ~ N(0, Sigma_s)``. Only their differences are observable (a constant added to every sensor moves
the fused joint, and no sensor can tell): with the residuals ``r_s = z_s - F`` against any common
reference F (the first pass's fused joints), their slow parts ``rbar_s`` (a Gaussian-weighted local
mean over ``window_s``) estimate ``b_s - e``, e the reference's own error, and the conditional mean of
the biases given them is the generalised least-squares split

    e_hat = (sum_s C_s^-1)^-1 sum_s C_s^-1 rbar_s,     b_hat_s = Sigma_s C_s^-1 (rbar_s - e_hat),

``C_s = Sigma_s + J_s / n_s`` (the local mean's own noise: jitter variance J_s over the n_s frames in
the window). For two sensors with equal priors and many frames, ``b_hat_1 = -b_hat_2 = (rbar_1 -
rbar_2) / 2``: both corrected sensors agree on their slow part, which is then the plain average's, and
the filter acts on what is left (jitter, occlusion, swaps) without a bias to inherit. A sensor with no
frames in the window (occluded, absent) gets ``b_hat_s -> 0`` and no say in ``e_hat``.

Which frames inform the estimate: Tracked, usable, not hidden from that sensor according to the
visibility model (:mod:`.visibility`, on the reference F) and within ``outlier_m`` of F (a left/right
swap or a wild frame is not a bias). The correction itself is applied to every frame of the sensor.
The estimate is iterated (``iterations``): the first reference is today's filter, whose gate may have
rejected one sensor where the biases disagree most; the second uses the corrected filter.

Parameters live in ``models/noise/kinect_v2.toml`` ``[systematic]`` (their reasons there).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from fusekin.errors import FormatError
from fusekin.fusion.noise import NoiseModel, lab_measurements
from fusekin.fusion.visibility import capsule_exclusion, occluded_joints
from fusekin.models import kinect_model, load_model, models_dir


@dataclass(frozen=True)
class SystematicModel:
    """Parameters of the systematic-error estimate (``[systematic]`` of the noise model file).

    Attributes
    ----------
    enabled : bool
    sd : float
        Prior sd of each sensor's systematic error across the line of sight, per axis, m.
    line_of_sight_sd : float
        The same along the sensor's line of sight to the joint, m.
    window_s : float
        Standard deviation of the Gaussian time window of the local mean, s.
    jitter_sd : float
        Per-frame jitter sd assumed for the local mean's own noise, m (``J_s`` above).
    outlier_m : float
        Residuals farther than this from the reference do not inform the estimate, m.
    iterations : int
        Estimate-and-refilter rounds (0: the plain filter).
    deviation_m : float
        Frames farther than this from the first local mean are left out of the second, m (``inf`` in the
        file: no reweighting).
    sensor_shares : bool
        Also weigh each sensor by its measured share of the jitter (:func:`fusekin.fusion.selfcal.sensor_shares`).
    """

    # no defaults: the values are the model file's (models/noise/kinect_v2.toml [systematic])
    enabled: bool
    sd: float
    line_of_sight_sd: float
    window_s: float
    jitter_sd: float
    outlier_m: float
    iterations: int
    sensor_shares: bool
    deviation_m: float


#: The plain filter: no systematic estimate (a noise model file without ``[systematic]``).
DISABLED = SystematicModel(enabled=False, sd=np.nan, line_of_sight_sd=np.nan, window_s=np.nan, jitter_sd=np.nan,
                           outlier_m=np.nan, iterations=0, sensor_shares=False, deviation_m=np.nan)


def load_systematic_model(name: str = "noise/kinect_v2") -> SystematicModel:
    """Read ``[systematic]`` of a noise model file (by name under ``models/`` or by path); a file
    without the section gives the disabled model (the plain filter)."""
    d = load_model(name).get("systematic")
    src = name if str(name).endswith(".toml") else models_dir() / f"{name}.toml"
    if d is None:
        return DISABLED
    try:
        m = SystematicModel(
            enabled=bool(d["enabled"]), sd=float(d["sd_m"]), line_of_sight_sd=float(d["line_of_sight_sd_m"]),
            window_s=float(d["window_s"]), jitter_sd=float(d["jitter_sd_m"]), outlier_m=float(d["outlier_m"]),
            iterations=int(d["iterations"]), sensor_shares=bool(d["sensor_shares"]),
            deviation_m=float(d["deviation_m"]))
    except KeyError as exc:
        raise FormatError(src, f"[systematic]: missing key {exc.args[0]!r}") from None
    if not (m.sd > 0 and m.line_of_sight_sd > 0 and m.window_s > 0 and m.jitter_sd > 0 and m.outlier_m > 0
            and m.deviation_m > 0 and m.iterations >= 0):
        raise FormatError(src, "[systematic]: sds, window and distances must be positive, iterations at least 0")
    return m


def interpolate_in_time(t_src: np.ndarray, X: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``X`` (K, ...) sampled at increasing ``t_src`` (K,) onto ``t_dst`` (N,),
    held constant beyond the ends. Returns (N, ...)."""
    if len(t_src) == 1:
        return np.broadcast_to(X, (len(t_dst),) + X.shape[1:]).copy()
    flat = X.reshape(len(t_src), -1)
    i = np.clip(np.searchsorted(t_src, t_dst) - 1, 0, len(t_src) - 2)
    f = np.clip((t_dst - t_src[i]) / np.maximum(t_src[i + 1] - t_src[i], 1e-12), 0.0, 1.0)[:, None]
    return (flat[i] * (1.0 - f) + flat[i + 1] * f).reshape((len(t_dst),) + X.shape[1:])


def hidden_frames(stream, reference_t, reference, noise: NoiseModel) -> np.ndarray:
    """Which joints of each frame the visibility model finds hidden from the stream's sensor, on the
    reference skeleton: (N, J) bool. Evaluated once per ``[occlusion] period_s`` of frame time and held,
    as the filter evaluates it (:func:`fusekin.fusion.ukf.step`); all False with the model off."""
    t = np.asarray(stream.t_ref, dtype=float)
    J = np.shape(stream.joints)[1]
    hidden = np.zeros((len(t), J), dtype=bool)
    if not (noise.occlusion and len(noise.capsule_radii)) or not len(t):
        return hidden
    tt = np.where(np.isfinite(t), t, reference_t[0])
    F = interpolate_in_time(reference_t, reference, tt)
    exclude = capsule_exclusion(noise.capsule_bones, J)
    eye = np.asarray(stream.pose.t, dtype=float)[None]
    last, row = -np.inf, None
    for i in np.argsort(tt, kind="stable"):
        if tt[i] - last >= noise.occlusion_period or row is None:
            if np.isfinite(F[i]).all():
                row = occluded_joints(eye, F[i], noise.capsule_bones, noise.capsule_radii, exclude, noise.margin)[0]
            last = tt[i]
        hidden[i] = row if row is not None else False
    return hidden


def informative_residuals(stream, reference_t, reference, noise: NoiseModel, outlier_m: float, hidden=None):
    """One sensor's lab-space residuals against a reference skeleton, and which frames may inform the
    systematic estimate.

    Parameters
    ----------
    stream : fusekin.fusion.engine.Stream
        ``t_ref`` (N,) s, camera-space ``joints`` (N, J, 3) m, ``state`` (N, J), ``pose``.
    reference_t : ndarray, shape (K,)
        Times of the reference, s, increasing.
    reference : ndarray, shape (K, J, 3)
        Reference joints in lab space, m (the previous pass's fused joints).
    noise : NoiseModel
        Its usability rules and the visibility model's capsules.
    outlier_m : float
    hidden : ndarray of bool, shape (N, J), optional
        :func:`hidden_frames` if already computed for this stream and reference.

    Returns
    -------
    r : ndarray, shape (N, J, 3)
        ``z_lab - F(t)``, m (0 where not informative).
    ok : ndarray of bool, shape (N, J)
        Usable, Tracked, not hidden from this sensor on the reference, within ``outlier_m``, finite time.
    """
    z, _, usable, tracked = lab_measurements(stream.joints, stream.state, stream.pose.R, stream.pose.t, noise)
    t = np.asarray(stream.t_ref, dtype=float)
    finite_t = np.isfinite(t)
    F = interpolate_in_time(reference_t, reference, np.where(finite_t, t, reference_t[0]))
    ok = usable & tracked & finite_t[:, None] & np.isfinite(F).all(axis=-1)
    ok &= ~(hidden_frames(stream, reference_t, reference, noise) if hidden is None else hidden)
    r = np.where(ok[..., None], z - np.nan_to_num(F), 0.0)
    with np.errstate(invalid="ignore"):
        ok &= np.sqrt((r * r).sum(axis=-1)) <= outlier_m
    return np.where(ok[..., None], r, 0.0), ok


def local_mean_on_grid(t_frames, r, ok, t_out, window_s: float):
    """Gaussian-weighted local mean of residuals on the output grid.

    Parameters
    ----------
    t_frames : ndarray, shape (N,)
        Frame times, s.
    r : ndarray, shape (N, J, 3)
    ok : ndarray of bool, shape (N, J)
    t_out : ndarray, shape (K,)
        Output grid, s, evenly spaced (each frame is binned to its nearest grid point).
    window_s : float
        The window's standard deviation, s.

    Returns
    -------
    mean : ndarray, shape (K, J, 3)
        ``sum w r / sum w`` (0 where no frame has weight).
    n_eff : ndarray, shape (K, J)
        The number of frames the mean rests on: ``sum w`` with the window's peak weight 1.
    """
    K = len(t_out)
    dt = float(np.median(np.diff(t_out))) if K > 1 else 1.0 / 30.0
    finite = np.isfinite(t_frames)
    k = np.clip(np.round((np.where(finite, t_frames, t_out[0]) - t_out[0]) / dt).astype(np.int64), 0, K - 1)
    num = np.zeros((K,) + r.shape[1:])
    den = np.zeros((K, r.shape[1]))
    np.add.at(num, k, np.where(ok[..., None], r, 0.0))
    np.add.at(den, k, ok.astype(float))
    sigma = window_s / dt
    num = gaussian_filter1d(num, sigma, axis=0, mode="constant", truncate=3.0)
    den = gaussian_filter1d(den, sigma, axis=0, mode="constant", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(den[..., None] > 1e-9, num / den[..., None], 0.0)
    return mean, den * sigma * np.sqrt(2.0 * np.pi)


def prior_covariance(reference, eye, model: SystematicModel) -> np.ndarray:
    """Each sensor's prior systematic-error covariance per output and joint, (K, J, 3, 3) m^2:
    ``sd^2`` across and ``line_of_sight_sd^2`` along the line of sight from ``eye`` (3,) to the joint."""
    u = reference - np.asarray(eye, dtype=float)
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-9)
    outer = u[..., :, None] * u[..., None, :]
    return model.sd ** 2 * np.eye(3) + (model.line_of_sight_sd ** 2 - model.sd ** 2) * outer


def split_biases(means, n_eff, priors, model: SystematicModel) -> np.ndarray:
    """The conditional mean of each sensor's systematic error given the local means of its residuals
    (the module's generalised least-squares split).

    Parameters
    ----------
    means : sequence of S ndarrays, shape (K, J, 3)
        Local mean residual of each sensor against the common reference, m.
    n_eff : sequence of S ndarrays, shape (K, J)
        Frames each mean rests on.
    priors : sequence of S ndarrays, shape (K, J, 3, 3)
        Prior covariances :func:`prior_covariance`, m^2.
    model : SystematicModel

    Returns
    -------
    ndarray, shape (S, K, J, 3)
        ``b_hat_s``, m. Sums of ``C_s^-1`` weighted terms: a sensor with no frames contributes nothing
        and gets no correction.
    """
    jitter = model.jitter_sd ** 2
    C_inv, terms = [], []
    for m, n, P in zip(means, n_eff, priors):
        # C = Sigma + (J / n) I; no frames: the mean's noise is infinite, C^-1 = 0
        noise = np.where(n > 1e-6, jitter / np.maximum(n, 1e-6), np.inf)
        with np.errstate(invalid="ignore"):
            Ci = np.linalg.inv(P + np.where(np.isfinite(noise), noise, 0.0)[..., None, None] * np.eye(3))
        Ci = np.where(np.isfinite(noise)[..., None, None], Ci, 0.0)
        C_inv.append(Ci)
        terms.append((Ci @ m[..., None])[..., 0])
    A = sum(C_inv)
    have = np.linalg.det(A) > 0
    A_safe = np.where(have[..., None, None], A, np.eye(3))
    e_hat = np.linalg.solve(A_safe, sum(terms)[..., None])[..., 0]
    e_hat = np.where(have[..., None], e_hat, 0.0)
    return np.stack([(P @ (Ci @ (m - e_hat)[..., None]))[..., 0] for m, P, Ci in zip(means, priors, C_inv)])


def correct_stream(stream, t_out, bias_lab):
    """A stream with its systematic error removed: camera-space joints minus ``R^T b_hat(t)``.

    ``bias_lab`` (K, J, 3) m on ``t_out``; interpolated to the frame times. NotTracked and NaN joints
    are corrected too (harmless: the filter does not use them).
    """
    t = np.asarray(stream.t_ref, dtype=float)
    b = interpolate_in_time(t_out, bias_lab, np.where(np.isfinite(t), t, t_out[0]))
    return stream._replace(joints=stream.joints - b @ np.asarray(stream.pose.R, dtype=float))


def estimate_biases(streams, reference_t, reference, noise: NoiseModel, model: SystematicModel, hidden=None):
    """Every sensor's systematic error on the output grid given a reference skeleton (``hidden``: each
    stream's :func:`hidden_frames`, if already computed).

    Returns
    -------
    bias : ndarray, shape (S, K, J, 3)
        m, on ``reference_t``.
    n_eff : ndarray, shape (S, K, J)
        Frames each estimate rests on.
    """
    means, counts, priors = [], [], []
    hidden = hidden if hidden is not None else [None] * len(streams)
    for s, h in zip(streams, hidden):
        r, ok = informative_residuals(s, reference_t, reference, noise, model.outlier_m, h)
        t = np.asarray(s.t_ref, dtype=float)
        m, n = local_mean_on_grid(t, r, ok, reference_t, model.window_s)
        if model.deviation_m < np.inf:
            # one reweighting step: a frame far from the local mean is not a slow error (a joint pulled
            # by an occluder the visibility model missed, a swap); the mean again without it
            m_at = interpolate_in_time(reference_t, m, np.where(np.isfinite(t), t, reference_t[0]))
            with np.errstate(invalid="ignore"):
                ok = ok & (np.sqrt(((r - m_at) ** 2).sum(axis=-1)) <= model.deviation_m)
            m, n = local_mean_on_grid(t, r, ok, reference_t, model.window_s)
        means.append(m)
        counts.append(n)
        priors.append(prior_covariance(reference, s.pose.t, model))
    return split_biases(means, counts, priors, model), np.stack(counts)


def group_rms(bias: np.ndarray, n_eff: np.ndarray) -> dict:
    """RMS of the estimated systematic error per joint group (models/kinect_v2.toml), 3-D, m, over the
    outputs where the estimate rests on at least one frame: ``{group: (S,) array}``."""
    km = kinect_model()
    out = {}
    for g, idx in km.groups.items():
        e2 = (bias[:, :, idx] ** 2).sum(axis=-1)
        w = n_eff[:, :, idx] >= 1.0
        with np.errstate(invalid="ignore"):
            out[g] = np.sqrt((e2 * w).sum(axis=(1, 2)) / np.maximum(w.sum(axis=(1, 2)), 1))
    return out
