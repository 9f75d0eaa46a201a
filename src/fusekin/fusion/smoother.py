"""Rauch-Tung-Striebel smoothing on the output grid, with measurements between the grid points.

The offline fuser needs the smoothed state only at the output times t_k, but sensor frames arrive between
them. A plain RTS pass over the output grid alone would be wrong (the frames between t_k and t_k+1 carry
information on x_k that does not pass through x_k+1), and a pass over every event would need the filtered
and predicted moments of every event. Instead, between two output times the filter carries, per joint, a
lag-one augmentation of its state (the augmented-state form of fixed-lag smoothing: Anderson & Moore 1979,
"Optimal Filtering", ch. 7; Sarkka 2013, "Bayesian Filtering and Smoothing", for the RTS smoother):

    m  = E[x_k | data so far],   Pk = Cov[x_k | data so far],   C = Cov[x_k, x_now | data so far].

The filter keeps them in its lag-augmented moment matrix ``[[Pk, C, m], [C^T, P, x]]`` (J, 12, 13) and
predicts and updates the stacked state ``[x_k, x_now]`` as a whole (:mod:`.moments`): prediction maps
``C -> C F^T`` and leaves ``m``, ``Pk`` alone; a measurement of ``x_now`` updates the lagged part with
``K_a = Cz S^-1`` (``Cz = Cov[x_k, z]``): ``m += K_a y``, ``Pk -= K_a Cz^T``, ``C -= K_a Pxz^T``. The
measurement function is affine, so ``Cz`` is exact. At t_k+1 (before the bone constraints, see below) the
Markov property gives ``p(x_k | x_k+1, all data) = p(x_k | x_k+1, data up to t_k+1)``, so

    G = C P_k+1^-1,   x_k^s = m + G (x_k+1^s - x_k+1),   P_k^s = (Pk - G C^T) + G P_k+1^s G^T,

which reduces to the textbook RTS smoother (Rauch, Tung & Striebel 1965) when no frame falls in the
interval (m = x_k, Pk = P_k, C = P_k F^T).

The bone-constraint pseudo-measurements are applied at t_k+1 *after* the interval closes: that is an
update at the node itself (zero time step), whose smoother gain is the identity, so the smoothed state
of the node is the same before and after it and nothing needs storing for it.

Memory (checkpointed, exact): the backward pass needs, per output time and joint, m, the state at the
interval's end, ``G`` and ``D = Pk - G C^T`` (84 float64, 16.8 kB per output frame for 25 joints). A
:class:`Chunk` holds them for a run of outputs only; the offline fuser keeps the filter state at the
start of each run (a checkpoint, every ``max(sqrt(K), CHUNK_MIN)`` outputs) and, in the backward pass,
re-filters each earlier run from its checkpoint (:func:`fusekin.fusion.engine.fuse_streams`). The same
steps on the same state give the same bits, so the output is that of the full smoother, for at most one
more filter pass, in memory that grows with sqrt(K) (plus the outputs) instead of K (Griewank 1992,
"Achieving logarithmic growth of temporal and spatial complexity in reverse automatic
differentiation", Optim. Methods Softw. 1(1), the checkpointing idea; here one level).

The gains, the per-node terms and the backward pass are compiled kernels (numba, :mod:`.kernels`'
conventions), batched over joints.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from fusekin.fusion.kernels import _JIT

#: Fewest output nodes a :class:`Chunk` holds (16.8 kB each for 25 joints): shorter sessions need no
#: re-filtering at all.
CHUNK_MIN = 1024


class Lag(NamedTuple):
    """Lag-one augmentation per joint: ``m`` (J, 6), ``Pk`` (J, 6, 6), ``C`` = Cov[x_k, x_now] (J, 6, 6)."""

    m: np.ndarray
    Pk: np.ndarray
    C: np.ndarray


def lag_of(PX: np.ndarray) -> Lag | None:
    """The lag held in lag-augmented moment matrices (J, 12, 13) (views), or None for plain ones (J, 6, 7)."""
    if PX.shape[-2] != 12:
        return None
    return Lag(PX[..., :6, 12], PX[..., :6, :6], PX[..., :6, 6:12])


@njit(**_JIT)
def _inv3_lower(a00, a10, a11, a20, a21, a22):
    """Inverse of the symmetric 3x3 matrix given by its lower triangle, by its adjugate: the 6 lower
    entries (i >= j, row-major) of the inverse."""
    c00 = a11 * a22 - a21 * a21
    c10 = a21 * a20 - a10 * a22
    c20 = a10 * a21 - a11 * a20
    c11 = a00 * a22 - a20 * a20
    c21 = a10 * a20 - a00 * a21
    c22 = a00 * a11 - a10 * a10
    r = 1.0 / (a00 * c00 + a10 * c10 + a20 * c20)
    return c00 * r, c10 * r, c11 * r, c20 * r, c21 * r, c22 * r


@njit(**_JIT)
def _sym3(t, out):
    """The symmetric 3x3 of lower entries ``t`` (c00, c10, c11, c20, c21, c22) into ``out``."""
    out[0, 0], out[1, 0], out[1, 1], out[2, 0], out[2, 1], out[2, 2] = t
    out[0, 1], out[0, 2], out[1, 2] = out[1, 0], out[2, 0], out[2, 1]


@njit(**_JIT)
def _mul3(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(**_JIT)
def _inv6(P, out, work):
    """Inverse of a symmetric positive definite 6x6 (lower triangle read) by 3x3 blocks:
    ``P = [[A, B], [B^T, D]]``, ``W = A^-1 B``, ``Z = D - B^T W``,
    ``P^-1 = [[A^-1 + W Z^-1 W^T, -W Z^-1], [-Z^-1 W^T, Z^-1]]``; ``work`` is (6, 3, 3) scratch."""
    Ai, Zi, B, W, Z, V = work[0], work[1], work[2], work[3], work[4], work[5]
    _sym3(_inv3_lower(P[0, 0], P[1, 0], P[1, 1], P[2, 0], P[2, 1], P[2, 2]), Ai)
    for i in range(3):
        for j in range(3):
            B[i, j] = P[3 + j, i]
    _mul3(Ai, B, W)
    for i in range(3):
        for j in range(i + 1):
            Z[i, j] = P[3 + i, 3 + j] - (B[0, i] * W[0, j] + B[1, i] * W[1, j] + B[2, i] * W[2, j])
    _sym3(_inv3_lower(Z[0, 0], Z[1, 0], Z[1, 1], Z[2, 0], Z[2, 1], Z[2, 2]), Zi)
    _mul3(W, Zi, V)
    for i in range(3):
        for j in range(i + 1):
            out[i, j] = out[j, i] = Ai[i, j] + V[i, 0] * W[j, 0] + V[i, 1] * W[j, 1] + V[i, 2] * W[j, 2]
        for j in range(3):
            out[3 + i, 3 + j] = Zi[i, j]
            out[i, 3 + j] = -V[i, j]
            out[3 + j, i] = -V[i, j]


@njit(**_JIT)
def _spd6_inverse(P):
    out = np.empty_like(P)
    work = np.empty((6, 3, 3))
    for b in range(P.shape[0]):
        _inv6(P[b], out[b], work)
    return out


def spd6_inverse(P: np.ndarray) -> np.ndarray:
    """Inverses of symmetric positive definite 6x6 matrices (..., 6, 6), by 3x3 blocks (only the lower
    triangle of P is read; the 3x3 inverses by their adjugates)."""
    P = np.asarray(P, dtype=float)
    return _spd6_inverse(np.ascontiguousarray(P.reshape(-1, 6, 6))).reshape(P.shape)


@njit(**_JIT)
def node_terms(prior, Gt, D, m, xe):
    """The backward step's operators of one output node from the lag-augmented moments predicted to it
    (J, 12, 13) (before its constraints): ``G^T = P^-1 C^T`` (P the filtered covariance at the node,
    C = Cov[x_k-1, x_k]), ``D = Pk - G C^T``, the lagged mean ``m`` and the filtered state ``xe``,
    written into the (J, 6, 6), (J, 6, 6), (J, 6), (J, 6) arrays given.

    A singular P cannot occur with positive process noise; if it does, its pseudo-inverse keeps the
    smoother finite.
    """
    J = prior.shape[0]
    Pi = np.empty((6, 6))
    work = np.empty((6, 3, 3))
    for j in range(J):
        X = prior[j]
        _inv6(X[6:, 6:12], Pi, work)
        ok = True
        for a in range(6):
            for b in range(6):
                ok = ok and np.isfinite(Pi[a, b])
        if not ok:
            Pi[:] = np.linalg.pinv(np.ascontiguousarray(X[6:, 6:12]))
        for a in range(6):
            for b in range(6):
                s = 0.0
                for c in range(6):
                    s += Pi[a, c] * X[b, 6 + c]                  # (P^-1 C^T)[a, b]
                Gt[j, a, b] = s
        for a in range(6):                      # D = Pk - C P^-1 C^T is symmetric: its lower triangle
            for b in range(a + 1):
                s = 0.0
                for c in range(6):
                    s += X[a, 6 + c] * Gt[j, c, b]
                D[j, a, b] = D[j, b, a] = X[a, b] - s
            m[j, a] = X[a, 12]
            xe[j, a] = X[6 + a, 12]


@njit(**_JIT)
def backward_chunk(Gt, D, m, xe, xs, Ps, k0, pos, cov):
    """RTS backward steps over the nodes of a chunk, last to first.

    ``Gt``, ``D``, ``m``, ``xe`` (n, J, ...) are the :func:`node_terms` of nodes ``k0 + 1 .. k0 + n``;
    ``xs`` (J, 6), ``Ps`` (J, 6, 6) the smoothed state of node ``k0 + n``, overwritten with that of
    node ``k0``. Writes the smoothed positions and symmetrised position covariances of nodes
    ``k0 .. k0 + n - 1`` into ``pos`` (K, J, 3) and ``cov`` (K, J, 3, 3):
    ``x^s_k-1 = m_k + G_k (x^s_k - xe_k)``, ``P^s_k-1 = D_k + G_k P^s_k G_k^T``.
    """
    n, J = Gt.shape[0], Gt.shape[1]
    d = np.empty(6)
    T = np.empty((6, 6))
    for i in range(n - 1, -1, -1):
        k = k0 + i
        for j in range(J):
            G = Gt[i, j]
            for a in range(6):
                d[a] = xs[j, a] - xe[i, j, a]
            for a in range(6):
                xs[j, a] = m[i, j, a] + (G[0, a] * d[0] + G[1, a] * d[1] + G[2, a] * d[2]
                                         + G[3, a] * d[3] + G[4, a] * d[4] + G[5, a] * d[5])
            for a in range(6):                                   # T = P^s G^T
                for b in range(6):
                    s = 0.0
                    for c in range(6):
                        s += Ps[j, a, c] * G[c, b]
                    T[a, b] = s
            for a in range(6):                   # D + G P^s G^T is symmetric: its lower triangle
                for b in range(a + 1):
                    s = 0.0
                    for c in range(6):
                        s += G[c, a] * T[c, b]
                    Ps[j, a, b] = Ps[j, b, a] = D[i, j, a, b] + s
            for a in range(3):
                pos[k, j, a] = xs[j, a]
                for b in range(3):
                    cov[k, j, a, b] = 0.5 * (Ps[j, a, b] + Ps[j, b, a])


def chunk_length(n_nodes: int) -> int:
    """Output nodes per chunk of a session of ``n_nodes``: ``max(ceil(sqrt(n)), CHUNK_MIN)``, so that
    checkpoints and one chunk's record both grow with sqrt(n)."""
    return max(int(np.ceil(np.sqrt(n_nodes))), CHUNK_MIN)


class Chunk:
    """The smoother's record of a run of output nodes ``k0 + 1 .. k0 + n`` (:func:`node_terms` of the
    moments predicted to each, before its constraints): 84 float64 per node and joint.

    Feed it the priors in node order (:meth:`add`), then :meth:`backward`.
    """

    def __init__(self, k0: int, size: int, J: int):
        self.k0, self.n = k0, 0
        self.Gt = np.empty((size, J, 6, 6))
        self.D = np.empty((size, J, 6, 6))
        self.m = np.empty((size, J, 6))
        self.xe = np.empty((size, J, 6))

    @property
    def full(self) -> bool:
        return self.n == len(self.m)

    def add(self, prior: np.ndarray):
        """Record the lag-augmented moments (J, 12, 13) predicted to the next node."""
        i = self.n
        node_terms(prior, self.Gt[i], self.D[i], self.m[i], self.xe[i])
        self.n = i + 1

    def backward(self, xs, Ps, pos, cov):
        """Backward steps from node ``k0 + n`` (smoothed ``xs`` (J, 6), ``Ps`` (J, 6, 6), overwritten
        with node ``k0``'s) down to node ``k0``, writing nodes ``k0 .. k0 + n - 1`` of ``pos``, ``cov``."""
        n = self.n
        backward_chunk(self.Gt[:n], self.D[:n], self.m[:n], self.xe[:n], xs, Ps, self.k0, pos, cov)


def start_backward(lag: Lag, k: int, pos, cov):
    """The smoothed state of the last node ``k`` (the lag carried since it: its state given all the data)
    as the start of the backward pass (copies ``xs`` (J, 6), ``Ps`` (J, 6, 6)); writes node ``k``."""
    xs, Ps = np.array(lag.m), np.array(lag.Pk)
    pos[k] = xs[:, :3]
    cov[k] = 0.5 * (Ps[:, :3, :3] + np.swapaxes(Ps[:, :3, :3], -1, -2))
    return xs, Ps
