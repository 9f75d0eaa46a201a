"""One session, end to end: read the trials, align every Kinect (pose, clock and joint offsets:
:mod:`fusekin.align`), combine the sensors (``ukf`` | ``mean`` | ``select`` | ``single:SENSOR``), build
segment frames with the six techniques and the marker-based reference, and compute joint angles.

Every method uses the same alignment, so methods differ only in how they combine the sensors.
The stages are the library's pure functions; this module only wires them (and, for `fusekin fuse FILE`,
one recording outside a session: :func:`fuse_file`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusekin.align import SensorPose, SessionAlignment, align_session, tracked_only, uncalibrated_sd
from fusekin.angles import angle_columns, joint_angles
from fusekin.errors import AlignmentError, FormatError
from fusekin.frames.kinect import sdk_segment_frames
from fusekin.frames.markers import calibrate_static, marker_segment_frames
from fusekin.fusion.engine import Stream, fuse_streams
from fusekin.fusion.select import choose_sensors, fallback_samples, select_joints, selection_scores
from fusekin.fusion.recording import fuse_recording
from fusekin.fusion.selfcal import fuse_self_calibrated
from fusekin.io import read, reader_for
from fusekin.io.session import Session, Trial, check_marker_names
from fusekin.kinematics import TECHNIQUES, check_frame_calibration, frame_calibration, kinect_angles, mb_targets, technique_space
from fusekin.models import body_model_for, kinect_model, markerset as load_markerset, movements, segment_names
from fusekin.preprocess import FILTERS, fill_gaps, resample_cubic, smooth
from fusekin.recording import KinectRecording, MarkerRecording
from fusekin.skeleton import Skeleton, output_grid

#: The ways of combining the Kinects (:func:`combine`); ``single:SENSOR`` names one of the session's.
FUSIONS = ("ukf", "mean", "select", "single:SENSOR")


def is_fusion(name: str) -> bool:
    """Whether ``name`` is one of :data:`FUSIONS` (``single:`` followed by a sensor name)."""
    return name in FUSIONS[:-1] or (name.startswith("single:") and len(name) > len("single:"))
FUSED_RATE_HZ = 30.0


# ------------------------------------------------------------------------------------ reading

def read_trial(session: Session, trial: Trial) -> dict:
    """Read every file of a trial: sensor name -> KinectRecording | MarkerRecording. The reference's
    marker names are checked against the session's marker set (:func:`check_marker_names`)."""
    recs = {name: reader_for(session.sensors[name].format)(path) for name, path in trial.files.items()}
    if session.reference in recs:
        check_marker_names(recs[session.reference], session.markerset)
    return recs


def read_trials(session: Session, data: dict | None = None) -> tuple[dict, dict]:
    """Every trial of a session read (:func:`read_trial`; those already in ``data`` are kept).

    Returns
    -------
    data : dict
        Trial id -> sensor name -> recording (``data`` itself when given), for the static trial and
        every readable movement trial.
    unreadable : dict
        Movement trial id -> why it could not be read. One unreadable trial does not stop the session:
        it is reported, and processing it fails later with the same message.

    Raises
    ------
    FormatError
        The static trial cannot be read (nothing can be aligned without it).
    """
    data = {} if data is None else data
    unreadable = {}
    for tr in ([session.static] if session.static is not None else []) + list(session.trials):
        if tr.id in data:
            continue
        try:
            data[tr.id] = read_trial(session, tr)
        except FormatError as exc:
            if tr is session.static:
                raise
            unreadable[tr.id] = str(exc)
    return data, unreadable


def read_and_align(session: Session, data: dict | None = None, refine: bool = True,
                   calibrate: bool = True) -> SessionAlignment:
    """The session's trials read (:func:`read_trials`, into ``data`` when given, to avoid reading twice)
    and aligned (:func:`fusekin.align.align_session`: poses, clocks, joint offsets)."""
    data, unreadable = read_trials(session, data)
    return align_session(session, data, unreadable, refine=refine, calibrate=calibrate)


# ---------------------------------------------------------------------------------- combination

def bone_lengths_from_static(session: Session, static: dict) -> np.ndarray:
    """Kinect bone lengths (24,), m: per sensor the median over the static trial's Tracked frames,
    averaged over sensors (NaN for a bone never seen)."""
    km = kinect_model()
    per = []
    for k in session.kinects:
        if k in static:
            j = tracked_only(static[k], allow_inferred=False)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                per.append(np.nanmedian(np.linalg.norm(j[:, km.bones[:, 1]] - j[:, km.bones[:, 0]], axis=-1), axis=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(per, axis=0) if per else np.full(len(km.bones), np.nan)


def _lab_on_grid(rec: KinectRecording, pose: SensorPose, clock, t_out, filter_name: str) -> np.ndarray:
    # resampled first: both filters assume uniform sampling, and Kinect frames are jittered and dropped
    lab = resample_cubic(clock.to_reference(rec.t), pose.apply(tracked_only(rec)), t_out)
    fs = 1.0 / np.median(np.diff(t_out)) if len(t_out) > 1 else FUSED_RATE_HZ
    return smooth(lab, fs, filter_name, profile="kinect")


def _each_on_grid(recs, alignment, trial, sensors, t_out, filter_name) -> np.ndarray:
    """Each sensor's trajectory as ``single:`` gives it (lab space, output grid, filtered): (S, K, 25, 3)."""
    return np.stack([_lab_on_grid(recs[k], alignment.poses[k], alignment.clocks[(trial.id, k)], t_out, filter_name)
                     for k in sensors])


def combine(method: str, session: Session, alignment: SessionAlignment, trial: Trial, recs: dict,
            t_out: np.ndarray, bone_lengths: np.ndarray | None = None, filter_name: str = "wavelet") -> Skeleton:
    """Combine the trial's Kinects into one skeleton on ``t_out``.

    Parameters
    ----------
    method : str
        ``"ukf"`` (fusion), ``"mean"`` (the frame-by-frame average of the ``single:`` outputs, the one
        sensor's where the other has no estimate), ``"select"`` (the study's per-joint selection; needs
        the reference) or ``"single:SENSOR"``.
    filter_name : str
        Trajectory filter for ``select``, ``mean`` and ``single`` (:func:`fusekin.preprocess.smooth`: the study's
        ``"wavelet"`` by default, ``"butterworth"`` or ``"none"``); ``ukf`` takes the raw frames, its
        smoother replaces the filter.

    Every method first gets the alignment's joint-offset corrections
    (:meth:`SessionAlignment.corrected`), so the methods differ only in how they combine the sensors.

    Returns
    -------
    fusekin.skeleton.Skeleton
        On ``t_out`` (reference clock, lab space). ``sd`` (K, 25), the 1-sigma position uncertainty, only
        for ``ukf``: the filter's, combined with :func:`fusekin.align.offsets.uncalibrated_sd` for the
        joints whose systematic offset was not calibrated (``info["systematic_sd_m"]``); ``ukf`` also
        gives ``flags`` and the filter's counts in ``info`` (:func:`fusekin.fusion.engine.fuse_streams`).
        ``info["sensors"]`` for every method, and ``select``'s ``scores`` and ``choice``.

    Raises
    ------
    AlignmentError
        ``select`` without a reference, or an unknown sensor.
    """
    present = [k for k in session.kinects if k in recs and (trial.id, k) in alignment.clocks]
    if not present:
        why = "; ".join(v for k, v in alignment.skipped.items() if k.split(":")[0] == trial.id)
        raise AlignmentError(f"trial {trial.id}: no aligned Kinect recording" + (f" ({why})" if why else ""))
    # every method gets the same corrected joints: methods differ only in how they combine sensors
    recs = {**recs, **{k: alignment.corrected(k, recs[k]) for k in present}}
    if method == "ukf":
        return _combine_ukf(alignment, trial, recs, present, t_out, bone_lengths)
    dn = filter_name
    if method.startswith("single:"):
        k = method.split(":", 1)[1]
        if k not in present:
            raise AlignmentError(f"trial {trial.id}: no aligned recording of sensor {k!r} "
                                 f"(sensors: {', '.join(present)})")
        return Skeleton(t_out, _lab_on_grid(recs[k], alignment.poses[k], alignment.clocks[(trial.id, k)], t_out, dn),
                        info={"sensors": [k]})
    if method == "mean":
        # the plain average of the single: outputs, frame by frame (issue 10's baseline): what the
        # combination adds beyond averaging; where one sensor has no estimate, the other's stands
        per = _each_on_grid(recs, alignment, trial, present, t_out, dn)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)         # a joint neither sensor has: NaN
            return Skeleton(t_out, np.nanmean(per, axis=0), info={"sensors": present})
    if method == "select":
        return _combine_select(session, alignment, trial, recs, present, t_out, dn)
    raise ValueError(f"unknown fusion method {method!r}: expected ukf, mean, select or single:SENSOR")


def _combine_ukf(alignment, trial, recs, present, t_out, bone_lengths) -> Skeleton:
    """``ukf``: every aligned Kinect's frames through the filter and smoother (see :func:`combine`)."""
    streams = [Stream(k, alignment.clocks[(trial.id, k)].to_reference(recs[k].t), recs[k].joints,
                      recs[k].state, alignment.poses[k]) for k in present]
    fused = fuse_self_calibrated(streams, t_out, bone_lengths)
    # the filter's sd covers random error; joints the calibration could not correct keep a
    # systematic offset common to the sensors (fusekin.align.offsets.uncalibrated_sd)
    sys_sd = uncalibrated_sd(alignment.offsets[k] for k in present if k in alignment.offsets)
    fused.cov[...] += sys_sd[:, None, None] ** 2 * np.eye(3)       # in place: no second (K, 25, 3, 3) array
    return Skeleton(fused.t, fused.joints, sd=np.sqrt(fused.sd ** 2 + sys_sd ** 2), flags=fused.flags,
                    cov=fused.cov,
                    info={"sensors": present, **fused.info, "systematic_sd_m": sys_sd})


def _combine_select(session, alignment, trial, recs, present, t_out, filter_name) -> Skeleton:
    """``select``: per joint the Kinect whose trajectory correlates best with its marker equivalent (the
    study's baseline; see :func:`combine`)."""
    ref = session.reference
    if ref is None or ref not in recs:
        raise AlignmentError(f"trial {trial.id}: selection needs the marker reference to choose, "
                             "and this trial has none (use --fusion ukf)")
    cands = _each_on_grid(recs, alignment, trial, present, t_out, filter_name)
    target = resample_cubic(recs[ref].t, alignment.equivalents(trial.id, recs[ref], session.markerset),
                            t_out)
    scores = selection_scores(cands, target)
    choice = choose_sensors(scores)
    joints = select_joints(cands, choice, scores)
    km = kinect_model()
    return Skeleton(t_out, joints, info={"sensors": present, "scores": scores,
                                         "choice": {km.joints[j]: present[c] for j, c in enumerate(choice)},
                                         "fallback_samples": fallback_samples(cands, choice, joints)})


# ------------------------------------------------------------------------------------- angles

def reference_angles(ref: MarkerRecording, calibration, filter_name: str = "wavelet",
                     model: dict | None = None) -> np.ndarray:
    """Marker-based joint angles (N, 10, 3), degrees: gaps filled (cubic spline, up to the configured
    length), filtered (the study's wavelet denoising at level 3 by default), cluster-tracked segment
    frames."""
    m, _ = fill_gaps(ref.markers)
    m = smooth(m, ref.rate_hz, filter_name, profile="markers")
    rec = MarkerRecording(ref.t, m, ref.names, ref.rate_hz, ref.source, ref.format, ref.meta)
    R, _ = marker_segment_frames(rec, calibration)
    return joint_angles(R, model)


def sdk_angles(rec: KinectRecording, clock, t_eval, model: dict | None = None) -> np.ndarray | None:
    """Angles from the SDK's own joint orientations (single sensor), on ``t_eval``; None without them."""
    if rec.orientations is None:
        return None
    a = joint_angles(sdk_segment_frames(rec.orientations), model)
    return resample_cubic(clock.to_reference(rec.t), a, t_eval)


@dataclass(frozen=True)
class TrialAngles:
    """Angles of every method of one trial on the reference clock: ``angles[method]`` (N, 10, 3), each
    joint's three rotations in the order of its Euler sequence in ``model`` (the body model with the
    movement's overrides, :func:`fusekin.models.body_model_for`)."""

    t: np.ndarray
    angles: dict
    combined: Skeleton
    model: dict

    def table(self) -> tuple[list[str], np.ndarray]:
        methods = list(self.angles)
        cols = angle_columns(methods, self.model)
        arr = np.stack([self.angles[m] for m in methods], axis=2)       # (N, J, M, 3)
        return cols, arr.reshape(arr.shape[0], -1)


def trial_times(session: Session, alignment: SessionAlignment, trial: Trial, recs: dict) -> np.ndarray:
    """The times a trial's outputs are evaluated on: the reference's frame times, or, without a
    reference, the first aligned Kinect's frames on the reference clock, s.

    Raises
    ------
    AlignmentError
        Neither a reference nor an aligned Kinect recording in the trial.
    """
    ref = session.reference
    if ref is not None and ref in recs:
        return recs[ref].t
    first = next((k for k in session.kinects if k in recs and (trial.id, k) in alignment.clocks), None)
    if first is None:
        raise AlignmentError(f"trial {trial.id}: no reference and no aligned Kinect recording")
    return alignment.clocks[(trial.id, first)].to_reference(recs[first].t)


def trial_angles(session: Session, trial: Trial, method: str, alignment: SessionAlignment,
                 calibration, recs: dict, bone_lengths=None, continuous: bool = False,
                 filter_name: str = "wavelet", frame_cal: tuple | None = None, reference=None) -> TrialAngles:
    """Angles of the marker-based reference (``MB``), the six techniques, and ``SDK`` where the input
    carries orientations, for one trial, on the reference clock (or the first sensor's without one).
    ``filter_name`` applies to the markers and to the Kinect trajectories of select/single.
    ``frame_cal`` = (kind, technique -> FrameCalibration) adds each technique calibrated, with limb-plane
    frames (``axial``), as ``<technique>_<kind>`` beside the raw one. ``reference``: the trial's ``MB``
    angles already computed (:func:`reference_angles`, same filter and model), shared by its methods."""
    ref = session.reference
    t_eval = trial_times(session, alignment, trial, recs)
    t_out = output_grid(t_eval[0], t_eval[-1], FUSED_RATE_HZ)
    comb = combine(method, session, alignment, trial, recs, t_out, bone_lengths, filter_name)
    model = body_model_for(trial.movement)
    angles = {}
    if ref is not None and ref in recs and calibration is not None:
        angles["MB"] = reference_angles(recs[ref], calibration, filter_name, model) if reference is None else reference
    vertical = session.vertical if alignment.frame == "lab" else "y"
    angles.update(kinect_angles(comb, t_eval, continuous=continuous, vertical=vertical, model=model))
    if frame_cal is not None:
        kind, cals = frame_cal
        cal = kinect_angles(comb, t_eval, continuous=continuous, vertical=vertical, model=model,
                            calibrations=cals, axial=True)
        angles.update({f"{m}_{kind}": a for m, a in cal.items()})
    if method.startswith("single:"):
        k = method.split(":", 1)[1]
        sdk = sdk_angles(recs[k], alignment.clocks[(trial.id, k)], t_eval, model)
        if sdk is not None:
            angles["SDK"] = sdk
    return TrialAngles(t_eval, angles, comb, model)


def calibration_for(session: Session, static: dict):
    """The static calibration of the marker-based reference, or None without a reference."""
    ref = session.reference
    if ref is None or ref not in static:
        return None
    return calibrate_static(static[ref], load_markerset(session.markerset))


def primary_of(trial: Trial) -> tuple[str, str]:
    """The joint (side applied) and axis carrying a trial's primary rotation (``models/movements.toml``)."""
    mv = movements()[trial.movement]
    joint = mv["joint"]
    if trial.side == "left":
        joint = joint[:-2] + "_l" if joint.endswith("_r") else joint
    return joint, mv["primary_axis"]


class SessionRun:
    """A session with everything that is shared by its trials computed once: the files read, the
    alignment (with the joint-offset calibration unless ``calibrate=False``), the static calibration of
    the reference and the bone lengths (of the corrected static joints)."""

    def __init__(self, session: Session, refine: bool = True, calibrate: bool = True):
        self.session = session
        self.data: dict = {}
        self._frame_cal: dict = {}
        self.alignment = read_and_align(session, self.data, refine=refine, calibrate=calibrate)
        static = self.data[session.static.id]
        self.calibration = calibration_for(session, static)
        self.bone_lengths = bone_lengths_from_static(
            session, {n: self.alignment.corrected(n, r) if n in session.kinects else r for n, r in static.items()})

    def trial(self, trial: Trial | str) -> Trial:
        """The session's :class:`~fusekin.io.session.Trial` for a trial or its id (``"knee_flexion_r_1"``).

        Raises
        ------
        KeyError
            No trial of that id (the message lists the session's trials).
        """
        return self.session.trial(trial) if isinstance(trial, str) else trial

    def recs(self, trial: Trial | str) -> dict:
        """The trial's recordings, sensor name -> recording (read once, then kept)."""
        trial = self.trial(trial)
        if trial.id not in self.data:
            self.data[trial.id] = read_trial(self.session, trial)
        return self.data[trial.id]

    def frame_calibration(self, method: str, kind: str, continuous: bool = False,
                          filter_name: str = "wavelet") -> dict:
        """Technique -> FrameCalibration from the static trial combined by ``method`` (``mb``: against the
        reference's static frames; ``neutral``: :func:`fusekin.kinematics.frame_calibration`), cached.
        FormatError for ``mb`` without the reference's static trial."""
        key = (method, kind, continuous, filter_name)
        if key not in self._frame_cal:
            st = self.session.static
            check_frame_calibration(self.session, kind, self.calibration is not None)
            recs = self.data[st.id]
            t = trial_times(self.session, self.alignment, st, recs)
            comb = combine(method, self.session, self.alignment, st, recs, output_grid(t[0], t[-1], FUSED_RATE_HZ),
                           self.bone_lengths, filter_name)
            Q = technique_space(self.session.vertical if self.alignment.frame == "lab" else "y")
            joints = resample_cubic(comb.t, comb.joints, t) @ Q.T
            target = mb_targets(self.calibration.static_frames if self.calibration else {}, segment_names(), Q)
            self._frame_cal[key] = frame_calibration(joints, kind, target, continuous=continuous)
        return self._frame_cal[key]

    def angles(self, trial: Trial | str, method: str, continuous: bool = False,
               filter_name: str = "wavelet", frame_calibration: str = "none", reference=None) -> TrialAngles:
        """Joint angles of one trial: the marker reference (``MB``, or ``reference`` if given), the six
        techniques and, for ``single:SENSOR`` with SDK orientations, ``SDK`` (:func:`trial_angles`).

        Parameters
        ----------
        trial : Trial or str
            A trial of the session or its id.
        method : str
            How the Kinects are combined first: ``"ukf"``, ``"select"`` or ``"single:SENSOR"``.

        Returns
        -------
        TrialAngles
            ``t`` (N,) s on the **reference clock, at the reference's frames** (100 Hz for the bundled
            Qualisys; without a reference, the first aligned Kinect's frames on its clock); ``angles``
            method -> (N, 10, 3) degrees in each joint's Euler sequence; ``combined`` the skeleton they
            were computed from (30 Hz grid, see :meth:`combined`).
        """
        trial = self.trial(trial)
        fc = None if frame_calibration == "none" else (
            frame_calibration, self.frame_calibration(method, frame_calibration, continuous, filter_name))
        return trial_angles(self.session, trial, method, self.alignment, self.calibration,
                            self.recs(trial), self.bone_lengths, continuous, filter_name, fc, reference)

    def combined(self, trial: Trial | str, method: str, filter_name: str = "wavelet") -> Skeleton:
        """One trial's Kinects combined into one skeleton (:func:`combine`).

        Parameters
        ----------
        trial : Trial or str
            A trial of the session or its id.
        method : str
            ``"ukf"``, ``"select"`` or ``"single:SENSOR"``.

        Returns
        -------
        Skeleton
            ``t`` (K,) s on a **30 Hz grid** (:data:`FUSED_RATE_HZ`) spanning the trial on the reference
            clock; ``joints`` (K, 25, 3) m in lab space (the first Kinect's camera space without a
            reference: ``self.alignment.frame``); ``sd`` (K, 25) m, 1-sigma, for ``ukf`` only.
        """
        trial = self.trial(trial)
        recs = self.recs(trial)
        t = trial_times(self.session, self.alignment, trial, recs)
        return combine(method, self.session, self.alignment, trial, recs, output_grid(t[0], t[-1], FUSED_RATE_HZ),
                       self.bone_lengths, filter_name)


# ------------------------------------------------- one recording outside a session (fuse FILE)

def is_recording_file(path) -> bool:
    """Whether ``path`` is one recording file rather than a session (a folder or its ``session.toml``)."""
    path = Path(path)
    return path.is_file() and path.name != "session.toml"


def fuse_file(path, method: str = "ukf"):
    """Read one recording (any supported Kinect format) and filter, gate and smooth it on its own; a
    skeleton MCAP stream of several sensors is fused offline (filter and smoother) with the poses and
    bone lengths of its calibration record.

    Parameters
    ----------
    path : str or Path
    method : str
        Only ``"ukf"``: with one sensor there is nothing to select or combine.

    Returns
    -------
    Skeleton
        One sensor: :func:`fusekin.fusion.recording.fuse_recording` of the recording, in the sensor's
        camera space and on its clock, metres. An MCAP stream of several sensors:
        :func:`fusekin.fusion.engine.fuse_streams` on a 30 Hz grid of the stream's clock, in the space of
        its poses. ``info`` adds ``what``, ``space`` and ``clock`` (for the output's comment lines).

    Raises
    ------
    FormatError
        The file is unreadable, holds markers rather than a Kinect skeleton, ``method`` is not ukf, or
        (MCAP) holds joint offsets still to remove (``export-mcap --raw``: replay it instead).
    """
    path = Path(path)
    if method != "ukf":
        raise FormatError(path, f"a single recording can only be filtered (--fusion ukf), not {method!r}")
    if path.suffix.lower() == ".mcap":
        from fusekin.io.mcap import read_skeleton_recordings

        header, recs = read_skeleton_recordings(path)
        if len(recs) > 1:
            return _fuse_mcap_streams(path, header, recs)
    rec = read(path)
    if not isinstance(rec, KinectRecording):
        raise FormatError(path, "fuse needs a Kinect recording or a session folder, not a marker file")
    try:
        sk = fuse_recording(rec)
    except ValueError as exc:       # the filter found no usable joint (e.g. all at the origin): the file's
        raise FormatError(path, f"nothing to filter: {exc}") from None
    sk.info.update(what="single sensor, ukf", space="the sensor camera space", clock="the sensor clock")
    return sk


def _fuse_mcap_streams(path: Path, header, recs: dict) -> Skeleton:
    """The sensors of a skeleton MCAP stream fused offline (log times = the stream's common clock)."""
    if any(header.joint_offsets.get(k) for k in recs):
        raise FormatError(path, "the stream carries joint offsets still to remove (export-mcap --raw): "
                                "fuse it with `fusekin replay`, or export it without --raw")
    missing = [k for k in recs if k not in header.poses]
    if missing:
        raise FormatError(path, f"no pose for sensor(s) {', '.join(missing)} in the calibration record")
    streams = [Stream(k, r.meta["stream_t"], r.joints, r.state, header.poses[k]) for k, r in recs.items()]
    t = np.concatenate([s.t_ref for s in streams])
    if t.size == 0:
        raise FormatError(path, "no frames")
    sk = fuse_streams(streams, output_grid(float(t.min()), float(t.max()), FUSED_RATE_HZ), header.bone_lengths)
    sk.info.update(sensors=list(recs), what=f"{len(recs)} sensors ({', '.join(recs)}), ukf offline",
                   space=header.space, clock="the stream clock")
    return sk


__all__ = ["FILTERS", "FUSIONS", "SessionRun", "TECHNIQUES", "TrialAngles", "bone_lengths_from_static", "calibration_for",
           "combine", "fuse_file", "is_fusion", "is_recording_file", "kinect_angles", "primary_of",
           "read_and_align", "read_trial", "read_trials", "reference_angles", "trial_angles",
           "trial_times"]
