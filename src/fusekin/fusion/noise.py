"""Kinect v2 joint measurement noise in camera space: depth-dependent, tracking-state and occlusion aware.

The noise is modelled where it arises: a diagonal covariance in the sensor's camera axes (x, y image
plane, z depth; FORMATS sec. 1), each standard deviation growing with the measured depth. Parameters and
sources: ``models/noise/kinect_v2.toml``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.stats import chi2

from fusekin.errors import FormatError
from fusekin.fusion.kernels import _JIT
from fusekin.models import kinect_model, load_model, models_dir
from fusekin.recording import INFERRED, TRACKED


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise parameters (``models/noise/kinect_v2.toml``).

    Attributes
    ----------
    sd_ref : ndarray, shape (3,)
        Standard deviation along camera x, y, z at the reference depth, m.
    exponent : ndarray, shape (3,)
        ``sd(d) = sd_ref * (d / reference_depth) ** exponent`` per axis.
    reference_depth, min_depth : float
        Metres; depths below ``min_depth`` use ``min_depth``.
    max_range : float
        Metres; a joint farther than this from the camera on any axis is not a measurement (a Kinect v2
        sees to 4.5 m; 1e308 in a field would otherwise overflow its variance to inf).
    inferred_scale, occluded_scale : float
        Multipliers of the sd for Inferred joints and for joints the visibility model finds occluded.
    occlusion : bool
        Whether the visibility model is used.
    margin : float
        Metres removed from the joint end of a line of sight (see :func:`fusekin.geometry.sight_blocked`).
    occlusion_period : float
        Seconds between re-evaluations of the visibility (at output ticks).
    gate_probability : float
        Probability of the chi-square (3 dof) validation gate.
    gate_d2 : float
        The gate on the squared Mahalanobis distance, ``chi2.ppf(gate_probability, 3)``.
    capsule_bones : ndarray of int, shape (C, 2)
        Joint indices of each capsule's axis end points.
    capsule_radii : ndarray, shape (C,)
        Capsule radii, m.
    """

    sd_ref: np.ndarray
    exponent: np.ndarray
    reference_depth: float
    min_depth: float
    inferred_scale: float
    occluded_scale: float
    occlusion: bool
    margin: float
    occlusion_period: float
    gate_probability: float
    gate_d2: float
    capsule_bones: np.ndarray
    capsule_radii: np.ndarray
    max_range: float = 10.0


def load_noise_model(name: str = "noise/kinect_v2") -> NoiseModel:
    """Read a noise model file (by name under ``models/`` or by path).

    Raises
    ------
    FormatError
        On a missing section, a non-positive sd, an unknown joint in a capsule or a gate probability
        outside (0, 1).
    """
    d = load_model(name)
    src = name if str(name).endswith(".toml") else models_dir() / f"{name}.toml"
    try:
        sd = d["sd"]
        sd_ref = np.array([sd["image_plane_m"], sd["image_plane_m"], sd["depth_m"]], dtype=float)
        exponent = np.array([sd["image_plane_exponent"], sd["image_plane_exponent"], sd["depth_exponent"]],
                            dtype=float)
        ref, dmin = float(sd["reference_depth_m"]), float(sd["min_depth_m"])
        inferred = float(d["tracking_state"]["inferred_sd_scale"])
        occ = d["occlusion"]
        p = float(d["gate"]["probability"])
    except KeyError as exc:
        raise FormatError(src, f"missing key {exc.args[0]!r}") from None
    if not ((sd_ref > 0).all() and ref > 0 and dmin > 0 and inferred >= 1 and occ["occluded_sd_scale"] >= 1):
        raise FormatError(src, "sd values and depths must be positive, scales at least 1")
    if not 0 < p < 1:
        raise FormatError(src, f"gate probability must be in (0, 1), got {p}")
    km = kinect_model()
    bones, radii = [], []
    for i, c in enumerate(d.get("capsule", [])):
        try:
            bones.append([km.index(c["bone"][0]), km.index(c["bone"][1])])
            radii.append(float(c["radius_m"]))
        except (KeyError, IndexError) as exc:
            raise FormatError(src, f"capsule {i + 1}: {exc}") from None
    return NoiseModel(
        sd_ref=sd_ref, exponent=exponent, reference_depth=ref, min_depth=dmin,
        max_range=float(sd.get("max_range_m", 10.0)),
        inferred_scale=inferred, occluded_scale=float(occ["occluded_sd_scale"]),
        occlusion=bool(occ.get("enabled", True)), margin=float(occ.get("margin_m", 0.05)),
        occlusion_period=float(occ.get("period_s", 0.0)),
        gate_probability=p, gate_d2=float(chi2.ppf(p, 3)),
        capsule_bones=np.array(bones, dtype=int).reshape(-1, 2), capsule_radii=np.array(radii, dtype=float),
    )


def measurement_variance(z_cam, state, occluded, model: NoiseModel):
    """Per-axis measurement variance of Kinect joints in camera space, and which joints are usable.

    Parameters
    ----------
    z_cam : array_like, shape (..., J, 3)
        Measured joint positions in camera space, m (NaN allowed).
    state : array_like of int, shape (..., J)
        TrackingState: 0 NotTracked, 1 Inferred, 2 Tracked.
    occluded : array_like of bool, shape (..., J), or None
        Joints the visibility model finds hidden behind another body segment.
    model : NoiseModel

    Returns
    -------
    var : ndarray, shape (..., J, 3)
        Variance along camera x, y, z, m^2. Always finite and positive (1.0 where unusable).
    usable : ndarray of bool, shape (..., J)
        Inferred or Tracked, with finite coordinates within ``max_range`` and a positive depth;
        NotTracked joints give no update.

    Notes
    -----
    ``sd = sd_ref * (max(z, min_depth) / reference_depth) ** exponent``, times ``inferred_scale`` for an
    Inferred joint, times ``occluded_scale`` for an occluded Tracked one, times the larger of the two for
    an occluded Inferred one (see the model file for the sources).
    """
    z = np.asarray(z_cam, dtype=float)
    state = np.asarray(state)
    occ = np.zeros(state.shape, bool) if occluded is None else np.broadcast_to(occluded, state.shape)
    var, usable = _camera_variance(np.ascontiguousarray(z.reshape(-1, 3)), _flat_state(state),
                                   np.ascontiguousarray(occ.reshape(-1)), *_constants(model))
    return var.reshape(z.shape), usable.reshape(state.shape)


def _flat_state(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(state.reshape(-1), dtype=np.int64)


def _constants(model: NoiseModel) -> tuple:
    return (np.ascontiguousarray(model.sd_ref, dtype=float), np.ascontiguousarray(model.exponent, dtype=float),
            float(model.reference_depth), float(model.min_depth), float(model.max_range),
            float(model.inferred_scale), float(model.occluded_scale))


@njit(**_JIT)
def _camera_variance(z, state, occluded, sd_ref, exponent, reference_depth, min_depth, max_range,
                     inferred_scale, occluded_scale):
    """:func:`measurement_variance` of N joints (z (N, 3), state (N,), occluded (N,)), compiled: one call
    per frame or block instead of a few dozen array operations (the real-time path prepares one frame
    at a time)."""
    N = z.shape[0]
    var = np.empty((N, 3))
    usable = np.empty(N, np.bool_)
    for i in range(N):
        d = z[i, 2]
        ok = state[i] >= INFERRED and np.isfinite(z[i, 0]) and np.isfinite(z[i, 1]) and np.isfinite(d) and d > 0
        # an absurd coordinate (1e3 m, 1e308) is a corrupted field, not a noisy measurement
        ok = ok and abs(z[i, 0]) <= max_range and abs(z[i, 1]) <= max_range and abs(d) <= max_range
        usable[i] = ok
        if not ok:
            var[i, 0] = var[i, 1] = var[i, 2] = 1.0
            continue
        ratio = min(max(d, min_depth), max_range) / reference_depth
        scale = inferred_scale if state[i] == INFERRED else 1.0
        if occluded[i]:
            scale = max(scale, occluded_scale)
        for k in range(3):
            sd = sd_ref[k] * ratio ** exponent[k]
            sd *= scale
            var[i, k] = sd * sd
    return var, usable


@njit(**_JIT)
def _lab(z, state, R, t, sd_ref, exponent, reference_depth, min_depth, max_range, inferred_scale,
         occluded_scale):
    """:func:`lab_measurements` of N joints, compiled (see :func:`_camera_variance`)."""
    N = z.shape[0]
    var, usable = _camera_variance(z, state, np.zeros(N, np.bool_), sd_ref, exponent, reference_depth,
                                   min_depth, max_range, inferred_scale, occluded_scale)
    z_lab = np.empty((N, 3))
    cov = np.empty((N, 3, 3))
    tracked = np.empty(N, np.bool_)
    for n in range(N):
        u = usable[n]
        z0, z1, z2 = (z[n, 0], z[n, 1], z[n, 2]) if u else (0.0, 0.0, 0.0)
        v0, v1, v2 = var[n, 0], var[n, 1], var[n, 2]
        for i in range(3):
            z_lab[n, i] = z0 * R[i, 0] + z1 * R[i, 1] + z2 * R[i, 2] + t[i]
            for j in range(i + 1):
                c = v0 * (R[i, 0] * R[j, 0]) + v1 * (R[i, 1] * R[j, 1]) + v2 * (R[i, 2] * R[j, 2])
                cov[n, i, j] = c
                cov[n, j, i] = c
        tracked[n] = state[n] == TRACKED
    return z_lab, cov, usable, tracked


def lab_measurements(z_cam, state, R_cam, t_cam, model: NoiseModel):
    """Kinect joint measurements and their noise covariances moved from camera space into lab space.

    The camera-space measurement ``z = R_cam^T (p - t_cam) + e``, ``e ~ N(0, diag(var))``, is the same
    measurement of ``p`` as ``z_lab = R_cam z + t_cam = p + R_cam e`` with covariance
    ``R_cam diag(var) R_cam^T``: the linear Kalman update (and the chi-square distance of the gate) is
    invariant under this invertible affine change of the measurement coordinates, and in lab space the
    measurement matrix is ``[I 0]``.

    Parameters
    ----------
    z_cam : array_like, shape (..., J, 3)
        Camera-space joints, m (NaN allowed).
    state : array_like of int, shape (..., J)
        TrackingState.
    R_cam : ndarray, shape (3, 3)
    t_cam : ndarray, shape (3,)
        The sensor's pose: ``p_lab = R_cam p_cam + t_cam``.
    model : NoiseModel

    Returns
    -------
    z_lab : ndarray, shape (..., J, 3)
        Lab-space measurements, m; ``t_cam`` where not usable (a finite placeholder).
    cov_lab : ndarray, shape (..., J, 3, 3)
        Their covariances, m^2 (:func:`measurement_variance`, without the visibility model; the identity
        where not usable).
    usable : ndarray of bool, shape (..., J)
    tracked : ndarray of bool, shape (..., J)
        TrackingState Tracked (the joints the visibility model may find occluded).

    Notes
    -----
    Joint by joint (no matrix products, whose rounding can depend on the batch size), so that one frame
    gives the same bits alone as inside a block of frames: the offline fuser prepares a segment at a
    time, an online fuser one frame at a time, and both must agree to the bit. Compiled (numba, the
    conventions of :mod:`.kernels`): as numpy, one frame cost a few dozen array calls.
    """
    z = np.asarray(z_cam, dtype=float)
    state = np.asarray(state)
    z_lab, cov, usable, tracked = _lab(np.ascontiguousarray(z.reshape(-1, 3)), _flat_state(state),
                                       np.ascontiguousarray(R_cam, dtype=float),
                                       np.ascontiguousarray(t_cam, dtype=float).reshape(3), *_constants(model))
    return (z_lab.reshape(z.shape), cov.reshape(z.shape + (3,)), usable.reshape(state.shape),
            tracked.reshape(state.shape))
