"""The filter's event loop, compiled: a run of events through the same kernels :func:`fusekin.fusion.ukf.step`
calls, without a return to Python per event.

Why: the kernels cost about 18 us per measurement and 25 us per output, but a filter step driven from
Python (building its arguments, the kernel dispatch, the state and diagnostics as Python objects) cost
several times that (issue #15: 141 us per fused frame). :func:`run` does the bookkeeping of
:func:`fusekin.fusion.ukf.step` (the state's time, lateness, the constraint and visibility clocks, the
visibility per sensor) in compiled code and calls the same kernels (:func:`fusekin.fusion.kernels.measure`,
:func:`~fusekin.fusion.kernels.tick`, :func:`~fusekin.fusion.kernels.occluded`,
:func:`fusekin.fusion.smoother.node_terms`) in the same order with the same arguments, so it gives the
same bits as :func:`step` event by event (tested). It is one implementation, not a second one: the
algebra is only in those kernels.

It hands an event back to Python (returns ``PYTHON`` with the state before that event) where ``step``
does bookkeeping that is not compiled: the re-acquisition of :mod:`.reacquire` (a joint lost, or a
sensor back after an absence, while the filter has two or more sensors). Those events are rare; the
caller runs them through :func:`step` and comes back. It returns ``CHUNK_FULL`` after the tick that
fills the smoother's record (the caller takes a checkpoint, :mod:`.smoother`), and ``DONE`` at the end
of the run.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from fusekin.fusion import kernels as _k
from fusekin.fusion.kernels import _JIT
from fusekin.fusion.smoother import node_terms

DONE, PYTHON, CHUNK_FULL = 0, 1, 2

#: Layout of :func:`run`'s ``fconst``.
FCONST = ("lost_var3", "scale2", "absent_s", "bone_var", "floor", "bone_c", "constraint_period",
          "occlusion_period", "margin")


@njit(**_JIT)
def _visibility(PX, eyes, capsule_bones, radii, exclude, margin):
    """:func:`fusekin.fusion.visibility.occluded_joints` on the current positions of ``PX``."""
    J, r = PX.shape[0], PX.shape[1]
    pos = np.empty((J, 3))
    for j in range(J):
        for a in range(3):
            pos[j, a] = PX[j, r - 6 + a, r]
    return _k.occluded(eyes, pos, capsule_bones, radii, exclude, margin)


@njit(**_JIT)
def _frame(PX, dt, zp, Z, R, RH, hidden, use_hidden, tracked, usable, gate, q, fconst, reacq_on, record, acc, occ):
    """One frame through :func:`fusekin.fusion.kernels.measure`: the posterior and 0, or 1 where a joint
    was lost; ``PX`` and 2 where :func:`fusekin.fusion.ukf.step` must take the frame (re-acquisition)."""
    r = PX.shape[1]
    for j in range(PX.shape[0]):
        for a in range(3):
            zp[j, a, r] = Z[j, a]
    new, flags, d2, status = _k.measure(PX, dt, q, zp, R, RH, hidden, use_hidden, tracked, usable, gate,
                                        fconst[0], fconst[1], 1 if reacq_on else 0)
    if status & 2 == 0:
        return PX, 2
    if record:
        for j in range(PX.shape[0]):
            acc[j] = flags[0, j]
            occ[j] = flags[1, j]
    return new, status & 1


@njit(**_JIT)
def _output(PX, pos, cov):
    """The filtered position and its covariance (the current state of ``PX``) into ``pos``, ``cov``."""
    r = PX.shape[1]
    o = r - 6
    for j in range(PX.shape[0]):
        for a in range(3):
            pos[j, a] = PX[j, o + a, r]
            for b in range(3):
                cov[j, a, b] = PX[j, o + a, o + b]


@njit(**_JIT)
def run(PX, t, con_t, vis_t, occ, hidden, seen,
        kind, src, arg, times, lo, hi,
        Z, R, RH, usable, tracked, gate,
        q, fconst, use_occlusion, reacq_on, vis_on, bones_model,
        pairs, lengths, gram, wm, wc, idx_bones, idx_plain,
        eyes, capsule_bones, radii, exclude,
        record, acc_rec, occ_rec,
        smooth, Gt, D, m, xe, n_rec, last_k, out_pos, out_cov):
    """Events ``lo .. hi - 1`` through the filter (the arguments: :func:`fusekin.fusion.passes.run_compiled`).

    ``PX, t, con_t, vis_t, occ, hidden, seen``: the :class:`fusekin.fusion.ukf.FilterState` (its tuples
    as arrays; ``occ``, ``hidden``, ``seen`` updated in place). Per event (E,): ``kind`` (0 frame, 1
    output), ``src`` (sensor), ``arg`` (the frame's row in ``Z .. gate``, :func:`~fusekin.fusion.ukf.
    prepare_measurements`' arrays, or the output index), ``times`` (s). The model's constants
    (:func:`fusekin.fusion.passes.loop_constants`; ``fconst`` in the order of :data:`FCONST`). Each
    frame's accepted and occluded joints into ``acc_rec``, ``occ_rec`` (with ``record``); the smoother's
    record (``Gt, D, m, xe`` filled to ``n_rec``, :class:`~fusekin.fusion.smoother.Chunk`) with
    ``smooth``, else the filtered outputs into ``out_pos``, ``out_cov``.

    Returns ``PX, t, con_t, vis_t, occ, e, reason, n_rec``: the state after the events run, the next
    event ``e`` and why it stopped (:data:`DONE`, :data:`PYTHON`: event ``e`` needs
    :func:`fusekin.fusion.ukf.step`, :data:`CHUNK_FULL`).
    """
    J, r = PX.shape[0], PX.shape[1]
    zp = np.zeros((J, 3, r + 1))
    for e in range(lo, hi):
        te = times[e]
        dt = te - t
        tn = te if dt > 0 else t
        if kind[e] == 0:
            f, s = arg[e], src[e]
            if reacq_on and not tn - seen[s] <= fconst[2]:     # a sensor's first frame, or its return
                return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
            new, code = _frame(PX, dt, zp, Z[f], R[f], RH[f], occ[s], use_occlusion and hidden[s], tracked[f],
                               usable[f], gate[f], q, fconst, reacq_on, record, acc_rec[f], occ_rec[f])
            if code == 2:                                       # a lost joint: re-acquisition
                return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
            if code == 1:
                vis_t = -np.inf
            if reacq_on:
                seen[s] = tn
            PX, t = new, tn
            continue
        k = arg[e]
        if smooth and n_rec >= Gt.shape[0]:                     # the record is full: never overwrite it
            return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
        b_on = bones_model and tn - con_t >= fconst[6]
        if b_on:
            con_t = tn
        prior, PX = _k.tick(PX, dt, q, b_on, pairs, lengths, fconst[3], fconst[4], gram, wm, wc, fconst[5],
                            idx_bones if b_on else idx_plain)
        t = tn
        if vis_on and tn - vis_t >= fconst[7]:
            occ = _visibility(PX, eyes, capsule_bones, radii, exclude, fconst[8])
            vis_t = tn
            for s in range(occ.shape[0]):
                hidden[s] = occ[s].any()
        if smooth:
            node_terms(prior, Gt[n_rec], D[n_rec], m[n_rec], xe[n_rec])
            n_rec += 1
            if n_rec == Gt.shape[0] and k < last_k:
                return PX, t, con_t, vis_t, occ, e + 1, CHUNK_FULL, n_rec
        else:
            _output(PX, out_pos[k], out_cov[k])
    return PX, t, con_t, vis_t, occ, hi, DONE, n_rec
