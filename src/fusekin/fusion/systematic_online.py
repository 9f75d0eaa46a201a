"""The causal counterpart of :mod:`.systematic` for the online fuser (:class:`fusekin.realtime.OnlineFuser`).

Offline, each sensor's systematic error is the Gaussian-weighted local mean of its residuals against
the previous pass's smoothed skeleton, split between the sensors by :func:`.systematic.split_biases`.
Online there is no previous pass and no future: each sensor keeps an exponentially weighted mean of its
residuals against the filter's own current estimate (time constant ``window_s``, a choice: the same
scale as the offline window, one-sided), and the split is recomputed from those means at most every
``period_s`` (the errors are slow; the split costs a few 3x3 inversions per joint). The same rules say
which frames inform it (Tracked, usable, not hidden according to the filter's visibility, within
``outlier_m`` of the estimate and within ``deviation_m`` of the sensor's current mean once it has one).
"""
from __future__ import annotations

import numpy as np

from fusekin.fusion.systematic import SystematicModel, prior_covariance, split_biases


class OnlineSystematic:
    """Exponentially weighted residual means per sensor and joint, and the current bias estimates.

    Parameters
    ----------
    eyes : ndarray, shape (S, 3)
        Sensor optical centres in lab space, m.
    n_joints : int
    model : SystematicModel
    period_s : float
        Least time between two splits, s.
    """

    def __init__(self, eyes, n_joints: int, model: SystematicModel, period_s: float = 0.1):
        self.eyes = np.asarray(eyes, dtype=float).reshape(-1, 3)
        S = len(self.eyes)
        self.model = model
        self.period = float(period_s)
        self.num = np.zeros((S, n_joints, 3))
        self.den = np.zeros((S, n_joints))
        self.t = np.full(S, -np.inf)
        self.bias = np.zeros((S, n_joints, 3))
        self.split_t = -np.inf

    def observe(self, s: int, t: float, z_lab: np.ndarray, informative: np.ndarray, estimate: np.ndarray) -> None:
        """Add one frame of sensor ``s`` at time ``t`` (s): lab-space joints ``z_lab`` (J, 3) m, which of
        them may inform the estimate (J,), and the filter's current joint estimate (J, 3) m."""
        m = self.model
        decay = np.exp(-(t - self.t[s]) / m.window_s) if np.isfinite(self.t[s]) else 0.0
        decay = min(decay, 1.0)                 # a late frame does not grow the weights
        self.num[s] *= decay
        self.den[s] *= decay
        self.t[s] = max(self.t[s], t)
        r = z_lab - estimate
        with np.errstate(invalid="ignore"):
            ok = informative & np.isfinite(r).all(axis=-1) & (np.sqrt((r * r).sum(axis=-1)) <= m.outlier_m)
            have = self.den[s] >= 1.0
            mean = self.num[s] / np.maximum(self.den[s], 1e-12)[:, None]
            ok &= ~have | (np.sqrt(((r - mean) ** 2).sum(axis=-1)) <= m.deviation_m)
        self.num[s][ok] += r[ok]
        self.den[s][ok] += 1.0

    def biases(self, t: float, estimate: np.ndarray) -> np.ndarray:
        """The current systematic error of every sensor, (S, J, 3) m, re-split when ``period_s`` has
        passed since the last split (positions ``estimate`` (J, 3) give the lines of sight)."""
        if t - self.split_t >= self.period and len(self.eyes) > 1:
            means = [self.num[s] / np.maximum(self.den[s], 1e-12)[:, None] for s in range(len(self.eyes))]
            priors = [prior_covariance(estimate[None], e, self.model) for e in self.eyes]
            b = split_biases([m[None] for m in means], [d[None] for d in self.den], priors, self.model)
            self.bias = np.nan_to_num(b[:, 0])
            self.split_t = t
        return self.bias


def online_model(model: SystematicModel | None) -> SystematicModel | None:
    """The model an online fuser uses: None when the systematic estimate is disabled."""
    if model is None or not model.enabled or model.iterations == 0:
        return None
    return model
