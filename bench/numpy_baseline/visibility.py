"""Geometric visibility of the joints from each sensor, on the filter's current estimate.

The body is a set of capsules around the Kinect bones (radii in ``models/noise/kinect_v2.toml``). A joint
whose line of sight from a sensor's optical centre passes through the capsule of a segment it does not
belong to is occluded for that sensor, whatever the sensor's TrackingState says; the noise model then
inflates that joint's variance.

The test is the one of :func:`fusekin.geometry.sight_blocked` (clamped segment-segment distance, Ericson
2005, Real-Time Collision Detection, sec. 5.1.9; the sight segment shortened by ``margin`` at the joint),
specialised for the filter's hot path: every line of sight of a sensor starts at the same eye, so all the
dot products come from two matrix products and the squared distance is expanded in them, with no
per-pair vector arithmetic. The tests check it against the generic routine.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-18


def capsule_exclusion(capsule_bones: np.ndarray, n_joints: int) -> np.ndarray:
    """Which capsules each joint belongs to (and so cannot be hidden by).

    Parameters
    ----------
    capsule_bones : ndarray of int, shape (C, 2)
        Joint indices of each capsule's end points.
    n_joints : int

    Returns
    -------
    ndarray of bool, shape (n_joints, C)
        ``True`` where joint j is an end point of capsule c.
    """
    capsule_bones = np.asarray(capsule_bones, dtype=int).reshape(-1, 2)
    j = np.arange(n_joints)[:, None]
    return (capsule_bones[None, :, 0] == j) | (capsule_bones[None, :, 1] == j)


def occluded_joints(eyes, positions, capsule_bones, radii, exclude, margin) -> np.ndarray:
    """Joints hidden from each sensor by the capsules of the other body segments.

    Parameters
    ----------
    eyes : array_like, shape (S, 3)
        Optical centre of each sensor in lab space, m (the translation of the sensor's pose).
    positions : array_like, shape (J, 3)
        Current joint estimates in lab space, m.
    capsule_bones : ndarray of int, shape (C, 2)
        Capsule end points as joint indices.
    radii : array_like, shape (C,)
        Capsule radii, m.
    exclude : ndarray of bool, shape (J, C)
        Capsules a joint is not tested against (:func:`capsule_exclusion`).
    margin : float
        Metres removed from the joint end of each line of sight.

    Returns
    -------
    ndarray of bool, shape (S, J)
        ``True`` where the line of sight from sensor s to joint j passes within a capsule's radius of
        its axis; capsules that contain the joint itself are skipped.
    """
    eyes = np.asarray(eyes, dtype=float).reshape(-1, 3)
    pos = np.asarray(positions, dtype=float)
    capsule_bones = np.asarray(capsule_bones)
    radii = np.asarray(radii, dtype=float)
    r2 = radii * radii
    qa = pos[capsule_bones[:, 0]]                            # (C, 3)
    d2 = pos[capsule_bones[:, 1]] - qa                       # capsule axes (C, 3)
    e = np.maximum((d2 * d2).sum(axis=1), _EPS)              # (C,); a zero-length axis has b = f = 0
    # A joint inside a capsule lies within that body part (a hip inside the pelvis, the neck inside
    # the trunk): that capsule cannot hide it, as in the simulator's occlusion model. Without this the
    # trunk joints were flagged occluded almost always (precision 0.13 against the simulator's truth).
    # Same expansion as below: |w - u d2|^2 = |w|^2 - 2 u (w.d2) + u^2 |d2|^2, w = p - qa.
    pq = pos @ qa.T                                          # (J, C)
    pp = (pos * pos).sum(axis=1)[:, None]
    qq = (qa * qa).sum(axis=1)
    wd = pos @ d2.T - (qa * d2).sum(axis=1)                  # (J, C) w.d2
    u = np.minimum(np.maximum(wd / e, 0.0), 1.0)
    inside = (pp - 2.0 * pq + qq) - u * (2.0 * wd - u * e) < r2
    skip = np.asarray(exclude, dtype=bool) | inside           # (J, C)

    ray = pos[None, :, :] - eyes[:, None, :]                 # (S, J, 3)
    length = np.sqrt((ray * ray).sum(axis=-1))
    kept = np.maximum(length - margin, 0.0)                  # length of the shortened sight segment
    d1 = ray * (kept / np.maximum(length, _EPS))[..., None]
    r = eyes[:, None, :] - qa[None, :, :]                    # (S, C, 3)
    a = np.maximum(kept * kept, _EPS)[:, :, None]            # |d1|^2, (S, J, 1)
    f = (r * d2).sum(axis=-1)[:, None, :]                    # (S, 1, C)
    rr = (r * r).sum(axis=-1)[:, None, :]                    # (S, 1, C)
    c = d1 @ r.transpose(0, 2, 1)                            # (S, J, C)
    b = d1 @ d2.T                                            # (S, J, C)
    # Parallel segments (denom ~ 0): any s in [0, 1] is a valid start (Ericson 2005, 5.1.9), so the
    # floor on denom only has to keep the quotient finite.
    s = np.minimum(np.maximum((b * f - c * e) / np.maximum(a * e - b * b, _EPS), 0.0), 1.0)
    t = (b * s + f) / e
    t_cl = np.minimum(np.maximum(t, 0.0), 1.0)
    # t outside [0, 1]: clamp it and take the s closest to the clamped point.
    s = np.where(t_cl != t, np.minimum(np.maximum((t_cl * b - c) / a, 0.0), 1.0), s)
    # |r + s d1 - t d2|^2 expanded in the dot products already at hand.
    dist2 = rr + s * (s * a + 2.0 * (c - t_cl * b)) + t_cl * (t_cl * e - 2.0 * f)
    return ((dist2 < r2) & ~skip).any(axis=-1)
