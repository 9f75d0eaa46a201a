"""The real-time mode: an online fuser fed one sensor frame at a time, and the replay of MCAP streams.

The online fuser runs each frame (and the output ticks it passes) through the same compiled event
loop as the offline fuser (:func:`fusekin.fusion.passes.run_compiled`, the rare events it hands back
through :func:`fusekin.fusion.ukf.step`), with the filter alone (no smoother: an online estimate cannot wait
for the future), so a replay reproduces the offline *filtered* skeleton
(``fuse_streams(..., smooth=False)``) on the same output times. Output ticks run at ``rate_hz`` from the
first frame that initialises the filter; a tick at time tau is emitted when the first frame later than
tau arrives (frames stamped at tau itself are applied before it, as offline), or by :meth:`flush` at the
end of the stream.

Where the stream's frames still carry the SDK's systematic joint offsets, the fuser removes the
session's joint-offset calibration frame by frame first (:class:`fusekin.align.offsets.OnlineOffsets`,
equal to the offline correction to rounding), so a raw live stream is fused as the offline pipeline
fuses a session.

Latency is measured per frame (wall time of the filter's work for that frame, including the ticks it
releases), and a replay can be paced in real time (``speed=1``) or run as fast as possible. One output
is a :class:`fusekin.skeleton.SkeletonFrame` (a NamedTuple: building a one-frame Skeleton at every
tick would cost the real-time path a few microseconds more); a replay stacks them into a
:class:`fusekin.skeleton.Skeleton`.
"""
from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fusekin.align.offsets import OnlineOffsets, offsets_from_dict, offsets_to_dict
from fusekin.errors import FormatError
from fusekin.fusion.systematic import load_systematic_model
from fusekin.fusion.systematic_online import OnlineSystematic, online_model
from fusekin.fusion.loop import DONE
from fusekin.fusion.passes import loop_constants, run_compiled
from fusekin.fusion.smoother import Chunk
from fusekin.fusion.ukf import (FusionParams, Measurement, Tick, frame_of, load_params, make_model,
                               prepare_measurements, step)
from fusekin.geometry import RigidTransform
from fusekin.io.common import LIMITS
from fusekin.io.mcap import (CALIBRATION_RECORD, SensorStream, iter_skeleton_messages, open_skeleton_mcap,
                             write_skeleton_mcap)
from fusekin.recording import TRACKED, mask_untracked
from fusekin.skeleton import FLAG_PREDICTED, Skeleton, SkeletonFrame, stack_frames


class OnlineFuser:
    """The fusion filter run one frame at a time.

    Parameters
    ----------
    sensors : sequence of str
        Sensor names, in the order of ``poses``' meaning below.
    poses : dict
        ``sensor -> fusekin.geometry.RigidTransform``, ``p_lab = R @ p_cam + t``, m.
    bone_lengths : array_like, shape (24,), optional
        Static-trial bone lengths (None: no bone constraints).
    params : FusionParams, optional
        Default: the models under ``models/`` (:func:`fusekin.fusion.ukf.load_params`).
    rate_hz : float
        Output rate.
    offsets : dict, optional
        ``sensor -> fusekin.align.offsets.JointOffsets``: calibrations to remove from that sensor's frames
        (built from its Tracked and Inferred joints) before the filter sees them.
    sd_scale : dict, optional
        ``sensor -> (25,)``: the session's measured shares of the noise (:mod:`fusekin.fusion.selfcal`).
    systematic : fusekin.fusion.systematic.SystematicModel, optional
        Estimate each sensor's systematic error causally and remove it from its frames
        (:class:`fusekin.fusion.systematic_online.OnlineSystematic`); None: the plain filter, whose
        output equals ``fuse_streams(..., smooth=False)`` to the bit.

    Notes
    -----
    ``push`` accepts frames in arrival order; one older than the filter's state is applied at the
    state's time (``step``'s ``late`` rule) and counted in ``late``. Counters: ``frames`` (S,) frames
    pushed per sensor, ``gated`` (S, 25) measurements the chi-square gate rejected, ``late``.
    Outputs are :class:`fusekin.skeleton.SkeletonFrame`: ``sd`` is ``sqrt(trace(cov) / 3)`` (as
    ``fused.csv``), ``flags`` ``FLAG_PREDICTED`` when no frame updated any joint since the previous
    output.
    """

    def __init__(self, sensors, poses: dict[str, RigidTransform], bone_lengths=None,
                 params: FusionParams | None = None, rate_hz: float = 30.0, offsets: dict | None = None,
                 sd_scale: dict | None = None, systematic=None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        params = params or load_params()
        self.sensors = tuple(sensors)
        self.correct = {s: OnlineOffsets(o) for s, o in (offsets or {}).items()}
        self.index = {s: i for i, s in enumerate(self.sensors)}
        scale = None
        if sd_scale:
            scale = np.ones((len(self.sensors), 25))
            for k, v in sd_scale.items():
                scale[self.index[k]] = v
        self.model = make_model([poses[s] for s in self.sensors], bone_lengths, params, track_lag=False,
                                sd_scale=scale)
        self.systematic = (None if systematic is None or len(self.sensors) < 2 else
                           OnlineSystematic(self.model.t_cam, 25, systematic))
        self.period = 1.0 / rate_hz
        self._consts = loop_constants(self.model)
        self._no_frame = prepare_measurements(np.zeros((0, 25, 3)), np.zeros((0, 25), np.int8), 0, self.model)
        self._no_chunk = Chunk(0, 1, 25)
        self.state = None
        self.t0 = None          # time of the first output tick (the first usable frame)
        self.k = 0              # index of the next tick
        self.updated = False    # a frame updated a joint since the last tick
        self.late = 0
        self.gated = np.zeros((len(self.sensors), 25), np.int64)
        self.frames = np.zeros(len(self.sensors), np.int64)

    def _next_tick(self) -> float:
        return self.t0 + self.k * self.period

    def _due(self, t: float, inclusive: bool = False) -> list[float]:
        """The output ticks due before ``t`` (or at it, with ``inclusive``), in order."""
        taus = []
        if self.t0 is not None:
            while self._next_tick() < t or (inclusive and self._next_tick() <= t + 1e-12):
                taus.append(self._next_tick())
                self.k += 1
        return taus

    def push(self, t: float, sensor: str, joints, state) -> list[SkeletonFrame]:
        """Apply one frame; returns the outputs whose time it passed (before applying it).

        Parameters
        ----------
        t : float
            Frame time on the stream's clock, s.
        sensor : str
        joints : array_like, shape (25, 3)
            Camera space, m (NaN allowed).
        state : array_like of int, shape (25,)
            TrackingState.
        """
        s = self.index[sensor]
        joints = np.asarray(joints, float)
        state = np.asarray(state)
        if sensor in self.correct:
            joints = self.correct[sensor].apply(joints, mask_untracked(joints, state))
        if self.systematic is not None and self.state is not None:
            joints = self._without_systematic(float(t), s, joints, state)
        taus = self._due(t)
        frame = prepare_measurements(joints[None], state[None], s, self.model)
        self.frames[s] += 1
        if self.state is None:
            self.state, _ = step(None, Measurement(float(t), s, joints, state, frame_of(frame, self.model, 0)),
                                 self.model)
            if self.state is not None:
                self.t0, self.k, self.updated = float(self.state.t), 0, True
            return []
        self.late += int(t < self.state.t)
        out, accepted = self._run(taus, (float(t), s, joints, state, frame))
        self.updated |= bool(accepted.any())
        self.gated[s] += frame[3][0] & ~accepted
        return out

    def _run(self, taus: list[float], meas=None):
        """The ticks ``taus`` and then, if given, the measurement ``meas`` (t, s, joints, state, the
        frame prepared by :func:`~fusekin.fusion.ukf.prepare_measurements`) through the compiled event
        loop (:func:`fusekin.fusion.passes.run_compiled`), the events it hands back through
        :func:`~fusekin.fusion.ukf.step`. Returns the outputs and the measurement's accepted joints."""
        n = len(taus)
        kind = np.ones(n + (meas is not None), np.int8)
        times = np.array(taus + ([meas[0]] if meas else []), float)
        arg = np.arange(len(kind), dtype=np.int64)
        src = np.zeros(len(kind), np.int64)
        if meas is not None:
            kind[-1], arg[-1], src[-1] = 0, 0, meas[1]
        frames = meas[4] if meas is not None else self._no_frame
        pos, cov = np.empty((n, 25, 3)), np.empty((n, 25, 3, 3))
        acc, occ = np.zeros((1, 25), bool), np.zeros((1, 25), bool)
        i, state = 0, self.state
        while i < len(kind):
            if state.reacq is None:
                state, i, reason, _ = run_compiled(state, self._consts, kind, src, arg, times, i, frames, True, acc,
                                                   occ, False, self._no_chunk, n, pos, cov)
                if reason == DONE:
                    break
            if kind[i] == 1:
                state, _ = step(state, Tick(taus[i]), self.model)
                pos[i], cov[i] = state.PX[:, :3, -1], state.PX[:, :3, :3]
            else:
                state, info = step(state, Measurement(*meas[:4], frame_of(frames, self.model, 0)), self.model)
                acc[0] = info.accepted
            i += 1
        self.state = state
        out = []
        for k, tau in enumerate(taus):
            c = cov[k]
            out.append(SkeletonFrame(tau, pos[k], np.sqrt(np.trace(c, axis1=-2, axis2=-1) / 3.0), c,
                                     0 if self.updated else FLAG_PREDICTED))
            self.updated = False
        return out, acc[0]

    def _without_systematic(self, t: float, s: int, joints: np.ndarray, state: np.ndarray) -> np.ndarray:
        """This frame with the sensor's current systematic-error estimate removed, after letting the frame
        inform the estimate (its residuals against the filter's estimate predicted to ``t``)."""
        x = self.state.x
        est = x[:, :3] + max(t - self.state.t, 0.0) * x[:, 3:]
        R, tc = self.model.R_cam[s], self.model.t_cam[s]
        z_lab = joints @ R.T + tc
        informative = (state == TRACKED) & ~self.state.occluded[s]
        self.systematic.observe(s, t, z_lab, informative, est)
        return joints - self.systematic.biases(t, est)[s] @ R

    def flush(self, t_end: float) -> list[SkeletonFrame]:
        """The outputs due up to and including ``t_end`` (the end of the stream)."""
        taus = self._due(t_end, inclusive=True)
        return self._run(taus)[0] if taus else []


@dataclass
class ReplayResult:
    """What :func:`replay` produced: the outputs stacked on time (``skeleton``, with ``sd``, ``cov`` and
    ``flags``; ``info["sensors"]``), per frame the filter's latency in seconds (``latency_s``, (N,)), how
    far a paced replay fell behind its schedule at worst (``behind_s``), the stream duration and the
    wall time, and the fuser (its counters)."""

    skeleton: Skeleton
    latency_s: np.ndarray
    stream_s: float
    wall_s: float
    behind_s: float
    fuser: OnlineFuser = field(repr=False)

    def latency_summary(self) -> dict:
        """Median, 99th percentile and maximum per-frame latency (microseconds), frames, outputs, and
        the stream-to-wall time ratio (how many times faster than real time the replay could run)."""
        lat = self.latency_s * 1e6
        return {"frames": int(lat.size), "outputs": len(self.skeleton),
                "median_us": float(np.median(lat)) if lat.size else float("nan"),
                "p99_us": float(np.percentile(lat, 99)) if lat.size else float("nan"),
                "max_us": float(lat.max()) if lat.size else float("nan"),
                "realtime_factor": self.stream_s / max(float(self.latency_s.sum()), 1e-12),
                "behind_s": self.behind_s}


def replay(messages: Iterable, fuser: OnlineFuser, speed: float | None = None, sink=None,
           status=None) -> ReplayResult:
    """Feed messages (objects with ``t``, ``sensor``, ``joints``, ``state``, in arrival order) through an
    online fuser.

    Parameters
    ----------
    messages : iterable
        E.g. :func:`fusekin.io.mcap.iter_skeleton_messages`.
    fuser : OnlineFuser
    speed : float, optional
        Pace the replay: message i is released no earlier than ``(t_i - t_0) / speed`` seconds of wall
        time after the start (1 = real time). None: as fast as possible.
    sink : callable, optional
        ``sink(outputs)``: called with the list of :class:`~fusekin.skeleton.SkeletonFrame` each frame
        releases (and the flush), before the next frame is read; its time counts in the frame's
        latency (e.g. :mod:`fusekin.live`'s angles and output writer).
    status : callable, optional
        ``status(frames_in, outputs, lag_s, latency_s)`` after every frame: ``lag_s`` the stream time
        from the last output tick to the last frame, ``latency_s`` the list of per-frame latencies so
        far (e.g. :class:`fusekin.progress.StatusLine`).

    Returns
    -------
    ReplayResult
    """
    frames, lat = [], []
    t_out = None
    t_first = t_last = None
    behind = 0.0
    wall0 = time.perf_counter()
    for m in messages:
        if t_first is None:
            t_first = m.t
        t_last = m.t
        if speed is not None:
            due = wall0 + (m.t - t_first) / speed
            now = time.perf_counter()
            if now < due:
                time.sleep(due - now)
            else:
                behind = max(behind, now - due)
        c0 = time.perf_counter()
        out = fuser.push(m.t, m.sensor, m.joints, m.state)
        if sink is not None and out:
            sink(out)
        lat.append(time.perf_counter() - c0)
        frames += out
        if status is not None:
            t_out = out[-1].t if out else t_out
            status(len(lat), len(frames), m.t - (t_first if t_out is None else t_out), lat)
    if t_last is not None:
        out = fuser.flush(t_last)
        if sink is not None and out:
            sink(out)
        frames += out
    wall = time.perf_counter() - wall0
    return ReplayResult(
        stack_frames(frames, {"sensors": list(fuser.sensors)}),
        latency_s=np.array(lat), stream_s=0.0 if t_first is None else float(t_last - t_first),
        wall_s=wall, behind_s=behind, fuser=fuser)


def replay_mcap(path, speed: float | None = None, params: FusionParams | None = None,
                rate_hz: float = 30.0, sink=None, status=None) -> ReplayResult:
    """Replay a fusekin skeleton MCAP file (:mod:`fusekin.io.mcap`) through an :class:`OnlineFuser`
    built from its calibration record (poses, bone lengths, and any joint offsets still to remove);
    ``sink`` and ``status`` as :func:`replay`.

    Raises
    ------
    FormatError
        A damaged file or message, or joint offsets that do not parse.
    """
    if not 0 < rate_hz <= LIMITS["max_rate_hz"]:
        raise ValueError(f"rate_hz must be in (0, {LIMITS['max_rate_hz']:g}] Hz, got {rate_hz:g}")
    header = open_skeleton_mcap(path)
    try:
        offsets = {s: offsets_from_dict(d) for s, d in header.joint_offsets.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(path, f"{CALIBRATION_RECORD}: malformed joint_offsets ({exc})") from None
    sc = header.self_calibration or {}
    systematic = online_model(load_systematic_model()) if sc.get("systematic") else None
    fuser = OnlineFuser(header.sensors, header.poses, header.bone_lengths, params, rate_hz, offsets,
                        sd_scale=sc.get("sd_scale"), systematic=systematic)
    return replay(_bounded_ticks(iter_skeleton_messages(path, header), rate_hz, path), fuser, speed, sink, status)


def _bounded_ticks(messages, rate_hz: float, path):
    """The messages, refusing (before the fuser allocates them) a stream whose span at ``rate_hz``
    asks for more than ``LIMITS["max_output_ticks"]`` output ticks."""
    first = None
    for m in messages:
        first = m.t if first is None else first
        if (m.t - first) * rate_hz > LIMITS["max_output_ticks"]:
            raise FormatError(path, f"the stream spans {m.t - first:.6g} s or more: at {rate_hz:g} Hz that is more "
                                    f"than the {LIMITS['max_output_ticks']} output ticks fusekin writes; "
                                    "lower --rate or split the stream")
        yield m
    if first is None:
        raise FormatError(path, "holds no skeleton frame: nothing to replay")


def export_trial_mcap(run, trial, path, corrected: bool = True, self_calibration: bool = True):
    """Write one trial of a session as the skeleton stream a live recording would have given: every
    aligned Kinect's frames on the trial's common clock (the reference clock through the session's clock
    alignment), the sensors' poses and the static-trial bone lengths in the calibration record.

    Parameters
    ----------
    run : fusekin.pipeline.SessionRun
    trial : fusekin.io.session.Trial
    path : str or Path
    corrected : bool
        Write the joints with the session's joint-offset calibration removed (the default: what the
        offline pipeline fuses), or as the sensors reported them, with the calibration in the stream's
        record so that the online fuser removes it frame by frame (as it would for a live stream).
    self_calibration : bool
        Fuse the trial offline first and write the session's own estimates into the record (each
        sensor's share of the noise, and that the systematic error is to be estimated), which the
        replay then uses (:func:`replay_mcap`).

    Returns
    -------
    Path

    Raises
    ------
    fusekin.align.AlignmentError
        When the trial has no aligned Kinect.
    """
    from fusekin.errors import AlignmentError

    session, al = run.session, run.alignment
    recs = run.recs(trial)
    streams = []
    for k in session.kinects:
        if k not in recs or (trial.id, k) not in al.clocks:
            continue
        rec = al.corrected(k, recs[k]) if corrected else recs[k]
        streams.append(SensorStream(k, al.clocks[(trial.id, k)].to_reference(rec.t), rec.t, rec.joints, rec.state))
    if not streams:
        raise AlignmentError(f"trial {trial.id}: no aligned Kinect recording to export")
    poses = {s.name: al.poses[s.name] for s in streams}
    offsets = {} if corrected else {s.name: offsets_to_dict(al.offsets[s.name]) for s in streams
                                    if s.name in al.offsets and al.offsets[s.name].calibrated.any()}
    return write_skeleton_mcap(path, streams, poses, run.bone_lengths, space=al.frame,
                               source=f"session {session.subject}, trial {trial.id}; joints "
                                      + ("with the joint-offset calibration removed" if corrected
                                         else "as reported" + (", calibration in this record" if offsets else "")),
                               joint_offsets=offsets,
                               self_calibration=_session_estimates(run, trial) if self_calibration else None)


def _session_estimates(run, trial) -> dict | None:
    """The offline fusion's own estimates for the trial, as the record's ``self_calibration``."""
    info = run.combined(trial, "ukf").info
    if info.get("sd_scale") is None and "systematic_rms_m" not in info:
        return None
    names = info["sensor_names"]
    scale = info.get("sd_scale")
    return {"systematic": "systematic_rms_m" in info,
            "sd_scale": {} if scale is None else {k: scale[i] for i, k in enumerate(names)}}
