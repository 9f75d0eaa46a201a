"""Agreement between a method's angles and the marker-based reference, aggregated per trial -> subject
(mean over repetitions) -> cohort (mean +- SD over subjects), as the study did (Matias 2016). The
per-trial scores are :func:`fusekin.stats.pearson` and :func:`fusekin.stats.rmse`; the tables that show
the aggregates are written by :mod:`fusekin.report.tables`.

Rows are ordered by movement, joint, axis, method and metric: joints in the body model's order
(``models/body11.toml``), axes and methods in the order of ``[score]`` (``models/preprocess.toml``).
"""
from __future__ import annotations

import numpy as np

from fusekin.models import joint_names, settings

#: The keys that identify a record; every other numeric key of a record is a metric.
ID_KEYS = ("subject", "movement", "trial", "joint", "method", "axis")
_GROUP_KEYS = ("movement", "joint", "method", "axis")
#: The keys of an aggregated row, in sort order.
ORDER_KEYS = ("movement", "joint", "axis", "method", "metric")
_SEP = "\x1f"


def _group(keys: list[str]):
    """Integer group ids in first-seen order, and the key of each group."""
    uniq, first, inv = np.unique(np.asarray(keys, dtype=object).astype(str), return_index=True,
                                 return_inverse=True)
    order = np.argsort(first)                 # first-seen order keeps the caller's ordering
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[np.ravel(inv)], uniq[order]


def _grouped_mean(values, gid, n_groups):
    ok = np.isfinite(values)
    cnt = np.bincount(gid[ok], minlength=n_groups)
    tot = np.bincount(gid[ok], weights=values[ok], minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, tot / cnt, np.nan)
    return mean, cnt


def aggregate(records, metrics=None, fisher_z: bool = False, correlation_metrics=("r",),
              order: dict | None = None) -> list[dict]:
    """Per-trial scores -> subject means over repetitions -> cohort mean +- SD over subjects.

    Parameters
    ----------
    records : iterable of dict
        One per trial, joint, method and axis: the keys of :data:`ID_KEYS` (``subject, movement,
        trial, joint, method, axis``) plus metric values (e.g. ``"r"``, ``"rmse"``; NaN = not scored).
    metrics : sequence of str, optional
        Which metrics to aggregate; default every non-identifying key of the first record.
    fisher_z : bool
        Average the correlation metrics as Fisher z = artanh(r) and transform the means back (at both
        levels). The study averaged r plainly, the default; with ``fisher_z`` the SD is still that of the
        subject-level r values, in r units.
    correlation_metrics : sequence of str
        Which metrics are correlations (for ``fisher_z``).
    order : dict, optional
        The canonical orders of the rows (:func:`canonical_order`); default :func:`default_order`.

    Returns
    -------
    list of dict
        One row per (movement, joint, method, axis, metric), ordered by movement, joint, axis, method
        (canonical orders where known, else first seen), with keys ``movement, joint, method, axis,
        metric, mean, sd`` (SD over subjects, ddof = 1; NaN for one subject), ``n_subjects`` (with a
        finite value), ``n_trials`` (finite trial values) and ``subjects`` (subject -> its mean).

    Raises
    ------
    ValueError
        A record lacks an identifying key, or the same trial is scored twice.
    """
    order = default_order() if order is None else order
    records = list(records)
    if not records:
        return []
    for i, rec in enumerate(records):
        missing = [k for k in ID_KEYS if k not in rec]
        if missing:
            raise ValueError(f"record {i} lacks {', '.join(missing)}")
    if metrics is None:
        metrics = [k for k in records[0] if k not in ID_KEYS
                   and isinstance(records[0][k], (int, float, np.floating, np.integer))]
    trial_keys = [_SEP.join(str(r[k]) for k in ID_KEYS) for r in records]
    tid, tkeys = _group(trial_keys)
    if tkeys.size != len(records):
        dup = np.nonzero(np.bincount(tid) > 1)[0][0]
        raise ValueError("trial scored twice: " + ", ".join(
            f"{k}={v}" for k, v in zip(ID_KEYS, str(tkeys[dup]).split(_SEP))))
    sid, skeys = _group([_SEP.join(str(r[k]) for k in (*_GROUP_KEYS, "subject")) for r in records])
    # the cohort group of each subject group: its key without the subject
    s_parts = [str(k).split(_SEP) for k in skeys]
    cid, ckeys = _group([_SEP.join(p[:4]) for p in s_parts])
    subject_of = [p[4] for p in s_parts]

    rows = []
    for metric in metrics:
        v = np.array([float(r.get(metric, np.nan)) for r in records])
        z = fisher_z and metric in correlation_metrics
        if z:
            v = np.arctanh(np.clip(v, -1 + 1e-15, 1 - 1e-15))
        subj_mean, trial_cnt = _grouped_mean(v, sid, skeys.size)
        coh_mean, subj_cnt = _grouped_mean(subj_mean, cid, ckeys.size)
        subj_r = np.tanh(subj_mean) if z else subj_mean
        sq = np.where(np.isfinite(subj_r), (subj_r - _grouped_mean(subj_r, cid, ckeys.size)[0][cid]) ** 2, np.nan)
        ss, _ = _grouped_mean(sq, cid, ckeys.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            sd = np.where(subj_cnt > 1, np.sqrt(ss * subj_cnt / (subj_cnt - 1)), np.nan)
        mean = np.tanh(coh_mean) if z else coh_mean
        n_trials = np.bincount(cid, weights=trial_cnt, minlength=ckeys.size).astype(int)
        for g, key in enumerate(ckeys):
            movement, joint, method, axis = str(key).split(_SEP)
            members = np.nonzero(cid == g)[0]
            rows.append({"movement": movement, "joint": joint, "method": method, "axis": axis,
                         "metric": metric, "mean": float(mean[g]), "sd": float(sd[g]),
                         "n_subjects": int(subj_cnt[g]), "n_trials": int(n_trials[g]),
                         "subjects": {subject_of[s]: float(subj_r[s]) for s in members}})
    return sorted(rows, key=row_order(rows, order))


def _rank(canonical, seen):
    order = {name: i for i, name in enumerate(canonical)}
    for name in seen:
        order.setdefault(name, len(order))
    return order


def canonical_order(score: dict, joints) -> dict:
    """The known orders of the row keys: ``joint`` (``joints``, the body model's), ``axis`` and ``method``
    (``score["axes"]``, ``score["methods"]``: the ``[score]`` settings)."""
    return {"joint": tuple(joints), "axis": tuple(score["axes"]), "method": tuple(score["methods"])}


def calibrated_order(order: dict, kind: str) -> dict:
    """``order`` with each technique's calibrated column ``<technique>_<kind>`` right after it (side by
    side); unchanged for ``none``.

    >>> calibrated_order({"method": ("MB", "TP", "EB")}, "mb")["method"]
    ('MB', 'TP', 'TP_mb', 'EB', 'EB_mb')
    """
    if kind == "none":
        return order
    return {**order, "method": tuple(x for m in order["method"]
                                     for x in ((m,) if m in ("MB", "SDK") else (m, f"{m}_{kind}")))}


def default_order() -> dict:
    """:func:`canonical_order` of ``[score]`` (``models/preprocess.toml``) and body11's joints."""
    return canonical_order(settings()["score"], joint_names())


def row_order(rows, order: dict):
    """Sort key of aggregated rows: by :data:`ORDER_KEYS`, each value by its rank in ``order`` (a dict of
    key -> canonical sequence, :func:`canonical_order`), then values not listed in the order first seen."""
    ranks = {k: _rank(order.get(k, ()), [r[k] for r in rows]) for k in ORDER_KEYS}
    return lambda r: tuple(ranks[k][r[k]] for k in ORDER_KEYS)
