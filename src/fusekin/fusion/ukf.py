"""The fusion filter: its model, its state and :func:`step`, the per-event function
``step(state, event, model) -> (state, info)``. The offline and online fusers run their events through
the compiled event loop of :mod:`.loop`, which calls the same kernels in the same order (the same bits,
event by event) and hands the events it does not compile (the re-acquisition bookkeeping of
:mod:`.reacquire`) to :func:`step`.

State: one ``[p, v]`` (lab m, m/s) per joint and no cross-covariances between joints, kept as a moment
matrix ``[P | x]`` per joint (:mod:`.moments`), lag-augmented while the offline smoother needs it
(:mod:`.smoother`). Events are :class:`Measurement` (one sensor frame, applied at its own timestamp)
and :class:`Tick` (an output time: predict to it, apply the bone constraints, refresh the visibility,
close the smoother interval). Every operation is vectorised over joints.

Where each part of the model lives (to change how the filter weighs a sensor, change the noise model,
not this module):

* the measurement noise per sensor, joint and TrackingState (depth-dependent sd, the Inferred and
  occluded scales, the chi-square gate), and each frame moved into lab space with its covariance:
  :mod:`.noise`, parameters ``models/noise/kinect_v2.toml``; :func:`prepare_frames` applies it;
* the visibility (occlusion) model that inflates that noise for hidden joints: :mod:`.visibility`,
  its capsules in the same TOML file;
* the motion model (constant velocity, process noise, initial uncertainty): :mod:`.motion`,
  ``models/motion.toml``;
* the closed-form Kalman predict and update: :mod:`.moments` (checked against the sigma points of
  :mod:`.sigma_points` and against filterpy);
* the bone-length pseudo-measurements, the one nonlinear model (unscented transform):
  :mod:`.constraints`.

The tuning values come in as one :class:`FusionParams`, which :func:`load_params` reads from the TOML
files (through the loaders of :mod:`.motion` and :mod:`.noise`) once, at the public entry points
(:func:`fusekin.fusion.engine.fuse_streams`, :class:`fusekin.realtime.OnlineFuser`,
:func:`fusekin.fusion.recording.fuse_recording`); :func:`make_model` and :func:`step` take them as
arguments.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from fusekin.fusion import constraints as _con
from fusekin.fusion import kernels as _k
from fusekin.fusion import reacquire as _rq
from fusekin.fusion import smoother as _sm
from fusekin.fusion.moments import Predictor, make_predictor, moments, node_index, update_moments
from fusekin.fusion.motion import MotionModel, load_motion_model
from fusekin.fusion.noise import NoiseModel, lab_measurements, load_noise_model
from fusekin.fusion.sigma_points import SigmaWeights, merwe_weights
from fusekin.fusion.visibility import capsule_exclusion, occluded_joints
from fusekin.models import kinect_model


@dataclass(frozen=True)
class FusionParams:
    """All model parameters of the fusion filter (the TOML files under ``models/``)."""

    motion: MotionModel
    noise: NoiseModel


def load_params(motion: str = "motion", noise: str = "noise/kinect_v2") -> FusionParams:
    """Load the motion and noise models (names under ``models/`` or paths)."""
    return FusionParams(load_motion_model(motion), load_noise_model(noise))


@dataclass(frozen=True)
class FilterModel:
    """Everything :func:`step` needs that does not change over a session (build with :func:`make_model`).

    Attributes
    ----------
    params : FusionParams
    R_cam : ndarray, shape (S, 3, 3)
        Sensor orientations: ``p_lab = R_cam @ p_cam + t_cam``.
    t_cam : ndarray, shape (S, 3)
        Sensor optical centres in lab space, m.
    bones : ndarray of int, shape (B, 2)
        Constrained bones (parent, child) - those with a finite positive length.
    lengths : ndarray, shape (B,)
        Their lengths, m.
    batches : tuple of (ndarray of int (n, 2), ndarray (n,))
        Joint-disjoint batches of ``bones`` (:func:`fusekin.fusion.constraints.bone_batches`): the
        (parent, child) pairs of the batch's n bones, and their lengths.
    w12 : fusekin.fusion.sigma_points.SigmaWeights
        Sigma-point weights for a (parent, child) pair (n = 12), of the bone constraints.
    q : ndarray, shape (J,)
        Process noise intensity per joint.
    exclude : ndarray of bool, shape (J, C)
        Capsules each joint belongs to.
    track_lag : bool
        Carry the smoother's lag augmentation (offline smoothing); an online fuser may switch it off.
    predictor : Predictor
        Constants of the prediction for this state layout.
    bone_terms : fusekin.fusion.constraints.BoneTerms
        Constants of the bone-length unscented transform.
    nobody : ndarray of bool, shape (J,)
        All False, read-only (the ``occluded`` of a frame when no joint is hidden).
    lost_var3 : float
        ``3 * lost_position_sd ** 2``, m^2: a joint whose predicted position covariance has a larger
        trace is lost (:func:`step`).
    unconfirmed_var : float
        ``unconfirmed_position_sd ** 2``, m^2: the least position variance per axis of a joint
        re-acquired from one sensor and not yet confirmed by another (0: no such bookkeeping).
    sd_scale : ndarray, shape (S, J), or None
        Multiplier of the noise model's sd of each sensor's joints (:mod:`.selfcal`); None: 1.
    bone_pairs, bone_len : ndarray of int (B, 2), ndarray (B,)
        ``batches`` one after the other (the order :func:`.constraints.constrain_moments` applies the bones in).
    """

    params: FusionParams
    R_cam: np.ndarray
    t_cam: np.ndarray
    bones: np.ndarray
    lengths: np.ndarray
    batches: tuple
    w12: SigmaWeights
    q: np.ndarray
    exclude: np.ndarray
    track_lag: bool = True
    predictor: Predictor = field(default=None, repr=False)
    bone_terms: _con.BoneTerms = field(default=None, repr=False)
    nobody: np.ndarray = field(default=None, repr=False)
    lost_var3: float = np.inf
    unconfirmed_var: float = 0.0
    sd_scale: np.ndarray | None = None
    bone_pairs: np.ndarray = field(default=None, repr=False)
    bone_len: np.ndarray = field(default=None, repr=False)

    @property
    def n(self) -> int:
        """Rows of the moment matrices: 12 with the lag augmentation, else 6."""
        return 12 if self.track_lag else 6


def make_model(poses, bone_lengths, params: FusionParams, track_lag: bool = True,
               sd_scale=None) -> FilterModel:
    """Build the filter model for a set of sensors.

    Parameters
    ----------
    poses : sequence of fusekin.geometry.RigidTransform
        Each sensor's pose in lab: ``p_lab = R @ p_cam + t`` (metres).
    bone_lengths : array_like, shape (24,), or None
        Length of each Kinect bone in the order of ``models/kinect_v2.toml`` ``bones``, metres (from the
        static trial). NaN or non-positive entries leave that bone unconstrained; None constrains none.
    params : FusionParams
        E.g. :func:`load_params`.
    track_lag : bool
        See :class:`FilterModel`.
    sd_scale : array_like, shape (S, 25), optional (see :class:`FilterModel`)

    Raises
    ------
    ValueError
        On a pose that is not a rotation, bone lengths of the wrong size, or an ``sd_scale`` of the wrong
        shape or not finite and positive.
    """
    km = kinect_model()
    R = np.array([np.asarray(p.R, dtype=float) for p in poses]).reshape(-1, 3, 3)
    t = np.array([np.asarray(p.t, dtype=float) for p in poses]).reshape(-1, 3)
    eye = np.broadcast_to(np.eye(3), R.shape)
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError("sensor poses must be finite")
    if not (np.allclose(R @ R.transpose(0, 2, 1), eye, atol=1e-6) and np.allclose(np.linalg.det(R), 1.0, atol=1e-6)):
        raise ValueError("each R_cam must be a rotation matrix (orthonormal, det +1)")
    lengths = np.full(len(km.bones), np.nan)
    if bone_lengths is not None:
        lengths = np.asarray(bone_lengths, dtype=float).reshape(-1)
        if lengths.shape != (len(km.bones),):
            raise ValueError(f"bone_lengths must have {len(km.bones)} entries, got {lengths.shape}")
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(lengths) & (lengths > 0) & params.motion.constraints
    bones = km.bones[keep]
    mm = params.motion
    w12 = merwe_weights(12, mm.alpha, mm.beta, mm.kappa)
    nobody = np.zeros(len(km.joints), dtype=bool)
    nobody.flags.writeable = False
    if sd_scale is not None:
        sd_scale = np.asarray(sd_scale, dtype=float)
        if sd_scale.shape != (len(R), len(km.joints)) or not (np.isfinite(sd_scale).all() and (sd_scale > 0).all()):
            raise ValueError(f"sd_scale must be finite and positive, shape ({len(R)}, {len(km.joints)})")
    batches = tuple((bones[b], lengths[keep][b]) for b in _con.bone_batches(bones))
    return FilterModel(
        params=params, R_cam=R, t_cam=t, bones=bones, lengths=lengths[keep], batches=batches,
        w12=w12,
        q=mm.q, exclude=capsule_exclusion(params.noise.capsule_bones, len(km.joints)),
        track_lag=track_lag, predictor=make_predictor(mm.q, track_lag), bone_terms=_con.bone_terms(w12),
        nobody=nobody, lost_var3=3.0 * mm.lost_position_sd ** 2,
        unconfirmed_var=(mm.unconfirmed_position_sd ** 2 if len(R) > 1 else 0.0), sd_scale=sd_scale,
        bone_pairs=np.concatenate([b for b, _ in batches] + [np.zeros((0, 2), np.int64)]).astype(np.int64),
        bone_len=np.concatenate([v for _, v in batches] + [np.zeros(0)]),
    )


class Frame(NamedTuple):
    """One sensor frame prepared for the update (:func:`prepare_frames`; the same fields with a leading
    time axis for a block of frames)."""

    z_pad: np.ndarray       # (J, 3, n + 1) zeros and the lab-space measurement (m) in the last column
    R: np.ndarray           # (J, 3, 3) its covariance in lab space, m^2 (identity where not usable)
    R_hidden: np.ndarray    # (J, 3, 3) the same for a joint the visibility model finds hidden
    usable: np.ndarray      # (J,) Inferred/Tracked with finite coordinates and positive depth
    tracked: np.ndarray     # (J,) usable and Tracked (the joints the visibility model may inflate)
    gate: np.ndarray        # (J,) the chi-square gate where usable, -1 elsewhere (never accepted)


def prepare_frames(joints, state, sensor: int, model: FilterModel) -> Frame:
    """Lab-space measurements of frames of one sensor, in the layout :func:`.moments.update_moments` takes.

    Parameters
    ----------
    joints : array_like, shape (..., J, 3)
        Camera-space joints, m (NaN allowed).
    state : array_like of int, shape (..., J)
        TrackingState.
    sensor : int
    model : FilterModel

    Returns
    -------
    Frame
        With the leading axes of the input. Elementwise arithmetic only
        (:func:`fusekin.fusion.noise.lab_measurements`): a frame prepared alone or in a block gives the
        same bits.
    """
    return frame_of(prepare_measurements(joints, state, sensor, model), model)


def frame_of(measurements: tuple, model: FilterModel, row: int | None = None) -> Frame:
    """The :class:`Frame` of :func:`prepare_measurements`' arrays (those of frame ``row`` of a block, or
    all of them): the measurement ``z`` padded into ``z_pad``."""
    z, *rest = measurements if row is None else (a[row] for a in measurements)
    z_pad = np.zeros(z.shape + (model.n + 1,))
    z_pad[..., model.n] = z
    return Frame(z_pad, *rest)


def prepare_measurements(joints, state, sensor: int, model: FilterModel):
    """:func:`prepare_frames` with the lab-space measurements ``z`` (..., J, 3), m, in place of
    ``z_pad``: ``z, R, R_hidden, usable, tracked, gate`` (what the compiled event loop takes,
    :mod:`.loop`)."""
    nm = model.params.noise
    z, R, usable, tracked = lab_measurements(joints, state, model.R_cam[sensor], model.t_cam[sensor], nm)
    if model.sd_scale is not None:
        R = R * (model.sd_scale[sensor] ** 2)[:, None, None]
    tracked &= usable
    # A hidden Tracked joint's sd is scaled by occluded_scale (noise.measurement_variance: the larger
    # of the scales applies, and a Tracked joint has none other).
    R_hidden = R * np.where(tracked, nm.occluded_scale ** 2, 1.0)[..., None, None]
    return z, R, R_hidden, usable, tracked, np.where(usable, nm.gate_d2, -1.0)


class Measurement(NamedTuple):
    """One sensor frame: time on the reference clock (s), sensor index, camera-space joints (J, 3) in m
    (NaN allowed), TrackingState (J,), and optionally the frame already prepared by
    :func:`prepare_frames` (the offline fuser prepares blocks of frames at once; :func:`step` prepares
    it otherwise)."""

    t: float
    sensor: int
    joints: np.ndarray
    state: np.ndarray
    frame: Frame | None = None


class Tick(NamedTuple):
    """An output time (s, reference clock)."""

    t: float


class FilterState(NamedTuple):
    """The filter between events.

    Attributes
    ----------
    t : float
        Time of the estimate, s.
    PX : ndarray, shape (J, n, n + 1)
        Moment matrices (:func:`.moments.moments`): ``[P | x]``, or lag-augmented while the model tracks the lag.
    occluded : ndarray of bool, shape (S, J)
        Visibility per sensor from the last evaluation.
    vis_t : float
        Time of that evaluation (-inf: never).
    hidden : tuple of bool, length S
        Whether ``occluded[s]`` has any joint (the measurement step skips the inflation otherwise).
    con_t : float
        Time the bone constraints were last applied (-inf: never).
    reacq : ndarray of int, shape (J,), or None
        Per joint, the sensor that re-acquired it and that no other sensor has confirmed yet (-1: none);
        None when no joint is unconfirmed.
    reacq_t : ndarray, shape (J,), or None
        When ``reacq`` was last set, s.
    seen : tuple of float, length S
        Time of each sensor's last frame, s (-inf: none yet).
    x : ndarray, shape (J, 6)
        (property) Mean ``[p, v]`` per joint, lab m and m/s.
    P : ndarray, shape (J, 6, 6)
        (property) Covariance per joint.
    lag : smoother.Lag or None
        (property) Smoother augmentation since the last tick.
    """

    t: float
    PX: np.ndarray
    occluded: np.ndarray
    vis_t: float
    hidden: tuple = ()
    con_t: float = -np.inf
    reacq: np.ndarray | None = None
    reacq_t: np.ndarray | None = None
    seen: tuple = ()

    @property
    def x(self) -> np.ndarray:
        return self.PX[:, -6:, -1]

    @property
    def P(self) -> np.ndarray:
        return self.PX[:, -6:, -7:-1]

    @property
    def lag(self) -> _sm.Lag | None:
        return _sm.lag_of(self.PX)


class MeasurementInfo(NamedTuple):
    """Diagnostics of a measurement step, per joint unless said otherwise."""

    sensor: int
    usable: np.ndarray      # Inferred/Tracked with finite coordinates
    accepted: np.ndarray    # applied
    occluded: np.ndarray    # Tracked, but hidden according to the visibility model (noise inflated)
    d2: np.ndarray          # squared Mahalanobis distance (0 where not usable)
    late: bool              # the frame was older than the state: applied at the state's time
    initialised: bool       # this frame initialised the filter

    @property
    def gated(self) -> np.ndarray:
        """Usable but rejected by the chi-square gate."""
        return self.usable & ~self.accepted


class TickInfo(NamedTuple):
    """Diagnostics of a tick: the moments predicted to the tick before the constraints (``prior``,
    with the lag of the interval that the tick closes when the model tracks it)."""

    prior: np.ndarray
    late: bool

    @property
    def x_prior(self) -> np.ndarray:
        return self.prior[:, -6:, -1]

    @property
    def P_prior(self) -> np.ndarray:
        return self.prior[:, -6:, -7:-1]

    @property
    def lag(self) -> _sm.Lag | None:
        return _sm.lag_of(self.prior)


def _blank_visibility(model: FilterModel, J: int):
    S = len(model.R_cam)
    return np.zeros((S, J), dtype=bool), (False,) * S


def initial_state(ev: Measurement, model: FilterModel, frame: Frame | None = None) -> FilterState | None:
    """Initialise the filter from a first frame (None if it has no usable joint).

    Measured joints: the lab position of the measurement with its measurement covariance; unmeasured
    joints: the centroid of the measured ones with ``init_unknown_position_sd``; velocities zero with
    ``init_velocity_sd`` (``models/motion.toml``).
    """
    mm = model.params.motion
    f = frame if frame is not None else prepare_frames(ev.joints, ev.state, ev.sensor, model)
    if not f.usable.any():
        return None
    J = f.usable.shape[0]
    p = f.z_pad[:, :, -1]
    p = np.where(f.usable[:, None], p, p[f.usable].mean(axis=0))
    x = np.zeros((J, 6))
    x[:, :3] = p
    P = np.zeros((J, 6, 6))
    P[:, :3, :3] = np.where(f.usable[:, None, None], f.R, mm.init_unknown_position_sd ** 2 * np.eye(3))
    P[:, 3:, 3:] = mm.init_velocity_sd ** 2 * np.eye(3)
    occ, hidden = _blank_visibility(model, J)
    seen = tuple(float(ev.t) if i == ev.sensor else -np.inf for i in range(len(model.R_cam)))
    return FilterState(float(ev.t), moments(x, P, model.track_lag), occ, -np.inf, hidden, seen=seen)


def step(state: FilterState | None, event, model: FilterModel):
    """Advance the filter by one event: the function both the offline and an online fuser call.

    Parameters
    ----------
    state : FilterState or None
        None before the first usable frame.
    event : Measurement or Tick
    model : FilterModel

    Returns
    -------
    state : FilterState or None
    info : MeasurementInfo or TickInfo (None for a tick before initialisation)

    Notes
    -----
    Measurement: predict to the frame's time (a frame older than the state is applied at the state's
    time and flagged ``late``), variance from the noise model (depth, TrackingState, the visibility
    found at the last tick; a joint that is lost, its predicted position sd above
    ``[reacquisition] lost_position_sd_m``, has its variance scaled by ``occluded_sd_scale ** 2``, as
    an occluded one, and the visibility is evaluated again at the next tick), Kalman update of the
    usable joints, chi-square gate; NotTracked joints and gated ones keep the prediction.
    Tick: predict to the tick, then (every ``[constraints] period_s``, default every tick) the
    bone-length pseudo-measurements, then (every ``[occlusion] period_s``) the visibility of each joint
    from each sensor on the new estimate.
    """
    if type(event) is Tick:
        return _tick(state, event, model)
    frame = event.frame if event.frame is not None else prepare_frames(event.joints, event.state, event.sensor, model)
    if state is None:
        st = initial_state(event, model, frame)
        J = frame.usable.shape[0]
        z = np.zeros(J, dtype=bool)
        if st is None:
            return None, MeasurementInfo(event.sensor, z, z, z, np.zeros(J), False, False)
        return st, MeasurementInfo(event.sensor, frame.usable, frame.usable, z, np.zeros(J), False, True)
    return _measure(state, event, frame, model)


def _measure(state: FilterState, ev: Measurement, frame: Frame, model: FilterModel):
    nm = model.params.noise
    s = ev.sensor
    dt = ev.t - state.t
    late, t = (False, ev.t) if dt > 0 else (bool(dt < 0), state.t)
    reacq, reacq_t, seen = state.reacq, state.reacq_t, state.seen
    if model.unconfirmed_var > 0:
        reacq, reacq_t, seen = _rq.sensor_returns(frame.usable, reacq, reacq_t, seen, s, t,
                                                  model.params.motion.sensor_absent_s)
    # One kernel call: the prediction; the noise (the visibility found at the last tick inflates that of
    # the hidden Tracked joints; a lost joint - an outage, a long NotTracked run - has no estimate the
    # visibility model could judge its measurement by: its re-acquiring measurement is weighed as
    # occluded, and the visibility looked at again at the next tick); the gated update, unless the
    # re-acquisition bookkeeping must come first (stop: 2 always, 1 if a joint is lost).
    stop = 2 if reacq is not None else (1 if model.unconfirmed_var > 0 else 0)
    args = (frame.R, frame.R_hidden, state.occluded[s], bool(nm.occlusion and state.hidden[s]), frame.tracked,
            frame.usable)
    PX, flags, d2, status = _k.measure(state.PX, dt, model.predictor.q, frame.z_pad, *args,
                                       frame.gate, model.lost_var3, nm.occluded_scale ** 2, stop)
    accepted, occ, lost = flags
    vis_t = state.vis_t
    if status & 1:
        vis_t = -np.inf
        if model.unconfirmed_var > 0:
            reacq, reacq_t = _rq.mark(lost, s, t, reacq, reacq_t)
    if not status & 2:
        R = _k.measurement_noise(PX, *args, model.lost_var3, nm.occluded_scale ** 2)
        gate = frame.gate
        if reacq is not None:
            R, PX, gate, reacq, reacq_t = _rq.unconfirmed_measurement(PX, frame, R, reacq, reacq_t, s, t, model)
        PX, accepted, d2 = update_moments(PX, frame.z_pad, R, gate)
        d2 = d2 * frame.usable
        if reacq is not None:
            PX = _rq.keep_uncertain(PX, reacq >= 0, model.unconfirmed_var)
    return (FilterState(t, PX, state.occluded, vis_t, state.hidden, state.con_t, reacq, reacq_t, seen),
            MeasurementInfo(s, frame.usable, accepted, occ, d2, late, False))


def _tick(state: FilterState | None, ev: Tick, model: FilterModel):
    if state is None:
        return None, None
    dt = ev.t - state.t
    late, t = (False, ev.t) if dt > 0 else (bool(dt < 0), state.t)
    con_t = state.con_t
    mm = model.params.motion
    bones_on = bool(len(model.bones)) and t - con_t >= mm.constraint_period
    if bones_on:
        con_t = t
    bt = model.bone_terms
    # One kernel call: the prediction, the bone constraints (every [constraints] period_s), the restart.
    prior, PX = _k.tick(state.PX, dt, model.predictor.q, bones_on, model.bone_pairs, model.bone_len,
                        mm.bone_length_sd ** 2, mm.variance_floor, bt.gram, bt.wm, bt.wc, bt.c,
                        node_index(6 if bones_on else state.PX.shape[1], model.track_lag))
    info = TickInfo(prior, late)
    nm = model.params.noise
    occ, vis_t, hidden = state.occluded, state.vis_t, state.hidden
    if nm.occlusion and len(nm.capsule_radii) and t - vis_t >= nm.occlusion_period:
        occ = occluded_joints(model.t_cam, PX[:, -6:-3, -1], nm.capsule_bones, nm.capsule_radii, model.exclude,
                              nm.margin)
        vis_t, hidden = t, tuple(occ.any(axis=1).tolist())
    return FilterState(t, PX, occ, vis_t, hidden, con_t, state.reacq, state.reacq_t, state.seen), info
