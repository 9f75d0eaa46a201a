"""The filter's closed-form algebra on moment matrices: the Kalman predict and update of
:func:`fusekin.fusion.ukf.step`, batched over joints.

A joint's Gaussian is kept as its *moment matrix* ``PX = [P | x]``, shape (J, 6, 7) for the state
``[p, v]`` (lab m, m/s), or, while the offline smoother needs it, the lag-augmented (J, 12, 13)
``[[Pk, C, m], [C^T, P, x]]`` of :mod:`.smoother`; there are no cross-covariances between joints.

The motion model (constant velocity, :mod:`.motion`) and the measurement function (lab position into a
sensor's camera space, an affine map, moved into lab space by :func:`fusekin.fusion.noise.lab_measurements`)
are linear, so their unscented transform is exact: it returns the linear Kalman predict and update
(Julier & Uhlmann 2004, "Unscented filtering and nonlinear estimation", Proc. IEEE 92(3), sec. IV: the
UT captures the mean and covariance of any linear map exactly). This module computes them in closed form
(compiled kernels, :mod:`.kernels`: a few products of the moment matrix per joint, the 3x3 innovation
covariances inverted by their adjugate), which gives the numbers of the textbook UKF as filterpy 2.0.0 implements it (the
tests check it against the batched UT of :mod:`.sigma_points` and the whole filter against filterpy).
What is *not* here: where the measurement noise comes from (:mod:`.noise`), the bone constraints
(:mod:`.constraints`), the filter's events and state (:mod:`.ukf`).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fusekin.fusion import kernels as _k


def moments(x: np.ndarray, P: np.ndarray, lag: bool = False) -> np.ndarray:
    """Moment matrices of per-joint Gaussians.

    Parameters
    ----------
    x : ndarray, shape (J, 6)
    P : ndarray, shape (J, 6, 6)
        Read from its lower triangle (the result is exactly symmetric).
    lag : bool
        Also start the smoother's lag augmentation at this state.

    Returns
    -------
    ndarray, shape (J, 6, 7) ``[P | x]``, or with ``lag`` (J, 12, 13) ``[[P, P, x], [P, P, x]]``: the
    lagged copy of the state equals the state, and so does their cross-covariance.
    """
    return node_moments(np.concatenate([P, x[:, :, None]], axis=2), lag)


def _node_index(r: int, lag: bool) -> np.ndarray:
    # Flat indices into (r, r + 1) moment matrices whose last 6 rows hold the current [P | x]: the
    # symmetric [P | x] (lower triangle of P), twice over with the lag.
    o = r - 6
    m = 12 if lag else 6
    idx = np.empty((m, m + 1), dtype=np.intp)
    for a in range(m):
        i = a % 6
        for b in range(m + 1):
            src = (o + i, r) if b == m else (o + max(i, b % 6), o + min(i, b % 6))
            idx[a, b] = src[0] * (r + 1) + src[1]
    return idx


_NODE_INDEX = {(r, lag): _node_index(r, lag) for r in (6, 12) for lag in (False, True)}


def node_index(r: int, lag: bool) -> np.ndarray:
    """The gather table of :func:`node_moments` for (J, r, r + 1) moments (what
    :func:`fusekin.fusion.kernels.tick` takes)."""
    return _NODE_INDEX[(r, lag)]


def node_moments(PX: np.ndarray, lag: bool) -> np.ndarray:
    """The moments a tick leaves: the current state of ``PX`` (J, r, r + 1) (its last 6 rows), with P
    symmetrised from its lower triangle, as ``[P | x]`` (J, 6, 7) or with the lag restarted (J, 12, 13).

    One gather: the symmetrisation costs nothing extra, and it keeps the rounding asymmetry of the
    predictions from accumulating over a session (the updates, whose innovation inverse reads a lower
    triangle too, do not amplify it).
    """
    return _k.gather(np.ascontiguousarray(PX), _NODE_INDEX[(PX.shape[1], lag)])


class Predictor(NamedTuple):
    """Constants of :func:`predict_moments` for one state layout (build with :func:`make_predictor`):
    the rows of the moment matrices (6, or 12 with the lag) and the process noise intensity per joint
    (the CWNA noise of :func:`.motion.process_noise_terms`, m^2 s^-3)."""

    n: int
    q: np.ndarray       # (J,) float64, contiguous


def make_predictor(q: np.ndarray, lag: bool) -> Predictor:
    """:class:`Predictor` for process noise intensities ``q`` (J,) and the plain or lag-augmented state."""
    return Predictor(12 if lag else 6, np.ascontiguousarray(q, dtype=float))


def predict_moments(PX: np.ndarray, dt: float, pred: Predictor) -> np.ndarray:
    """Constant-velocity prediction of moment matrices over ``dt`` seconds (closed form).

    Parameters
    ----------
    PX : ndarray, shape (J, n, n + 1)
        ``[P | x]`` (n = 6), or the lag-augmented moments (n = 12, the current state in the last 6 rows).
    dt : float
        Seconds, >= 0.
    pred : Predictor

    Returns
    -------
    ndarray, shape (J, n, n + 1)
        ``F PX Fc + Q(dt)``: ``x -> F x``, ``P -> F P F^T + Q``, the lag's ``C -> C F^T`` and its mean and
        covariance unchanged (``F = [[I, dt I], [0, I]]``, ``Q(dt) = q [[dt^3/3 I, dt^2/2 I],
        [dt^2/2 I, dt I]]`` the CWNA noise of :mod:`.motion`) - the moments the unscented transform of
        the linear transition returns. Compiled (:func:`fusekin.fusion.kernels.predict`).
    """
    return _k.predict(PX, float(dt), pred.q)


def update_moments(PX: np.ndarray, z_pad: np.ndarray, R: np.ndarray, gate):
    """Kalman update of moment matrices with a lab-space position measurement and a chi-square gate.

    Parameters
    ----------
    PX : ndarray, shape (J, n, n + 1)
        Prior moments (:func:`predict_moments`); the measured position is in rows ``n-6 .. n-4``.
    z_pad : ndarray, shape (J, 3, n + 1)
        Zeros, and the measured lab positions (m) in the last column: finite everywhere.
    R : ndarray, shape (J, 3, 3)
        Their covariances, m^2, positive definite everywhere (any placeholder where not usable).
    gate : float or ndarray, shape (J,)
        A measurement with ``d2 = y^T S^-1 y > gate`` is rejected; a negative gate marks a joint
        without a measurement (:class:`fusekin.fusion.ukf.Frame` ``gate``).

    Returns
    -------
    PX : ndarray, shape (J, n, n + 1)
        Posterior moments: ``x + K y`` and ``P - K S K^T`` (``K = Pxz S^-1``, ``S = H P H^T + R``,
        ``H = [I 0]``; for the augmented moments the same update of the stacked state, which is the lag
        update of :mod:`.smoother`) where accepted, the prior elsewhere.
    accepted : ndarray of bool, shape (J,)
        Within the gate.
    d2 : ndarray, shape (J,)
        Squared Mahalanobis distance of the innovation (meaningless where there is no measurement).

    Notes
    -----
    ``T = PX[rows of p] - z_pad`` holds ``[Pxz^T | -y]``, so one product ``Pxz^T``-by-``S^-1 T`` updates
    covariance and mean together. ``S^-1 = adj(S) / det(S)`` in closed form (S is symmetric positive
    definite: its measurement-noise part alone is), the adjugate read from the lower triangle of S only
    (as ``np.linalg.cholesky`` does), so the inverse is that of an exactly symmetric matrix even when
    rounding has left S slightly asymmetric: a Kalman update with an asymmetric ``S^-1`` would amplify
    the asymmetry of the covariance from step to step. Compiled (:func:`fusekin.fusion.kernels.update`).
    """
    J = PX.shape[0]
    if np.ndim(gate) == 0:
        gate = np.full(J, float(gate))
    return _k.update(PX, z_pad, R, gate)
