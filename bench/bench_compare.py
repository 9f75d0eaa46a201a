"""``fusekin compare`` from nothing to a finished report: the bars of issue 12.

    OPENBLAS_NUM_THREADS=1 python bench/bench_compare.py [--jobs 2] [--full]

Times, as a user would run them (a fresh ``fusekin`` process each, imports included):

* ``fusekin compare -o TMP --jobs N``: with no session it simulates the built-in quick cohort
  (``scenarios/quick.toml``: 2 subjects, 4 trials) into a temporary folder, runs every trial through
  ukf, mean, select and each single sensor and every technique, and writes the report. Bar: < 120 s
  on 2 cores.
* the baseline in the same run: ``fusekin simulate quick`` then ``fusekin validate --fusion select`` on
  it (what a user ran before compare, for one method), and the ratio.
* ``--subjects N``: N subjects of the default cohort simulated, then ``fusekin compare`` on them with
  ``--jobs N``; the time per subject and its projection to the 28 subjects of the full cohort (an upper
  bound: the start-up and the ten figures, drawn once per run, are counted 28 / N times). With N = 2 and
  2 jobs each worker scores one whole session, as in the full cohort.
* ``--full``: the default cohort (``scenarios/default.toml``: 28 subjects, 1,428 trials) simulated with
  ``--jobs N``, then ``fusekin compare SESSIONS --jobs N`` on it. Bar: < 600 s on 2 cores with 2 jobs.
  Long: run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _timed(cmd: list[str]) -> float:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    subprocess.run(cmd, check=False, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="also the full default cohort (long)")
    ap.add_argument("--subjects", type=int, default=0, help="also N default subjects, projected to 28")
    args = ap.parse_args(argv)
    fk = [sys.executable, "-m", "fusekin.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t_cmp = _timed(fk + ["compare", "-o", str(tmp / "report"), "--jobs", str(args.jobs), "--quiet"])
        ok = (tmp / "report" / "index.html").is_file()
        t_sim = _timed(fk + ["simulate", "quick", "-o", str(tmp / "quick"), "--quiet"])
        sessions = sorted(str(p) for p in (tmp / "quick").iterdir())
        t_val = _timed(fk + ["validate", *sessions, "--out", str(tmp / "val"), "--fusion", "select"])
        print(f"quick cohort, --jobs {args.jobs}, {os.cpu_count()} cores visible")
        print(f"  fusekin compare (simulate + 4 trials x every method + report): {t_cmp:6.1f} s "
              f"{'(report written)' if ok else '(NO REPORT)'}  bar < 120 s -> {'PASS' if ok and t_cmp < 120 else 'FAIL'}")
        print(f"  baseline: simulate {t_sim:.1f} s + validate --fusion select {t_val:.1f} s = {t_sim + t_val:.1f} s; "
              f"compare / baseline = {t_cmp / (t_sim + t_val):.2f}")
        if args.subjects:
            _timed(fk + ["simulate", "default", "-o", str(tmp / "some"), "--subjects", str(args.subjects),
                         "--jobs", str(args.jobs), "--quiet"])
            some = sorted(str(p) for p in (tmp / "some").iterdir())
            t_s = _timed(fk + ["compare", *some, "-o", str(tmp / "some_report"), "--jobs", str(args.jobs), "--quiet"])
            print(f"{len(some)} default subject(s), --jobs {args.jobs}: compare {t_s:.0f} s, {t_s / len(some):.1f} s "
                  f"per subject; projected to 28 subjects: {28 * t_s / len(some):.0f} s (bar < 600 s)")
        if args.full:
            t_fs = _timed(fk + ["simulate", "default", "-o", str(tmp / "full"), "--jobs", str(args.jobs), "--quiet"])
            full = sorted(str(p) for p in (tmp / "full").iterdir())
            t_fc = _timed(fk + ["compare", *full, "-o", str(tmp / "full_report"), "--jobs", str(args.jobs), "--quiet"])
            print(f"full default cohort ({len(full)} subjects): simulate {t_fs:.0f} s, compare {t_fc:.0f} s; "
                  f"bar < 600 s -> {'PASS' if t_fc < 600 else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
