"""Every table fusekin writes: Markdown for the reports and the README, CSV for machines, and the
plain-text tables of the terminal summaries.

The scores' tables take the aggregated rows of :func:`fusekin.score.aggregate` and the ``[score]``
settings (``models/preprocess.toml``: the method and axis order, the decimals) as arguments; the
wiring layers (validate, the studies) pass them. A user calling a table writer directly may leave them
out: None means the settings file's values.
"""
from __future__ import annotations

import csv
import io
import math

import numpy as np

from fusekin.models import movements as movement_table
from fusekin.models import settings
from fusekin.score import default_order, row_order

#: The columns of the per-trial records CSV.
RECORD_COLUMNS = ("subject", "movement", "trial", "joint", "method", "axis", "r", "rmse")


def _decimals(decimals: int | None) -> int:
    return int(settings()["score"]["decimals"] if decimals is None else decimals)


def _fmt(x: float, decimals: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{decimals}f}"


def mean_sd(mean: float, sd: float, decimals: int) -> str:
    """``"mean ± SD"`` with ``decimals`` decimals; the mean alone where the SD is undefined (one subject:
    the caption gives n), not ``± nan``."""
    if not math.isfinite(sd):
        return f"{mean:.{decimals}f}"
    return f"{mean:.{decimals}f} ± {sd:.{decimals}f}"


def score_cell(row: dict | None, decimals: int) -> str:
    """One aggregated row as a table cell: ``mean ± SD``; the mean alone where the SD is undefined (one
    subject); empty where the row is absent or its mean not finite."""
    if row is None or not math.isfinite(row["mean"]):
        return ""
    if math.isfinite(row["sd"]):
        return mean_sd(row["mean"], row["sd"], decimals)
    return _fmt(row["mean"], decimals)


def _methods(rows, key) -> list[str]:
    """The methods of ``rows`` in column order, by the sort key :func:`fusekin.score.row_order` gave."""
    return list(dict.fromkeys(r["method"] for r in sorted(rows, key=lambda r: key(r)[3])))


# ------------------------------------------------------------------------------------------ Table 1

def _table(aggregated, movement, metric, order):
    """(row keys, methods, cell lookup) of one movement and metric, in table order."""
    rows = [r for r in aggregated if r["metric"] == metric and (movement is None or r["movement"] == movement)]
    if not rows:
        raise ValueError(f"no aggregated rows for movement={movement!r}, metric={metric!r}")
    key = row_order(rows, order)
    rows = sorted(rows, key=key)
    cells = {(r["movement"], r["joint"], r["axis"], r["method"]): r for r in rows}
    keys = list(dict.fromkeys((r["movement"], r["joint"], r["axis"]) for r in rows))
    return keys, _methods(rows, key), cells


def table1_markdown(aggregated, movement: str, metric: str = "r", decimals: int | None = None,
                    order: dict | None = None) -> str:
    """One movement's scores as a Markdown table in the study's Table 1 layout (Matias 2016).

    Parameters
    ----------
    aggregated : list of dict
        Output of :func:`fusekin.score.aggregate`.
    movement : str
    metric : str
        E.g. ``"r"`` or ``"rmse"`` (degrees).
    decimals : int, optional
        Default ``[score] decimals``.
    order : dict, optional
        Row and column order (:func:`fusekin.score.canonical_order`); default
        :func:`fusekin.score.default_order`.

    Returns
    -------
    str
        A caption line, then rows ``joint | axis`` and one column per method with ``mean ± SD`` over
        subjects (just the mean for a single subject; empty where the method was not scored).
    """
    decimals = _decimals(decimals)
    keys, methods, cells = _table(aggregated, movement, metric, default_order() if order is None else order)
    n = max(cells[k].get("n_subjects", 0) for k in cells)
    lines = [f"**{movement}: {metric}, mean ± SD over subjects (n = {n})**", "",
             "| joint | axis | " + " | ".join(methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for mv, joint, axis in keys:
        out = [score_cell(cells.get((mv, joint, axis, m)), decimals) for m in methods]
        lines.append(f"| {joint} | {axis} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def table1_csv(aggregated, movement: str | None = None, metric: str = "r", order: dict | None = None) -> str:
    """Scores as CSV text in the Table 1 layout, machine-readable.

    Parameters
    ----------
    aggregated : list of dict
        Output of :func:`fusekin.score.aggregate`.
    movement : str, optional
        One movement, or every movement (default).
    metric : str
    order : dict, optional
        As :func:`table1_markdown`.

    Returns
    -------
    str
        Header ``movement,joint,axis`` then ``<method>_mean,<method>_sd,<method>_n`` per method; one row
        per movement, joint and axis; full precision, empty cells where not scored.
    """
    keys, methods, cells = _table(aggregated, movement, metric, default_order() if order is None else order)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["movement", "joint", "axis"] + [f"{m}_{s}" for m in methods for s in ("mean", "sd", "n")])
    for mv, joint, axis in keys:
        row = [mv, joint, axis]
        for m in methods:
            c = cells.get((mv, joint, axis, m))
            if c is None:
                row += ["", "", ""]
            else:
                row += [repr(float(c["mean"])) if math.isfinite(c["mean"]) else "",
                        repr(float(c["sd"])) if math.isfinite(c["sd"]) else "", c["n_subjects"]]
        w.writerow(row)
    return buf.getvalue()


def records_csv(records: list[dict]) -> str:
    """Per-trial records as CSV (:data:`RECORD_COLUMNS`; floats to 6 significant digits)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=RECORD_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in RECORD_COLUMNS})
    return buf.getvalue()


# ------------------------------------------------------------------------------ validation summary

def movement_markdown(aggregated, movement: str, fusion: str, decimals: int, order: dict) -> str:
    """A movement's section of the validation report: Table 1 of Pearson r, then of RMSE."""
    return (f"### {movement} ({fusion}): Pearson r, mean ± SD over subjects\n\n"
            + table1_markdown(aggregated, movement, "r", decimals, order) + "\n\n"
            + "RMSE (degrees), mean ± SD over subjects\n\n"
            + table1_markdown(aggregated, movement, "rmse", decimals, order) + "\n")


def primary_summary_markdown(aggregated: dict, metric: str = "r", decimals: int | None = None,
                             movements: dict | None = None, order: dict | None = None) -> str:
    """One row per movement: the primary joint and axis, then mean ± SD over subjects of each technique,
    for each fusion method side by side.

    Parameters
    ----------
    aggregated : dict of str -> list of dict
        Fusion method -> rows of :func:`fusekin.score.aggregate`.
    metric : str
    decimals : int, optional
        Default ``[score] decimals``.
    movements : dict, optional
        Movement -> its ``joint`` and ``primary_axis``; default ``models/movements.toml``.
    order : dict, optional
        Column order of the methods (:func:`fusekin.score.canonical_order`); default
        :func:`fusekin.score.default_order`.
    """
    decimals = _decimals(decimals)
    movements = movement_table() if movements is None else movements
    order = default_order() if order is None else order
    fusions = list(aggregated)
    scored = [r for rows in aggregated.values() for r in rows if r["method"] != "MB"]
    methods = _methods(scored, row_order(scored, order))
    head = "| movement | joint axis | " + " | ".join(f"{m} {f}" for m in methods for f in fusions) + " |"
    out = [head, "|" + "---|" * (2 + len(methods) * len(fusions))]
    for mv, d in movements.items():
        cells = []
        for m in methods:
            for f in fusions:
                row = next((r for r in aggregated[f] if r["movement"] == mv and r["joint"] == d["joint"]
                            and r["axis"] == d["primary_axis"] and r["method"] == m and r["metric"] == metric),
                           None)
                cells.append("" if row is None else mean_sd(row["mean"], row["sd"], decimals))
        if any(cells):
            out.append(f"| {mv} | {d['joint']} {d['primary_axis']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def validation_summary_markdown(n_sessions: int, aggregated: dict, tables: dict, failures,
                                decimals: int, movements: dict, order: dict) -> str:
    """``summary.md`` of a validation: the primary axis of each movement (r, then RMSE to 0.1 degree),
    every movement's tables, and the trials not validated.

    Parameters
    ----------
    n_sessions : int
    aggregated : dict of str -> list of dict
        Fusion method -> aggregated rows.
    tables : dict of str -> dict of str -> str
        Fusion method -> movement -> :func:`movement_markdown`.
    failures : sequence of (session, trial, fusion, message)
    decimals, movements, order
        As :func:`primary_summary_markdown` (the RMSE summary takes 1 decimal).
    """
    fusions = list(aggregated)
    lines = ["# fusekin validation", "", f"sessions: {n_sessions}; fusion: {', '.join(fusions)}", "",
             "## Primary axis of each movement: Pearson r, mean ± SD over subjects", "",
             primary_summary_markdown(aggregated, "r", decimals, movements, order), "",
             "## Primary axis: RMSE (degrees), mean ± SD over subjects", "",
             primary_summary_markdown(aggregated, "rmse", 1, movements, order), ""]
    for fusion in fusions:
        lines += list(tables[fusion].values())
    if failures:
        lines += ["## Trials not validated", ""] + [f"- {s} {t} ({f}): {m}" for s, t, f, m in failures]
    return "\n".join(lines) + "\n"


def residual_markdown(kind: str, per_session) -> str:
    """The segment-frame calibration's residual: per fusion, technique and segment, the RMS angle of the
    per-frame offset about its mean over the static pose (degrees), mean ± SD over sessions.

    Parameters
    ----------
    kind : str
        ``mb`` or ``neutral``.
    per_session : sequence of dict
        Per session, fusion -> technique -> segment -> degrees
        (:func:`fusekin.kinematics.residual_table`).
    """
    lines = [f"## Segment-frame calibration ({kind}): residual over the static pose (degrees, mean ± SD "
             "over sessions)", ""]
    fusions = list(dict.fromkeys(f for ps in per_session for f in ps))
    for f in fusions:
        techs = list(dict.fromkeys(t for ps in per_session for t in ps.get(f, {})))
        segs = list(dict.fromkeys(s for ps in per_session for t in ps.get(f, {}).values() for s in t))
        lines += [f"{f}:", "", "| technique | " + " | ".join(segs) + " |", "|---|" + "---|" * len(segs)]
        for t in techs:
            cells = [_pooled_mean_sd([ps[f][t][s] for ps in per_session if t in ps.get(f, {})], 1) for s in segs]
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ UI-PRMD

def _pooled_mean_sd(vals, decimals: int) -> str:
    """Mean ± SD (ddof = 1) of the finite values; the value alone if one, empty if none."""
    v = np.asarray([x for x in vals if np.isfinite(x)], dtype=float)
    if v.size == 0:
        return ""
    if v.size == 1:
        return f"{v[0]:.{decimals}f}"
    return mean_sd(v.mean(), v.std(ddof=1), decimals)


def uiprmd_markdown(aggregated, entries, names: dict, kinds, decimals: int | None = None,
                    order: dict | None = None) -> str:
    """The README's UI-PRMD tables: primary-axis Pearson r per technique, pooled per joint kind, then
    per movement and joint, with the Vicon range of each angle (degrees) beside it.

    Parameters
    ----------
    aggregated : list of dict
        Rows over episodes (:func:`fusekin.studies.uiprmd.aggregate_episodes`): metrics ``r`` and
        ``vicon_range``, with ``n_episodes``.
    entries : sequence of (movement, joint, axis)
        The rows of the second table, in order (each movement's active joints on their primary axis).
    names : dict of str -> str
        Movement -> its name.
    kinds : sequence of str
        The joint kinds (``knee``, ...: a joint's name without its side) of the first table, in order.
    decimals : int, optional
        Default ``[score] decimals``.
    order : dict, optional
        Column order of the methods; default :func:`fusekin.score.default_order`.

    Returns
    -------
    str
        Markdown: (1) pooled over movements, per joint kind: mean ± SD over the entries of table 2 (each
        entry the mean over its episodes); (2) per movement and joint: mean ± SD over the episodes.

    Raises
    ------
    ValueError
        No entry is given.
    """
    decimals = _decimals(decimals)
    if not entries:
        raise ValueError("no aggregated rows for the movements' active joints")
    cell = {(r["movement"], r["joint"], r["axis"], r["method"], r["metric"]): r for r in aggregated}
    key = row_order(aggregated, default_order() if order is None else order)
    methods = [m for m in _methods(aggregated, key) if any(e + (m, "r") in cell for e in entries)]

    def mean(e, m, metric):
        c = cell.get(e + (m, metric))
        return np.nan if c is None else c["mean"]

    def rng(e):
        return np.nanmean([mean(e, m, "vicon_range") for m in methods])

    head = " | ".join(methods)
    rule = "---|" * len(methods)
    scored = [cell[e + (m, "r")] for e in entries for m in methods if e + (m, "r") in cell]
    n_ep = max(c["n_episodes"] for c in scored)
    subjects = ", ".join(sorted({k.split("_")[0] for c in scored for k in c.get("subjects", {})}))
    title = (f"**UI-PRMD subject {subjects} (up to {n_ep} episodes per movement): Kinect v2 vs Vicon, "
             "Pearson r on the primary axis, pooled over movements** (mean ± SD over the movement/joint "
             "entries of the second table; range: the Vicon angle's range, degrees)")
    lines = [title, "", f"| joint | axes | entries | range | {head} |", f"|---|---|---|---|{rule}"]
    for kind in kinds:
        es = [e for e in entries if e[1].rsplit("_", 1)[0] == kind]
        if not es:
            continue
        axes = ", ".join(dict.fromkeys(e[2] for e in es))
        vals = " | ".join(_pooled_mean_sd([mean(e, m, "r") for e in es], decimals) for m in methods)
        lines.append(f"| {kind} | {axes} | {len(es)} | {np.nanmean([rng(e) for e in es]):.0f} | {vals} |")
    lines += ["", "**Per movement** (mean ± SD over episodes)", "",
              f"| movement | joint | axis | range | {head} |", f"|---|---|---|---|{rule}"]
    for e in entries:
        vals = [score_cell(cell.get(e + (m, "r")), decimals) for m in methods]
        lines.append(f"| {e[0]} {names.get(e[0], '')} | {e[1]} | {e[2]} | {rng(e):.0f} | "
                     + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ terminal summaries

def _pct(x: float) -> str:
    return f"{100 * x:5.1f}%"


def state_table(states: dict, indent: str = "") -> list[str]:
    """Tracking-state fractions per Kinect joint group (``{group: {tracked, inferred, not_tracked}}``)."""
    out = [f"{indent}{'group':<12} tracked inferred not-tracked"]
    for g, f in states.items():
        out.append(f"{indent}{g:<12} {_pct(f['tracked'])}  {_pct(f['inferred'])}  {_pct(f['not_tracked'])}")
    return out


def gap_table(gaps: dict, indent: str = "") -> list[str]:
    """One line per marker with gaps (``{marker: {gaps, missing_frames, longest_gap_s}}``)."""
    return [f"{indent}{k:<10} {v['gaps']:3d} gap(s), {v['missing_frames']:6d} frames missing, "
            f"longest {v['longest_gap_s']:.2f} s" for k, v in gaps.items()]


def residual_table(residual_m: dict, indent: str = "  ") -> list[str]:
    """Registration residual per joint (metres in, millimetres out)."""
    return [f"{indent}{j:<14} {1000 * r:6.1f} mm" for j, r in residual_m.items()]


def clock_table(clocks: dict, indent: str = "  ") -> list[str]:
    """Clock offset, rate and lag confidence per (trial, sensor)."""
    return [f"{indent}{key:<40} offset {c['offset_s']:+.4f} s  rate {c['rate']:.6f}  "
            f"confidence {c['lag_confidence']:.2f}" for key, c in clocks.items()]


def uiprmd_median_markdown(records, entries, methods) -> str:
    """Per movement and active joint (primary axis): the median over episodes of Pearson r and RMSE
    (degrees) of each of ``methods`` (e.g. TP raw and calibrated), and the median Vicon range.

    Parameters
    ----------
    records : list of dict
        Per-episode rows (:func:`fusekin.studies.uiprmd.validate_uiprmd`).
    entries : sequence of (movement, joint, axis)
    methods : sequence of str
    """
    cols = " | ".join(f"{m} r | {m} RMSE" for m in methods)
    lines = ["**Median over episodes, primary axis** (r; RMSE in degrees; range: median Vicon range, "
             "degrees)", "", f"| movement | joint | axis | range | {cols} |",
             "|---|---|---|---|" + "---|---|" * len(methods)]
    for mv, j, ax in entries:
        rows = [r for r in records if (r["movement"], r["joint"], r["axis"]) == (mv, j, ax)]
        cells = [f"{np.nanmedian([r['vicon_range'] for r in rows if r['method'] == methods[0]]):.0f}"]
        for m in methods:
            mine = [r for r in rows if r["method"] == m]
            cells += [f"{np.nanmedian([r['r'] for r in mine]):.3f}" if mine else "",
                      f"{np.nanmedian([r['rmse'] for r in mine]):.1f}" if mine else ""]
        lines.append(f"| {mv} | {j} | {ax} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
