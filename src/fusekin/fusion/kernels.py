"""Compiled kernels of the filter's hot path (numba), batched over joints: the prediction, the noise
the measurement update uses (visibility inflation, lost joints), the update with its chi-square gate
(and the three in one call, :func:`measure`),
the restart of the moments at a tick, the bone-length pseudo-measurements and the visibility test.

Why compiled: each filter step is a few hundred flops per joint; as numpy it was a dozen array calls
of about 1 us each plus stacked small matrix products (issue #15: 146 us per fused frame for filter +
smoother, the floor of that formulation). A loop over joints compiled by numba does the same
arithmetic without the per-call overhead. The algebra and its derivations are documented where the
public functions live (:mod:`.moments`, :mod:`.constraints`, :mod:`.visibility`); these kernels are
their only implementation.

Conventions: ``cache=True`` (compiled on the first call of a session and cached on disk beside this
module, so later sessions load it), nothing compiles at import; no ``fastmath`` (IEEE arithmetic:
results equal the former numpy code's up to the order of a few additions). Inputs are never written:
every kernel returns new arrays.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from fusekin.fusion import jit_cache  # noqa: F401  (before any cached kernel: their cache's freshness)

_JIT = dict(cache=True, nogil=True, error_model="numpy")
_EPS = 1e-18


@njit(**_JIT)
def _predict_joint(PX, out, j, dt, c3, c2, qj):
    """Row ``j`` of :func:`predict` (``out[j]`` holds a copy of ``PX[j]``)."""
    n, m = PX.shape[1], PX.shape[2]
    o = n - 6
    for i in range(n):
        for k in range(o, o + 3):
            out[j, i, k] += PX[j, i, k + 3] * dt          # columns: C F^T, P F^T
    for i in range(o, o + 3):
        for k in range(m):
            out[j, i, k] += dt * out[j, i + 3, k]         # rows: p += dt v (mean column too)
    for a in range(3):
        out[j, o + a, o + a] += c3 * qj
        out[j, o + a, o + 3 + a] += c2 * qj
        out[j, o + 3 + a, o + a] += c2 * qj
        out[j, o + 3 + a, o + 3 + a] += dt * qj


@njit(**_JIT)
def cwna_terms(dt):
    """``dt^3 / 3`` and ``dt^2 / 2`` of the CWNA process noise (0 for ``dt <= 0``), computed here only,
    so that every caller (:func:`fusekin.fusion.ukf.step`, the compiled loop of :mod:`.loop`) gets the
    same bits."""
    if dt > 0:
        return dt * dt * dt / 3.0, dt * dt / 2.0
    return 0.0, 0.0


@njit(**_JIT)
def predict(PX, dt, q):
    """``F PX Fc + Q(dt)`` of :func:`fusekin.fusion.moments.predict_moments` (``q`` (J,) the CWNA
    intensities); returns a new (J, n, n + 1) array."""
    c3, c2 = cwna_terms(dt)
    out = PX.copy()
    for j in range(PX.shape[0]):
        _predict_joint(PX, out, j, dt, c3, c2, q[j])
    return out


@njit(**_JIT)
def _noise_joint(PX, j, R, R_hidden, hidden, use_hidden, tracked, usable, lost_var3, scale2, Rout, occ, lost):
    """The covariance joint ``j``'s measurement is weighed with (:func:`fusekin.fusion.ukf.step`), into
    ``Rout[j]``: ``R_hidden`` where ``use_hidden`` and the joint is ``hidden`` (the last visibility
    evaluation), and ``scale2`` times that where the joint is lost (usable, predicted position trace
    above ``lost_var3``); sets ``occ[j]`` (hidden and tracked) and ``lost[j]``, and returns the latter."""
    o = PX.shape[1] - 6
    h = use_hidden and hidden[j]
    occ[j] = h and tracked[j]
    lj = usable[j] and (PX[j, o, o] + PX[j, o + 1, o + 1] + PX[j, o + 2, o + 2] > lost_var3)
    lost[j] = lj
    for a in range(3):
        for b in range(3):
            v = R_hidden[j, a, b] if h else R[j, a, b]
            Rout[j, a, b] = v * scale2 if lj else v
    return lj


@njit(**_JIT)
def _update_joint(PX, j, z_pad, R, gate, out, T, U):
    """Row ``j`` of :func:`update` into ``out[j]`` (a copy of ``PX[j]``, or ``PX`` itself: the position
    rows are read into T first, and row i's entries ``k <= i`` and their mirrors are written when rows
    ``< i`` are done, reading only row i's lower part); T, U (3, n + 1) scratch.
    Returns ``d2``; the joint is accepted when ``d2 <= gate[j]``.

    ``S^-1 = adj(S) / det(S)``, the adjugate from the lower triangle of S (cofactor expansion along the
    first column), as :func:`fusekin.fusion.moments.update_moments` documents.
    """
    n = PX.shape[1]
    o, m = n - 6, n + 1
    X, T0, T1, T2, U0, U1, U2 = PX[j], T[0], T[1], T[2], U[0], U[1], U[2]
    for k in range(m):
        T0[k], T1[k], T2[k] = X[o, k], X[o + 1, k], X[o + 2, k]
    T0[n] -= z_pad[j, 0, n]
    T1[n] -= z_pad[j, 1, n]
    T2[n] -= z_pad[j, 2, n]
    s00, s10, s11 = T0[o] + R[j, 0, 0], T1[o] + R[j, 1, 0], T1[o + 1] + R[j, 1, 1]
    s20, s21, s22 = T2[o] + R[j, 2, 0], T2[o + 1] + R[j, 2, 1], T2[o + 2] + R[j, 2, 2]
    a00, a10, a20 = s11 * s22 - s21 * s21, s21 * s20 - s10 * s22, s10 * s21 - s11 * s20
    a11, a21, a22 = s00 * s22 - s20 * s20, s10 * s20 - s00 * s21, s00 * s11 - s10 * s10
    det = s00 * a00 + s10 * a10 + s20 * a20
    for k in range(m):
        U0[k] = a00 * T0[k] + a10 * T1[k] + a20 * T2[k]
        U1[k] = a10 * T0[k] + a11 * T1[k] + a21 * T2[k]
        U2[k] = a20 * T0[k] + a21 * T1[k] + a22 * T2[k]
    dj = (T0[n] * U0[n] + T1[n] * U1[n] + T2[n] * U2[n]) / det
    if dj <= gate[j]:
        f = 1.0 / det
        for k in range(m):
            U0[k] *= f
            U1[k] *= f
            U2[k] *= f
        # P - Pxz S^-1 Pxz^T is symmetric: its lower triangle, mirrored (half the products, and the
        # posterior exactly symmetric); then the mean column.
        Y = out[j]
        for i in range(n):
            t0, t1, t2 = T0[i], T1[i], T2[i]
            for k in range(i + 1):
                v = X[i, k] - (t0 * U0[k] + t1 * U1[k] + t2 * U2[k])
                Y[i, k] = v
                Y[k, i] = v
            Y[i, n] = X[i, n] - (t0 * U0[n] + t1 * U1[n] + t2 * U2[n])
    return dj


@njit(**_JIT)
def update(PX, z_pad, R, gate):
    """The gated Kalman update of :func:`fusekin.fusion.moments.update_moments` (same arguments);
    returns new moments, ``accepted`` (J,) and ``d2`` (J,)."""
    J, n = PX.shape[0], PX.shape[1]
    out = PX.copy()
    accepted = np.zeros(J, np.bool_)
    d2 = np.empty(J)
    T, U = np.empty((3, n + 1)), np.empty((3, n + 1))
    for j in range(J):
        d2[j] = _update_joint(PX, j, z_pad, R, gate, out, T, U)
        accepted[j] = d2[j] <= gate[j]
    return out, accepted, d2


@njit(**_JIT)
def measurement_noise(PX, R, R_hidden, hidden, use_hidden, tracked, usable, lost_var3, scale2):
    """:func:`_noise_joint` of every joint: the noise ``R`` (J, 3, 3) used, new."""
    Rout = np.empty_like(R)
    flags = np.zeros((2, PX.shape[0]), np.bool_)
    for j in range(PX.shape[0]):
        _noise_joint(PX, j, R, R_hidden, hidden, use_hidden, tracked, usable, lost_var3, scale2, Rout, flags[0],
                     flags[1])
    return Rout


@njit(**_JIT)
def measure(PX, dt, q, z_pad, R, R_hidden, hidden, use_hidden, tracked, usable, gate, lost_var3, scale2,
            stop):
    """One measurement step in one call: :func:`predict` (``dt > 0``), the noise of each joint
    (:func:`_noise_joint`) and :func:`update` - unless ``stop`` is 2, or 1 and a joint is lost (the
    caller's re-acquisition bookkeeping must come before the update; :func:`measurement_noise` then
    gives the noise).

    Returns ``PX`` (posterior, or the prior when stopped), ``flags`` bool (3, J) (``accepted``,
    ``occluded``, ``lost``), ``d2`` (J,) (0 where not usable) and ``status`` (bit 0: a joint is lost;
    bit 1: updated). Few returned arrays: each costs a Python object.
    """
    J, n = PX.shape[0], PX.shape[1]
    c3, c2 = cwna_terms(dt)
    prior = PX.copy()
    if dt > 0:
        for j in range(J):
            _predict_joint(PX, prior, j, dt, c3, c2, q[j])
    Rout = np.empty_like(R)
    flags = np.zeros((3, J), np.bool_)
    d2 = np.zeros(J)
    status = 0
    for j in range(J):
        if _noise_joint(prior, j, R, R_hidden, hidden, use_hidden, tracked, usable, lost_var3, scale2, Rout,
                        flags[1], flags[2]):
            status = 1
    if stop == 2 or (stop == 1 and status == 1):
        return prior, flags, d2, status
    T, U = np.empty((3, n + 1)), np.empty((3, n + 1))
    for j in range(J):
        dj = _update_joint(prior, j, z_pad, Rout, gate, prior, T, U)     # in place: see there
        flags[0, j] = dj <= gate[j]
        if usable[j]:
            d2[j] = dj
    return prior, flags, d2, status | 2


@njit(**_JIT)
def gather(PX, idx):
    """``PX.reshape(J, -1)[:, idx]`` for a (m, m + 1) table of flat indices (:func:`.moments.node_moments`)."""
    J = PX.shape[0]
    flat = PX.reshape(J, -1)
    m, m1 = idx.shape
    out = np.empty((J, m, m1))
    for j in range(J):
        for a in range(m):
            for b in range(m1):
                out[j, a, b] = flat[j, idx[a, b]]
    return out


@njit(**_JIT)
def _cholesky6(P, L):
    """Lower Cholesky factor of the 6x6 ``P`` (lower triangle read) into ``L``; False if not positive
    definite."""
    for i in range(6):
        for k in range(6):
            L[i, k] = 0.0
    for k in range(6):
        s = P[k, k]
        for m in range(k):
            s -= L[k, m] * L[k, m]
        if not s > 0.0:
            return False
        L[k, k] = np.sqrt(s)
        for i in range(k + 1, 6):
            s = P[i, k]
            for m in range(k):
                s -= L[i, m] * L[k, m]
            L[i, k] = s / L[k, k]
    return True


@njit(**_JIT)
def _guarded_cholesky6(P, floor, L):
    """:func:`fusekin.fusion.sigma_points.guarded_cholesky` of one 6x6 matrix: repaired (symmetrised,
    eigenvalues floored) when not positive definite."""
    if _cholesky6(P, L):
        return
    A = np.zeros((6, 6))
    for i in range(6):
        for k in range(6):
            v = 0.5 * (P[i, k] + P[k, i])
            A[i, k] = v if np.isfinite(v) else 0.0
    w, V = np.linalg.eigh(A)
    for i in range(6):
        for k in range(6):
            s = 0.0
            for m in range(6):
                s += V[i, m] * max(w[m], floor) * V[k, m]
            A[i, k] = s
    _cholesky6(A, L)


@njit(**_JIT)
def bones(PX6, pairs, lengths, var, floor, gram, wm, wc, c):
    """Bone-length pseudo-measurements of :func:`fusekin.fusion.constraints.bone_update`, applied bone
    after bone in the order of ``pairs`` (B, 2) (the joint-disjoint batches one after the other, so the
    same as updating each batch at once); ``gram``, ``wm`` (the mean weights, column 0 of
    ``BoneTerms.mix``), ``wc`` and ``c`` from :class:`~fusekin.fusion.constraints.BoneTerms`.

    Returns new (J, 6, 7) moments and the residual per bone (m).
    """
    out = PX6.copy()
    return out, _apply_bones(out, pairs, lengths, var, floor, gram, wm, wc, c)


@njit(**_JIT)
def _apply_bones(out, pairs, lengths, var, floor, gram, wm, wc, c):
    """:func:`bones` in place on ``out`` (J, 6, 7); returns the residuals."""
    B = pairs.shape[0]
    res = np.empty(B)
    L = np.empty((2, 6, 6))
    Y = np.empty((4, 3))
    gm = np.empty(16)
    h = np.empty(14)
    a = np.empty((2, 6))
    for bi in range(B):
        for side in range(2):
            _guarded_cholesky6(out[pairs[bi, side], :, :6], floor, L[side])
        for side in range(2):
            jn, jo = pairs[bi, side], pairs[bi, 1 - side]
            for r in range(3):
                Y[0, r], Y[1, r], Y[2, r] = L[side, r, 0], L[side, r, 1], L[side, r, 2]
                Y[3, r] = out[jn, r, 6] - out[jo, r, 6]     # the bone vector seen from this joint
            for p in range(4):
                for q in range(4):
                    gm[4 * p + q] = Y[p, 0] * Y[q, 0] + Y[p, 1] * Y[q, 1] + Y[p, 2] * Y[q, 2]
            for k in range(7):
                s = 0.0
                for f in range(16):
                    s += gm[f] * gram[f, k]
                h[7 * side + k] = np.sqrt(s)
        zbar = 0.0
        for k in range(14):
            zbar += h[k] * wm[k]
        sw = 0.0
        for k in range(14):
            dv = h[k] - zbar
            sw += dv * dv * wc[k]
        S = sw + var
        k_ = c / S
        resid = lengths[bi] - zbar
        res[bi] = resid
        for side in range(2):
            for r in range(6):
                a[side, r] = (L[side, r, 0] * (h[7 * side] - h[7 * side + 3])
                              + L[side, r, 1] * (h[7 * side + 1] - h[7 * side + 4])
                              + L[side, r, 2] * (h[7 * side + 2] - h[7 * side + 5]))
        for side in range(2):
            jn = pairs[bi, side]
            for r in range(6):
                for col in range(6):
                    out[jn, r, col] += a[side, r] * (a[side, col] * (-c * k_))
                out[jn, r, 6] += a[side, r] * (resid * k_)
    return res


@njit(**_JIT)
def tick(PX, dt, q, bones_on, pairs, lengths, var, floor, gram, wm, wc, c, idx):
    """A tick's moments in one call: :func:`predict` (``dt > 0``) gives the prior; then, if
    ``bones_on``, :func:`bones` on its current state (J, 6, 7); then :func:`gather` with ``idx``
    (:func:`fusekin.fusion.moments.node_moments`' table for the (J, 6, 7) or the prior's layout).
    Returns the prior and the node's moments (new arrays)."""
    c3, c2 = cwna_terms(dt)
    prior = PX.copy()
    if dt > 0:
        for j in range(PX.shape[0]):
            _predict_joint(PX, prior, j, dt, c3, c2, q[j])
    if not bones_on:
        return prior, gather(prior, idx)
    o = PX.shape[1] - 6
    cur = prior[:, o:, o:].copy()                  # a copy also without the lag (o = 0): prior is returned
    _apply_bones(cur, pairs, lengths, var, floor, gram, wm, wc, c)
    return prior, gather(cur, idx)


@njit(**_JIT)
def occluded(eyes, pos, capsule_bones, radii, exclude, margin):
    """The visibility test of :func:`fusekin.fusion.visibility.occluded_joints` (same arguments, arrays);
    returns bool (S, J)."""
    S, J, C = eyes.shape[0], pos.shape[0], capsule_bones.shape[0]
    qa = np.empty((C, 3))
    d2 = np.empty((C, 3))
    e = np.empty(C)
    for c in range(C):
        for k in range(3):
            qa[c, k] = pos[capsule_bones[c, 0], k]
            d2[c, k] = pos[capsule_bones[c, 1], k] - qa[c, k]
        e[c] = max(d2[c, 0] * d2[c, 0] + d2[c, 1] * d2[c, 1] + d2[c, 2] * d2[c, 2], _EPS)
    skip = np.empty((J, C), np.bool_)
    for j in range(J):
        p0, p1, p2 = pos[j, 0], pos[j, 1], pos[j, 2]
        pp = p0 * p0 + p1 * p1 + p2 * p2
        for c in range(C):
            # A joint inside a capsule lies within that body part: that capsule cannot hide it.
            pq = p0 * qa[c, 0] + p1 * qa[c, 1] + p2 * qa[c, 2]
            qq = qa[c, 0] * qa[c, 0] + qa[c, 1] * qa[c, 1] + qa[c, 2] * qa[c, 2]
            wd = (p0 * d2[c, 0] + p1 * d2[c, 1] + p2 * d2[c, 2]) - (
                qa[c, 0] * d2[c, 0] + qa[c, 1] * d2[c, 1] + qa[c, 2] * d2[c, 2])
            u = min(max(wd / e[c], 0.0), 1.0)
            inside = (pp - 2.0 * pq + qq) - u * (2.0 * wd - u * e[c]) < radii[c] * radii[c]
            skip[j, c] = exclude[j, c] or inside
    out = np.zeros((S, J), np.bool_)
    for s in range(S):
        for j in range(J):
            out[s, j] = _sight_blocked(eyes[s], pos[j], qa, d2, e, radii, skip[j], margin)
    return out


@njit(**_JIT)
def _sight_blocked(eye, p, qa, d2, e, radii, skip, margin):
    """Whether the sight segment eye -> p (shortened by margin at p) passes within a capsule's radius
    (clamped segment-segment distance, Ericson 2005, sec. 5.1.9, expanded in dot products)."""
    r0, r1, r2_ = p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]
    length = np.sqrt(r0 * r0 + r1 * r1 + r2_ * r2_)
    kept = max(length - margin, 0.0)
    sc = kept / max(length, _EPS)
    a0, a1, a2 = r0 * sc, r1 * sc, r2_ * sc
    a = max(kept * kept, _EPS)
    for c in range(qa.shape[0]):
        if skip[c]:
            continue
        w0, w1, w2 = eye[0] - qa[c, 0], eye[1] - qa[c, 1], eye[2] - qa[c, 2]
        f = w0 * d2[c, 0] + w1 * d2[c, 1] + w2 * d2[c, 2]
        rr = w0 * w0 + w1 * w1 + w2 * w2
        cc = a0 * w0 + a1 * w1 + a2 * w2
        b = a0 * d2[c, 0] + a1 * d2[c, 1] + a2 * d2[c, 2]
        ec = e[c]
        # Parallel segments (denom ~ 0): any s in [0, 1] is a valid start; the floor keeps it finite.
        s = min(max((b * f - cc * ec) / max(a * ec - b * b, _EPS), 0.0), 1.0)
        t = (b * s + f) / ec
        t_cl = min(max(t, 0.0), 1.0)
        if t_cl != t:
            s = min(max((t_cl * b - cc) / a, 0.0), 1.0)
        dist2 = rr + s * (s * a + 2.0 * (cc - t_cl * b)) + t_cl * (t_cl * ec - 2.0 * f)
        if dist2 < radii[c] * radii[c]:
            return True
    return False
