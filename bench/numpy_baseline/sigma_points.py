"""Sigma points and the scaled unscented transform, batched over joints (no Python loop over joints or
sigma points).

Two users:

* the filter's one nonlinear model, the bone-length pseudo-measurements (:mod:`.constraints`), takes
  its sigma-point weights (:func:`merwe_weights`) and the Cholesky factors of the joints' covariances
  (:func:`guarded_cholesky`) from here;
* the unscented predict and update of the linear models (:func:`ukf_predict`, :func:`ukf_update` with
  the camera-space measurement function :func:`camera_hx`) are the reference the tests check the
  filter's closed form (:mod:`.moments`) against, and against filterpy 2.0.0: the unscented transform
  of a linear map is exact (Julier & Uhlmann 2004, "Unscented filtering and nonlinear estimation",
  Proc. IEEE 92(3), sec. IV), so the filter itself never draws sigma points for them.

Weights and sigma-point order are those of filterpy's ``MerweScaledSigmaPoints`` (van der Merwe 2004;
Julier 2002).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np


class SigmaWeights(NamedTuple):
    """Weights of the scaled unscented transform for dimension ``n`` (van der Merwe 2004; Julier 2002).

    ``lambda = alpha^2 (n + kappa) - n``, ``gamma = sqrt(n + lambda)``; ``Wm`` and ``Wc`` have 2n + 1
    entries in the order centre, +columns, -columns (as filterpy's ``MerweScaledSigmaPoints``).
    ``pattern`` is the (2n + 1, n) matrix ``gamma [0; I; -I]``: the sigma-point offsets are
    ``pattern @ L^T`` for a Cholesky factor L.
    """

    n: int
    gamma: float
    Wm: np.ndarray
    Wc: np.ndarray
    pattern: np.ndarray


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> SigmaWeights:
    """Scaled unscented transform weights (van der Merwe 2004; Julier 2002), see :class:`SigmaWeights`."""
    lam = alpha ** 2 * (n + kappa) - n
    if n + lam <= 0:
        raise ValueError(f"sigma-point parameters give n + lambda = {n + lam} <= 0")
    Wm = np.full(2 * n + 1, 0.5 / (n + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + 1.0 - alpha ** 2 + beta
    gamma = float(np.sqrt(n + lam))
    pattern = gamma * np.concatenate([np.zeros((1, n)), np.eye(n), -np.eye(n)])
    return SigmaWeights(n, gamma, Wm, Wc, pattern)


def repair_covariance(P: np.ndarray, floor: float) -> np.ndarray:
    """Nearest symmetric matrix with eigenvalues at least ``floor`` (batched, shape (..., n, n)).

    Non-finite entries (which the filter never produces) are replaced by zeros first, so that the
    repair itself cannot fail.
    """
    P = np.where(np.isfinite(P), P, 0.0)
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    w, V = np.linalg.eigh(P)
    w = np.maximum(w, floor)
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


def guarded_cholesky(P: np.ndarray, floor: float) -> np.ndarray:
    """Lower Cholesky factors of a batch of covariances, repairing any that is not positive definite.

    Parameters
    ----------
    P : ndarray, shape (..., n, n)
    floor : float
        Eigenvalue floor used by :func:`repair_covariance` when a factorisation fails.

    Returns
    -------
    ndarray, shape (..., n, n)
        ``L`` with ``L L^T = P`` (or the repaired P).
    """
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return np.linalg.cholesky(repair_covariance(P, floor))


def sigma_offsets(L: np.ndarray, w: SigmaWeights) -> np.ndarray:
    """Sigma-point offsets ``[0, +gamma L[:, i], -gamma L[:, i]]`` for a batch of Cholesky factors.

    Parameters
    ----------
    L : ndarray, shape (B, n, n)
        Lower Cholesky factors of the covariances.
    w : SigmaWeights

    Returns
    -------
    ndarray, shape (B, 2n + 1, n)
        Add the means ``x[:, None, :]`` to get the sigma points (filterpy's order: centre, then
        ``x + gamma L[:, i]`` for i = 0..n-1, then ``x - gamma L[:, i]``).
    """
    return w.pattern @ np.swapaxes(L, -1, -2)


def unscented_transform(sig: np.ndarray, w: SigmaWeights, noise: np.ndarray | None = None):
    """Weighted mean and covariance of transformed sigma points.

    Parameters
    ----------
    sig : ndarray, shape (B, 2n + 1, m)
    w : SigmaWeights
    noise : ndarray, shape (B, m, m), optional
        Added to the covariance.

    Returns
    -------
    mean : ndarray, shape (B, m)
    cov : ndarray, shape (B, m, m)
    dev : ndarray, shape (B, 2n + 1, m)
        ``sig - mean``.
    """
    mean = w.Wm @ sig
    dev = sig - mean[..., None, :]
    cov = (np.swapaxes(dev, -1, -2) * w.Wc) @ dev
    if noise is not None:
        cov += noise
    return mean, cov, dev


def ukf_predict(x, P, F, Q, w: SigmaWeights, floor: float):
    """UKF prediction through a transition applied to the sigma points, batched over joints.

    Parameters
    ----------
    x : ndarray, shape (J, 6)
    P : ndarray, shape (J, 6, 6)
    F : ndarray, shape (6, 6)
        The constant-velocity transition for the step (:func:`fusekin.fusion.motion.transition`),
        applied to every sigma point.
    Q : ndarray, shape (J, 6, 6)
        Process noise for the step (:func:`fusekin.fusion.motion.process_noise`).
    w : SigmaWeights
        For n = 6.
    floor : float
        Eigenvalue floor of the guarded Cholesky.

    Returns
    -------
    x_pred, P_pred : ndarrays, shapes (J, 6), (J, 6, 6)
    """
    sig = (x[:, None, :] + sigma_offsets(guarded_cholesky(P, floor), w)) @ F.T
    mean, cov, _ = unscented_transform(sig, w, Q)
    return mean, cov


class UpdateResult(NamedTuple):
    """What :func:`ukf_update` computes, per joint: posterior, innovation and its statistics."""

    x: np.ndarray         # (J, 6) posterior mean (the prior where not accepted)
    P: np.ndarray         # (J, 6, 6) posterior covariance, symmetrised (the prior where not accepted)
    y: np.ndarray         # (J, m) innovation z - z_pred
    Sinv: np.ndarray      # (J, m, m) inverse innovation covariance
    Pxz: np.ndarray       # (J, 6, m) state-measurement cross-covariance
    d2: np.ndarray        # (J,) squared Mahalanobis distance y^T S^-1 y
    accepted: np.ndarray  # (J,) bool


def ukf_update(x, P, z, R, hx: Callable[[np.ndarray], np.ndarray], w: SigmaWeights, floor: float,
               usable=None, gate_d2: float = np.inf) -> UpdateResult:
    """UKF measurement update with a chi-square validation gate, batched over joints.

    The sigma points are redrawn from the prior (as filterpy 2.0.0 does after its prediction).

    Parameters
    ----------
    x : ndarray, shape (J, 6)
    P : ndarray, shape (J, 6, 6)
    z : ndarray, shape (J, m)
        Measurements; must be finite where ``usable``.
    R : ndarray, shape (J, m, m)
        Measurement noise covariances.
    hx : callable
        Measurement function on sigma points, (J, 2n + 1, 6) -> (J, 2n + 1, m).
    w : SigmaWeights
    floor : float
        Eigenvalue floor of the guarded Cholesky.
    usable : ndarray of bool, shape (J,), optional
        Joints that have a measurement (default all).
    gate_d2 : float
        A measurement with ``y^T S^-1 y > gate_d2`` is rejected.

    Returns
    -------
    UpdateResult
        Accepted joints get ``x + K y`` and ``P - K Pxz^T`` (= ``P - K S K^T``), ``K = Pxz S^-1``;
        the others keep the prior. ``d2`` is 0 where not usable.
    """
    dx = sigma_offsets(guarded_cholesky(P, floor), w)
    zp, S, dz = unscented_transform(hx(x[:, None, :] + dx), w, R)
    Pxz = (np.swapaxes(dx, -1, -2) * w.Wc) @ dz
    Sinv = np.linalg.inv(S)
    y = z - zp
    if usable is not None:
        y *= usable[:, None]        # unusable joints: finite placeholder, never applied
    Sy = Sinv @ y[..., None]
    d2 = (y[:, None, :] @ Sy)[:, 0, 0]
    acc = d2 <= gate_d2
    if usable is not None:
        acc &= usable
    K = (Pxz @ Sinv) * acc[:, None, None]
    Pn = P - K @ np.swapaxes(Pxz, -1, -2)
    xn = x + (Pxz @ Sy)[..., 0] * acc[:, None]
    return UpdateResult(xn, 0.5 * (Pn + np.swapaxes(Pn, -1, -2)), y, Sinv, Pxz, d2, acc)


def camera_hx(R: np.ndarray, t: np.ndarray):
    """The measurement function of a sensor for :func:`ukf_update`: lab ``[p, v]`` of sigma points
    (..., 6) -> camera ``R^T (p - t)`` (..., 3). Affine, so the filter applies it in closed form
    (:func:`fusekin.fusion.moments.update_moments`); this form is the unscented reference the tests
    compare with."""
    H = np.zeros((6, 3))
    H[:3] = R                       # [p, v] @ H = p @ R = (R^T p)^T
    offset = t @ R

    def hx(sig):
        return sig @ H - offset
    return hx
