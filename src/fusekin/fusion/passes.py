"""The offline fuser's filter passes over the merged events (:func:`fusekin.fusion.engine.fuse_streams`):
the forward pass, and the re-filtering of a chunk from its checkpoint in the backward pass.

Events go through the compiled loop (:func:`fusekin.fusion.loop.run`) a segment at a time: the sensor
frames of a segment of events are moved into lab space with their noise covariances at once
(:func:`fusekin.fusion.ukf.prepare_measurements`, vectorised over the segment, elementwise: the same bits
as preparing each frame alone), in event order. The events the loop hands back (before the first
output of the first estimate, and the re-acquisition bookkeeping, :mod:`.loop`) go through
:func:`fusekin.fusion.ukf.step` with the same prepared frame. Memory: one segment's frames (about 4 kB
each) and, per sensor frame of the session, its place in the event order and a flag.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fusekin.fusion import loop as _loop
from fusekin.fusion import smoother as _sm
from fusekin.fusion.moments import node_index
from fusekin.fusion.ukf import FilterModel, FilterState, Measurement, Tick, frame_of, prepare_measurements, step

_SEGMENT = 1024             # events whose frames are prepared and run at once


class Events(NamedTuple):
    """Sensor frames and outputs merged into one event order (:func:`fusekin.fusion.engine.merge_events`)."""

    kind: np.ndarray        # (E,) 0 frame, 1 output
    src: np.ndarray         # (E,) sensor index, or -1
    idx: np.ndarray         # (E,) output index (outputs)
    times: np.ndarray       # (E,) event time, s
    pos: np.ndarray         # (E,) a frame's consumption position in its stream (0 for outputs)
    order: list             # per stream, the rows of its finite-time frames in consumption (time) order
    dropped: np.ndarray     # (S,) frames with a non-finite time


class Checkpoint(NamedTuple):
    """Where the backward pass can re-filter from: the state after the tick of output ``k`` and the
    index of the next event."""

    k: int
    state: FilterState
    event: int


class _Segment(NamedTuple):
    lo: int
    hi: int
    arg: np.ndarray         # per event: its frame's row in the arrays below, or its output index
    fsrc: np.ndarray        # (F,) sensor of each frame
    frames: tuple           # prepare_measurements' z, R, R_hidden, usable, tracked, gate, each (F, ...)
    rows: np.ndarray        # (F,) each frame's row in its stream
    pos: np.ndarray         # (F,) each frame's consumption position in its stream


def loop_constants(model: FilterModel) -> tuple:
    """The model's constants in the order :func:`fusekin.fusion.loop.run` takes them (after the frames)."""
    nm, mm, bt = model.params.noise, model.params.motion, model.bone_terms
    fconst = np.array([model.lost_var3, nm.occluded_scale ** 2, mm.sensor_absent_s, mm.bone_length_sd ** 2,
                       mm.variance_floor, bt.c, mm.constraint_period, nm.occlusion_period, nm.margin], float)
    r = model.n
    return (model.predictor.q, fconst, bool(nm.occlusion), model.unconfirmed_var > 0,
            bool(nm.occlusion and len(nm.capsule_radii)), bool(len(model.bones)),
            model.bone_pairs, np.ascontiguousarray(model.bone_len, dtype=float), bt.gram, bt.wm, bt.wc,
            node_index(6, model.track_lag), node_index(r, model.track_lag),
            np.ascontiguousarray(model.t_cam, dtype=float).reshape(-1, 3),
            np.ascontiguousarray(nm.capsule_bones, dtype=np.int64).reshape(-1, 2),
            np.ascontiguousarray(nm.capsule_radii, dtype=float), np.ascontiguousarray(model.exclude, dtype=bool))


class Runner:
    """One session's filter passes: the forward pass (:meth:`forward`), which records the per-frame
    counts, the filtered outputs or the smoother's record and checkpoints, and the re-filtering
    (:meth:`refilter`)."""

    def __init__(self, ev: Events, streams: list, model: FilterModel, t_out: np.ndarray, smooth: bool):
        self.ev, self.streams, self.model, self.t_out, self.smooth = ev, streams, model, t_out, smooth
        J, K = streams[0].joints.shape[1], len(t_out)
        self.J, self.K = J, K
        self.consts = loop_constants(model)
        self.counts = np.zeros((len(streams), 4, J), np.int64)      # updates, usable, occluded, inferred
        self.any_update = [np.zeros(len(o), bool) for o in ev.order]
        self.out_pos = np.zeros((K, J, 3))
        self.out_cov = np.zeros((K, J, 3, 3))
        self.first, self.first_state = -1, None
        self.checkpoints: list[Checkpoint] = []
        self.chunk: _sm.Chunk | None = None
        self._blank = _sm.Chunk(0, 1, J)
        self.python_events = self.compiled_events = 0      # how the events went (the tests read them)

    # -- the passes ---------------------------------------------------------------------------------

    def forward(self) -> FilterState | None:
        """The filter pass over all events; returns the state after the last."""
        return self._run(0, len(self.ev.kind), None, record=True)

    def refilter(self, cp: Checkpoint, k_end: int, chunk: _sm.Chunk):
        """Re-run the filter from checkpoint ``cp`` to the tick of output ``k_end``, recording the
        priors of outputs ``cp.k + 1 .. k_end`` into ``chunk`` (the same steps on the same state: the
        same bits)."""
        chunk.k0, chunk.n = cp.k, 0
        hi = int(np.flatnonzero((self.ev.kind == 1) & (self.ev.idx == k_end))[0]) + 1
        self.chunk = chunk
        self._run(cp.event, hi, cp.state, record=False)

    # -- segments -----------------------------------------------------------------------------------

    def _run(self, lo: int, hi: int, state, record: bool):
        for a in range(lo, hi, _SEGMENT):
            seg = self._segment(a, min(a + _SEGMENT, hi))
            state = self._run_segment(seg, state, record)
        return state

    def _segment(self, lo: int, hi: int) -> _Segment:
        ev, J = self.ev, self.J
        frame = ev.kind[lo:hi] == 0
        fe = np.flatnonzero(frame) + lo
        arg = ev.idx[lo:hi].copy()
        arg[frame] = np.arange(len(fe))
        fsrc = ev.src[fe]
        rows = np.empty(len(fe), np.int64)
        parts = [[] for _ in range(6)]
        for s, st in enumerate(self.streams):
            mine = fsrc == s
            if mine.any():
                rows[mine] = ev.order[s][ev.pos[fe[mine]]]
                for part, a in zip(parts, prepare_measurements(st.joints[rows[mine]], st.state[rows[mine]], s,
                                                               self.model)):
                    part.append((mine, a))
        tails = ((J, 3), (J, 3, 3), (J, 3, 3), (J,), (J,), (J,))
        kinds = (float, float, float, bool, bool, float)
        frames = tuple(_interleave(p, len(fe), tail, dt) for p, tail, dt in zip(parts, tails, kinds))
        return _Segment(lo, hi, arg, fsrc, frames, rows, ev.pos[fe])

    def _run_segment(self, seg: _Segment, state, record: bool):
        F, J = len(seg.fsrc), self.J
        acc = np.zeros((F, J), bool)
        occ = np.zeros((F, J), bool)
        i, n = 0, seg.hi - seg.lo
        while i < n:
            if state is None or state.reacq is not None or (record and self.first < 0):
                state = self._python_event(seg, i, state, record, acc, occ)
                i += 1
                continue
            i0 = i
            state, i, reason = self._compiled(seg, i, state, record, acc, occ)
            self.compiled_events += i - i0
            if reason == _loop.PYTHON:
                state = self._python_event(seg, i, state, record, acc, occ)
                i += 1
            elif reason == _loop.CHUNK_FULL and record:
                self._checkpoint(seg.lo + i, state)
        if record:
            self._count(seg, acc, occ)
        return state

    def _compiled(self, seg: _Segment, i: int, state: FilterState, record: bool, acc, occ):
        ev, a, b = self.ev, seg.lo, seg.hi
        ch = self.chunk if self.smooth else self._blank
        state, e, reason, ch.n = run_compiled(state, self.consts, ev.kind[a:b], ev.src[a:b], seg.arg, ev.times[a:b],
                                              i, seg.frames, record, acc, occ, self.smooth, ch, self.K - 1,
                                              self.out_pos, self.out_cov)
        return state, e, reason

    def _python_event(self, seg: _Segment, i: int, state, record: bool, acc, occ):
        ev, e = self.ev, seg.lo + i
        self.python_events += 1
        if ev.kind[e] == 0:
            f, s = seg.arg[i], int(ev.src[e])
            st, row = self.streams[s], seg.rows[f]
            meas = Measurement(ev.times[e], s, st.joints[row], st.state[row], frame_of(seg.frames, self.model, f))
            state, info = step(state, meas, self.model)
            if record and state is not None:
                acc[f], occ[f] = info.accepted, info.occluded
            return state
        k = int(ev.idx[e])
        state, info = step(state, Tick(self.t_out[k]), self.model)
        if state is not None:
            self._on_tick(e, k, state, info, record)
        return state

    def _on_tick(self, e: int, k: int, state: FilterState, info, record: bool):
        """What :func:`fusekin.fusion.loop.run` does at an output, for a tick run by :func:`step`, and the
        first output's initialisation of the smoother's record."""
        if record and self.first < 0:
            self.first, self.first_state = k, state
            if self.smooth:
                K = self.K
                self.chunk = _sm.Chunk(k, min(_sm.chunk_length(K - k), max(K - 1 - k, 1)), self.J)
                self.checkpoints.append(Checkpoint(k, state, e + 1))
        elif self.smooth:
            self.chunk.add(info.prior)
            if record and self.chunk.full and k < self.K - 1:
                self._checkpoint(e + 1, state)
        if not self.smooth:
            self.out_pos[k] = state.PX[:, :3, 6]
            self.out_cov[k] = state.PX[:, :3, :3]

    def _checkpoint(self, e_next: int, state: FilterState):
        """A checkpoint after the tick at event ``e_next - 1``, and a new chunk of the record from it."""
        k = int(self.ev.idx[e_next - 1])
        self.checkpoints.append(Checkpoint(k, state, e_next))
        self.chunk.k0, self.chunk.n = k, 0          # the finished chunk is re-filtered in the backward pass

    def _count(self, seg: _Segment, acc, occ):
        """Reduce a segment's per-frame records into the per-stream counts."""
        usable = seg.frames[3]
        for s, st in enumerate(self.streams):
            mine = seg.fsrc == s
            if not mine.any():
                continue
            a = acc[mine]
            self.counts[s] += [a.sum(axis=0), usable[mine].sum(axis=0), occ[mine].sum(axis=0),
                               (a & (st.state[seg.rows[mine]] == 1)).sum(axis=0)]
            self.any_update[s][seg.pos[mine]] = a.any(axis=1)


def run_compiled(state: FilterState, consts: tuple, kind, src, arg, times, i: int, frames: tuple, record: bool,
                 acc, occ, smooth: bool, chunk: _sm.Chunk, last_k: int, out_pos, out_cov):
    """Events ``i ..`` of the event arrays through :func:`fusekin.fusion.loop.run` from ``state`` (which
    must have no unconfirmed joint: ``state.reacq is None``), its ``consts`` from :func:`loop_constants`
    and ``frames`` as :func:`fusekin.fusion.ukf.prepare_measurements` returns them; returns the new
    state, the next event, the reason the loop stopped and the smoother record's fill."""
    S = state.occluded.shape[0]
    hidden = np.array(state.hidden if len(state.hidden) == S else (False,) * S, dtype=bool)
    seen = np.array(state.seen if len(state.seen) == S else (-np.inf,) * S, dtype=float)
    PX, t, con_t, vis_t, occluded, e, reason, n_rec = _loop.run(
        state.PX, state.t, state.con_t, state.vis_t, state.occluded.copy(), hidden, seen, kind, src, arg, times,
        i, len(kind), *frames, *consts, record, acc, occ, smooth, chunk.Gt, chunk.D, chunk.m, chunk.xe, chunk.n,
        last_k, out_pos, out_cov)
    # the loop updates the sensors' last-seen times only where the re-acquisition bookkeeping uses them
    seen = tuple(seen.tolist()) if consts[3] else state.seen
    return FilterState(t, PX, occluded, vis_t, tuple(hidden.tolist()), con_t, None, None, seen), e, reason, n_rec


def _interleave(parts: list, F: int, tail: tuple, dtype) -> np.ndarray:
    """The per-stream arrays ``parts`` [(mask (F,), values (n_s, *tail)), ...] as one (F, *tail) array
    in event order."""
    out = np.empty((F,) + tail, dtype)
    for mask, values in parts:
        out[mask] = values
    return out
