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
def run(PX, t, con_t, vis_t, occ, hidden, seen,
        kind, src, arg, times, lo, hi,
        Z, R, RH, usable, tracked, gate,
        q, fconst, use_occlusion, reacq_on, vis_on, bones_model,
        pairs, lengths, gram, wm, wc, idx_bones, idx_plain,
        eyes, capsule_bones, radii, exclude,
        record, acc_rec, occ_rec,
        smooth, Gt, D, m, xe, n_rec, last_k, out_pos, out_cov):
    """Events ``lo .. hi - 1`` through the filter.

    Parameters
    ----------
    PX, t, con_t, vis_t : the :class:`fusekin.fusion.ukf.FilterState` fields (moments, s, s, s)
    occ : ndarray of bool, shape (S, J)
        Its ``occluded``; ``hidden`` (S,) bool and ``seen`` (S,) float its tuples as arrays. ``occ``,
        ``hidden`` and ``seen`` are updated in place (pass copies).
    kind, src, arg, times : ndarray, shape (E,)
        Per event: 0 frame / 1 output; the sensor; the frame's row in the frame arrays, or the output
        index; its time, s (reference clock).
    Z, R, RH, usable, tracked, gate : ndarray, (F, J, 3), (F, J, 3, 3), (F, J, 3, 3), (F, J) x 3
        The frames prepared by :func:`fusekin.fusion.ukf.prepare_frames` (``Z`` the lab-space
        measurement, the last column of its ``z_pad``).
    q, fconst, use_occlusion, reacq_on, vis_on, bones_model, pairs, lengths, gram, wm, wc, idx_bones,
    idx_plain, eyes, capsule_bones, radii, exclude : the :class:`fusekin.fusion.ukf.FilterModel`'s
        constants (:func:`fusekin.fusion.engine` builds them; ``fconst`` in the order of
        :data:`FCONST`).
    record, acc_rec, occ_rec : bool, ndarray of bool (F, J) x 2
        Where to write each frame's accepted and occluded joints (with ``record``).
    smooth, Gt, D, m, xe, n_rec, last_k : the smoother's record (:class:`fusekin.fusion.smoother.Chunk`
        arrays and fill), written at each output; ``last_k`` the last output index.
    out_pos, out_cov : ndarray (K, J, 3), (K, J, 3, 3)
        The filtered outputs, written without ``smooth``.

    Returns
    -------
    PX, t, con_t, vis_t, occ, e, reason, n_rec
        The state after the events run; ``e`` the next event to run; ``reason`` :data:`DONE`,
        :data:`PYTHON` (event ``e`` needs :func:`fusekin.fusion.ukf.step`) or :data:`CHUNK_FULL`.
    """
    lost_var3, scale2, absent_s = fconst[0], fconst[1], fconst[2]
    bone_var, floor, bone_c = fconst[3], fconst[4], fconst[5]
    con_period, occ_period, margin = fconst[6], fconst[7], fconst[8]
    J, r = PX.shape[0], PX.shape[1]
    o = r - 6
    zp = np.zeros((J, 3, r + 1))
    stop = 1 if reacq_on else 0
    for e in range(lo, hi):
        te = times[e]
        dt = te - t
        tn = te if dt > 0 else t
        if kind[e] == 0:
            f, s = arg[e], src[e]
            if reacq_on and not tn - seen[s] <= absent_s:      # a sensor's first frame, or its return
                return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
            for j in range(J):
                for a in range(3):
                    zp[j, a, r] = Z[f, j, a]
            new, flags, d2, status = _k.measure(PX, dt, q, zp, R[f], RH[f], occ[s],
                                                use_occlusion and hidden[s], tracked[f], usable[f], gate[f],
                                                lost_var3, scale2, stop)
            if status & 2 == 0:                                 # a lost joint: re-acquisition
                return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
            if status & 1:
                vis_t = -np.inf
            if reacq_on:
                seen[s] = tn
            PX, t = new, tn
            if record:
                for j in range(J):
                    acc_rec[f, j] = flags[0, j]
                    occ_rec[f, j] = flags[1, j]
            continue
        k = arg[e]
        if smooth and n_rec >= Gt.shape[0]:                     # the record is full: never overwrite it
            return PX, t, con_t, vis_t, occ, e, PYTHON, n_rec
        b_on = bones_model and tn - con_t >= con_period
        if b_on:
            con_t = tn
        prior, PX = _k.tick(PX, dt, q, b_on, pairs, lengths, bone_var, floor, gram, wm, wc, bone_c,
                            idx_bones if b_on else idx_plain)
        t = tn
        if vis_on and tn - vis_t >= occ_period:
            occ = _visibility(PX, eyes, capsule_bones, radii, exclude, margin)
            vis_t = tn
            for s in range(occ.shape[0]):
                hidden[s] = occ[s].any()
        if smooth:
            node_terms(prior, Gt[n_rec], D[n_rec], m[n_rec], xe[n_rec])
            n_rec += 1
            if n_rec == Gt.shape[0] and k < last_k:
                return PX, t, con_t, vis_t, occ, e + 1, CHUNK_FULL, n_rec
        else:
            for j in range(J):
                for a in range(3):
                    out_pos[k, j, a] = PX[j, o + a, r]
                    for b in range(3):
                        out_cov[k, j, a, b] = PX[j, o + a, o + b]
    return PX, t, con_t, vis_t, occ, hi, DONE, n_rec
