"""One trial of a comparison: every combination method through the same alignment, scored against the
marker reference (angles) and against the joint positions (the simulator's truth, or the marker-derived
joint centres of a lab session).

:func:`score_trial` is what the batch engine sends to a worker: it takes a :class:`TrialTask` (plain,
picklable) and returns a plain dict (JSON-serialisable, so that it can be cached on disk for
``--resume``). A worker keeps the last sessions it aligned (:func:`session_run`), so a session is
aligned once per worker, not once per trial.
"""
from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusekin.batch import ITEM_ERRORS
from fusekin.errors import FusekinError
from fusekin.io.session import read_session
from fusekin.models import body_model_for, joint_names, kinect_model
from fusekin.pipeline import SessionRun, primary_of, reference_angles
from fusekin.simulate.truth import load_trial_truth, load_truth
from fusekin.validate import trial_scores

#: Kinect tracking state reported as Tracked (FORMATS: 0 NotTracked, 1 Inferred, 2 Tracked).
TRACKED = 2
_CACHE_SIZE = 2
_RUNS: OrderedDict = OrderedDict()
_LOCK = threading.Lock()


@dataclass(frozen=True)
class TrialTask:
    """One trial to compare: the session folder, the trial id, the methods (``single`` stands for
    ``single:SENSOR`` of every Kinect of the session) and the trajectory filter."""

    session: str
    trial: str
    methods: tuple
    filter_name: str = "wavelet"
    frame_calibration: str = "none"


def jsonable(x):
    """``x`` with numpy arrays and scalars as lists and Python numbers, NaN as None (valid JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        if all(type(v) is float for v in x):            # the bulk: a row of plain floats, NaN -> None
            return [None if v != v else v for v in x]
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None if np.isnan(x) else x
    return x


def expand_methods(methods, kinects) -> list[str]:
    """``single`` -> ``single:K`` for each Kinect ``K``; the others as given, order kept.

    >>> expand_methods(["ukf", "single", "mean"], ["a", "b"])
    ['ukf', 'single:a', 'single:b', 'mean']
    """
    out = []
    for m in methods:
        out += [f"single:{k}" for k in kinects] if m == "single" else [m]
    return out


def session_run(path: str) -> SessionRun:
    """The aligned session at ``path``, from this process's cache (the last two sessions).

    The lock makes threads of one process (a Dask worker with threads) align a session once.
    """
    key = str(Path(path).resolve())
    with _LOCK:
        if key in _RUNS:
            _RUNS.move_to_end(key)
            return _RUNS[key]
        run = SessionRun(read_session(key))
        _RUNS[key] = run
        while len(_RUNS) > _CACHE_SIZE:
            _RUNS.popitem(last=False)
        return run


def _on_times(t_eval: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``x`` (N, 25, 3) from ``t`` onto ``t_eval``; NaN outside ``t`` and
    where a neighbour is NaN."""
    i = np.clip(np.searchsorted(t, t_eval), 1, len(t) - 1)
    w = ((t_eval - t[i - 1]) / (t[i] - t[i - 1]))[:, None, None]
    out = (1 - w) * x[i - 1] + w * x[i]
    out[(t_eval < t[0]) | (t_eval > t[-1])] = np.nan
    return out


def position_target(run: SessionRun, trial, recs: dict) -> tuple[str, np.ndarray, np.ndarray]:
    """What the joint positions are scored against: ``("truth", t, joints)`` for a simulated session
    (``truth/<trial>.npz``, :mod:`fusekin.simulate.truth`), else ``("markers", t, joints)``, the
    marker-derived joint centres (:func:`fusekin.align.equivalent_joints`; NaN for the joints without an
    equivalent). Lab metres on the reference clock, (N, 25, 3)."""
    root = run.session.root
    if (Path(root) / "truth" / f"{trial.id}.npz").is_file():
        tr = load_trial_truth(root, trial.id)
        return "truth", np.asarray(tr["t"], float), np.asarray(tr["joints"], float)
    ref = recs[run.session.reference]
    return "markers", ref.t, run.alignment.equivalents(trial.id, ref, run.session.markerset)


def position_error(comb, t: np.ndarray, target: np.ndarray) -> dict:
    """Squared 3-D error sums per joint of a combined skeleton against a target: ``se`` (25,) m^2 and
    ``n`` (25,) the samples with both finite."""
    ref = _on_times(comb.t, t, target)
    e2 = np.sum((comb.joints - ref) ** 2, axis=-1)
    ok = np.isfinite(e2)
    return {"se": np.where(ok, e2, 0.0).sum(axis=0).tolist(), "n": ok.sum(axis=0).tolist()}


def occlusion_rate(recs: dict, kinects) -> list[float]:
    """Per joint (25,), the fraction of Kinect frames in which the joint was not reported Tracked
    (Inferred or NotTracked), averaged over the trial's sensors. Labelled: the SDK's own state, which a
    lab has too, stands in for the truth's occlusion classes so that lab and simulated sessions are
    measured alike."""
    per = [np.mean(recs[k].state != TRACKED, axis=0) for k in kinects if k in recs]
    return np.mean(per, axis=0).tolist() if per else [float("nan")] * len(kinect_model().joints)


def true_clocks(root) -> dict:
    """A simulated session's true clocks, ``"trial:sensor" -> offset_s`` (``truth/truth.json``); empty
    for a lab session."""
    if not (Path(root) / "truth" / "truth.json").is_file():
        return {}
    return {f"{tr['id']}:{k}": float(c["offset_s"]) for tr in load_truth(root)["trials"]
            for k, c in tr.get("clock", {}).items()}


def _primary_curves(curves: dict, trial, model) -> dict:
    """Per technique (and MB), the primary joint's three axes (101, 3) as lists."""
    pj, _ = primary_of(trial)
    j = joint_names().index(pj)
    return {m: np.round(c[:, j], 6).tolist() for m, c in curves.items()}


def _reference(run, trial, recs, filter_name: str):
    """The trial's marker-based angles (:func:`fusekin.pipeline.reference_angles`), computed once and
    shared by its methods (they were the same array, recomputed per method); None where there are none
    or they cannot be computed (each method then computes them itself and fails with its own message,
    as before)."""
    ref = run.session.reference
    if ref not in recs or run.calibration is None:
        return None
    try:
        return reference_angles(recs[ref], run.calibration, filter_name, body_model_for(trial.movement))
    except (FusekinError, ValueError):
        return None


def _one_method(run, trial, m, task, rate, target, out, mb=None) -> None:
    """Score one method of one trial into ``out`` (records, curves, positions, selection); ``mb``: the
    trial's marker-based angles (:func:`_reference`)."""
    ta = run.angles(trial, m, filter_name=task.filter_name, frame_calibration=task.frame_calibration,
                    reference=mb)
    records, curves = trial_scores(ta, run.session.subject, trial, rate)
    out["records"][m] = [[r["joint"], r["method"], r["axis"], r["r"], r["rmse"]] for r in records]
    out["curves"][m] = _primary_curves(curves, trial, ta.model)
    if target is not None:
        out["position"][m] = position_error(ta.combined, target[1], target[2])
    if m == "select":
        out["choice"] = dict(ta.combined.info["choice"])


def score_trial(task: TrialTask) -> dict:
    """Every method of one trial, scored.

    Returns
    -------
    dict
        Plain (:func:`jsonable`: lists and Python numbers, NaN as None). ``session``, ``subject``,
        ``trial``, ``movement``, ``primary`` (joint, axis), ``methods`` (as expanded), ``records`` (method -> rows [joint, technique, axis, r, rmse deg]), ``curves`` (method
        -> technique -> (101, 3) primary-joint curves, deg), ``position`` (method -> ``se``/``n`` per
        joint), ``against`` (``truth`` | ``markers``), ``occlusion`` (25,), ``choice`` (select's sensor
        per joint), ``alignment`` (the session's alignment report), ``true_clocks`` (simulated sessions:
        the true clock offsets, :func:`true_clocks`) and ``failures`` (method, message).

    Raises
    ------
    FusekinError, ValueError
        The session cannot be read or aligned, or the trial is unknown (the batch records it).
    """
    run = session_run(task.session)
    session = run.session
    try:
        trial = session.trial(task.trial)
    except KeyError as exc:
        raise ValueError(exc.args[0]) from None
    recs = run.recs(trial)
    methods = expand_methods(task.methods, session.kinects)
    out = {"session": task.session, "subject": session.subject, "trial": trial.id, "movement": trial.movement,
           "primary": list(primary_of(trial)), "methods": methods, "records": {}, "curves": {}, "position": {},
           "against": None, "occlusion": occlusion_rate(recs, session.kinects), "choice": None,
           "alignment": run.alignment.report(), "true_clocks": true_clocks(session.root), "failures": []}
    target = None
    try:
        target = position_target(run, trial, recs)
        out["against"] = target[0]
    except (FusekinError, ValueError, KeyError) as exc:
        out["failures"].append(["positions", str(exc)])
    rate = recs[session.reference].rate_hz if session.reference in recs else 30.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mb = _reference(run, trial, recs, task.filter_name)
    for m in methods:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                _one_method(run, trial, m, task, rate, target, out, mb)
        except (FusekinError, ValueError) as exc:
            out["failures"].append([m, str(exc)])
    # plain here, in the worker: converting ~20,000 numbers was the parent's serial share of each trial
    return jsonable(out)


def score_trials(tasks) -> list:
    """:func:`score_trial` over a chunk of tasks (the trials of one session, :func:`fusekin.compare.session_chunks`)
    in one worker, so that the worker reads and aligns the session once for all of them.

    Returns
    -------
    list
        Per task, its result, or the message (str) of the error that failed it (:data:`fusekin.batch.ITEM_ERRORS`,
        as :func:`fusekin.batch.run_all` records a failed item): one failed trial does not fail the chunk.
    """
    out = []
    for task in tasks:
        try:
            out.append(score_trial(task))
        except ITEM_ERRORS as exc:
            out.append(str(exc))
    return out
