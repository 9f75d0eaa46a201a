"""Offline fusion of several Kinect streams: merge the events in time order, run the filter, smooth.

:func:`fuse_streams` runs, in this order: event merging (:func:`merge_events`), the filter pass
(:class:`fusekin.fusion.passes.Runner`: the sensor frames moved into lab space with their noise
covariances a segment at a time, the events through the compiled event loop of :mod:`.loop`, the rare
ones it hands back through :func:`fusekin.fusion.ukf.step`, the function the online fuser calls), the
output assembly (the smoother's backward pass, :func:`_backward`: chunk by chunk, each earlier chunk
re-filtered from its checkpoint, :class:`fusekin.fusion.smoother.Chunk`; the outputs before the first
estimate, the flags) and the diagnostics (per-joint counts, reduced a segment at a time). The result
is a :class:`fusekin.skeleton.Skeleton`. Memory beyond the outputs grows with sqrt(K) only (one chunk's
record and a filter state per checkpoint, one segment's prepared frames; the input arrays the caller
already holds aside): per sensor frame there is only its place in the event order and a flag, well
under 100 bytes.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fusekin.fusion import smoother as _sm
from fusekin.fusion.passes import Events, Runner
from fusekin.fusion.ukf import FusionParams, load_params, make_model
from fusekin.geometry import RigidTransform
from fusekin.skeleton import FLAG_BEFORE_FIRST, FLAG_PREDICTED, Skeleton

class Stream(NamedTuple):
    """One sensor's frames, ready for fusion (a plain tuple in this order is accepted too).

    Attributes
    ----------
    name : str
    t_ref : ndarray, shape (N,)
        Frame times already mapped to the reference clock, s.
    joints : ndarray, shape (N, 25, 3)
        Camera-space joints, m (NaN allowed).
    state : ndarray of int, shape (N, 25)
        TrackingState.
    pose : fusekin.geometry.RigidTransform
        The sensor's pose in lab: ``p_lab = pose.R @ p_cam + pose.t``.
    """

    name: str
    t_ref: np.ndarray
    joints: np.ndarray
    state: np.ndarray
    pose: RigidTransform


def _check_stream(i, s) -> Stream:
    name, t, joints, state, pose = s
    t = np.asarray(t, dtype=float).reshape(-1)
    joints = np.asarray(joints, dtype=float)
    state = np.asarray(state)
    n = t.shape[0]
    if joints.shape != (n, 25, 3) or state.shape != (n, 25):
        raise ValueError(f"stream {i} ({name}): joints must be ({n}, 25, 3) and state ({n}, 25), "
                         f"got {joints.shape} and {state.shape}")
    return Stream(str(name), t, joints, state.astype(np.int8), pose)


def merge_events(times, t_out):
    """Order sensor frames and output times into one event sequence.

    Parameters
    ----------
    times : sequence of ndarray
        Frame times of each sensor, s (finite).
    t_out : ndarray, shape (K,)
        Output times, s.

    Returns
    -------
    kind : ndarray of int8
        0 frame, 1 output.
    src : ndarray of int
        Sensor index (frames) or -1 (outputs).
    idx : ndarray of int
        Frame index in its stream, or output index.

    Notes
    -----
    Sorted by time; at equal times frames come before outputs (so an output includes a frame taken at
    its own time), and otherwise the order is the input order (stable sort). A stream whose stamps go
    backward is thus applied in time order.
    """
    t_all = np.concatenate([np.asarray(t, dtype=float) for t in times] + [np.asarray(t_out, dtype=float)])
    kind = np.concatenate([np.zeros(len(t), np.int8) for t in times] + [np.ones(len(t_out), np.int8)])
    src = np.concatenate([np.full(len(t), s) for s, t in enumerate(times)] + [np.full(len(t_out), -1)])
    idx = np.concatenate([np.arange(len(t)) for t in times] + [np.arange(len(t_out))])
    order = np.lexsort((kind, t_all))
    return kind[order], src[order], idx[order]


def fuse_streams(streams, t_out, bone_lengths=None, params: FusionParams | None = None,
                 smooth: bool = True, sd_scale=None) -> Skeleton:
    """Fuse Kinect streams with the batched UKF (and RTS smoother) onto output times.

    Parameters
    ----------
    streams : sequence of Stream or of tuples (name, t_ref, joints, state, pose)
        See :class:`Stream`. Frames with a non-finite time are dropped (counted).
    t_out : array_like, shape (K,)
        Output times on the reference clock, s, non-decreasing.
    bone_lengths : array_like, shape (24,), optional
        Bone lengths in the order of ``models/kinect_v2.toml`` ``bones`` (static trial), m; NaN leaves a
        bone free; None disables the constraints.
    params : FusionParams, optional
        Default :func:`fusekin.fusion.ukf.load_params` (the models under ``models/``).
    smooth : bool
        Rauch-Tung-Striebel smoothing over the filtered states (offline); False returns the filtered
        states (what an online fuser would have output).
    sd_scale : array_like, shape (S, 25), optional
        Multiplier of the noise model's sd per sensor and joint (:class:`fusekin.fusion.ukf.FilterModel`).

    Returns
    -------
    fusekin.skeleton.Skeleton
        In lab space on ``t_out``: ``joints`` (K, 25, 3) m (smoothed when ``smooth=True``, else
        filtered), ``cov`` (K, 25, 3, 3) m^2, ``sd`` (K, 25) m (``sqrt(trace(cov) / 3)``, the root mean
        square of the standard deviations along three orthogonal axes: FORMATS sec. 7 ``_sd``),
        ``flags`` (K,) (:data:`~fusekin.skeleton.FLAG_PREDICTED`,
        :data:`~fusekin.skeleton.FLAG_BEFORE_FIRST`), and ``info``: ``sensor_names`` (S,); per sensor and
        joint (S, 25) counts ``updates`` (measurements applied), ``gated`` (rejected by the chi-square
        gate), ``occluded`` (Tracked but hidden according to the visibility model, noise inflated),
        ``inferred`` (Inferred measurements applied); per sensor (S,) ``frames`` (frames fused) and
        ``dropped_frames`` (non-finite time); per output (K, S) ``frames_per_output`` (frames of each
        sensor in the interval ending at that output); ``first_output`` (index of the first output
        after the first usable frame; -1 if none).

    Raises
    ------
    ValueError
        On malformed shapes, a non-rotation pose, decreasing or non-finite output times, or when no
        stream holds a single usable joint.

    Examples
    --------
    Two sensors see a still skeleton 2 m in front of them (one of them 5 mm off), for one second at
    30 Hz; the fused joints lie between the two, and their sd is below either sensor's noise:

    >>> import numpy as np
    >>> from fusekin.geometry import RigidTransform
    >>> from fusekin.recording import TRACKED
    >>> t = np.arange(30) / 30.0
    >>> joints = np.zeros((30, 25, 3)) + [0.0, 0.0, 2.0]                 # camera space, m
    >>> state = np.full((30, 25), TRACKED)
    >>> a = Stream("kinect_a", t, joints, state, RigidTransform.identity())
    >>> b = Stream("kinect_b", t, joints + [0.005, 0.0, 0.0], state, RigidTransform.identity())
    >>> fused = fuse_streams([a, b], t_out=t)
    >>> fused.joints.shape, fused.sd.shape
    ((30, 25, 3), (30, 25))
    >>> bool(0.0 < fused.joints[15, 0, 0] < 0.005), bool(fused.sd[15].max() < 0.01)
    (True, True)
    """
    params = params or load_params()
    t_out = np.asarray(t_out, dtype=float).reshape(-1)
    if not np.isfinite(t_out).all() or (np.diff(t_out) < 0).any():
        raise ValueError("t_out must be finite and non-decreasing")
    streams = [_check_stream(i, s) for i, s in enumerate(streams)]
    model = make_model([s.pose for s in streams], bone_lengths, params, track_lag=smooth, sd_scale=sd_scale)
    ev = _merge_streams(streams, t_out)
    per_stream, frames_per_output = _output_intervals(ev, len(t_out), len(streams))
    run = Runner(ev, streams, model, t_out, smooth)
    state = run.forward()
    if state is None:
        raise ValueError("no stream has a usable joint (all NotTracked or NaN)")
    flags = _predicted_flags(run.any_update, per_stream, run.first, len(t_out))
    _complete_outputs(run, state, t_out, model, smooth, flags)
    sd = np.sqrt(np.trace(run.out_cov, axis1=-2, axis2=-1) / 3.0)
    return Skeleton(t_out, run.out_pos, sd=sd, cov=run.out_cov, flags=flags,
                    info=_diagnostics(streams, ev, run.counts, frames_per_output, run.first))


def _merge_streams(streams: list[Stream], t_out: np.ndarray) -> Events:
    finite = [np.isfinite(s.t_ref) for s in streams]
    t_fin = [s.t_ref[f] for s, f in zip(streams, finite)]
    kind, src, idx = merge_events(t_fin, t_out)
    # Frames of a stream are consumed in time order (the merge is a stable sort): the p-th frame event
    # of stream s is the row order[s][p], and arrays indexed by that position count per frame.
    order = [np.flatnonzero(f)[np.argsort(t, kind="stable")] for f, t in zip(finite, t_fin)]
    times = np.empty(len(kind))
    pos = np.zeros(len(kind), np.int64)
    out = kind == 1
    times[out] = t_out[idx[out]]
    for s, t in enumerate(t_fin):
        mine = (src == s) & ~out
        times[mine] = t[idx[mine]]
        pos[mine] = np.arange(int(mine.sum()))
    return Events(kind, src, idx, times, pos, order, np.array([int((~f).sum()) for f in finite]))


def _output_intervals(ev: Events, K: int, S: int):
    """The output interval each frame falls in (frames after the last output: K), which counts its
    frames and decides FLAG_PREDICTED: per stream in consumption order, and the frames of each sensor
    per output (K, S)."""
    interval = np.cumsum(ev.kind == 1)[ev.kind == 0]
    fsrc = ev.src[ev.kind == 0]
    frames_per_output = np.zeros((K + 1, S), np.int64)
    np.add.at(frames_per_output, (interval, fsrc), 1)
    return [interval[fsrc == s] for s in range(S)], frames_per_output[:K].astype(np.uint16)


def _predicted_flags(any_update: list, per_stream: list, first: int, K: int) -> np.ndarray:
    """FLAG_PREDICTED on the outputs from the first on whose interval no frame updated a joint in."""
    updated = np.zeros(K + 1, bool)
    for upd, interval in zip(any_update, per_stream):
        updated[interval[upd]] = True
    flags = np.zeros(K, np.uint8)
    if first >= 0:
        flags[first:][~updated[first:K]] |= FLAG_PREDICTED
    return flags


def _complete_outputs(run: Runner, state, t_out: np.ndarray, model, smooth: bool, flags: np.ndarray):
    """Write the smoothed outputs (the backward pass) and those before the first estimate into
    ``run.out_pos``, ``run.out_cov``, and flag the latter FLAG_BEFORE_FIRST."""
    pos, cov, first = run.out_pos, run.out_cov, run.first
    if first < 0:
        flags[:] |= FLAG_BEFORE_FIRST | FLAG_PREDICTED
        _fill_before_first(pos, cov, t_out, len(t_out), state.x, state.P, model.q, t_ref=state.t)
        return
    if smooth:
        x0, P0 = _backward(run, state, t_out)
    else:
        x0, P0 = run.first_state.x, run.first_state.P
    if first > 0:
        _fill_before_first(pos, cov, t_out, first, x0, P0, model.q)
        flags[:first] |= FLAG_BEFORE_FIRST


def _backward(run: Runner, state, t_out):
    """The smoother's backward pass, chunk by chunk from the last output (the last chunk from the forward
    pass's record, each earlier one re-filtered from its checkpoint); returns the smoothed full state
    at the first output."""
    pos, cov = run.out_pos, run.out_cov
    # Frames after the last output still inform it: the lag carried since then holds the last output's
    # state given all the data, the start of the backward pass.
    xs, Ps = _sm.start_backward(state.lag, len(t_out) - 1, pos, cov)
    chunk = run.chunk
    chunk.backward(xs, Ps, pos, cov)
    for c in range(len(run.checkpoints) - 2, -1, -1):
        run.refilter(run.checkpoints[c], run.checkpoints[c + 1].k, chunk)
        chunk.backward(xs, Ps, pos, cov)
    return xs, 0.5 * (Ps + np.swapaxes(Ps, -1, -2))


def _diagnostics(streams: list[Stream], ev: Events, counts: np.ndarray, frames_per_output: np.ndarray,
                 first: int) -> dict:
    """The counts of :func:`fuse_streams` ``info``."""
    updates, usable, occluded, inferred = counts.transpose(1, 0, 2)
    return {
        "sensor_names": tuple(s.name for s in streams), "updates": updates, "gated": usable - updates,
        "occluded": occluded, "inferred": inferred, "frames": np.array([len(o) for o in ev.order], np.int64),
        "dropped_frames": ev.dropped, "frames_per_output": frames_per_output, "first_output": first,
    }


def _fill_before_first(out_pos, out_cov, t_out, n, x0, P0, q, t_ref=None):
    """Outputs before the first estimate: its position held, its covariance propagated back to each
    output time by the motion model (the position block of F(dt) P F(dt)^T + Q(|dt|), dt < 0); the caller
    flags them. Holding the position instead of extrapolating the velocity is a choice: a body at rest
    before the sensors start is more likely than one moving at its first velocity estimate."""
    if n == 0:
        return
    t0 = t_out[n] if t_ref is None else t_ref
    dt = (t_out[:n] - t0)[:, None, None, None]
    Ppp, Ppv, Pvv = P0[:, :3, :3], P0[:, :3, 3:], P0[:, 3:, 3:]
    out_pos[:n] = x0[:, :3]
    out_cov[:n] = (Ppp + dt * (Ppv + np.swapaxes(Ppv, -1, -2)) + dt ** 2 * Pvv
                   + (np.abs(dt) ** 3 / 3.0) * q[:, None, None] * np.eye(3))
