"""Bone-length constraints as nonlinear scalar pseudo-measurements through the unscented transform.

Each bone (parent p, child c) with a length L measured in the static trial gives the pseudo-measurement
``|p_c - p_p| = L`` with a small variance (``models/motion.toml``, ``[constraints]``). The filter keeps one
6x6 covariance per joint (no cross-covariances between joints), so the prior of a (parent, child) pair is
block diagonal and its 12-dimensional scaled unscented transform (van der Merwe 2004) has a simple
structure, used here instead of forming the 25 sigma points:

* the sigma points are the pair's mean and the mean moved by +-gamma times a column of the Cholesky factor
  of *one* joint, so each moves the bone vector ``d = p_c - p_p`` by ``-+gamma L_p[:3, i]`` (parent
  columns) or ``+-gamma L_c[:3, i]`` (child columns);
* the factors are lower triangular, so columns 3-5 (the velocity columns) have no position part: their
  12 sigma points have the length of the mean and only 12 lengths need computing,
  ``|d_j +- gamma l_i|^2 = |d_j|^2 + gamma^2 |l_i|^2 +- 2 gamma l_i . d_j`` (``d_j`` the bone vector seen
  from joint j, ``l_i`` the position part of its column i) - all from the Gram matrix of
  ``[L_j[:3, :3] | d_j]``;
* the predicted length is the weighted mean of those lengths, its variance the weighted spread plus the
  pseudo-measurement variance, and the cross-covariance with each joint's state is
  ``w gamma L_j[:, :3] (h+ - h-)`` (the centre point does not contribute).

This is algebraically the same as the full 12-dimensional UT on the pair (the tests check it against
filterpy's sigma points and unscented transform).

Approximations (labelled): the bones are applied sequentially in joint-disjoint batches (an edge
colouring of the skeleton tree, 4 batches for the Kinect v2 tree), each batch vectorised over its
bones; the cross-covariance the update creates between parent and child is dropped after each batch,
as the per-joint filter has no place for it. A joint in several bones is therefore corrected once per
batch, each time with its marginal covariance only.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


def bone_batches(bones: np.ndarray) -> tuple[np.ndarray, ...]:
    """Split bones into batches in which no joint appears twice (greedy edge colouring).

    Parameters
    ----------
    bones : ndarray of int, shape (B, 2)
        (parent, child) joint indices.

    Returns
    -------
    tuple of ndarray of int
        Indices into ``bones``, one array per batch, in order. For a tree the greedy colouring in the
        given order needs at most (maximum joint degree) batches when parents come before children.
    """
    bones = np.asarray(bones, dtype=int).reshape(-1, 2)
    batches: list[list[int]] = []
    used: list[set[int]] = []
    for b, (p, c) in enumerate(bones):
        for k, u in enumerate(used):
            if p not in u and c not in u:
                batches[k].append(b)
                u.update((p, c))
                break
        else:
            batches.append([b])
            used.append({int(p), int(c)})
    return tuple(np.array(b, dtype=int) for b in batches)


class BoneTerms(NamedTuple):
    """Constants of :func:`bone_update` for the 12-dimensional sigma-point weights (:func:`bone_terms`).

    Per joint of a pair, 7 lengths: the 3 ``+`` points, the 3 ``-`` points, the mean. ``gram`` maps the
    flattened 4x4 Gram matrix of ``[L[:3, :3] | d]`` to their squares; ``mix`` maps the 14 lengths of a
    pair to the predicted length (column 0: the weighted mean, the mean's slots carrying the centre point
    and the 12 velocity-column points) and to ``h+ - h-`` per column (columns 1-6: parent, child);
    ``wc`` weighs the 14 squared deviations; ``c`` is the weight times gamma of the cross-covariance.
    """

    gram: np.ndarray    # (16, 7)
    mix: np.ndarray     # (14, 7)
    wc: np.ndarray      # (14,)
    c: float


def bone_terms(w) -> BoneTerms:
    """:class:`BoneTerms` of scaled-UT weights for n = 12 (:func:`fusekin.fusion.sigma_points.merwe_weights`)."""
    if w.n != 12:
        raise ValueError(f"bone constraints need the weights of a joint pair (n = 12), got n = {w.n}")
    g = w.gamma
    gram = np.zeros((16, 7))
    for i in range(3):
        for k, sign in ((i, 1.0), (3 + i, -1.0)):
            gram[15, k] = 1.0                   # |d|^2
            gram[5 * i, k] = g * g              # |l_i|^2
            gram[4 * i + 3, k] = 2.0 * sign * g  # l_i . d
    gram[15, 6] = 1.0
    wi = w.Wm[1]                                # every non-centre point has this weight (Wm = Wc there)
    wm = np.tile(np.r_[np.full(6, wi), 0.5 * w.Wm[0] + 6 * wi], 2)
    wc = np.tile(np.r_[np.full(6, wi), 0.5 * w.Wc[0] + 6 * wi], 2)
    mix = np.zeros((14, 7))
    mix[:, 0] = wm
    for j in range(2):
        for i in range(3):
            mix[7 * j + i, 1 + 3 * j + i] = 1.0
            mix[7 * j + 3 + i, 1 + 3 * j + i] = -1.0
    return BoneTerms(gram, mix, wc, float(wi * g))


def bone_update(G, L, length, var, terms: BoneTerms):
    """Unscented update of (parent, child) joint pairs with the pseudo-measurement ``|p_c - p_p| = L``.

    Parameters
    ----------
    G : ndarray, shape (B, 2, 6, 7)
        Moment matrices ``[P | x]`` (m, m/s) of each bone's parent (index 0) and child (index 1).
    L : ndarray, shape (B, 2, 6, 6)
        Lower Cholesky factors of their covariances ``G[..., :6]``.
    length : ndarray, shape (B,)
        Bone lengths, m.
    var : float
        Pseudo-measurement variance, m^2.
    terms : BoneTerms
        For the scaled-UT weights of n = 12.

    Returns
    -------
    delta : ndarray, shape (B, 2, 6, 7)
        Corrections of the moment matrices: ``[-pxz pxz^T / S | pxz (L - zbar) / S]`` per joint, the
        marginal (rank 1) covariance correction and the mean correction.
    residual : ndarray, shape (B,)
        ``L`` minus the predicted length ``zbar``, m.
    """
    B = G.shape[0]
    xp = G[:, :, :3, 6]
    dj = xp - xp[:, ::-1]                                              # bone vector seen from each joint
    Y = np.concatenate([L[:, :, :3, :3], dj[..., None]], axis=3)       # (B, 2, 3, 4)
    h = np.sqrt((np.swapaxes(Y, 2, 3) @ Y).reshape(B, 2, 16) @ terms.gram).reshape(B, 14)
    zv = h @ terms.mix                                                 # zbar, h+ - h- per column
    zbar = zv[:, 0]
    dev = h - zbar[:, None]
    k = terms.c / ((dev * dev) @ terms.wc + var)                       # c / S
    residual = length - zbar
    a = L[:, :, :, :3] @ zv[:, 1:].reshape(B, 2, 3, 1)                # Cov[x_j, z] / c, (B, 2, 6, 1)
    coef = np.empty((B, 2, 7))
    coef[:, :, :6] = a[..., 0] * (-terms.c * k)[:, None, None]
    coef[:, :, 6] = (residual * k)[:, None]
    return a * coef[:, :, None, :], residual
