"""The comparison's tables, from the per-trial results of :func:`fusekin.compare.trial.score_trial`.

Every number is computed here and formatted once; :mod:`fusekin.report.html` only lays the cells out.
Aggregation follows the study (Matias 2016): per trial -> subject mean over repetitions -> mean ± SD
over subjects (:func:`fusekin.score.aggregate`).
"""
from __future__ import annotations

import warnings

import numpy as np
from scipy import stats as sps

from fusekin.models import kinect_model, movements
from fusekin.report.html import Table
from fusekin.score import aggregate, default_order

#: Fewest subject pairs the two-sided Wilcoxon signed-rank test needs to reach p < 0.05 at all (with 5
#: pairs its smallest exact p is 2/32 = 0.0625).
MIN_PAIRS = 6
TEST_NAME = "Wilcoxon signed-rank, two-sided, exact, on the subject means"


def _f(x, d: int) -> str:
    return "" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def _num(x) -> float:
    """A cached number (JSON keeps NaN as null)."""
    return np.nan if x is None else float(x)


def records_of(results, method: str) -> list[dict]:
    """The per-trial score records of one combination method (the form :func:`aggregate` takes)."""
    return [{"subject": r["subject"], "movement": r["movement"], "trial": r["trial"], "joint": j,
             "method": tech, "axis": a, "r": _num(rv), "rmse": _num(ev)}
            for r in results for j, tech, a, rv, ev in r["records"].get(method, [])]


def aggregated(results, methods) -> dict:
    """Method -> (movement, joint, axis, technique, metric) -> aggregated row."""
    out = {}
    for m in methods:
        rows = aggregate(records_of(results, m), metrics=["r", "rmse"])
        out[m] = {(r["movement"], r["joint"], r["axis"], r["method"], r["metric"]): r for r in rows}
    return out


def paired(a: dict | None, b: dict | None) -> tuple[float, int, float | None]:
    """Mean difference a - b over the subjects both have, the number of pairs and the test's p (None
    below :data:`MIN_PAIRS`; 1.0 when every difference is zero)."""
    if a is None or b is None:
        return np.nan, 0, None
    common = [s for s in a["subjects"] if s in b["subjects"]
              and np.isfinite(a["subjects"][s]) and np.isfinite(b["subjects"][s])]
    d = np.array([a["subjects"][s] - b["subjects"][s] for s in common])
    if d.size == 0:
        return np.nan, 0, None
    if d.size < MIN_PAIRS:
        return float(d.mean()), int(d.size), None
    if np.all(d == 0):
        return 0.0, int(d.size), 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = sps.wilcoxon(d, alternative="two-sided", method="exact" if d.size <= 25 else "auto").pvalue
    return float(d.mean()), int(d.size), float(p)


def comparisons(methods) -> list[tuple[str, str]]:
    """The pairs compared: ukf against select and against mean (those present); without ukf, the first
    method against each other one."""
    if "ukf" in methods:
        return [("ukf", b) for b in ("select", "mean") if b in methods]
    return [(methods[0], b) for b in methods[1:]]


def _primary_rows(results, movement, agg, methods):
    """(joint, axis, technique) rows of a movement's primary joint(s), in the table order."""
    joints = list(dict.fromkeys(r["primary"][0] for r in results if r["movement"] == movement))
    keys = [k for m in methods for k in agg[m] if k[0] == movement and k[1] in joints and k[4] == "r"]
    order = default_order()
    base = {k: k[3].split("_")[0] for k in keys}        # a calibrated TP_mb right after TP
    rank = {k: (joints.index(k[1]), list(order["axis"]).index(k[2]) if k[2] in order["axis"] else 9,
                list(order["method"]).index(base[k]) if base[k] in order["method"] else 99, k[3] != base[k])
            for k in keys}
    return [k[1:4] for k in sorted(dict.fromkeys(keys), key=lambda k: rank[k])]


def table1(results, movement: str, metric: str, methods, agg) -> Table:
    """The study's Table 1 for one movement's primary joint: one row per axis and technique, each
    combination method's mean and SD over subjects side by side, then for each compared pair the mean
    difference, the number of subject pairs and the paired test's p."""
    d = 3 if metric == "r" else 2
    pairs = comparisons(methods)
    cols = ["joint", "axis", "technique"] + [f"{m} {s}" for m in methods for s in ("mean", "sd")] + ["n"]
    cols += [c for a, b in pairs for c in (f"{a} - {b}", f"pairs {a}/{b}", f"p {a}/{b}")]
    rows = []
    for joint, axis, tech in _primary_rows(results, movement, agg, methods):
        cells = [agg[m].get((movement, joint, axis, tech, metric)) for m in methods]
        row = [joint, axis, tech]
        for c in cells:
            row += [_f(c["mean"], d), _f(c["sd"], d)] if c else ["", ""]
        row.append(str(max((c["n_subjects"] for c in cells if c), default=0)))
        for a, b in pairs:
            diff, n, p = paired(agg[a].get((movement, joint, axis, tech, metric)),
                                agg[b].get((movement, joint, axis, tech, metric)))
            row += [_f(diff, d), str(n), _f(p, 3) if p is not None else f"n < {MIN_PAIRS}"]
        rows.append(row)
    what = "Pearson r" if metric == "r" else "RMSE (degrees)"
    return Table(f"table1_{metric}_{movement}", f"{movement}: {what} of the primary joint, mean and SD over "
                 f"subjects", cols, rows,
                 [f"n: subjects. Paired test across subjects: {TEST_NAME}; p is given only with at least "
                  f"{MIN_PAIRS} subject pairs (fewer cannot reach p < 0.05), else 'n < {MIN_PAIRS}'. "
                  "The difference is the mean over subjects of (first - second)."])


def headline(results, methods, agg) -> Table:
    """Per movement, the primary axis: each method's r and RMSE, median over the six techniques."""
    pairs = comparisons(methods)
    cols = ["movement", "joint", "axis"] + [f"{m} {s}" for m in methods for s in ("r", "RMSE")]
    cols += [f"{a} better than {b} (r; RMSE)" for a, b in pairs]
    rows = []
    for mv in movements():
        prim = [r["primary"] for r in results if r["movement"] == mv]
        if not prim:
            continue
        joint, axis = prim[0]
        row = [mv, joint, axis]
        for m in methods:
            for metric, d in (("r", 3), ("rmse", 2)):
                vals = [v["mean"] for k, v in agg[m].items() if k[:3] == (mv, joint, axis) and k[4] == metric
                        and k[3] not in ("MB", "SDK") and "_" not in k[3]]     # raw techniques
                row.append(_f(np.median(vals), d) if vals else "")
        row += [_wins(agg, mv, joint, a, b) for a, b in pairs]
        rows.append(row)
    return Table("headline", "Primary axis of each movement: r and RMSE (deg), median over the six "
                 "techniques of the cohort means", cols, rows,
                 ["The median, not the mean: an axis-only technique whose axis comes out flipped gives r "
                  "near -1 and would dominate a mean; every technique is in Table 1. 'better than': of the "
                  "primary joint's rows of Table 1 (every axis and technique), how many have the higher r, and "
                  "the lower RMSE; Table 1 says which differences the paired test finds real."])


def _wins(agg, movement, joint, a, b) -> str:
    """``"r_wins/n; rmse_wins/n"``: rows of the joint's Table 1 where ``a`` has the higher mean r, and
    the lower mean RMSE, than ``b``."""
    out = []
    for metric, better in (("r", np.greater), ("rmse", np.less)):
        pairs = [(v["mean"], agg[b][k]["mean"]) for k, v in agg[a].items()
                 if k[:2] == (movement, joint) and k[4] == metric and k[3] != "MB" and k in agg[b]]
        pairs = [(x, y) for x, y in pairs if np.isfinite(x) and np.isfinite(y)]
        out.append(f"{sum(bool(better(x, y)) for x, y in pairs)}/{len(pairs)}")
    return "; ".join(out)


def _group_of() -> dict:
    km = kinect_model()
    out = {}
    for g, idx in km.groups.items():
        for i in idx:
            out[int(i)] = g
    return out


def position_tables(results, methods) -> tuple[Table, Table, dict]:
    """Joint-position RMSE per joint group and method (pooled over samples), with the occlusion rate;
    the Spearman correlation of error and occlusion over (trial, joint group); and the scatter points
    (method -> (P, 2) occlusion rate, RMSE mm)."""
    groups = list(kinect_model().groups)
    gi = _group_of()
    against = sorted({r["against"] for r in results if r["against"]})
    se = {m: {g: 0.0 for g in groups} for m in methods}
    n = {m: {g: 0 for g in groups} for m in methods}
    occ = {g: [] for g in groups}
    pts = {m: [] for m in methods}
    for r in results:
        o = np.asarray(r["occlusion"], float)
        for g in groups:
            idx = [j for j, gg in gi.items() if gg == g]
            occ[g].append(float(np.nanmean(o[idx])))
            for m in methods:
                p = r["position"].get(m)
                if p is None:
                    continue
                s, c = float(np.sum(np.asarray(p["se"])[idx])), int(np.sum(np.asarray(p["n"])[idx]))
                se[m][g] += s
                n[m][g] += c
                if c:
                    pts[m].append((float(np.nanmean(o[idx])), 1000 * np.sqrt(s / c)))
    rows = []
    for g in groups:
        if not any(n[m][g] for m in methods):
            continue
        rows.append([g, _f(100 * np.mean(occ[g]), 1)]
                    + [_f(1000 * np.sqrt(se[m][g] / n[m][g]), 1) if n[m][g] else "" for m in methods])
    allrow = ["all", _f(100 * np.mean([x for g in groups for x in occ[g]]), 1) if results else ""]
    for m in methods:
        s, c = sum(se[m].values()), sum(n[m].values())
        allrow.append(_f(1000 * np.sqrt(s / c), 1) if c else "")
    rows.append(allrow)
    t1 = Table("position_error", f"Joint-position RMSE (mm) per joint group and method, against "
               f"{' and '.join(against) or 'nothing'}", ["joint group", "occlusion %"] + list(methods), rows,
               ["truth: the simulator's anatomical joint centres (simulated sessions); markers: the "
                "marker-derived joint centres (lab sessions; only the joints that have one). RMSE pooled over "
                "every sample of every trial. Occlusion %: the Kinect frames in which the joint was not "
                "reported Tracked, mean over the sensors."])
    rho_rows = []
    for m in methods:
        p = np.asarray(pts[m], float).reshape(-1, 2)
        ok = np.isfinite(p).all(axis=1)
        if ok.sum() >= 3 and np.ptp(p[ok, 0]) > 0:
            rho = sps.spearmanr(p[ok, 0], p[ok, 1]).statistic
            rho_rows.append([m, _f(rho, 2), str(int(ok.sum()))])
        else:
            rho_rows.append([m, "", str(int(ok.sum()))])
    t2 = Table("position_vs_occlusion", "Error against occlusion: Spearman rank correlation over (trial, joint "
               "group)", ["method", "Spearman rho", "pairs"], rho_rows)
    return t1, t2, pts
