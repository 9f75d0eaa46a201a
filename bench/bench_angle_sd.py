"""Is the angle sd honest? The 2-sd coverage of true angle errors on the simulator (issue 11's bar:
90-98 %, TP, primary and secondary axes, ukf).

    python bench/bench_angle_sd.py /tmp/sdsim/S01 /tmp/sdsim/S02 [--trials 10] [--methods TP] [--out x.json]

Sessions made by ``fusekin simulate default -o /tmp/sdsim --subjects 2`` (anywhere outside the
repository). Per movement trial (first repetitions of every movement first, as bench_accuracy):

* the angles and their sd: :class:`fusekin.pipeline.SessionRun` ``angles(trial, fusion)`` and
  :func:`fusekin.pipeline_sd.session_angle_sd` (the fusion's joint covariance through the technique's
  frames and Euler decomposition by the unscented transform), on the reference's frames (100 Hz);
* the TRUE angle of a technique: the same technique applied to the simulator's true joint centres
  (``truth/<trial>.npz`` ``joints``: the anatomical point behind each Kinect joint, on the same frames),
  through the same :func:`fusekin.kinematics.technique_angles_of`. Not the marker-based reference angles
  (``truth`` ``angles`` or MB): Kinect-derived segment frames differ from the anatomical ones by
  constant rotations (which joints define an axis) that no sd of the joints can cover; what the sd
  claims to cover is the error of the technique's angle caused by the joints' error;
* the error, wrapped to [-180, 180) degrees, and whether it lies within 2 sd.

Coverage is reported per technique and fusion for the movement's own joint, its primary axis
(``models/movements.toml``) and its two secondary axes, and for all ten joints and three axes pooled;
a Gaussian error with an honest sd gives 95.4 %. ``mean |err| / sd`` (the RMS of err/sd, the "normalised
error"; 1 for an honest Gaussian sd) says whether the sd is too small (> 1) or too large (< 1).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from fusekin.angle_sd import wrap_deg
from fusekin.io.session import read_session
from fusekin.models import body_model_for, joint_names, kinect_model, movements
from fusekin.kinematics import technique_angles_of
from fusekin.pipeline import SessionRun, primary_of
from fusekin.align import uncalibrated_sd
from fusekin.pipeline_sd import fusion_cov, interp_linear, trial_angle_sd
from fusekin.simulate.truth import load_trial_truth
from fusekin.validate import joint_axes


def trial_errors(run: SessionRun, path: Path, trial, fusion: str, methods, systematic: bool = True) -> dict:
    """method -> (err (N, 10, 3) deg, sd (N, 10, 3) deg) of one trial against the truth; ``systematic``
    False (a diagnostic): the sd from the fusion's covariance without the uncalibrated joints'
    systematic term."""
    ta = run.angles(trial, fusion)
    cov = None
    if not systematic:
        sys_sd = uncalibrated_sd(run.alignment.offsets[k] for k in ta.combined.info["sensors"]
                                 if k in run.alignment.offsets)
        cov = fusion_cov(run, trial, fusion, ta.combined) - sys_sd[:, None, None] ** 2 * np.eye(3)
    sd = trial_angle_sd(run, trial, fusion, ta.t, ta.combined, methods, model=ta.model, cov=cov)
    truth = load_trial_truth(path, trial.id)
    true_joints = interp_linear(ta.t, truth["t"], truth["joints"].astype(float))
    vertical = run.session.vertical if run.alignment.frame == "lab" else "y"
    out = {}
    for m in methods:
        true = technique_angles_of(m, vertical=vertical, model=ta.model)(true_joints)
        out[m] = (wrap_deg(ta.angles[m] - true), sd[m])
    return out


def counts(err: np.ndarray, sd: np.ndarray) -> dict:
    """Within-2-sd count, sample count, sum of (err/sd)^2 and of err^2 and sd^2 over the finite samples."""
    ok = np.isfinite(err) & np.isfinite(sd) & (sd > 0)
    e, s = err[ok], sd[ok]
    return {"within": int((np.abs(e) <= 2 * s).sum()), "n": int(ok.sum()), "z2": float(np.sum((e / s) ** 2)),
            "e2": float(np.sum(e ** 2)), "s2": float(np.sum(s ** 2))}


def add(acc: dict, c: dict) -> None:
    for k, v in c.items():
        acc[k] = acc.get(k, 0) + v


def position_diagnostics(run: SessionRun, path: Path, trial, fusion: str) -> dict:
    """Sum of per-coordinate Pearson correlations between the position errors of each segment's two
    axis joints (``kinect_axis``) and their count (what the joint-independence assumption ignores), and,
    where the fusion has an ``sd`` (ukf), the per-coordinate position errors within 2 sd and their count
    (bench_accuracy's coverage, here on this bench's trials)."""
    comb = run.combined(trial, fusion)
    truth = load_trial_truth(path, trial.id)
    e = comb.joints - interp_linear(comb.t, truth["t"], truth["joints"].astype(float))
    pos = {}
    if comb.sd is not None:
        ok = np.isfinite(e) & np.isfinite(comb.sd)[..., None]
        pos = {"pos_within": int((np.abs(e) <= 2 * comb.sd[..., None])[ok].sum()), "pos_n": int(ok.sum())}
    km = kinect_model()
    total, n = 0.0, 0
    for seg in body_model_for(trial.movement)["segment"].values():
        a, b = (km.index(j) for j in seg["kinect_axis"])
        for k in range(3):
            ok = np.isfinite(e[:, a, k]) & np.isfinite(e[:, b, k])
            if ok.sum() > 10:
                total += float(np.corrcoef(e[ok, a, k], e[ok, b, k])[0, 1])
                n += 1
    return {"r": total, "nr": n, **pos}


def evaluate(sessions, n_trials, fusions, methods, systematic: bool = True, log=print) -> dict:
    """Accumulated counts: (fusion, method, group) -> counts; groups ``primary``, ``secondary``, ``all``,
    and per movement ``<movement>:primary`` / ``:secondary``."""
    acc: dict = {}
    joints = joint_names()
    for path in sessions:
        session = read_session(path)
        t0 = time.perf_counter()
        run = SessionRun(session)
        log(f"{session.subject}: aligned in {time.perf_counter() - t0:.1f} s")
        trials = sorted(session.trials, key=lambda tr: (tr.repetition or 0, session.trials.index(tr)))
        for tr in trials[:n_trials] if n_trials else trials:
            pj, pax = primary_of(tr)
            j = joints.index(pj)
            a = joint_axes(pj, body_model_for(tr.movement)).index(pax)
            sec = [k for k in range(3) if k != a]
            for fusion in fusions:
                t1 = time.perf_counter()
                add(acc.setdefault((fusion, "-", "error correlation"), {}), position_diagnostics(run, path, tr, fusion))
                for m, (err, sd) in trial_errors(run, path, tr, fusion, methods, systematic).items():
                    for group, e, s in (("primary", err[:, j, a], sd[:, j, a]),
                                        ("secondary", err[:, j, sec], sd[:, j, sec]), ("all", err, sd)):
                        c = counts(e, s)
                        add(acc.setdefault((fusion, m, group), {}), c)
                        if group != "all":
                            add(acc.setdefault((fusion, m, f"{tr.movement}:{group}"), {}), c)
                log(f"  {tr.id} {fusion}: {time.perf_counter() - t1:.1f} s")
    return acc


def summary(acc: dict) -> dict:
    out = {}
    for (fusion, m, group), c in acc.items():
        if group == "error correlation":
            pos = c["pos_within"] / c["pos_n"] if c.get("pos_n") else None
            out[f"{fusion} {group}"] = {"mean_r": c["r"] / max(c["nr"], 1), "n": c["nr"], "position_coverage_2sd": pos}
        elif c["n"]:
            out[f"{fusion} {m} {group}"] = {"coverage_2sd": c["within"] / c["n"], "n": c["n"],
                                            "rms_err_over_sd": float(np.sqrt(c["z2"] / c["n"])),
                                            "rms_err_deg": float(np.sqrt(c["e2"] / c["n"])),
                                            "rms_sd_deg": float(np.sqrt(c["s2"] / c["n"]))}
    return out


def print_summary(res: dict) -> None:
    print("\n| fusion technique group | 2-sd coverage | RMS err/sd | RMS err (deg) | RMS sd (deg) | samples |")
    print("|---|---|---|---|---|---|")
    for k, v in res.items():
        if "mean_r" in v:
            continue
        print(f"| {k} | {100 * v['coverage_2sd']:.1f} % | {v['rms_err_over_sd']:.2f} | {v['rms_err_deg']:.2f} | "
              f"{v['rms_sd_deg']:.2f} | {v['n']} |")
    for k, v in res.items():
        if "mean_r" in v:
            print(f"\n{k}: mean Pearson r {v['mean_r']:.2f} between the position errors of each segment's two "
                  f"axis joints ({v['n']} segment-coordinate pairs; 0 if the joints were independent)")
            if v["position_coverage_2sd"] is not None:
                print(f"  position errors within 2 sd (per coordinate, all joints): "
                      f"{100 * v['position_coverage_2sd']:.1f} %")
    print("\nbar (ukf TP, primary and secondary axes, 90-98 %):")
    for g in ("primary", "secondary"):
        v = res.get(f"ukf TP {g}")
        if v:
            ok = 0.90 <= v["coverage_2sd"] <= 0.98
            print(f"  {g}: {100 * v['coverage_2sd']:.1f} % -> {'PASS' if ok else 'FAIL'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path, help="simulated session folders (with truth/)")
    ap.add_argument("--trials", type=int, default=10,
                    help="movement trials per session, first repetitions of every movement first (default 10: "
                         "one of each movement; 0 for all)")
    ap.add_argument("--fusions", nargs="*", default=["ukf"], help="default ukf (also: select, mean, single:K)")
    ap.add_argument("--methods", nargs="*", default=["TP"], help="techniques (default TP)")
    ap.add_argument("--no-systematic", action="store_true",
                    help="diagnostic: the sd without the uncalibrated joints' systematic term")
    ap.add_argument("--out", type=Path, default=None, help="write the summary as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = summary(evaluate(args.sessions, args.trials, args.fusions, args.methods, not args.no_systematic))
    print_summary(res)
    moves = sorted(movements())
    print(f"\n{len(args.sessions)} sessions, {args.trials or 'all'} trials each ({len(moves)} movements), "
          f"{time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
