"""Offline fusion of several Kinect streams: merge the events in time order, run the filter, smooth.

:func:`fuse_streams` is a loop over :func:`fusekin.fusion.ukf.step` (the function the online fuser
calls) with the bookkeeping around it, in this order: event merging (:func:`merge_events`), block
preparation (:class:`_Blocks`: the sensor frames moved into lab space with their noise covariances a
block at a time by :func:`fusekin.fusion.ukf.prepare_frames`, vectorised over the block; the events carry
them to :func:`step`, which gives the same bits as preparing each frame alone), the filter pass
(:func:`_forward` over :func:`_steps`, the hot loop), the output assembly (the smoother's backward pass,
:func:`_backward`: chunk by chunk, each earlier chunk re-filtered from its checkpoint,
:class:`fusekin.fusion.smoother.Chunk`; the outputs before the first estimate, the flags) and the
diagnostics (per-joint counts, reduced a block at a time). The result is a
:class:`fusekin.skeleton.Skeleton`. Memory beyond the outputs grows with sqrt(K) only (one chunk's record
and a filter state per checkpoint; the input arrays the caller already holds aside): per sensor frame
there is only its place in the event order and a flag, well under 100 bytes.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fusekin.fusion import smoother as _sm
from fusekin.fusion.ukf import (
    FilterModel,
    FilterState,
    Frame,
    FusionParams,
    Measurement,
    Tick,
    load_params,
    make_model,
    prepare_frames,
    step,
)
from fusekin.geometry import RigidTransform
from fusekin.skeleton import FLAG_BEFORE_FIRST, FLAG_PREDICTED, Skeleton

_BLOCK = 64                 # sensor frames prepared (moved into lab space) at once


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
    blocks = [_Blocks(s, st, order, model) for s, (st, order) in enumerate(zip(streams, ev.order))]
    per_stream, frames_per_output = _output_intervals(ev, len(t_out), len(streams))
    run = _forward(ev, blocks, model, t_out, smooth)
    flags = _predicted_flags(blocks, per_stream, run.first, len(t_out))
    _complete_outputs(run, t_out, model, smooth, flags, blocks, ev)
    sd = np.sqrt(np.trace(run.cov, axis1=-2, axis2=-1) / 3.0)
    return Skeleton(t_out, run.pos, sd=sd, cov=run.cov, flags=flags,
                    info=_diagnostics(streams, ev, blocks, frames_per_output, run.first))


class _Events(NamedTuple):
    """Sensor frames and outputs merged into one event order (:func:`merge_events`)."""

    kind: np.ndarray        # 0 frame, 1 output
    src: np.ndarray         # sensor index, or -1
    idx: np.ndarray         # frame index among the stream's finite-time frames, or output index
    order: list             # per stream, the rows of its finite-time frames in consumption (time) order
    dropped: np.ndarray     # (S,) frames with a non-finite time


def _merge_streams(streams: list[Stream], t_out: np.ndarray) -> _Events:
    finite = [np.isfinite(s.t_ref) for s in streams]
    kind, src, idx = merge_events([s.t_ref[f] for s, f in zip(streams, finite)], t_out)
    # Frames of a stream are consumed in time order (the merge is a stable sort): prepare them in that
    # order, a block at a time, and count per frame with arrays indexed by that order.
    order = [np.flatnonzero(f)[np.argsort(s.t_ref[f], kind="stable")] for s, f in zip(streams, finite)]
    return _Events(kind, src, idx, order, np.array([int((~f).sum()) for f in finite]))


def _output_intervals(ev: _Events, K: int, S: int):
    """The output interval each frame falls in (frames after the last output: K), which counts its
    frames and decides FLAG_PREDICTED: per stream in consumption order, and the frames of each sensor
    per output (K, S)."""
    interval = np.cumsum(ev.kind == 1)[ev.kind == 0]
    fsrc = ev.src[ev.kind == 0]
    frames_per_output = np.zeros((K + 1, S), np.int64)
    np.add.at(frames_per_output, (interval, fsrc), 1)
    return [interval[fsrc == s] for s in range(S)], frames_per_output[:K].astype(np.uint16)


class _Checkpoint(NamedTuple):
    """Where the backward pass can re-filter from: the state after the tick of output ``k``, the index
    of the next event, and each stream's consumption position of its next frame."""

    k: int
    state: FilterState
    event: int
    frames: tuple


class _Pass(NamedTuple):
    """What the filter pass leaves for the output assembly."""

    state: FilterState               # after the last event
    first: int                       # the first output after the first usable frame (-1: none)
    first_state: FilterState | None  # the state at that output
    checkpoints: list                # _Checkpoint at the start of each chunk of outputs (smooth only)
    chunk: _sm.Chunk | None          # the smoother's record of the last chunk (smooth only)
    pos: np.ndarray                  # (K, J, 3) the filtered outputs (without smoothing), else zeros
    cov: np.ndarray                  # (K, J, 3, 3) likewise


def _steps(ev: _Events, lo: int, hi: int, blocks: list, model: FilterModel, t_out, state, on_tick,
           record: bool = True):
    """Events ``lo .. hi - 1`` through :func:`step`, in the merged order: the hot loop (per frame only the
    row of its prepared block and, with ``record``, its per-joint records). ``on_tick(e, k, state, info)``
    after each output's tick (e its event index); returns the state after the last event."""
    occlusion = record and model.params.noise.occlusion
    events = [[] for _ in blocks]           # the current block's events of each stream
    row = [0] * len(blocks)
    for e, kd, s, i in zip(range(lo, hi), ev.kind[lo:hi].tolist(), ev.src[lo:hi].tolist(), ev.idx[lo:hi].tolist()):
        if kd == 0:
            r = row[s]
            if r == len(events[s]):
                events[s], r = blocks[s].load(), 0
            row[s] = r + 1
            state, info = step(state, events[s][r], model)
            if record and state is not None:
                bl = blocks[s]
                bl.acc[r] = info.accepted
                if occlusion:
                    bl.occ[r] = info.occluded
            continue
        state, info = step(state, Tick(t_out[i]), model)
        if state is not None:
            on_tick(e, i, state, info, row)
    return state


def _forward(ev: _Events, blocks: list, model: FilterModel, t_out: np.ndarray, smooth: bool) -> _Pass:
    """The filter pass: the filtered outputs (``smooth=False``), or the smoother's record of the last
    chunk of outputs and a checkpoint at the start of each chunk (:mod:`.smoother`)."""
    K, J = len(t_out), 25
    out_pos = np.zeros((K, J, 3))
    out_cov = np.zeros((K, J, 3, 3))
    run = {"first": -1, "first_state": None, "chunk": None}
    checkpoints = []

    def on_tick(e, k, state, info, row):
        chunk = run["chunk"]
        if run["first"] < 0:
            run["first"], run["first_state"] = k, state
            if smooth:
                run["chunk"] = _sm.Chunk(k, min(_sm.chunk_length(K - k), max(K - 1 - k, 1)), J)
                checkpoints.append(_Checkpoint(k, state, e + 1, _positions(blocks, row)))
        elif smooth:
            chunk.add(info.prior)
            if chunk.full and k < K - 1:
                checkpoints.append(_Checkpoint(k, state, e + 1, _positions(blocks, row)))
                chunk.k0, chunk.n = k, 0            # the finished chunk is re-filtered in the backward pass
        if not smooth:
            out_pos[k] = state.PX[:, :3, 6]
            out_cov[k] = state.PX[:, :3, :3]

    state = _steps(ev, 0, len(ev.kind), blocks, model, t_out, None, on_tick)
    if state is None:
        raise ValueError("no stream has a usable joint (all NotTracked or NaN)")
    for bl in blocks:
        bl.flush()
    return _Pass(state, run["first"], run["first_state"], checkpoints, run["chunk"], out_pos, out_cov)


def _positions(blocks: list, row: list) -> tuple:
    """Each stream's consumption position of its next frame."""
    return tuple(bl.at_row(r) for bl, r in zip(blocks, row))


def _refilter(ev: _Events, blocks: list, model: FilterModel, t_out, cp: _Checkpoint, k_end: int, chunk):
    """Re-run the filter from checkpoint ``cp`` to the tick of output ``k_end``, recording the priors of
    outputs ``cp.k + 1 .. k_end`` into ``chunk`` (the same steps on the same state: the same bits)."""
    chunk.k0, chunk.n = cp.k, 0
    hi = int(np.flatnonzero((ev.kind == 1) & (ev.idx == k_end))[0]) + 1
    readers = [bl.reader(p) for bl, p in zip(blocks, cp.frames)]
    _steps(ev, cp.event, hi, readers, model, t_out, cp.state, lambda e, k, st, info, row: chunk.add(info.prior),
           record=False)


def _predicted_flags(blocks: list, per_stream: list, first: int, K: int) -> np.ndarray:
    """FLAG_PREDICTED on the outputs from the first on whose interval no frame updated a joint in."""
    updated = np.zeros(K + 1, bool)
    for bl, interval in zip(blocks, per_stream):
        updated[interval[bl.any_update]] = True
    flags = np.zeros(K, np.uint8)
    if first >= 0:
        flags[first:][~updated[first:K]] |= FLAG_PREDICTED
    return flags


def _complete_outputs(run: _Pass, t_out: np.ndarray, model: FilterModel, smooth: bool, flags: np.ndarray,
                      blocks: list, ev: _Events):
    """Write the smoothed outputs (the backward pass) and those before the first estimate into
    ``run.pos``, ``run.cov``, and flag the latter FLAG_BEFORE_FIRST."""
    pos, cov, first, state = run.pos, run.cov, run.first, run.state
    if first < 0:
        flags[:] |= FLAG_BEFORE_FIRST | FLAG_PREDICTED
        _fill_before_first(pos, cov, t_out, len(t_out), state.x, state.P, model.q, t_ref=state.t)
        return
    if smooth:
        x0, P0 = _backward(run, blocks, ev, model, t_out)
    else:
        x0, P0 = run.first_state.x, run.first_state.P
    if first > 0:
        _fill_before_first(pos, cov, t_out, first, x0, P0, model.q)
        flags[:first] |= FLAG_BEFORE_FIRST


def _backward(run: _Pass, blocks: list, ev: _Events, model: FilterModel, t_out):
    """The smoother's backward pass, chunk by chunk from the last output (the last chunk from the forward
    pass's record, each earlier one re-filtered from its checkpoint); returns the smoothed full state
    at the first output."""
    pos, cov = run.pos, run.cov
    # Frames after the last output still inform it: the lag carried since then holds the last output's
    # state given all the data, the start of the backward pass.
    xs, Ps = _sm.start_backward(run.state.lag, len(t_out) - 1, pos, cov)
    chunk = run.chunk
    chunk.backward(xs, Ps, pos, cov)
    for c in range(len(run.checkpoints) - 2, -1, -1):
        _refilter(ev, blocks, model, t_out, run.checkpoints[c], run.checkpoints[c + 1].k, chunk)
        chunk.backward(xs, Ps, pos, cov)
    return xs, 0.5 * (Ps + np.swapaxes(Ps, -1, -2))


def _diagnostics(streams: list[Stream], ev: _Events, blocks: list, frames_per_output: np.ndarray,
                 first: int) -> dict:
    """The counts of :func:`fuse_streams` ``info``."""
    counts = np.array([bl.counts for bl in blocks]).reshape(len(blocks), 4, 25).transpose(1, 0, 2)
    updates, usable, occluded, inferred = counts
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


class _Blocks:
    """One stream's frames in consumption (time) order: prepared for the filter a block at a time, and
    the per-joint counts of what the filter did with them, reduced a block at a time."""

    def __init__(self, s: int, stream: Stream, order: np.ndarray, model: FilterModel, start: int = 0):
        self.s, self.model, self.occlusion, self.stream = s, model, model.params.noise.occlusion, stream
        self.t, self.joints, self.state = stream.t_ref, stream.joints, stream.state
        self.order = order
        self.pos = -1                                      # consumption position of the current frame
        self.counts = np.zeros((4, self.joints.shape[1]), np.int64)   # updates, usable, occluded, inferred
        self.any_update = np.zeros(len(order), bool)
        self._lo = self._hi = start

    def at_row(self, r: int) -> int:
        """Consumption position of row ``r`` of the current block."""
        return self._lo + r

    def reader(self, start: int) -> _Blocks:
        """The same frames from consumption position ``start`` on (for re-filtering; its counts are not
        used)."""
        return _Blocks(self.s, self.stream, self.order, self.model, start)

    def load(self):
        """Prepare the next block; returns its Measurement events in consumption order."""
        self.flush()
        lo = self._hi
        hi = min(lo + _BLOCK, len(self.order))
        rows = self.order[lo:hi]
        f = self.frame = prepare_frames(self.joints[rows], self.state[rows], self.s, self.model)
        self.inferred = self.state[rows] == 1
        self.acc = np.zeros((hi - lo, self.joints.shape[1]), bool)
        self.occ = np.zeros_like(self.acc) if self.occlusion else None
        self._lo, self._hi = lo, hi
        t, joints, state, s = self.t, self.joints, self.state, self.s
        return [Measurement(t[fi], s, joints[fi], state[fi], Frame(*row))
                for fi, *row in zip(rows.tolist(), *f)]

    def flush(self):
        """Reduce the current block's per-frame records into the counts."""
        if self._hi == self._lo:
            return
        acc = self.acc
        self.counts[0] += acc.sum(axis=0)
        self.counts[1] += self.frame.usable.sum(axis=0)
        if self.occ is not None:
            self.counts[2] += self.occ.sum(axis=0)
        self.counts[3] += (acc & self.inferred).sum(axis=0)
        self.any_update[self._lo:self._hi] = acc.any(axis=1)
        self._lo = self._hi
