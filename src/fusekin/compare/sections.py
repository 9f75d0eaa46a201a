"""The comparison report's sections: what each shows, built from the per-trial results."""
from __future__ import annotations

import warnings

import numpy as np

from fusekin.compare import tables as tb
from fusekin.models import body_model_for, kinect_model, movements
from fusekin.report.compare_figures import plot_method_curves, plot_position_occlusion
from fusekin.report.html import Figure, Section, Table
from fusekin.validate import joint_axes


def _subject_curves(results, movement, method, tech, axis_index):
    """(S, 101) per-subject mean curves (over repetitions) of one technique, method and axis."""
    per: dict = {}
    for r in results:
        c = r["curves"].get(method, {}).get(tech)
        if r["movement"] == movement and c is not None:
            per.setdefault(r["subject"], []).append(np.asarray(c, float)[:, axis_index])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.stack([np.nanmean(v, axis=0) for _, v in sorted(per.items())]) if per else None


def curve_figures(results, movements_, methods, agg, render=map) -> list[Figure]:
    """Per movement with curves, its mean ± SD curves (primary joint, every axis and technique), methods
    overlaid; drawn by ``render(plot_method_curves, *argument lists)``: ``map``, or an executor's ``map``
    that draws them in parallel (seconds each; the same figures)."""
    plots = [p for p in (_curve_plot(results, mv, methods, agg) for mv in movements_) if p is not None]
    pngs = render(plot_method_curves, *zip(*[p[0] for p in plots])) if plots else []
    return [Figure(f"curves_{mv}", png, caption) for (_, mv, caption), png in zip(plots, pngs)]


def _curve_plot(results, movement: str, methods, agg):
    """``(plot_method_curves arguments, movement, caption)`` of one movement, or None without curves."""
    res = [r for r in results if r["movement"] == movement and r["curves"]]
    if not res:
        return None
    joint = res[0]["primary"][0]
    axes = joint_axes(joint, body_model_for(movement))
    src = next(m for m in methods if any("MB" in r["curves"].get(m, {}) for r in res))
    mb = {a: _subject_curves(res, movement, src, "MB", i) for i, a in enumerate(axes)}
    techs = list(dict.fromkeys(t for r in res for m in methods for t in r["curves"].get(m, {}) if t != "MB"))
    curves, stats = {}, {}
    for tech in techs:
        curves[tech] = {}
        for m in methods:
            per = {a: _subject_curves(res, movement, m, tech, i) for i, a in enumerate(axes)}
            if all(v is not None for v in per.values()):
                curves[tech][m] = per
                for a in axes:
                    r = agg[m].get((movement, joint, a, tech, "r"))
                    e = agg[m].get((movement, joint, a, tech, "rmse"))
                    stats[(tech, m, a)] = (r["mean"] if r else np.nan, e["mean"] if e else np.nan)
    n = mb[axes[0]].shape[0]
    return ((mb, curves, stats, f"{movement}, {joint}", n), movement,
            f"{movement}: {joint} angles per technique (rows) and axis (columns): each method's mean "
            f"curve over subjects (n = {n}; each subject the mean of its repetitions) on the marker "
            "reference (black, band: ± SD over subjects; the methods' SDs are in Table 1). In each "
            "panel: each method's r and RMSE (deg), mean over subjects. The y "
            "limits follow the reference and the methods that track it; a method outside them is "
            "drawn dashed and clipped, and marked off-scale.")


def selection_table(results) -> Table | None:
    """Which sensor ``select`` picked per joint and trial."""
    rows = [r for r in results if r.get("choice")]
    if not rows:
        return None
    joints = list(kinect_model().joints)
    return Table("selection", "select: the sensor chosen per joint (columns) and trial (rows)",
                 ["subject", "trial"] + joints,
                 [[r["subject"], r["trial"]] + [r["choice"].get(j, "") for j in joints] for r in rows],
                 ["The study's per-joint selection: for each joint the Kinect closest to the marker "
                  "equivalent over the trial (fusekin.fusion.select)."])


def alignment_tables(results) -> list[Table]:
    """The alignment per session: each sensor's registration, and each trial's clock."""
    per, truth = {}, {}
    for r in results:
        per.setdefault(r["subject"], r["alignment"])
        truth.setdefault(r["subject"], r.get("true_clocks") or {})
    poses, clocks = [], []
    for subj, rep in per.items():
        for name, p in rep["poses"].items():
            poses.append([subj, name, p["source"], tb._f(1000 * p["rms_m"], 1), str(len(p["joints"]))])
        for key, c in rep["clocks"].items():
            trial, sensor = key.split(":", 1)
            true = truth[subj].get(key)
            err = None if true is None or c["offset_s"] is None else 1000 * (c["offset_s"] - true)
            clocks.append([subj, trial, sensor, tb._f(c["offset_s"], 4), tb._f(c["rate"], 6),
                           tb._f(c["lag_confidence"], 2), tb._f(c["peak_corr"], 3), tb._f(true, 4), tb._f(err, 1)])
    return [Table("alignment_poses", "Each Kinect's pose in the lab: registration residual per session",
                  ["subject", "sensor", "source", "RMS (mm)", "joints"], poses),
            Table("alignment_clocks", "Each trial's clock: t_ref = offset + rate * t_device",
                  ["subject", "trial", "sensor", "offset (s)", "rate", "lag confidence", "peak corr",
                   "true offset (s)", "offset error (ms)"], clocks,
                  ["true offset, and the estimated minus the true offset: simulated sessions only (the "
                   "simulator's truth/truth.json); where the rates differ too, the time error within a trial "
                   "also has a part proportional to the device time."])]


def failure_table(failures) -> Table:
    """Every trial (or method of a trial) that failed, and why."""
    return Table("failures", "Trials that failed", ["session", "trial", "method", "why"],
                 [list(map(str, f)) for f in failures],
                 [] if failures else ["None: every trial of every method was scored."])


def build_sections(results, methods, failures, provenance: list[list[str]], figures: bool = True,
                   render=map) -> list[Section]:
    """Every section of the report, in reading order (without figures when ``figures`` is False; the
    curve figures drawn by ``render``, :func:`curve_figures`)."""
    agg = tb.aggregated(results, methods)
    n_subj = len({r["subject"] for r in results})
    mvs = [m for m in movements() if any(r["movement"] == m for r in results)]
    head = Section("summary", "Summary", [
        f"{len(results)} trials of {n_subj} subjects, {len(mvs)} movements; combination methods: "
        f"{', '.join(methods)}; {len(failures)} failures. Each method goes through the same alignment and "
        "joint-offset calibration; the six orthogonalisation techniques (and SDK orientations where the "
        "input has them) are scored against the marker reference (Pearson r and RMSE per trial on the "
        "time-normalised movement, mean over repetitions, then mean ± SD over subjects).",
        tb.headline(results, methods, agg)])
    t1 = Section("table1", "Table 1 per movement: methods side by side", [])
    curves = Section("curves", "Curves per movement and axis", [])
    for mv in mvs:
        t1.items += [tb.table1(results, mv, "r", methods, agg), tb.table1(results, mv, "rmse", methods, agg)]
    if figures:
        curves.items += curve_figures(results, mvs, methods, agg, render)
    pos_t, rho_t, pts = tb.position_tables(results, methods)
    pos = Section("positions", "Joint-position error and occlusion", [pos_t, rho_t])
    if figures and any(len(p) for p in pts.values()):
        pos.items.append(Figure("position_vs_occlusion", plot_position_occlusion(
            pts, "joint position RMSE per (trial, joint group)"),
            "Joint-position RMSE per trial and joint group against the occlusion rate, per method."))
    sel = selection_table(results)
    return [head, t1, curves, pos,
            Section("selection", "Which sensor select picked", [sel] if sel else ["select was not run."]),
            Section("alignment", "Alignment and clocks per session", alignment_tables(results)),
            Section("failures", "Failures", [failure_table(failures)]),
            Section("provenance", "Provenance", [Table("provenance", "How this report was made",
                                                       ["item", "value"], provenance)])]
