"""Geometric visibility of the joints from each sensor, on the filter's current estimate.

The body is a set of capsules around the Kinect bones (radii in ``models/noise/kinect_v2.toml``). A joint
whose line of sight from a sensor's optical centre passes through the capsule of a segment it does not
belong to is occluded for that sensor, whatever the sensor's TrackingState says; the noise model then
inflates that joint's variance.

The test is the one of :func:`fusekin.geometry.sight_blocked` (clamped segment-segment distance, Ericson
2005, Real-Time Collision Detection, sec. 5.1.9; the sight segment shortened by ``margin`` at the joint),
specialised for the filter's hot path: every line of sight of a sensor starts at the same eye, and the
squared distance is expanded in the dot products of the two segments' vectors; compiled
(:func:`fusekin.fusion.kernels.occluded`), with an early exit at the first blocking capsule. The tests
check it against the generic routine.
"""
from __future__ import annotations

import numpy as np

from fusekin.fusion import kernels as _k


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
    return _k.occluded(np.ascontiguousarray(eyes, dtype=float).reshape(-1, 3),
                       np.ascontiguousarray(positions, dtype=float),
                       np.ascontiguousarray(capsule_bones, dtype=np.int64).reshape(-1, 2),
                       np.ascontiguousarray(radii, dtype=float), np.ascontiguousarray(exclude, dtype=bool),
                       float(margin))
