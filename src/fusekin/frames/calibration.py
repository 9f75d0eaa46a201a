"""Segment-frame calibration: per segment, the constant rotation between a Kinect-derived frame and the
anatomical frame, estimated over a static pose and applied to every frame of a movement.

A Kinect frame R_k (built from joints by a technique) and the anatomical frame R_a of the same segment
differ, in a static pose, by a rotation C = R_k^T R_a fixed in the segment (the Kinect joints are not
the anatomical landmarks). The same idea as the study's eq. 11 for marker clusters (Matias 2016), applied
to Kinect frames: C is estimated once, over the static frames, and every movement frame is corrected as
R_k C (applied after the frame is built, so the joints -> frames -> angles path stays a function of the
joints with C as an argument).

Two targets R_a:

- ``mb``: the marker-based anatomical frames of the static trial (a lab session);
- ``neutral``: the static pose taken as the anatomical neutral pose, all joint angles zero: every segment's
  target is one body frame (:func:`body_frame`), the sensor-to-segment calibration of inertial motion
  capture (Roetenberg, Luinge, Slycke 2009, "Xsens MVN: Full 6DOF human motion tracking using miniature
  inertial sensors", Xsens Technologies technical report, sec. "Sensor to segment calibration": the
  subject stands in a known pose, the N-pose, and each sensor's orientation in it defines its offset to
  its segment).

R = [eta zeta xi] throughout (FORMATS sec. 6); time on axis 0.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from fusekin.errors import FormatError
from fusekin.frames.orthogonalization import _unit
from fusekin.geometry import nearest_rotation
from fusekin.models import kinect_model

#: The frame calibrations (``--frame-calibration``): none, against the markers' static frames, or the
#: static pose as the neutral pose.
FRAME_CALIBRATIONS = ("none", "mb", "neutral")


class FrameCalibration(NamedTuple):
    """One technique's segment-frame calibration.

    Attributes
    ----------
    offset : ndarray, shape (S, 3, 3)
        C per segment (body model order): the calibrated frame is R_k C. The identity for a segment
        that could not be calibrated (no finite static frame or target), whose ``residual_deg`` is NaN.
    residual_deg : ndarray, shape (S,)
        Root-mean-square angle between the per-frame offsets R_k(t)^T R_a(t) and C over the static
        frames, degrees: 0 for a perfectly constant offset (:func:`rotation_spread_deg`).
    n_frames : ndarray, shape (S,)
        Static frames each offset was estimated from (both frames finite).
    kind : str
        ``mb`` or ``neutral``.
    seeds : ndarray, shape (S, 3), or None
        The starting tangents the frames were built with (axis-only techniques under ``continuous``:
        :func:`fusekin.frames.kinect.tangent_seeds`); the movement trials must use the same.
    """

    offset: np.ndarray
    residual_deg: np.ndarray
    n_frames: np.ndarray
    kind: str
    seeds: np.ndarray | None = None


def mean_rotation(R) -> np.ndarray:
    """The chordal L2 mean of rotations: the rotation nearest (Frobenius) to their arithmetic mean.

    Hartley, Trumpf, Dai, Li (2013), "Rotation averaging", Int J Comput Vis 103(3):267-305:
    the chordal L2 mean is the projection onto SO(3) of the arithmetic mean of the matrices
    (:func:`fusekin.geometry.nearest_rotation`).

    Parameters
    ----------
    R : array_like, shape (N, 3, 3)
        Rotations; frames with any NaN are left out.

    Returns
    -------
    ndarray, shape (3, 3)
        NaN when no frame is finite.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.spatial.transform import Rotation
    >>> R = Rotation.from_euler("z", [[-10], [10]], degrees=True).as_matrix()
    >>> bool(np.allclose(mean_rotation(R), np.eye(3)))
    True
    """
    R = np.asarray(R, dtype=float)
    ok = np.isfinite(R).all(axis=(-2, -1))
    if not ok.any():
        return np.full((3, 3), np.nan)
    return nearest_rotation(R[ok].mean(axis=0))


def rotation_angle_deg(R) -> np.ndarray:
    """The angle of each rotation (its geodesic distance from the identity), degrees, (...)."""
    R = np.asarray(R, dtype=float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_spread_deg(R, mean) -> float:
    """Root-mean-square geodesic angle between rotations and their mean, degrees (NaN frames left out;
    NaN when none is finite)."""
    R = np.asarray(R, dtype=float)
    ok = np.isfinite(R).all(axis=(-2, -1))
    if not ok.any() or not np.isfinite(mean).all():
        return float("nan")
    ang = rotation_angle_deg(np.swapaxes(R[ok], -1, -2) @ mean)
    return float(np.sqrt(np.mean(ang ** 2)))


def estimate_offsets(R_static, R_target, kind: str = "mb") -> FrameCalibration:
    """Per segment, the constant rotation C taking the static Kinect frames onto the target frames.

    C = mean over the static frames of R_k(t)^T R_a(t) (:func:`mean_rotation`, chordal L2).

    Parameters
    ----------
    R_static : array_like, shape (N, S, 3, 3)
        The technique's segment frames over the static pose (the technique's space), NaN where undefined.
    R_target : array_like, shape (N, S, 3, 3) or (S, 3, 3)
        The anatomical frames in the same space, per frame or one per segment (the static trial's mean
        marker frames), NaN where unknown.
    kind : str
        Stored in the result (``mb`` or ``neutral``).

    Returns
    -------
    FrameCalibration
    """
    Rk = np.asarray(R_static, dtype=float)
    Ra = np.broadcast_to(np.asarray(R_target, dtype=float), Rk.shape)
    per = np.swapaxes(Rk, -1, -2) @ Ra                            # (N, S, 3, 3): C(t)
    S = Rk.shape[1]
    offset, resid = np.tile(np.eye(3), (S, 1, 1)), np.full(S, np.nan)
    n = np.isfinite(per).all(axis=(-2, -1)).sum(axis=0)
    for s in range(S):
        if n[s]:
            offset[s] = mean_rotation(per[:, s])
            resid[s] = rotation_spread_deg(per[:, s], offset[s])
    return FrameCalibration(offset, resid, n, kind)


def apply_offsets(R, offset) -> np.ndarray:
    """The calibrated frames R C: (N, S, 3, 3) @ (S, 3, 3); ``offset`` None gives ``R`` unchanged."""
    R = np.asarray(R, dtype=float)
    return R if offset is None else R @ np.asarray(offset, dtype=float)


def _neutral_spec(model: dict):
    where = f"body model {model.get('name', '?')!r} [frame_calibration]"
    spec = model.get("frame_calibration", {})
    km = kinect_model()
    try:
        zeta = [km.index(j) for j in spec["neutral_zeta"]]
        xi = [[km.index(j) for j in side] for side in spec["neutral_xi"]]
    except KeyError as exc:
        raise FormatError(where, f"missing or unknown joint {exc.args[0]!r} (neutral_zeta = [bottom, top], "
                                 "neutral_xi = [[left joints], [right joints]])") from None
    if len(zeta) != 2 or len(xi) != 2:
        raise FormatError(where, "neutral_zeta must be [bottom, top] and neutral_xi [[left...], [right...]]")
    return zeta, xi


def body_frame(joints, model: dict) -> np.ndarray:
    """The body's anatomical frame from Kinect joints: the target of every segment in ``neutral``.

    zeta = unit(top - bottom) of the model's ``[frame_calibration] neutral_zeta`` (the trunk's long axis);
    xi = the mean of the right ``neutral_xi`` joints minus the mean of the left ones (hips and shoulders:
    to the subject's right), made orthogonal to zeta; eta = zeta x xi (anterior). A choice of fusekin's:
    it needs no lab vertical (UI-PRMD is in camera space) and no technique.

    Parameters
    ----------
    joints : array_like, shape (N, 25, 3)
        Metres, any space.
    model : dict
        Parsed body model with ``[frame_calibration]``.

    Returns
    -------
    ndarray, shape (N, 3, 3)
        [eta zeta xi]; NaN where a joint is.
    """
    (lo, hi), (left, right) = _neutral_spec(model)
    j = np.asarray(joints, dtype=float)
    zeta = _unit(j[:, hi] - j[:, lo])
    lat = j[:, right].mean(axis=1) - j[:, left].mean(axis=1)
    xi = _unit(lat - np.sum(lat * zeta, axis=-1, keepdims=True) * zeta)
    return np.stack([np.cross(zeta, xi), zeta, xi], axis=-1)


def swing(a, b) -> np.ndarray:
    """The minimal rotation taking unit vectors ``a`` to ``b`` (about a x b), (..., 3, 3) (Rodrigues:
    R = I + [v]x + [v]x^2 / (1 + c), v = a x b, c = a . b; NaN for opposite vectors)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)[..., None, None]
    z = np.zeros(v.shape[:-1])
    K = np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                  np.stack([-v[..., 1], v[..., 0], z], -1)], -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.eye(3) + K + K @ K / (1.0 + c)


def neutral_targets(R_static, joints_static, model: dict) -> np.ndarray:
    """Every segment's anatomical frame in a still pose taken as the neutral pose, (N, S, 3, 3).

    A segment whose long axis (column zeta of ``R_static``) lies within the model's
    ``[frame_calibration] neutral_swing_deg`` of the body's (mean over the frames) is taken to be in
    its neutral orientation: its target is the body frame (:func:`body_frame`), so that every joint angle
    is zero there. A segment farther from it is not in its anatomical orientation (a pose such as
    UI-PRMD's shoulder-rotation start, the arm abducted and the elbow flexed): its target is the body
    frame swung onto the segment's own long axis by the minimal rotation (:func:`swing`), so that only
    its twist about its long axis is calibrated. FUSEKIN'S CHOICE (the threshold).
    """
    Rk = np.asarray(R_static, dtype=float)
    body = body_frame(joints_static, model)                                # (N, 3, 3)
    zeta_b, zeta_s = body[:, :, 1], Rk[..., :, 1]                         # (N, 3), (N, S, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        off = np.degrees(np.arccos(np.clip(np.nanmean(np.sum(zeta_s * zeta_b[:, None], -1), axis=0), -1, 1)))
    far = off > float(model.get("frame_calibration", {}).get("neutral_swing_deg", 180.0))
    target = np.broadcast_to(body[:, None], Rk.shape).copy()
    if far.any():
        target[:, far] = swing(zeta_b[:, None], zeta_s[:, far]) @ body[:, None]
    return target


def neutral_offsets(R_static, joints_static, model: dict) -> FrameCalibration:
    """``neutral``: the still pose is the neutral pose (:func:`neutral_targets`).

    Parameters
    ----------
    R_static : array_like, shape (N, S, 3, 3)
        The technique's frames over the static (still) frames.
    joints_static : array_like, shape (N, 25, 3)
        The joints those frames were built from (same space).
    model : dict
        Parsed body model (``[frame_calibration]``).

    Returns
    -------
    FrameCalibration
        Applied to a static pose in the anatomical position itself, every joint angle is zero up to the
        residual.
    """
    return estimate_offsets(R_static, neutral_targets(R_static, joints_static, model), "neutral")


def _speeds(joints, rate_hz: float, percentile: float) -> np.ndarray:
    """Per frame, the ``percentile`` of the finite joints' speeds (central differences), m/s, (N,)."""
    v = np.linalg.norm(np.gradient(joints, axis=0), axis=-1) * rate_hz                 # (N, 25)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)                    # an all-NaN frame: NaN, moving
        return np.nanpercentile(v, percentile, axis=1)


def still_frames(joints, rate_hz: float, speed_m_s: float, min_s: float, max_s: float,
                 percentile: float = 90.0) -> int:
    """How many frames at the start of a recording count as still: the leading run in which the
    ``percentile`` of the joint speeds (m/s, central differences; a high percentile, so that one moving
    limb counts and one jittery joint does not) stays below ``speed_m_s``, at most ``max_s`` seconds.
    fusekin's choice for recordings with no static trial (UI-PRMD's episodes).

    Parameters
    ----------
    joints : array_like, shape (N, 25, 3)
        Metres.
    rate_hz : float
    speed_m_s, min_s, max_s : float
        The speed threshold, and the shortest and longest still span, seconds.
    percentile : float
        Of the joints' speeds per frame.

    Returns
    -------
    int
        Frames from frame 0; at least ``round(min_s * rate_hz)`` (and 1) even when the recording never
        rests: the caller labels such a calibration (:func:`is_still`).
    """
    j = np.asarray(joints, dtype=float)
    n_min = max(1, int(round(min_s * rate_hz)))
    n_max = max(n_min, int(round(max_s * rate_hz)))
    if j.shape[0] < 3:
        return min(j.shape[0], n_min)
    moving = ~(_speeds(j, rate_hz, percentile) < speed_m_s)
    first = int(np.argmax(moving)) if moving.any() else j.shape[0]
    return int(min(max(first, n_min), n_max, j.shape[0]))


def is_still(joints, n: int, rate_hz: float, speed_m_s: float, percentile: float = 90.0) -> bool:
    """Whether the first ``n`` frames are still by :func:`still_frames`' test."""
    j = np.asarray(joints, dtype=float)
    if len(j) < 3:
        return False
    return bool(np.all(_speeds(j, rate_hz, percentile)[:n] < speed_m_s))


__all__ = ["FRAME_CALIBRATIONS", "FrameCalibration", "apply_offsets", "body_frame", "estimate_offsets",
           "is_still", "mean_rotation", "neutral_offsets", "neutral_targets", "rotation_angle_deg",
           "rotation_spread_deg", "still_frames", "swing"]
