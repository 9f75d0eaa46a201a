"""Generalisation of the fusion (issue 10): one configuration on every stress scenario.

    python bench/bench_generalisation.py [--scenarios white_jitter heights ...] [--out gen.json]

For every scenario of ``scenarios/stress/`` plus ``default`` and ``wide`` it simulates a small cohort
into a temporary folder (by default 2 subjects, each the static trial and ``--movements`` once each: see
:data:`MOVEMENTS`), runs ``ukf``, ``mean`` (the frame-by-frame average of the two
``single:`` outputs), ``select`` and ``single:SENSOR`` for each Kinect through one
:class:`fusekin.pipeline.SessionRun` per session. Nothing is tuned per scenario: every run uses the
repository's model files.

Per scenario, pooled over all samples (3-D error norm against ``truth/<trial>.npz`` ``joints`` on
each method's 30 Hz grid, within the reference trial, on the samples where every method is finite):

* ``ukf/mean`` over all samples, over the ``clean`` samples (neither sensor's nearest frame, in true
  time, has class 1, 2 or 5: occluded or swapped) and over the ``occluded`` ones (at least one has);
* ``ukf/select``, ``ukf/best single`` (the single sensor with the lower all-sample RMSE);
* ``coverage``: ukf's 2-sd coverage per coordinate (bench_accuracy.position_scores);
* ``combinable`` ukf/mean: each method's RMSE with the FLOOR taken out in quadrature,
  sqrt(max(RMSE^2 - floor^2, 0)), over all samples (0 where a method is at or below the floor).

How the floor comes from the truth (a definition, labelled as such): the bench sets
``[truth] systematic = true``, so the truth holds each sensor's systematic error b_k (joint offset,
per-subject, per-sensor and pose-dependent bias; before jitter, occlusion and glitches). b_k is carried
through the pipeline's own estimated pose and joint-offset correction (:func:`systematic_in_pipeline`:
what the sensor's frames would be off by through the pipeline with no jitter, occlusion or glitch) and
interpolated onto the output grid. Then

* ``floor`` = RMS |(b_1 + b_2) / 2|: the systematic error of the plain average, which no fixed
  weighting of two equally good sensors removes (with b_k = c + p_k, c shared and p_k per sensor,
  independent and of equal size, the average is the best fixed weighting);
* ``half_diff`` = RMS |(b_1 - b_2) / 2|, what the sensors disagree on systematically; under that model
  the SHARED part is ``shared`` = sqrt(floor^2 - half_diff^2) (RMS of c) and each sensor's own part
  ``own`` = sqrt(2) half_diff (RMS of p_k). A scenario is PER-SENSOR DOMINATED (the issue's third bar
  applies) when own > shared.

Where the mean itself is at or below the floor, ``combinable`` is n/a and its bar is not judged.
The floor includes what the alignment adds (pose and joint-offset estimates spoiled by occlusion in
the static trial become systematic errors of that sensor), and it is not a strict bound: a method that
uses more than the two sensors' frames (ukf's bone-length constraints) can go below it.

A second table gives, per scenario, the same split on the sensors' TRUE poses and clocks (no
pipeline, :func:`true_pose_split`): how far the two sensors disagree where both report Tracked, the
shared c and own p_k systematic parts, and mean / better sensor against the truth, for comparison with
the real multi-view figure of issue 10 (views disagree by 66-72 mm RMS per joint after rigid
registration; their average 0.86-0.89 x the better view against a third view).

The bars (issue 10) are printed per scenario: clean ukf/mean <= 1.00, occluded ukf/mean <= 0.65,
coverage 90-98 %, combinable ukf/mean <= 0.80; per-sensor dominated: ukf/mean <= 0.95,
ukf/select <= 0.80, ukf/best single <= 0.70.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_accuracy import position_scores, truth_on
from fusekin.compare import jsonable
from fusekin.io.session import read_session
from fusekin.models import scenarios_dir
from fusekin.pipeline import SessionRun
from fusekin.recording import TRACKED
from fusekin.simulate.cohort import simulate_cohort
from fusekin.simulate.stats import kinect_in_lab
from fusekin.simulate.truth import load_trial_truth, load_truth

#: Error classes that make a sample "occluded or swapped" (kinect.CLASS_CODES 1, 2, 5), as issue 10 splits.
DISTURBED = (1, 2, 5)
#: The reduced protocol of each simulated session (after the static trial), one repetition each.
MOVEMENTS = ("knee_flexion", "shoulder_abduction", "hip_abduction", "elbow_flexion")
BARS = {"clean": 1.00, "occluded": 0.65, "combinable": 0.80,
        "all_per_sensor": 0.95, "select_per_sensor": 0.80, "single_per_sensor": 0.70}


def family() -> list[str]:
    """The scenarios the bench runs: default, wide and every ``scenarios/stress/*.toml``."""
    return ["default", "wide"] + [f"stress/{p.stem}" for p in sorted((scenarios_dir() / "stress").glob("*.toml"))]


def nearest_classes(t_eval: np.ndarray, truth: dict, sensor: str) -> np.ndarray:
    """(K, 25) error class of the sensor's frame nearest in true time to each of ``t_eval``."""
    tr, cls = truth[f"{sensor}_t_ref"], truth[f"{sensor}_class"]
    i = np.clip(np.searchsorted(tr, t_eval), 1, len(tr) - 1)
    return cls[np.where(np.abs(tr[i - 1] - t_eval) <= np.abs(tr[i] - t_eval), i - 1, i)]


def systematic_in_pipeline(run: SessionRun, trial, truth: dict, truth_json: dict, sensor: str) -> np.ndarray:
    """A sensor's systematic error (K, 25, 3) in the pipeline's lab frame, m, at its own frames.

    The simulator's systematic point (true anatomical point + ``<sensor>_systematic``) is taken into
    camera space by the TRUE pose, then given the pipeline's joint-offset correction of that frame
    (the displacement :meth:`SessionAlignment.corrected` applies to the recorded frame) and mapped
    back by the ESTIMATED pose; the true point is subtracted. So it is what the sensor's frames would
    be off by through the pipeline with no jitter, occlusion or glitch.
    """
    rec = run.recs(trial)[sensor]
    sys_lab = truth[f"{sensor}_systematic"].astype(float)
    if sys_lab.shape[0] != rec.joints.shape[0]:
        raise ValueError(f"{trial.id} {sensor}: {sys_lab.shape[0]} truth rows for {rec.joints.shape[0]} frames")
    p_true = truth_on(truth[f"{sensor}_t_ref"], truth["t"], truth["joints"])
    R, t = np.asarray(truth_json["sensors"][sensor]["R"]), np.asarray(truth_json["sensors"][sensor]["t"])
    cam = (p_true + sys_lab - t) @ R                                  # p_cam = R^T (p_lab - t)
    delta = np.nan_to_num(run.alignment.corrected(sensor, rec).joints - rec.joints)
    return run.alignment.poses[sensor].apply(cam + delta) - p_true


def _n2(x: np.ndarray) -> np.ndarray:
    return np.sum(x ** 2, axis=-1)


def true_pose_split(path: Path, trial, sensors) -> dict:
    """Squared-norm samples of the sensors' errors on their TRUE poses and clocks (no pipeline), for
    comparing the scenario with the real multi-view figure of issue 10: ``disagree`` between the two
    sensors where both report Tracked, the systematic ``shared`` ((b_1 + b_2) / 2) and ``half_diff``
    ((b_1 - b_2) / 2) parts, and each sensor's and the average's total error against the truth
    (``e_<sensor>``, ``e_mean``, where both report Tracked). Times: the first sensor's frames."""
    a, b = (kinect_in_lab(path, trial.id, k) for k in sensors)
    truth = load_trial_truth(path, trial.id)
    t = a["t_ref"]
    inside = np.isfinite(a["truth"][..., 0])
    bj = truth_on(t, b["t_ref"], b["joints"])
    both = inside & (a["state"] == TRACKED) & (truth_on(t, b["t_ref"], b["state"].astype(float)) == TRACKED)
    sa = truth[f"{sensors[0]}_systematic"].astype(float)
    sb = truth_on(t, b["t_ref"], truth[f"{sensors[1]}_systematic"].astype(float))
    return {"disagree": _n2(a["joints"] - bj)[both], "shared": _n2(0.5 * (sa + sb))[inside],
            "half_diff": _n2(0.5 * (sa - sb))[inside], f"e_{sensors[0]}": _n2(a["joints"] - a["truth"])[both],
            f"e_{sensors[1]}": _n2(bj - a["truth"])[both], "e_mean": _n2(0.5 * (a["joints"] + bj) - a["truth"])[both]}


def split_summary(samples: list[dict]) -> dict:
    """RMS (m) of each :func:`true_pose_split` quantity pooled over trials, plus ``shared_c`` and
    ``own_p`` (the model c + p_k of the module notes) and ``mean/better``."""
    r = {k: float(np.sqrt(np.nanmean(np.concatenate([s[k] for s in samples])))) for k in samples[0]}
    r["shared_c"] = float(np.sqrt(max(r["shared"] ** 2 - r["half_diff"] ** 2, 0.0)))
    r["own_p"] = float(np.sqrt(2.0) * r["half_diff"])
    r["mean/better"] = r["e_mean"] / min(v for k, v in r.items() if k.startswith("e_") and k != "e_mean")
    return r


def trial_errors(run: SessionRun, trial, truth: dict, truth_json: dict) -> dict:
    """Squared 3-D errors (K, 25) per method on the output grid, the floor's, and the class masks."""
    kin = list(run.session.kinects)
    comb = {m: run.combined(trial, m) for m in ["ukf", "mean", "select"] + [f"single:{k}" for k in kin]}
    t = comb["ukf"].t
    inside = (t >= truth["t"][0]) & (t <= truth["t"][-1])
    ref = truth_on(t[inside], truth["t"], truth["joints"])
    e2 = {m: np.sum((c.joints[inside] - ref) ** 2, axis=-1) for m, c in comb.items()}
    sysk = [truth_on(t[inside], truth[f"{k}_t_ref"], systematic_in_pipeline(run, trial, truth, truth_json, k))
            for k in kin]
    disturbed = np.zeros(ref.shape[:2], dtype=bool)
    for k in kin:
        disturbed |= np.isin(nearest_classes(t[inside], truth, k), DISTURBED)
    pos = position_scores(comb["ukf"], truth, kin)
    return {"e2": e2, "floor2": np.sum((0.5 * (sysk[0] + sysk[1])) ** 2, axis=-1),
            "half_diff2": np.sum((0.5 * (sysk[0] - sysk[1])) ** 2, axis=-1), "disturbed": disturbed,
            "within": pos["within_2sd"], "n_coord": pos["n_coord"]}


def pooled(trials: list[dict]) -> dict:
    """Pooled RMSEs per method (all, clean, occluded), the floor, coverage and sample counts."""
    e2 = {m: np.concatenate([tr["e2"][m].ravel() for tr in trials]) for m in trials[0]["e2"]}
    floor2 = np.concatenate([tr["floor2"].ravel() for tr in trials])
    half2 = np.concatenate([tr["half_diff2"].ravel() for tr in trials])
    dist = np.concatenate([tr["disturbed"].ravel() for tr in trials])
    ok = np.isfinite(floor2) & np.all([np.isfinite(v) for v in e2.values()], axis=0)
    rms = {}
    for m, v in e2.items():
        rms[m] = {"all": float(np.sqrt(v[ok].mean())), "clean": float(np.sqrt(v[ok & ~dist].mean())),
                  "occluded": float(np.sqrt(v[ok & dist].mean())) if (ok & dist).any() else float("nan")}
        rms[m]["combinable"] = float(np.sqrt(max(rms[m]["all"] ** 2 - floor2[ok].mean(), 0.0)))
    f2, h2 = float(floor2[ok].mean()), float(half2[ok].mean())
    return {"rmse_m": rms, "floor_m": np.sqrt(f2), "half_diff_m": np.sqrt(h2),
            "shared_m": np.sqrt(max(f2 - h2, 0.0)), "own_m": np.sqrt(2.0 * h2),
            "coverage_2sd": sum(tr["within"] for tr in trials) / sum(tr["n_coord"] for tr in trials),
            "samples": int(ok.sum()), "occluded_fraction": float((ok & dist).sum() / ok.sum())}


def ratios(p: dict) -> dict:
    """The issue's ratios and which bars they meet."""
    r = p["rmse_m"]
    singles = [m for m in r if m.startswith("single:")]
    best = min(singles, key=lambda m: r[m]["all"])
    q = {"all": r["ukf"]["all"] / r["mean"]["all"], "clean": r["ukf"]["clean"] / r["mean"]["clean"],
         "occluded": r["ukf"]["occluded"] / r["mean"]["occluded"],
         "select": r["ukf"]["all"] / r["select"]["all"], "single": r["ukf"]["all"] / r[best]["all"],
         "best_single": best,
         "combinable": (r["ukf"]["combinable"] / r["mean"]["combinable"]
                        if r["mean"]["combinable"] > 0 else float("nan"))}
    per_sensor = p["own_m"] > p["shared_m"]
    bars = {"clean": q["clean"] <= BARS["clean"], "occluded": q["occluded"] <= BARS["occluded"],
            "coverage": 0.90 <= p["coverage_2sd"] <= 0.98}
    if np.isfinite(q["combinable"]):      # not judged where the mean itself is at or below the floor
        bars["combinable"] = q["combinable"] <= BARS["combinable"]
    if per_sensor:
        bars.update({"all_per_sensor": q["all"] <= BARS["all_per_sensor"],
                     "select_per_sensor": q["select"] <= BARS["select_per_sensor"],
                     "single_per_sensor": q["single"] <= BARS["single_per_sensor"]})
    return {**q, "per_sensor_dominated": per_sensor, "bars": {k: bool(v) for k, v in bars.items()}}


def run_scenario(name: str, work: Path, subjects: int, movements, seed: int | None, log=print) -> dict:
    """Simulate the scenario's reduced cohort under ``work`` and score every method on it."""
    src = scenarios_dir() / f"{name}.toml"
    wrap = work / f"{name.replace('/', '_')}.toml"
    wrap.write_text(f'extends = "{src.as_posix()}"\n\n[protocol]\nmovements = {json.dumps(list(movements))}\n'
                    'repetitions = 1\n\n[truth]\nsystematic = true\n')
    paths = simulate_cohort(wrap, work / wrap.stem, subjects=subjects, seed=seed)
    trials, split = [], []
    for path in paths:
        session, tj = read_session(path), load_truth(path)
        run = SessionRun(session)
        for tr in session.trials:
            trials.append(trial_errors(run, tr, load_trial_truth(path, tr.id), tj))
            split.append(true_pose_split(path, tr, list(session.kinects)))
    p = pooled(trials)
    return {"scenario": name, "subjects": subjects, "trials": len(trials), **p, "ratios": ratios(p),
            "true_pose_split_m": split_summary(split)}


def print_table(results: list[dict]) -> None:
    print("| scenario | ukf mm | mean mm | floor mm (shared / own) | ukf/mean all | clean | occluded (frac) | "
          "ukf/select | ukf/best single | combinable ukf/mean | coverage 2sd | bars met |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for res in results:
        q, r = res["ratios"], res["rmse_m"]
        met = [k for k, v in q["bars"].items() if v]
        failed = [k for k, v in q["bars"].items() if not v]
        print(f"| {res['scenario']}{' (per-sensor)' if q['per_sensor_dominated'] else ''} | "
              f"{1000 * r['ukf']['all']:.1f} | {1000 * r['mean']['all']:.1f} | "
              f"{1000 * res['floor_m']:.1f} ({1000 * res['shared_m']:.1f} / {1000 * res['own_m']:.1f}) | {q['all']:.3f} | "
              f"{q['clean']:.3f} | {q['occluded']:.3f} ({100 * res['occluded_fraction']:.1f} %) | {q['select']:.3f} | "
              f"{q['single']:.3f} | {'n/a' if not np.isfinite(q['combinable']) else format(q['combinable'], '.3f')} | "
              f"{100 * res['coverage_2sd']:.1f} % | "
              f"{len(met)}/{len(met) + len(failed)}{' (fails: ' + ', '.join(failed) + ')' if failed else ''} |")


def print_split(results: list[dict]) -> None:
    print("\nOn the sensors' TRUE poses and clocks (no pipeline; compare the real multi-view figure of issue 10: "
          "views disagree by 66-72 mm, mean / better view 0.86-0.89 against a third view):")
    print("| scenario | disagreement, both Tracked (mm) | systematic shared c / own p_k (mm) | "
          "mean / better sensor vs truth |")
    print("|---|---|---|---|")
    for res in results:
        s = res["true_pose_split_m"]
        print(f"| {res['scenario']} | {1000 * s['disagree']:.1f} | {1000 * s['shared_c']:.1f} / {1000 * s['own_p']:.1f} | "
              f"{s['mean/better']:.3f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="*", default=None,
                    help="scenario names (default, wide, stress/NAME or just NAME for a stress one); default all")
    ap.add_argument("--subjects", type=int, default=2, help="subjects simulated per scenario (default 2)")
    ap.add_argument("--movements", nargs="*", default=list(MOVEMENTS),
                    help=f"movement trials after the static one, once each (default {' '.join(MOVEMENTS)})")
    ap.add_argument("--seed", type=int, default=None, help="cohort seed (default: each scenario's own)")
    ap.add_argument("--out", type=Path, default=None, help="write the per-scenario results as JSON")
    args = ap.parse_args(argv)
    names = family() if not args.scenarios else [
        n if n in ("default", "wide", "quick", "sensor_specific") or "/" in n else f"stress/{n}"
        for n in args.scenarios]
    t0, results = time.perf_counter(), []
    with tempfile.TemporaryDirectory(prefix="fusekin_gen_") as tmp:
        for name in names:
            t1 = time.perf_counter()
            results.append(run_scenario(name, Path(tmp), args.subjects, args.movements, args.seed))
            print(f"{name}: {results[-1]['trials']} trials, {time.perf_counter() - t1:.0f} s", file=sys.stderr)
    print_table(results)
    print_split(results)
    print(f"\n{len(results)} scenarios, {args.subjects} subject(s) x static + {len(args.movements)} movements each, "
          f"one configuration (the repository's model files), {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(jsonable(results), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
