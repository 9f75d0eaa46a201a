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

from fusekin.fusion import kernels as _k
from fusekin.fusion.moments import moments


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
    wm: np.ndarray      # (14,) mix[:, 0], contiguous (what the kernel reads)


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
    return BoneTerms(gram, mix, wc, float(wi * g), np.ascontiguousarray(mix[:, 0]))


def apply_bones(PX6, pairs, lengths, var: float, floor: float, terms: BoneTerms):
    """Unscented updates of joints' moments with the pseudo-measurements ``|p_c - p_p| = L``, bone after
    bone in the order given (compiled: :func:`fusekin.fusion.kernels.bones`).

    Parameters
    ----------
    PX6 : ndarray, shape (J, 6, 7)
        Moment matrices ``[P | x]`` (m, m/s).
    pairs : ndarray of int, shape (B, 2)
        (parent, child) of each bone, the joint-disjoint batches of :func:`bone_batches` one after the
        other (within a batch the order does not matter: no joint is in two of its bones).
    lengths : ndarray, shape (B,)
        Bone lengths, m.
    var : float
        Pseudo-measurement variance, m^2.
    floor : float
        Eigenvalue floor of the Cholesky factor of a covariance that is not positive definite
        (:func:`fusekin.fusion.sigma_points.guarded_cholesky`, applied to that joint alone).
    terms : BoneTerms
        For the scaled-UT weights of n = 12.

    Returns
    -------
    PX6 : ndarray, shape (J, 6, 7)
        New moments: per bone and joint of the pair, ``+ [-pxz pxz^T / S | pxz (L - zbar) / S]``, the
        marginal (rank 1) covariance correction and the mean correction, with
        ``pxz = w gamma L_j[:, :3] (h+ - h-)`` and ``S`` the weighted spread of the 14 distinct lengths
        plus ``var`` (module docstring).
    residual : ndarray, shape (B,)
        ``L`` minus the predicted length ``zbar``, m, of each bone before its update.
    """
    return _k.bones(np.ascontiguousarray(PX6, dtype=float), np.ascontiguousarray(pairs, dtype=np.int64),
                    np.ascontiguousarray(lengths, dtype=float), float(var), float(floor), terms.gram, terms.wm,
                    terms.wc, terms.c)


def bone_update(G, length, var, terms: BoneTerms, floor: float = 1e-12):
    """:func:`apply_bones` on (parent, child) pairs given apart: ``G`` (B, 2, 6, 7) the moment matrices of
    each bone's parent (index 0) and child (index 1), ``length`` (B,); returns the corrections
    ``delta`` (B, 2, 6, 7) and the residuals (B,)."""
    B = G.shape[0]
    PX6 = np.ascontiguousarray(G, dtype=float).reshape(2 * B, 6, 7)
    out, residual = apply_bones(PX6, np.arange(2 * B).reshape(B, 2), length, var, floor, terms)
    return (out - PX6).reshape(G.shape), residual


def constrain_moments(PX6: np.ndarray, model) -> np.ndarray:
    """Apply the bone-length pseudo-measurements to moment matrices ``[P | x]`` (J, 6, 7), in the
    joint-disjoint batches of a :class:`fusekin.fusion.ukf.FilterModel`; returns a new array."""
    if not len(model.bones):
        return PX6.copy()
    mm = model.params.motion
    return apply_bones(PX6, model.bone_pairs, model.bone_len, mm.bone_length_sd ** 2, mm.variance_floor,
                            model.bone_terms)[0]


def apply_constraints(x: np.ndarray, P: np.ndarray, model):
    """Apply the bone-length pseudo-measurements in their joint-disjoint batches.

    Parameters
    ----------
    x : ndarray, shape (J, 6)
    P : ndarray, shape (J, 6, 6)
    model : fusekin.fusion.ukf.FilterModel

    Returns
    -------
    x, P : new arrays, same shapes.
    """
    PX6 = constrain_moments(moments(x, P), model)
    return PX6[:, :, 6].copy(), PX6[:, :, :6].copy()
