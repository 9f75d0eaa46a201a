"""Aligning a whole session, from recordings already read: every Kinect's pose from the static trial
(:func:`static_poses`), per movement trial its clock onto the reference's (:func:`trial_clocks`), the
poses refined over the synchronised movement trials (:func:`refined_poses`), and the joint-offset
calibration (:func:`calibrate_offsets`); :func:`align_session` runs the stages in that order and
:class:`SessionAlignment` holds the result. This module wires the mathematics of
:mod:`~fusekin.align.clock`, :mod:`~fusekin.align.registration`, :mod:`~fusekin.align.targets` and
:mod:`~fusekin.align.offsets`, and passes them the ``[sync]`` and ``[registration]`` settings of
``models/preprocess.toml``; reading the files is :mod:`fusekin.pipeline`'s.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from fusekin.align.clock import ClockModel, LagEstimate, clock_jump, estimate_clock, estimate_lag_points
from fusekin.align.offsets import apply_offsets, estimate_offsets, fit_pose
from fusekin.align.registration import SensorPose, refit_pose, register_sensor
from fusekin.align.targets import (LandmarkCalibration, StaticTarget, equivalent_joints, mean_tracked, static_target,
                                   tracked_only, trial_target)
from fusekin.errors import AlignmentError
from fusekin.frames.transport import detached_joints, length_tolerance, static_lengths
from fusekin.models import kinect_model, settings
from fusekin.preprocess import resample_cubic
from fusekin.recording import KinectRecording, MarkerRecording

if TYPE_CHECKING:                                   # the manifest only: align/ reads no files
    from fusekin.io.session import Session


@dataclass
class SessionAlignment:
    """Poses of every Kinect, per trial each Kinect's clock model onto the trial's reference clock, and
    each Kinect's joint-offset calibration (:mod:`fusekin.align.offsets`; empty without a reference)."""

    poses: dict                                      # sensor -> SensorPose
    clocks: dict = field(default_factory=dict)       # (trial_id, sensor) -> ClockModel
    lags: dict = field(default_factory=dict)         # (trial_id, sensor) -> LagEstimate
    skipped: dict = field(default_factory=dict)      # trial id (or "trial:sensor") -> why not aligned
    frame: str = "lab"                               # "lab" or "<first sensor> camera"
    offsets: dict = field(default_factory=dict)      # sensor -> JointOffsets
    calibration: str = "none"                        # how the offsets were found, or why not
    landmarks: LandmarkCalibration | None = None     # the reference's cluster-carried joint centres
    # the last few corrected recordings, (sensor, recording, result): every combination method of a
    # trial corrects the same recordings, and each correction builds every frame's segment frames
    _corrected: list = field(default_factory=list, repr=False, compare=False)
    # trial id -> (a weak reference to the reference recording, its marker equivalents (N, 25, 3)), as
    # computed for the clocks; weak, so that `fuse --trial all` still frees each trial's recordings
    _equivalents: dict = field(default_factory=dict, repr=False, compare=False)

    def equivalents(self, trial_id: str, ref: MarkerRecording, marker_set: str) -> np.ndarray:
        """A trial's marker equivalents of the Kinect joints (:func:`~fusekin.align.targets.equivalent_joints`
        with the session's landmarks), (N, 25, 3) lab metres, read-only: those the alignment computed for
        the trial's clock when ``ref`` is the very recording it aligned, else computed now."""
        hit = self._equivalents.get(trial_id)
        if hit is not None and hit[0]() is ref:
            return hit[1]
        return equivalent_joints(ref, marker_set, self.landmarks)

    def corrected(self, sensor: str, rec: KinectRecording) -> KinectRecording:
        """The recording with the sensor's calibrated joint offsets removed (itself when there are none).

        The segment frames that carry the offsets are built from the frame's own Tracked and Inferred
        joints (:func:`fusekin.align.offsets.apply_offsets`). The result is remembered for the last few
        recordings (the same object ``rec``: recordings are not modified in place)."""
        off = self.offsets.get(sensor)
        if off is None or not off.calibrated.any():
            return rec
        for s, r, out in self._corrected:
            if s == sensor and r is rec:
                return out
        out = replace(rec, joints=apply_offsets(rec.joints, off, tracked_only(rec)))
        self._corrected = [(sensor, rec, out)] + self._corrected[:3]
        return out

    def report(self) -> dict:
        return {
            "frame": self.frame,
            "poses": {n: {"rms_m": p.rms_m, "joints": list(p.joints), "source": p.source,
                          "residual_m": p.residual_m} for n, p in self.poses.items()},
            "clocks": {f"{k[0]}:{k[1]}": {"offset_s": c.offset_s, "rate": c.rate,
                                           "lag_confidence": self.lags[k].confidence,
                                           "peak_corr": self.lags[k].peak_corr}
                       for k, c in self.clocks.items()},
            "joint_offsets": {"calibration": self.calibration,
                              "offsets_mm": {n: o.report() for n, o in self.offsets.items()}},
        }


def align_session(session: Session, recordings: dict, unreadable: dict | None = None, refine: bool = True,
                  calibrate: bool = True) -> SessionAlignment:
    """Each Kinect's pose from the static trial (refined over the movement trials), clock per trial,
    and joint-offset calibration.

    With a reference: robust rigid registration of each Kinect's time-averaged static-trial joints
    (Tracked only) onto their marker-based equivalents; then, per movement trial, the clock model from
    the cross-correlation of a motion signal (the reference equivalents' first principal direction,
    applied to both systems; the limb joint centres whose landmarks are removed after the static trial
    follow their clusters, :func:`fusekin.align.targets.calibrate_landmarks`; Kinect joints detached from
    the trunk by a non-rigid segment, :func:`fusekin.frames.transport.detached_joints`, are left out);
    then the pose re-estimated from all synchronised frames of the movement trials. With ``calibrate``
    (CALIBRATION, :mod:`fusekin.align.offsets`): each Kinect joint's systematic offset from its marker
    equivalent in the static trial, in the Kinect segment frame (:meth:`SessionAlignment.corrected`
    applies it), and (with ``refine``) each pose fitted together with those offsets over the movement
    trials (:func:`fusekin.align.offsets.fit_pose`). Without a reference: the first Kinect's camera
    space is the lab and its clock the reference; the others are registered and synchronised to it,
    and no offsets are calibrated (there is nothing to calibrate them against; ``calibration`` says so).

    Parameters
    ----------
    session : Session
    recordings : dict
        Trial id -> {sensor name: KinectRecording | MarkerRecording}, for the static trial and every
        movement trial not in ``unreadable`` (:func:`fusekin.pipeline.read_trials`).
    unreadable : dict, optional
        Trial id -> why its files could not be read: recorded in ``skipped``, and the session goes on.
    refine : bool
        Re-estimate the poses from the synchronised movement trials.
    calibrate : bool
        Calibrate the joint offsets (needs the reference).

    Raises
    ------
    AlignmentError
        No static trial, too few joints seen by both systems, or no usable motion for a clock.
    """
    if session.static is None:
        raise AlignmentError(f"{session.root}: no [static] trial - cannot register the Kinects")
    cfg = settings()
    sync, registration = cfg["sync"], cfg["registration"]
    tol = length_tolerance()
    kinects = session.kinects
    static = recordings[session.static.id]
    target = static_target(static, kinects, session.reference, session.markerset, session.root)
    for k in kinects:
        if k not in static:
            raise AlignmentError(f"{session.root}: the static trial has no {k} file - cannot register it")
    al = SessionAlignment(poses=static_poses(static, target.points, kinects, target.anchor, registration),
                          frame=target.frame, landmarks=target.landmarks)
    lengths = {k: static_lengths(tracked_only(static[k], allow_inferred=False)) for k in kinects}
    # The static trial has no motion to synchronise on; its clocks assume the recordings started
    # together (confidence 0 says so). Its frames are averaged over time, so this costs nothing.
    ref = session.reference
    t0_static = static[ref].t[0] if ref in static else static[target.anchor].t[0]
    for k in kinects:
        al.clocks[(session.static.id, k)] = ClockModel.start_aligned(static[k].t[0], t0_static)
        al.lags[(session.static.id, k)] = LagEstimate.zero(confidence=0.0)
    targets = {}
    for tr in session.trials:
        if unreadable and tr.id in unreadable:
            # one unreadable trial does not stop the session: it is reported, and processing it fails
            # later with the same message
            al.skipped[tr.id] = unreadable[tr.id]
            continue
        tgt = trial_target(recordings[tr.id], ref, target.anchor, session.markerset, target.landmarks)
        if tgt is not None:
            targets[tr.id] = tgt
            if ref in recordings[tr.id]:                # kept for select and the position error
                tgt[1].flags.writeable = False
                al._equivalents[tr.id] = (weakref.ref(recordings[tr.id][ref]), tgt[1])
            trial_clocks(al, tr.id, recordings[tr.id], tgt, kinects, target.anchor if ref is None else None,
                         lengths, sync, tol)
    if refine:
        al.poses = refined_poses(al, kinects, recordings, targets, target.anchor, registration)
    al.poses, al.offsets, al.calibration = calibrate_offsets(al, kinects, static, target, recordings, targets,
                                                             refine, calibrate, tol)
    return al


def static_poses(static: dict, target: np.ndarray, kinects, anchor: str | None, registration: dict) -> dict:
    """Each Kinect's pose from the static trial: its time-averaged Tracked joints registered onto the
    target (25, 3) (:func:`~fusekin.align.registration.register_sensor`); the anchor, which defines the
    frame, gets the identity. ``registration``: the ``[registration]`` settings."""
    names = kinect_model().joints
    poses = {}
    for k in kinects:
        if k == anchor:
            poses[k] = SensorPose(np.eye(3), np.zeros(3), 0.0, {}, (), "anchor (defines the frame)")
            continue
        poses[k] = register_sensor(mean_tracked(static[k]), target, names, f"{k} static registration",
                                   **registration)
    return poses


def trial_clocks(al: SessionAlignment, trial_id: str, recs: dict, target: tuple, kinects, anchor: str | None,
                 lengths: dict, sync: dict, tol: float) -> None:
    """Each Kinect's clock in one movement trial, into ``al.clocks`` and ``al.lags`` (or, where it cannot
    be synchronised, why into ``al.skipped``).

    ``target``: the trial's ``(t, points)`` (:func:`~fusekin.align.targets.trial_target`); ``anchor``:
    the Kinect whose clock is the reference (None with a marker reference); ``lengths``: per Kinect its
    segments' static lengths; ``sync``: the ``[sync]`` settings; ``tol``: the rigidity tolerance.
    """
    t_tgt, tgt = target
    for k in kinects:
        if k not in recs:
            continue
        if k == anchor:
            al.clocks[(trial_id, k)] = ClockModel.identity()
            al.lags[(trial_id, k)] = LagEstimate.zero()
            continue
        # a swapped or pulled limb shifts the correlation peak of the joints that move most, which
        # decide the lag: those samples are left out (gaps are bridged)
        cam = tracked_only(recs[k], allow_inferred=False)
        lab = al.poses[k].apply(np.where(detached_joints(cam, lengths[k], tol)[..., None], np.nan, cam))
        try:
            lag = estimate_lag_points(recs[k].t, lab, t_tgt, tgt, max_lag_s=sync["max_lag_s"])
            clock = estimate_clock(recs[k].t, lab, t_tgt, tgt, window_s=sync["window_s"], step_s=sync["step_s"],
                                   max_lag_s=sync["max_lag_s"], window_max_lag_s=sync["window_max_lag_s"],
                                   min_confidence=sync["min_confidence"], center_s=lag.lag_s,
                                   lag_fn=estimate_lag_points, reject_k=sync["reject_k"])
        except AlignmentError as exc:
            al.skipped[f"{trial_id}:{k}"] = f"trial {trial_id}, {k}: cannot synchronise: {exc}"
            continue
        jump = clock_jump(recs[k].t, lab, t_tgt, tgt, lag.lag_s, max_lag_s=sync["max_lag_s"],
                          min_confidence=0.5 * sync["min_confidence"])
        if jump is not None:
            # one line: the file, the time and what was wrong (docs/faults.md: refused, not split)
            al.skipped[f"{trial_id}:{k}"] = (
                f"trial {trial_id}, {k}: {recs[k].source}: time_s jumps {jump[1]:+.3f} s at {jump[0]:.3f} s "
                "(the clock lags before and after that gap disagree): not synchronised")
            continue
        al.lags[(trial_id, k)], al.clocks[(trial_id, k)] = lag, clock


def _synchronised(al: SessionAlignment, k: str, recordings: dict, targets: dict):
    """Per movement trial with a clock for Kinect ``k``: its recording, its frame times on the reference
    clock, and the trial's target ``(t, points)``."""
    for tid, tgt in targets.items():
        rec = recordings[tid].get(k)
        if rec is not None and (tid, k) in al.clocks:
            yield rec, al.clocks[(tid, k)].to_reference(rec.t), tgt


def refined_poses(al: SessionAlignment, kinects, recordings: dict, targets: dict, anchor: str | None,
                  registration: dict) -> dict:
    """Each pose re-estimated from every synchronised movement-trial frame (the Kinect resampled onto the
    target's times with its clock; :func:`~fusekin.align.registration.refit_pose`)."""
    poses = dict(al.poses)
    for k in kinects:
        if k == anchor:
            continue
        src, dst = [], []
        for rec, t_on_ref, (t_tgt, tgt) in _synchronised(al, k, recordings, targets):
            src.append(resample_cubic(t_on_ref, tracked_only(rec, allow_inferred=False), t_tgt).reshape(-1, 3))
            dst.append(tgt.reshape(-1, 3))
        if src:
            poses[k] = refit_pose(al.poses[k], np.concatenate(src), np.concatenate(dst),
                                  ", refined over the synchronised movement trials", **registration)
    return poses


def calibrate_offsets(al: SessionAlignment, kinects, static: dict, target: StaticTarget, recordings: dict,
                      targets: dict, refine: bool, calibrate: bool, tol: float) -> tuple[dict, dict, str]:
    """The joint-offset calibration: ``(poses, offsets, calibration)``, the poses (with ``refine`` each
    fitted together with its offsets over the movement trials), per Kinect its
    :class:`~fusekin.align.offsets.JointOffsets`, and how they were found or why not."""
    if not calibrate:
        return al.poses, {}, "not requested"
    if target.frame != "lab":
        return al.poses, {}, ("skipped: the joint offsets need the marker reference's static trial, and "
                              "this session has no reference")
    poses = dict(al.poses)
    # A pose error and a common joint offset are indistinguishable in the static trial; the movement
    # trials separate them (the offsets turn with the limbs), so each pose is fitted together with its
    # offsets there (fusekin.align.offsets.fit_pose), starting from the robust registration above.
    if refine:
        for k in kinects:
            trials = [(tracked_only(rec, allow_inferred=False), resample_cubic(t_tgt, tgt, t_on_ref))
                      for rec, t_on_ref, (t_tgt, tgt) in _synchronised(al, k, recordings, targets)]
            R, t, rms = fit_pose(tracked_only(static[k], allow_inferred=False), target.points, trials,
                                 poses[k].R, poses[k].t, tol=tol)
            poses[k] = replace(poses[k], R=R, t=t, rms_m=rms, source=poses[k].source
                               + ", fitted with the static joint offsets over the movement trials")
    offsets = {k: estimate_offsets(tracked_only(static[k], allow_inferred=False),
                                   (target.points - poses[k].t) @ poses[k].R, tol=tol) for k in kinects}
    return poses, offsets, ("static trial against the marker equivalents, in the segment frames of the "
                            "Kinect skeleton (fusekin.align.offsets)")


__all__ = ["SessionAlignment", "align_session", "calibrate_offsets", "refined_poses", "static_poses",
           "trial_clocks"]
