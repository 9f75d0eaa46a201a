"""Validation against the marker-based reference: per trial Pearson r and RMSE per joint, method and
axis on the time-normalised movement, the study's Table 1 per movement, and its curve figures.

Protocol (Matias 2016): the movement window is detected on the marker-based primary angle; every
method's angles and the reference are time-normalised over it to 0-100 % (101 samples); r and RMSE
(degrees) are computed per trial, averaged over a subject's repetitions, then mean ± SD over subjects.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusekin.angles import angle_axes
from fusekin.batch import run_all
from fusekin.errors import AlignmentError, FormatError
from fusekin.io.output_paths import atomic_output
from fusekin.io.session import read_session
from fusekin.kinematics import residual_table
from fusekin.models import body_model, body_model_for, joint_names, movements, segment_names, settings
from fusekin.pipeline import SessionRun, TrialAngles, primary_of
from fusekin.pipeline_sd import session_angle_sd
from fusekin.preprocess import detect_movement, time_normalise
from fusekin.report.figures import plot_curves
from fusekin.report.tables import (movement_markdown, records_csv, residual_markdown, table1_csv,
                                   validation_summary_markdown)
from fusekin.score import aggregate, calibrated_order, canonical_order
from fusekin.stats import pearson, rmse


def joint_axes(joint: str, model: dict | None = None) -> tuple[str, ...]:
    """Output axis names of a joint, in rotation order (its Euler sequence in ``model``, default
    body11.toml)."""
    model = body_model() if model is None else model
    return angle_axes(model["joint"][joint].get("euler", "ZXY"))


def trial_scores(ta: TrialAngles, subject: str, trial, rate_hz: float, sd: dict | None = None
                 ) -> tuple[list[dict], dict]:
    """Scores and normalised curves of one trial (and, given the angles' ``sd``, method -> (N, 10, 3)
    deg, their time-normalised curves as ``curves["sd"]``, method -> (101, 10, 3)).

    Returns
    -------
    records : list of dict
        Keys subject, movement, trial, joint, method, axis, r, rmse (degrees), one per joint, non-MB
        method and axis.
    curves : dict of str -> ndarray, shape (101, 10, 3)
        Time-normalised angles per method (MB included), degrees.

    Raises
    ------
    AlignmentError
        The trial has no marker-based angles, or no movement can be detected in them.
    """
    if "MB" not in ta.angles:
        raise AlignmentError(f"trial {trial.id}: no marker-based reference to validate against")
    joints = joint_names()
    pj, pax = primary_of(trial)
    j, a = joints.index(pj), joint_axes(pj, ta.model).index(pax)
    mb = ta.angles["MB"]
    cfg = settings()
    try:
        start, stop = detect_movement(mb[:, j, a], rate_hz, **cfg["movement_detection"])
    except ValueError as exc:
        raise AlignmentError(f"trial {trial.id}: no movement found in the reference {pj} {pax} angle "
                             f"({exc})") from None
    gap = int(cfg["time_normalise"]["max_gap_frames"])
    # every technique in one call: their columns share the splines of a validity mask (same values)
    names = list(ta.angles)
    normed = time_normalise(np.stack([ta.angles[m] for m in names], axis=1), start, stop, max_gap_frames=gap)
    curves = {m: normed[:, i] for i, m in enumerate(names)}
    records = []
    for m, c in curves.items():
        if m == "MB":
            continue
        r = pearson(c, curves["MB"], axis=0)            # (10, 3)
        e = rmse(c, curves["MB"], axis=0, period=360.0)     # a 360-degree wrap is no error
        for jj, jn in enumerate(joints):
            for aa, an in enumerate(joint_axes(jn, ta.model)):
                records.append({"subject": subject, "movement": trial.movement, "trial": trial.id,
                                "joint": jn, "method": m, "axis": an,
                                "r": float(r[jj, aa]), "rmse": float(e[jj, aa])})
    if sd:
        curves["sd"] = {m: time_normalise(v, start, stop, max_gap_frames=gap) for m, v in sd.items()}
    return records, curves


@dataclass
class SessionResult:
    subject: str
    records: dict = field(default_factory=dict)        # fusion -> list of records
    curves: dict = field(default_factory=dict)         # (fusion, movement) -> list of curve dicts
    failures: list = field(default_factory=list)       # (trial id, fusion, message)
    alignment: dict = field(default_factory=dict)
    frame_residuals: dict = field(default_factory=dict)  # fusion -> technique -> segment -> deg


def validate_session(path, fusions=("select",), progress=None, filter_name: str = "wavelet",
                     continuous: bool = False, frame_calibration: str = "none",
                     with_sd: bool = True) -> SessionResult:
    """Validate every trial of one session with each fusion method. A failed trial is recorded in
    ``failures`` and the others go on; a session that cannot be aligned raises. ``frame_calibration``
    (``mb`` | ``neutral``) scores each technique calibrated, as ``<technique>_<kind>``, beside the raw one
    (:meth:`fusekin.pipeline.SessionRun.angles`), and keeps the calibration's residuals. ``with_sd``: the
    techniques' angle sd (:mod:`fusekin.pipeline_sd`) for the figures' uncertainty band."""
    session = read_session(path)
    run = SessionRun(session)
    out = SessionResult(session.subject, alignment=run.alignment.report())
    ref = session.reference
    if frame_calibration != "none":
        for fusion in fusions:
            cals = run.frame_calibration(fusion, frame_calibration, continuous, filter_name)
            out.frame_residuals[fusion] = residual_table(cals, segment_names())
    total = len(session.trials) * len(fusions)
    done = 0
    for trial in session.trials:
        for fusion in fusions:
            try:
                ta = run.angles(trial, fusion, continuous, filter_name, frame_calibration)
                rate = run.recs(trial)[ref].rate_hz if ref in run.recs(trial) else 30.0
                sd = (session_angle_sd(run, trial, fusion, ta, continuous, filter_name) if with_sd else None)
                recs, curves = trial_scores(ta, session.subject, trial, rate, sd)
                out.records.setdefault(fusion, []).extend(recs)
                out.curves.setdefault((fusion, trial.movement), []).append(curves)
            except (FormatError, AlignmentError, ValueError) as exc:
                out.failures.append((trial.id, fusion, str(exc)))
            done += 1
            if progress:
                progress(done, total)
    return out


def _validate_one(args):
    path, fusions, opts = args
    return validate_session(path, fusions, None, *opts)


def _write(path: Path, text: str):
    with atomic_output(path) as fh:
        fh.write(text)


def _validate_serially(sessions, fusions, progress, opts):
    """Sessions one after the other, progress over all their trials; a session that fails is None."""
    results, failures = [], []
    counts = [len(read_session(s).trials) * len(fusions) for s in sessions]
    total, base = sum(counts), 0
    for s, n in zip(sessions, counts):
        try:
            results.append(validate_session(s, fusions, progress and (lambda d, t, b=base: progress(b + d, total)),
                                            *opts))
        except (FormatError, AlignmentError, ValueError) as exc:
            results.append(None)
            failures.append((str(s), "*", "*", str(exc)))
        base += n
    return results, failures


def _validate_sessions(sessions, fusions, jobs, progress, opts):
    """Every session's :class:`SessionResult` (None where it failed) and the failures, (session, trial,
    fusion, message); serially or on a process pool (progress then per session)."""
    if jobs <= 1:
        results, failures = _validate_serially(sessions, fusions, progress, opts)
    else:
        results, fails = run_all(_validate_one, [(s, tuple(fusions), opts) for s in sessions], jobs=jobs,
                                 progress=progress, catch=(FormatError, AlignmentError, ValueError))
        failures = [(str(f.item[0]), "*", "*", f.error) for f in fails]
    for res, s in zip(results, sessions):
        if res is not None:
            failures += [(str(s), *f) for f in res.failures]
    return results, failures


def _primary_curves(curves: list[dict], movement: str) -> tuple[dict, str, dict]:
    """Per method, the (S, 101) curves of the movement's primary joint and axis, their title, and per
    method with an sd the (S, 101) sd curves of the same angle."""
    tr = movements()[movement]
    pj = tr["joint"]
    j = joint_names().index(pj)
    a = joint_axes(pj, body_model_for(movement)).index(tr["primary_axis"])
    per_method = {m: np.stack([c[m][:, j, a] for c in curves if m in c]) for m in curves[0] if m != "sd"}
    sd = {m: np.stack([c["sd"][m][:, j, a] for c in curves if m in c.get("sd", {})])
          for m in curves[0].get("sd", {})}
    return per_method, f"{pj} {tr['primary_axis']}", sd


def _write_fusion(out_dir: Path, fusion: str, results, order: dict, decimals: int):
    """One fusion method's records, Table 1 per movement and curve figures; returns its aggregated rows,
    its tables (movement -> Markdown) and the files written."""
    recs = [r for res in results if res for r in res.records.get(fusion, [])]
    agg = aggregate(recs, metrics=["r", "rmse"], order=order)
    tag = fusion.replace(":", "-")
    files = [out_dir / f"records_{tag}.csv"]
    _write(files[-1], records_csv(recs))
    tables = {}
    for mv in movements():
        if not any(r["movement"] == mv for r in recs):
            continue
        tables[mv] = movement_markdown(agg, mv, fusion, decimals, order)
        files.append(out_dir / f"table1_{tag}_{mv}.md")
        _write(files[-1], tables[mv])
        files.append(out_dir / f"table1_{tag}_{mv}.csv")
        _write(files[-1], table1_csv(agg, mv, "r", order))
        curves = [c for res in results if res for c in res.curves.get((fusion, mv), [])]
        if curves:
            per_method, what, sd = _primary_curves(curves, mv)
            files.append(out_dir / f"curves_{tag}_{mv}.png")
            plot_curves(per_method, f"{mv} ({fusion}): {what}", files[-1], sd=sd)
    return agg, tables, files


INCOMPLETE_MARKER = "INCOMPLETE"


def validate_cohort(sessions, out_dir, fusions=("select",), jobs: int = 1, progress=None,
                    filter_name: str = "wavelet", continuous: bool = False, frame_calibration: str = "none",
                    with_sd: bool = True) -> dict:
    """Validate sessions and write Table 1 per movement (CSV and Markdown), the per-trial records and
    the mean ± SD curve figures of each movement's primary joint.

    Parameters
    ----------
    sessions : sequence of path
        Session folders.
    out_dir : path
    fusions : sequence of str
        ``select`` (the study), ``ukf``, ``single:SENSOR``; one set of tables per method.
    jobs : int
        Sessions validated in parallel (process pool).
    progress : callable(done, total), optional
        Over trials (per session when ``jobs > 1``).
    filter_name : str
        Trajectory filter (:func:`fusekin.preprocess.smooth`): the study's ``wavelet`` (default),
        ``butterworth`` or ``none``.
    continuous : bool
        Continuity-preserving tangents for the axis-only techniques (``--continuous``).
    frame_calibration : {"none", "mb", "neutral"}
        Also score each technique with its segment-frame calibration, as ``<technique>_<kind>`` beside
        the raw one in every table, and add the calibration's residual to ``summary.md``.
    with_sd : bool
        Draw each technique's angle-uncertainty band in the curve figures (:mod:`fusekin.pipeline_sd`;
        about half of the run's time). The tables do not depend on it.

    Returns
    -------
    dict
        ``tables`` (fusion -> movement -> Markdown), ``aggregated`` (fusion -> rows), ``failures``
        (list of (session, trial, fusion, message)), ``files`` (written paths).

    Raises
    ------
    FormatError
        A session has no marker reference (there would be only empty tables).
    """
    out_dir = Path(out_dir)
    sessions = [Path(s) for s in sessions]
    for s in sessions:
        if read_session(s).reference is None:
            raise FormatError(s / "session.toml", "no marker reference: nothing to validate against")
    # Until summary.md is written, a marker says the folder is incomplete: an interrupted or failed
    # run leaves it, so partial tables are never mistaken for a finished validation.
    marker = out_dir / INCOMPLETE_MARKER
    _write(marker, "fusekin validate started here and has not finished: the files in this folder are "
                   "partial. Rerun `fusekin validate`.\n")
    results, failures = _validate_sessions(sessions, fusions, jobs, progress,
                                           (filter_name, continuous, frame_calibration, with_sd))
    score = settings()["score"]
    order = calibrated_order(canonical_order(score, joint_names()), frame_calibration)
    files, tables, aggregated = [], {}, {}
    for fusion in fusions:
        aggregated[fusion], tables[fusion], written = _write_fusion(out_dir, fusion, results, order,
                                                                    int(score["decimals"]))
        files += written
    files.append(out_dir / "summary.md")
    summary = validation_summary_markdown(len(sessions), aggregated, tables, failures, int(score["decimals"]),
                                          movements(), order)
    if frame_calibration != "none":
        summary += "\n" + residual_markdown(frame_calibration, [r.frame_residuals for r in results if r])
    _write(files[-1], summary)
    marker.unlink()
    return {"tables": tables, "aggregated": aggregated, "failures": failures, "files": files}
