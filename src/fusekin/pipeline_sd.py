"""Each trial angle's standard deviation: the covariance every fusion already has for its joints, through
the techniques' joints -> segment frames -> angles path (:func:`fusekin.kinematics.technique_angles_of`)
by the unscented transform of :mod:`fusekin.angle_sd`.

The joint covariance per fusion (lab space, on the combined skeleton's 30 Hz grid):

* ``ukf``: the filter's (smoothed) covariance plus the systematic term of the joints whose offset the
  calibration could not remove (:func:`fusekin.align.offsets.uncalibrated_sd`, isotropic): the same
  numbers as ``fused.csv``'s ``_sd``, as a 3 x 3 matrix.
* ``single:SENSOR``: the sensor's measurement noise model (:func:`fusekin.fusion.noise.lab_measurements`:
  depth-dependent, Inferred joints scaled; without the visibility model), moved into lab space by its
  pose and interpolated linearly onto the grid, plus the same systematic term. ASSUMPTION (labelled):
  the covariance of the raw measurement, not reduced for the trajectory filter that ``single:`` applies
  (wavelet or Butterworth): for white noise that is an upper bound; Kinect error is correlated over
  frames, which the filter removes less of, and the reduction is not modelled.
* ``select``: per joint and sample, that of the sensor the selection took it from (its choice, or the
  fallback where the chosen sensor has no sample).
* ``mean``: ``(C1 + C2) / 4`` where both sensors have the joint (the average of two estimates whose
  errors are ASSUMED independent), the one sensor's covariance where only one has it.

The sd is computed on the 30 Hz grid and interpolated linearly onto the angles' times (the reference's
frames), where the angles are computed from cubic-resampled joints: the sd changes slowly with the
pose and the noise, so the interpolation is an approximation far below the sd itself (labelled).
MB (markers) and SDK (the sensor's own orientations) get no sd.
"""
from __future__ import annotations

import numpy as np

from fusekin.align import uncalibrated_sd
from fusekin.angle_sd import angle_sd
from fusekin.fusion.noise import lab_measurements, load_noise_model
from fusekin.kinematics import technique_angles_of
from fusekin.pipeline import TECHNIQUES, SessionRun, _each_on_grid
from fusekin.skeleton import Skeleton


def interp_linear(t_new, t, x) -> np.ndarray:
    """Linear interpolation of ``x`` (N, ...) from times ``t`` onto ``t_new``; NaN outside ``t`` and
    wherever a neighbouring sample is NaN."""
    x = np.asarray(x, dtype=float)
    t, t_new = np.asarray(t, dtype=float), np.asarray(t_new, dtype=float)
    if t.size == 0:
        return np.full((t_new.size,) + x.shape[1:], np.nan)
    i = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, max(t.size - 2, 0))
    j = np.minimum(i + 1, t.size - 1)
    span = np.where(t[j] > t[i], t[j] - t[i], 1.0)
    w = ((t_new - t[i]) / span).reshape((-1,) + (1,) * (x.ndim - 1))
    out = (1.0 - w) * x[i] + w * x[j]
    out[(t_new < t[0]) | (t_new > t[-1])] = np.nan
    return out


def measurement_cov(rec, pose, clock, t_out, noise=None) -> np.ndarray:
    """One sensor's measurement covariance in lab space on ``t_out``, (K, 25, 3, 3) m^2.

    :func:`fusekin.fusion.noise.lab_measurements` of the recording's camera-space joints (NaN where a
    joint is not usable: NotTracked, absurd or missing), interpolated linearly from the frames' times on
    the reference clock (``clock.to_reference``) onto ``t_out``.
    """
    noise = load_noise_model() if noise is None else noise
    _, cov, usable, _ = lab_measurements(rec.joints, rec.state, pose.R, pose.t, noise)
    cov = np.where(usable[..., None, None], cov, np.nan)
    return interp_linear(t_out, clock.to_reference(rec.t), cov)


def _source_index(candidates: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """(K, 25) the index of the candidate (S, K, 25, 3) each selected joint sample was taken from; -1
    where none matches (no sensor has it)."""
    src = np.full(joints.shape[:2], -1)
    for s in range(candidates.shape[0] - 1, -1, -1):
        src = np.where(np.all(candidates[s] == joints, axis=-1), s, src)
    return src


def fusion_cov(run: SessionRun, trial, fusion: str, combined: Skeleton, filter_name: str = "wavelet",
               noise=None) -> np.ndarray:
    """The joint covariance of one fusion's combined skeleton, (K, 25, 3, 3) m^2 (module docstring).

    Raises
    ------
    ValueError
        ``ukf`` output without its covariance, or an unknown fusion.
    """
    if fusion == "ukf":
        if combined.cov is None:
            raise ValueError("the ukf skeleton carries no covariance")
        return combined.cov
    al, recs = run.alignment, run.recs(trial)
    sensors = list(combined.info["sensors"])
    t_out = combined.t
    # the same corrected joints as combine() used (the covariance depends on the measured depth)
    covs = np.stack([measurement_cov(al.corrected(k, recs[k]), al.poses[k], al.clocks[(trial.id, k)], t_out,
                                     noise) for k in sensors])
    # the systematic term as ukf's: from the offsets of every sensor aligned in the trial
    present = [k for k in run.session.kinects if (trial.id, k) in al.clocks and k in al.offsets]
    sys_var = uncalibrated_sd(al.offsets[k] for k in present)[:, None, None] ** 2 * np.eye(3)
    if fusion.startswith("single:"):
        return covs[0] + sys_var
    cands = _each_on_grid({**recs, **{k: al.corrected(k, recs[k]) for k in sensors}}, al, trial, sensors, t_out,
                          filter_name)
    if fusion == "select":
        src = _source_index(cands, combined.joints)
        picked = np.take_along_axis(covs, np.maximum(src, 0)[None, ..., None, None], axis=0)[0]
        return np.where((src >= 0)[..., None, None], picked, np.nan) + sys_var
    if fusion == "mean":
        has = np.isfinite(cands).all(axis=-1)[..., None, None] & np.isfinite(covs).all(axis=(-2, -1),
                                                                                   keepdims=True)
        n = has.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            # the mean of n independent estimates: sum C_i / n^2 (n = 2: (C1 + C2) / 4)
            return np.where(n > 0, np.where(has, covs, 0.0).sum(axis=0) / n ** 2, np.nan) + sys_var
    raise ValueError(f"no covariance for fusion {fusion!r}")


def trial_angle_sd(run: SessionRun, trial, fusion: str, t_eval, combined: Skeleton, methods=TECHNIQUES,
                   continuous: bool = False, filter_name: str = "wavelet", model: dict | None = None,
                   cov=None) -> dict:
    """The sd of every technique's angles of one trial: method -> (len(t_eval), 10, 3) degrees.

    Parameters
    ----------
    run : SessionRun
    trial : Trial or str
    fusion : str
        How ``combined`` was made (``ukf``, ``mean``, ``select``, ``single:SENSOR``).
    t_eval : ndarray, shape (N,)
        The angles' times, s (:func:`fusekin.pipeline.trial_times`).
    combined : Skeleton
        The fusion's skeleton the angles were computed from (``TrialAngles.combined``).
    methods : sequence of str
        Techniques (``TP HH EB SP SF PM``), or calibrated ones (``TP_mb``: the session's frame calibration
        of that kind, :meth:`fusekin.pipeline.SessionRun.frame_calibration`, with limb-plane frames).
    continuous, model
        As for the angles (:func:`fusekin.pipeline.kinect_angles`).
    cov : ndarray, shape (K, 25, 3, 3), optional
        The joint covariance to propagate instead of the fusion's (:func:`fusion_cov`), m^2.
    """
    trial = run.trial(trial)
    cov = fusion_cov(run, trial, fusion, combined, filter_name) if cov is None else cov
    vertical = run.session.vertical if run.alignment.frame == "lab" else "y"
    out = {}
    for m in methods:
        tech, _, kind = m.partition("_")
        # a calibrated technique (<technique>_<kind>, e.g. TP_mb) goes through its calibrated path
        cal = run.frame_calibration(fusion, kind, continuous, filter_name)[tech] if kind else None
        f = technique_angles_of(tech, continuous, vertical, model, cal, axial=bool(kind))
        # TP and the memoryless axis-only rules treat each frame alone: sigma points may be batched
        sd = angle_sd(combined.joints, cov, f, memoryless=(tech == "TP" or not continuous))
        out[m] = interp_linear(t_eval, combined.t, sd)
    return out


def session_angle_sd(run: SessionRun, trial, fusion: str, ta, continuous: bool = False,
                     filter_name: str = "wavelet") -> dict:
    """:func:`trial_angle_sd` for a :class:`fusekin.pipeline.TrialAngles` (its times, skeleton, model and
    techniques)."""
    techniques = [m for m in ta.angles if m.partition("_")[0] in TECHNIQUES]   # raw and calibrated
    return trial_angle_sd(run, trial, fusion, ta.t, ta.combined, techniques, continuous, filter_name, ta.model)


__all__ = ["fusion_cov", "interp_linear", "measurement_cov", "session_angle_sd", "trial_angle_sd"]
