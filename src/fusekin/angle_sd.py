"""Each joint angle's standard deviation: the joints' covariance propagated through any
joints -> segment frames -> joint angles function by an unscented transform, frame by frame.

The transform (Julier & Uhlmann 2004, "Unscented filtering and nonlinear estimation", Proc. IEEE 92(3),
401-422; their symmetric sigma-point set):

* Sigma points: the centre (the joints themselves) and, for every joint j and every principal direction
  k of its 3 x 3 covariance C_j = sum_k w_k v_k v_k^T, the two points that move joint j alone by
  ``+- sqrt(n + kappa) sqrt(w_k) v_k``. Moving one joint at a time is the symmetric set of the full
  (3J)-dimensional state because the covariance is **block diagonal**: the fused joints have no
  cross-covariance between joints (fusekin's filter keeps each joint's own covariance only: its
  bone-length pseudo-measurements couple joints, but their cross-covariances are not kept), so a square
  root of the full covariance
  is made of the joints' own square roots. That no cross-joint correlation exists is the filter's own
  assumption, not a property of the body, and it is inherited here.
* Parameters: ``n + kappa = 3``, Julier & Uhlmann's heuristic for Gaussian inputs (it matches the
  Gaussian's fourth moment along every sigma direction): the points sit at +-sqrt(3) sd of each
  joint's principal axes, each with weight ``1 / (2 (n + kappa)) = 1/6``. With n = 3J, kappa is
  negative and the centre's weight ``kappa / (n + kappa)`` too; the
  variance is therefore taken about the centre point's image, the modified form Julier & Uhlmann give
  for negative kappa (Julier, Uhlmann & Durrant-Whyte 2000, "A new method for the nonlinear
  transformation of means and covariances in filters and estimators", IEEE TAC 45(3)), which is never
  negative. The reported angle stays the centre point's (the method's own angle); only its sd comes
  from here.
* Assumed: Gaussian joint errors with the given covariance (what the filter assumes), no correlation
  between joints, none over time (the sd is per frame; it says nothing about how errors of
  neighbouring frames correlate).

Angle wrapping: each sigma point's angle is compared with the centre's as the difference wrapped to
[-180, 180) degrees, so an angle near +-180 whose sigma points fall on both sides of the cut has a small
sd, not one near 360.

For a linear function the transform is exact (variance a^T C a, whatever kappa): the tests check that,
a Monte-Carlo propagation on a synthetic skeleton, zero covariance and the wrapping.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: n + kappa of the symmetric sigma set (Julier & Uhlmann 2004: 3 for Gaussian inputs).
N_PLUS_KAPPA = 3.0


def joint_sqrt(joint_cov) -> np.ndarray:
    """Symmetric square-root columns of each joint's covariance: ``S[..., :, k] = sqrt(w_k) v_k``.

    Parameters
    ----------
    joint_cov : array_like, shape (..., 3, 3)
        Covariances, m^2 (symmetrised; negative eigenvalues from rounding are clipped to zero).

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``S S^T = C``; NaN where the covariance has a non-finite entry.
    """
    C = np.asarray(joint_cov, dtype=float)
    bad = ~np.isfinite(C).all(axis=(-2, -1))
    C = np.where(bad[..., None, None], 0.0, 0.5 * (C + np.swapaxes(C, -1, -2)))
    w, V = np.linalg.eigh(C)
    S = V * np.sqrt(np.maximum(w, 0.0))[..., None, :]
    S[bad] = np.nan
    return S


def sigma_offsets(joint_cov, joints_used=None) -> tuple[np.ndarray, np.ndarray]:
    """The non-centre sigma points as (joint, displacement) pairs, per frame.

    Parameters
    ----------
    joint_cov : array_like, shape (T, J, 3, 3)
        Block-diagonal joint covariance, m^2.
    joints_used : sequence of int, optional
        The joints whose uncertainty the angles depend on (default all J): the others' sigma points
        would reproduce the centre's angles exactly, so leaving them out changes nothing but the time.

    Returns
    -------
    joint : ndarray of int, shape (P,)
        The joint each sigma point moves (P = 6 per used joint: 3 directions, two signs).
    delta : ndarray, shape (T, P, 3)
        Its displacement, m: ``+- sqrt(N_PLUS_KAPPA) S[:, j, :, k]``.
    """
    C = np.asarray(joint_cov, dtype=float)
    used = np.arange(C.shape[1]) if joints_used is None else np.asarray(joints_used, dtype=int)
    S = np.sqrt(N_PLUS_KAPPA) * joint_sqrt(C[:, used])         # (T, U, 3, 3), columns = directions
    cols = np.swapaxes(S, -1, -2)                                # (T, U, k, 3)
    delta = np.concatenate([cols, -cols], axis=2).reshape(C.shape[0], -1, 3)   # (T, U*6, 3)
    return np.repeat(used, 6), delta


def wrap_deg(d) -> np.ndarray:
    """Angle differences wrapped to [-180, 180) degrees."""
    return (np.asarray(d, dtype=float) + 180.0) % 360.0 - 180.0


def _sigma_angles(joints, joint, delta, angles_of, memoryless: bool, block: int) -> np.ndarray:
    """Angles of every sigma point, (P, T, A, 3): the sigma point's joints as a time series each."""
    T, P = joints.shape[0], joint.shape[0]
    t_idx = np.arange(T)
    out = None
    if memoryless:
        # frames independent: many sigma points' series in one call, each contiguous in time
        per_call = max(1, block // max(T, 1))
        for p0 in range(0, P, per_call):
            ps = range(p0, min(P, p0 + per_call))
            batch = np.repeat(joints[None], len(ps), axis=0)                  # (b, T, J, 3)
            for b, p in enumerate(ps):
                batch[b, t_idx, joint[p]] += delta[:, p]
            a = np.asarray(angles_of(batch.reshape((-1,) + joints.shape[1:])), dtype=float)
            a = a.reshape((len(ps), T) + a.shape[1:])
            if out is None:
                out = np.empty((P,) + a.shape[1:])
            out[p0:p0 + len(ps)] = a
        return out
    for p in range(P):
        x = joints.copy()
        x[t_idx, joint[p]] += delta[:, p]
        a = np.asarray(angles_of(x), dtype=float)
        if out is None:
            out = np.empty((P,) + a.shape)
        out[p] = a
    return out


def angle_sd(joints, joint_cov, angles_of: Callable[[np.ndarray], np.ndarray], joints_used=None,
             memoryless: bool = False, block: int = 20000) -> np.ndarray:
    """The 1-sigma uncertainty of every angle, by the unscented transform of the module docstring.

    Parameters
    ----------
    joints : array_like, shape (T, J, 3)
        Joint positions, m (the centre sigma point), time on axis 0.
    joint_cov : array_like, shape (T, J, 3, 3)
        Each joint's position covariance, m^2; joints are taken as uncorrelated (block diagonal).
    angles_of : callable
        ``angles_of(x)`` with x (N, J, 3) gives the angles (N, A, 3), degrees: the same joints ->
        segment frames -> angles path as the angles themselves (e.g. :func:`fusekin.frames.kinect.
        kinect_segment_frames` then :func:`fusekin.angles.joint_angles`). Unwrapping over N is harmless
        (differences are wrapped).
    joints_used : sequence of int, optional
        See :func:`sigma_offsets`.
    memoryless : bool
        Whether ``angles_of`` treats every frame on its own (TP, the memoryless axis-only rules): then
        the sigma points are evaluated in batches of about ``block`` frames. Otherwise (a function that
        carries state over time, e.g. ``continuous=True``) each sigma point is evaluated as a whole
        T-frame series, its displacement applied at every frame.
    block : int
        Frames per call in the memoryless case (memory: ``block * J * 3`` floats).

    Returns
    -------
    ndarray, shape (T, A, 3)
        Standard deviation, degrees. NaN where the centre angle is NaN, or where a joint the angle
        depends on has a non-finite covariance; 0 where the covariance is zero.

    Examples
    --------
    The angle of a 2-D vector from joint 0 to joint 1 (1 m long, joint 1 with 1 cm isotropic sd): the sd
    is 0.01 rad whichever direction the vector points:

    >>> import numpy as np
    >>> f = lambda x: np.degrees(np.arctan2(*(x[:, 1] - x[:, 0])[:, [1, 0]].T))[:, None, None] * [1, 1, 1]
    >>> j = np.array([[[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [-1, 0, 0]]], float)   # 0 and 180 degrees
    >>> C = np.zeros((2, 2, 3, 3)); C[:, 1] = 1e-4 * np.eye(3)
    >>> np.round(angle_sd(j, C, f, memoryless=True)[:, 0, 0], 3)
    array([0.573, 0.573])
    """
    joints = np.asarray(joints, dtype=float)
    C = np.asarray(joint_cov, dtype=float)
    if joints.ndim != 3 or joints.shape[-1] != 3 or C.shape != joints.shape + (3,):
        raise ValueError(f"joints (T, J, 3) and joint_cov (T, J, 3, 3) expected, got {joints.shape} "
                         f"and {C.shape}")
    centre = np.asarray(angles_of(joints), dtype=float)
    joint, delta = sigma_offsets(C, joints_used)
    if joint.size == 0 or joints.shape[0] == 0:
        return np.where(np.isfinite(centre), 0.0, np.nan)
    # a joint without a finite covariance is probed by a 1 mm move: the angles it changes get NaN
    bad = ~np.isfinite(delta).all(axis=-1)                                # (T, P)
    probe = np.tile(1e-3 * np.concatenate([np.eye(3), -np.eye(3)]), (joint.size // 6, 1))   # (P, 3)
    delta = np.where(bad[..., None], probe[None], delta)
    ang = _sigma_angles(joints, joint, delta, angles_of, memoryless, block)    # (P, T, A, 3)
    with np.errstate(invalid="ignore"):
        d = wrap_deg(ang - centre[None])
    bad = bad.T[:, :, None, None]
    poisoned = (bad & ~(np.abs(d) <= 1e-9)).any(axis=0)
    var = np.sum(np.where(bad, 0.0, d) ** 2, axis=0) / (2.0 * N_PLUS_KAPPA)
    var[poisoned] = np.nan
    return np.sqrt(var)


__all__ = ["N_PLUS_KAPPA", "angle_sd", "joint_sqrt", "sigma_offsets", "wrap_deg"]
