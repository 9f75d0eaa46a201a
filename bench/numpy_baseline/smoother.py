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

Memory: per output time and joint, m and the state at its end (6 + 6 float64) and G and
D = Pk - G C^T (6x6 each, stored as float32: they multiply small corrections, see the tests), about
9.6 kB per output frame for 25 joints.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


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


def _sym_inv3(s):
    """Inverse of symmetric 3x3 matrices held as a dict {(i, j): array, i >= j} of entries (SoA)."""
    g = lambda i, j: s[(i, j)] if i >= j else s[(j, i)]
    c = {(0, 0): g(1, 1) * g(2, 2) - g(2, 1) * g(2, 1), (1, 0): g(2, 1) * g(2, 0) - g(1, 0) * g(2, 2),
         (2, 0): g(1, 0) * g(2, 1) - g(1, 1) * g(2, 0), (1, 1): g(0, 0) * g(2, 2) - g(2, 0) * g(2, 0),
         (2, 1): g(1, 0) * g(2, 0) - g(0, 0) * g(2, 1), (2, 2): g(0, 0) * g(1, 1) - g(1, 0) * g(1, 0)}
    r = 1.0 / (g(0, 0) * c[(0, 0)] + g(1, 0) * c[(1, 0)] + g(2, 0) * c[(2, 0)])
    return {k: v * r for k, v in c.items()}


def spd6_inverse(P: np.ndarray) -> np.ndarray:
    """Inverses of symmetric positive definite 6x6 matrices (..., 6, 6), by 3x3 blocks.

    ``P = [[A, B], [B^T, D]]``: with ``W = A^-1 B`` and the Schur complement ``Z = D - B^T W``,
    ``P^-1 = [[A^-1 + W Z^-1 W^T, -W Z^-1], [-Z^-1 W^T, Z^-1]]`` (both pivots are positive definite when
    P is), the 3x3 inverses by their adjugates. Only the lower triangle of P is read. Computed entry by
    entry over the whole batch at once (each entry a contiguous array over the leading axes): for
    the thousands of states of a block of outputs this is several times faster than
    ``np.linalg.solve``, whose cost is per matrix.
    """
    shape = P.shape
    F = np.moveaxis(P, (-2, -1), (0, 1)).reshape(36, -1)      # one copy, entry-major
    e = lambda i, j: F[6 * max(i, j) + min(i, j)]
    Ai = _sym_inv3({(i, j): e(i, j) for i in range(3) for j in range(i + 1)})
    ai = lambda i, j: Ai[(i, j)] if i >= j else Ai[(j, i)]
    B = [[e(i, 3 + j) for j in range(3)] for i in range(3)]
    W = [[ai(i, 0) * B[0][j] + ai(i, 1) * B[1][j] + ai(i, 2) * B[2][j] for j in range(3)] for i in range(3)]
    Zi = _sym_inv3({(i, j): e(3 + i, 3 + j) - (B[0][i] * W[0][j] + B[1][i] * W[1][j] + B[2][i] * W[2][j])
                    for i in range(3) for j in range(i + 1)})
    zi = lambda i, j: Zi[(i, j)] if i >= j else Zi[(j, i)]
    V = [[W[i][0] * zi(0, j) + W[i][1] * zi(1, j) + W[i][2] * zi(2, j) for j in range(3)] for i in range(3)]
    out = np.empty((6, 6, F.shape[1]))
    for i in range(3):
        for j in range(i + 1):
            out[i, j] = out[j, i] = ai(i, j) + V[i][0] * W[j][0] + V[i][1] * W[j][1] + V[i][2] * W[j][2]
            out[3 + i, 3 + j] = out[3 + j, 3 + i] = zi(i, j)
        for j in range(3):
            out[i, 3 + j] = out[3 + j, i] = -V[i][j]
    return np.moveaxis(out.reshape((6, 6) + shape[:-2]), (0, 1), (-2, -1))


def interval_gains(C, Pk, P_end):
    """Smoother gains of output intervals, vectorised over any leading axes.

    Parameters
    ----------
    C, Pk : ndarray, shape (..., 6, 6)
        Lag cross-covariance and lagged covariance at the end of each interval.
    P_end : ndarray, shape (..., 6, 6)
        Filtered covariance at the end of each interval (before the bone constraints).

    Returns
    -------
    Gt : ndarray, shape (..., 6, 6)
        ``G^T = P_end^-1 C^T`` (the transposed gain, the form the backward pass uses).
    D : ndarray, shape (..., 6, 6)
        ``Pk - G C^T``: the smoothed covariance is ``D + G P^s G^T`` (symmetric up to rounding; the
        backward pass does not amplify an asymmetry and its outputs are symmetrised).
    """
    Ct = np.swapaxes(C, -1, -2)
    with np.errstate(all="ignore"):
        Gt = spd6_inverse(P_end) @ Ct
    if not np.isfinite(Gt).all():
        # A singular end covariance cannot occur with positive process noise; if it does, the
        # pseudo-inverse keeps the smoother finite.
        Gt = np.linalg.pinv(P_end, hermitian=True) @ Ct
    return Gt, Pk - C @ Gt


class Intervals:
    """The smoother's record of the output intervals: what the backward pass needs per output node,
    and nothing per sensor frame.

    Feed it, in node order, the lag-augmented moments (J, 12, 13) predicted to each output node after the
    first (:meth:`add`); they are buffered and turned into the backward step's operators a block at a
    time (:func:`interval_gains`, vectorised). Per node and joint it keeps ``G^T`` and ``D`` (float32:
    they multiply and add small corrections, see the tests), ``e = m_k - x_k-1`` (the lagged mean of node
    k-1 relative to its filtered state) and the filtered position: about 9 kB per output frame for 25
    joints.
    """

    def __init__(self, K: int, J: int, first: int, block: int = 256):
        self.K, self.J, self.first, self.block = K, J, first, block
        self.Gt = np.zeros((K, J, 6, 6), np.float32)
        self.D = np.zeros((K, J, 6, 6), np.float32)
        self.e = np.zeros((K, J, 6))
        self.xe = np.zeros((K, J, 3))
        self.m_first = np.zeros((J, 6))         # m of node first + 1: the first node's own mean
        self._buf = np.empty((block, J, 12, 13))
        self._n, self._k0 = 0, first + 1
        self._prev_xe = None                     # filtered state of the node before the buffered ones

    def add(self, prior: np.ndarray):
        """Record the moments predicted to the next node (before its constraints)."""
        if self._n == self.block:
            self._flush()
        self._buf[self._n] = prior
        self._n += 1

    def _flush(self):
        n, k0 = self._n, self._k0
        if not n:
            return
        b = self._buf[:n]
        sl = slice(k0, k0 + n)
        self.Gt[sl], self.D[sl] = interval_gains(b[..., :6, 6:12], b[..., :6, :6], b[..., 6:, 6:12])
        m, xe = b[..., :6, 12], b[..., 6:, 12]
        e = self.e[sl]
        e[1:] = m[1:] - xe[:-1]
        if self._prev_xe is None:               # node k0 - 1 is the first node: e stays 0, m kept apart
            self.m_first = m[0].copy()
        else:
            e[0] = m[0] - self._prev_xe
        self.xe[sl] = xe[..., :3]
        self._prev_xe = xe[-1].copy()
        self._n, self._k0 = 0, k0 + n

    def backward(self, x_last, P_last, out_pos, out_cov):
        """Backward pass over the nodes, writing smoothed positions and their covariances.

        Parameters
        ----------
        x_last, P_last : ndarray, shapes (J, 6), (J, 6, 6)
            Smoothed state at the last node K-1.
        out_pos : ndarray, shape (K, J, 3)
            Written for nodes first..K-1: smoothed positions, m.
        out_cov : ndarray, shape (K, J, 3, 3)
            Written likewise: smoothed position covariances, m^2 (symmetrised).

        Returns
        -------
        x_first, P_first : ndarray, shapes (J, 6), (J, 6, 6)
            The smoothed full state at the first node.

        Notes
        -----
        One step is two products of 7x7 matrices per joint: with ``d_k = x_k^s - x_k`` (the smoothed
        minus the filtered state at node k) in ``M_k = [[0, d_k^T], [d_k, P_k^s]]`` and
        ``A_k = [[1, 0], [0, G_k]]``, ``A_k M_k A_k^T = [[0, (G d)^T], [G d, G P^s G^T]]``, and adding
        ``[[0, e^T], [e, D_k]]`` gives ``M_k-1``. Only the first three rows of ``[d | P^s]`` are kept per
        node (positions); the filtered states are added back at the end.
        """
        self._flush()
        K, J, first = self.K, self.J, self.first
        M = np.zeros((J, 7, 7))
        M[:, 1:, 1:] = P_last
        M[:, 1:, 0] = M[:, 0, 1:] = x_last if K - 1 == first else x_last - self._prev_xe
        self._write(M[None], K - 1, out_pos, out_cov)
        tmp = np.empty((J, 7, 7))
        hi = K - 1
        while hi > first:
            lo = max(first, hi - self.block)        # steps k = hi .. lo + 1, giving nodes hi - 1 .. lo
            sl = slice(lo + 1, hi + 1)
            At = np.zeros((hi - lo, J, 7, 7))       # A^T, so that both products read contiguous rows
            At[:, :, 0, 0] = 1.0
            At[:, :, 1:, 1:] = self.Gt[sl]
            A = np.ascontiguousarray(np.swapaxes(At, -1, -2))
            Ms = np.zeros((hi - lo, J, 7, 7))
            Ms[:, :, 1:, 1:] = self.D[sl]
            Ms[:, :, 1:, 0] = Ms[:, :, 0, 1:] = self.e[sl]
            for i in range(hi - lo - 1, -1, -1):
                np.matmul(A[i], M, out=tmp)
                M = np.add(np.matmul(tmp, At[i]), Ms[i], out=Ms[i])
            if lo == first and K - 1 > first:
                Ms[0, :, 1:, 0] += self.m_first     # the first node's mean is absolute, not a deviation
            self._write(Ms, lo, out_pos, out_cov)
            hi = lo
        Ps = M[:, 1:, 1:]
        return M[:, 1:, 0].copy(), 0.5 * (Ps + np.swapaxes(Ps, -1, -2))

    def _write(self, Ms, lo, out_pos, out_cov):
        """Smoothed positions and symmetrised position covariances of nodes lo, lo + 1, ... from M."""
        hi = lo + len(Ms)
        out_pos[lo:hi] = Ms[:, :, 1:4, 0]
        if lo == self.first:
            out_pos[lo + 1:hi] += self.xe[lo + 1:hi]
        else:
            out_pos[lo:hi] += self.xe[lo:hi]
        P = Ms[:, :, 1:4, 1:4]
        out_cov[lo:hi] = 0.5 * (P + np.swapaxes(P, -1, -2))
