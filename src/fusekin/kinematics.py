"""Joints -> segment frames -> (calibrated) frames -> joint angles: the one path from a skeleton to its
angles, a pure function of the joints (time on axis 0) with the frame calibration passed in.

:func:`technique_angles` is what every caller runs (the offline pipeline, an unscented transform pushing
sigma points through it, a live tick): ``technique_angles(joints, method, offsets, model, continuous,
axial)``. :func:`frame_calibration` estimates the offsets from a static pose
(:mod:`fusekin.frames.calibration`).
"""
from __future__ import annotations

import numpy as np

from fusekin.angles import joint_angles
from fusekin.errors import FormatError
from fusekin.frames.calibration import (FrameCalibration, apply_offsets, estimate_offsets, is_still,
                                        neutral_offsets, still_frames)
from fusekin.frames.kinect import kinect_segment_frames, tangent_seeds
from fusekin.models import body_model
from fusekin.preprocess import resample_cubic

TECHNIQUES = ("TP", "HH", "EB", "SP", "SF", "PM")


def technique_space(vertical: str = "z") -> np.ndarray:
    """Rotation (3, 3) from lab coordinates to the space the techniques are applied in.

    The axis-only techniques depend on the coordinates they are applied in (their switch points are
    fixed directions). The study applied them in Kinect camera space, where y is vertical; fusekin
    applies them to lab-space skeletons rotated so that the lab vertical becomes y, so that their
    switches fall where the study's did (upright segments near n = +-e2) whatever the fusion method.
    Joint angles from TP, which uses a third joint, do not depend on this choice.
    """
    k = "xyz".index(vertical)
    # cyclic permutation taking the vertical axis to y keeps the frame right-handed
    perm = [(k + 2) % 3, k, (k + 1) % 3]
    return np.eye(3)[perm]


def segment_frames(joints, method: str, offsets=None, model: dict | None = None, continuous: bool = False,
                   axial: bool = False, seeds=None) -> np.ndarray:
    """Calibrated segment frames of one technique: R_k C.

    Parameters
    ----------
    joints : array_like, shape (N, 25, 3)
        Metres, in the technique's space (:func:`technique_space`), JointType order, NaN where unknown.
    method : str
        ``TP HH EB SP SF PM``.
    offsets : array_like, shape (S, 3, 3), optional
        :attr:`FrameCalibration.offset`; None: uncalibrated.
    model : dict, optional
        Parsed body model; default body11.
    continuous, axial : bool
        :func:`fusekin.frames.kinect.kinect_segment_frames`.
    seeds : array_like, shape (S, 3), optional
        With ``continuous``, the axis-only techniques' starting tangents (:attr:`FrameCalibration.seeds`).

    Returns
    -------
    ndarray, shape (N, S, 3, 3)
        [eta zeta xi] per segment, NaN where undefined.
    """
    R = kinect_segment_frames(joints, method, model, continuous=continuous, axial=axial, seeds=seeds).R
    return apply_offsets(R, offsets)


def technique_angles(joints, method: str, offsets=None, model: dict | None = None, continuous: bool = False,
                     axial: bool = False, seeds=None) -> np.ndarray:
    """Joint angles (N, J, 3), degrees, of one technique from joints: :func:`segment_frames` then
    :func:`fusekin.angles.joint_angles` (each joint's Euler sequence in ``model``)."""
    return joint_angles(segment_frames(joints, method, offsets, model, continuous, axial, seeds), model)


def technique_angles_of(method: str, continuous: bool = False, vertical: str = "z", model: dict | None = None,
                        calibration: FrameCalibration | None = None, axial: bool = False):
    """:func:`kinect_angles`' path of one technique as a function of lab joints (N, 25, 3) m -> angles
    (N, J, 3) deg: into :func:`technique_space`, the segment frames (calibrated by ``calibration``,
    with limb-plane frames if ``axial``), the joint angles. What :mod:`fusekin.angle_sd` pushes sigma
    points through."""
    space = technique_space(vertical).T
    off = None if calibration is None else calibration.offset
    seeds = None if calibration is None else calibration.seeds
    return lambda j: technique_angles(np.asarray(j) @ space, method, off, model, continuous, axial, seeds)


def kinect_angles(combined, t_eval: np.ndarray, methods=TECHNIQUES, continuous: bool = False,
                  vertical: str = "z", model: dict | None = None, calibrations: dict | None = None,
                  axial: bool = False) -> dict:
    """Joint angles of each technique from a combined skeleton, resampled (cubic, joints first as the
    study did) onto ``t_eval``: method -> (len(t_eval), 10, 3) degrees. The techniques are applied in
    :func:`technique_space` of the lab's ``vertical`` axis; ``calibrations``: method ->
    :class:`FrameCalibration` (None: uncalibrated)."""
    joints = resample_cubic(combined.t, combined.joints, t_eval) @ technique_space(vertical).T
    cals = calibrations or {}
    # technique_angles of each, with the techniques' joint angles in one batch (same values, one scipy
    # call per Euler sequence instead of one per technique)
    R = [segment_frames(joints, m, cals[m].offset if m in cals else None, model, continuous, axial,
                        cals[m].seeds if m in cals else None) for m in methods]
    angles = joint_angles(np.stack(R, axis=1), model) if R else []
    return {m: angles[:, i] for i, m in enumerate(methods)}


def frame_calibration(joints_static, kind: str, targets=None, methods=TECHNIQUES, model: dict | None = None,
                      continuous: bool = False, axial: bool = True) -> dict:
    """Each technique's segment-frame calibration from a static pose.

    Parameters
    ----------
    joints_static : array_like, shape (N, 25, 3)
        The static pose's joints in the technique's space, metres.
    kind : {"mb", "neutral"}
    targets : array_like, shape (S, 3, 3) or (N, S, 3, 3)
        ``mb``: the marker-based anatomical frames of the static trial in the same space (NaN for a
        segment without one). Unused for ``neutral`` (the body frame of the joints).
    methods, model, continuous, axial
        As :func:`segment_frames` (the frames are built as in the movement trials).

    Returns
    -------
    dict of str -> FrameCalibration
    """
    model = body_model() if model is None else model
    out = {}
    for m in methods:
        # under continuous, the axis-only techniques start from their tangent of the static mean pose,
        # here and in every movement trial, so that the offsets hold (their own start is arbitrary)
        seeds = tangent_seeds(joints_static, m, model) if continuous and m != "TP" else None
        R = segment_frames(joints_static, m, None, model, continuous, axial, seeds)
        if kind == "mb":
            out[m] = estimate_offsets(R, targets, "mb")._replace(seeds=seeds)
        elif kind == "neutral":
            out[m] = neutral_offsets(R, joints_static, model)._replace(seeds=seeds)
        else:
            raise ValueError(f"frame calibration must be mb or neutral, not {kind!r}")
    return out


def check_frame_calibration(session, kind: str, have_markers: bool | None = None) -> None:
    """Refuse a frame calibration the session cannot give: ``mb`` needs the marker reference's static
    trial (``have_markers``: whether its frames exist; default: whether the manifest declares both).
    Raises FormatError naming the manifest (the CLI's one line, exit 2)."""
    if kind not in ("none", "mb", "neutral"):
        raise ValueError(f"frame calibration must be none, mb or neutral, not {kind!r}")
    if have_markers is None:
        have_markers = session.reference is not None and session.static is not None
    if kind == "mb" and not have_markers:
        raise FormatError(session.root / "session.toml", "--frame-calibration mb needs the marker reference's "
                          "static trial, and this session has none (use --frame-calibration neutral)")


def mb_targets(static_frames: dict, segments, Q) -> np.ndarray:
    """The marker-based static frames (segment -> (R, origin), :attr:`Calibration.static_frames`) in the
    technique space ``Q`` (3, 3), stacked in ``segments`` order: (S, 3, 3), NaN for a segment without."""
    return np.stack([Q @ static_frames[n][0] if n in static_frames else np.full((3, 3), np.nan)
                     for n in segments])


def start_calibration(joints, rate_hz: float, methods=TECHNIQUES, model: dict | None = None,
                      continuous: bool = False, axial: bool = True) -> tuple[dict, int, bool]:
    """``neutral`` from the still frames at the start of a recording with no static trial
    (:func:`fusekin.frames.calibration.still_frames`, settings ``[frame_calibration]`` of the model).

    Returns
    -------
    calibrations : dict of str -> FrameCalibration
    n_still : int
        The leading frames used.
    still : bool
        Whether they passed the stillness test (False: the recording never rested; the first
        ``still_min_s`` were used anyway, and the caller says so).
    """
    model = body_model() if model is None else model
    cfg = model["frame_calibration"]
    v, pc = cfg["still_speed_m_s"], cfg["still_percentile"]
    n = still_frames(joints, rate_hz, v, cfg["still_min_s"], cfg["still_max_s"], pc)
    j = np.asarray(joints, dtype=float)
    cal = frame_calibration(j[:n], "neutral", None, methods, model, continuous, axial)
    return cal, n, is_still(j, n, rate_hz, v, pc)


def start_angles(joints, rate_hz: float, methods=TECHNIQUES, model: dict | None = None) -> dict:
    """``<technique>_neutral`` -> (N, J, 3) degrees: each technique calibrated on the recording's first
    still frames (:func:`start_calibration`), with the limb-plane frames (``axial``), not continuous."""
    cals, _, _ = start_calibration(joints, rate_hz, methods, model)
    return {f"{m}_neutral": technique_angles(joints, m, c.offset, model, axial=True) for m, c in cals.items()}


def residual_table(cals: dict, segments) -> dict:
    """``{technique: {segment: residual_deg}}`` of :func:`frame_calibration`'s result (report rows)."""
    return {m: {s: float(c.residual_deg[i]) for i, s in enumerate(segments)} for m, c in cals.items()}


__all__ = ["FrameCalibration", "TECHNIQUES", "check_frame_calibration", "frame_calibration", "kinect_angles", "mb_targets", "residual_table",
           "segment_frames", "start_angles", "start_calibration", "technique_angles", "technique_space"]
