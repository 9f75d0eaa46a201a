"""A whole cohort fused, every trial, ukf: the cohort bar of issue 15, measured from outside.

    OPENBLAS_NUM_THREADS=1 python bench/bench_cohort_fuse.py COHORT_DIR [--jobs 2]

COHORT_DIR holds one session folder per subject (``fusekin simulate default -o COHORT_DIR``: 28
subjects, about 51 trials each). Runs ``fusekin fuse SESSION --trial all --method ukf --out TMP/S
--quiet`` for every session, ``--jobs`` processes at a time (one session per process, as a lab would
script it), and prints the wall time of the whole cohort, the sum of the processes' CPU time, the
trials written and any session that failed. The first session is fused once beforehand so that the
filter's kernels are loaded from numba's cache, not compiled, in the timed run. Bar: < 120 s on 2
cores.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def fuse(session: Path, out: Path) -> tuple[int, float]:
    """One ``fusekin fuse --trial all`` in a fresh process: its exit status and CPU seconds (its own
    rusage, from ``os.wait4``)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "fusekin.cli", "fuse", str(session), "--trial", "all", "--method",
                          "ukf", "--out", str(out), "--quiet"], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        print(f"  {session.name}: exit {p.returncode}: {err.strip().splitlines()[-1:]}")
    return p.returncode, usage.ru_utime + usage.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cohort", type=Path)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    sessions = sorted(p for p in args.cohort.iterdir() if (p / "session.toml").exists())
    if not sessions:
        print(f"{args.cohort}: no session folders", file=sys.stderr)
        return 2
    print(f"OPENBLAS_NUM_THREADS=1 in each child; {len(sessions)} sessions, {args.jobs} processes at a time")
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        fuse(sessions[0], out / "warm")                     # kernels compiled or loaded into the cache
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.jobs) as pool:         # threads only wait on the child processes
            results = list(pool.map(lambda s: fuse(s, out / s.name), sessions))
        wall = time.perf_counter() - t0
        trials = sum(len(list((out / s.name).glob("*_fused.csv"))) for s in sessions)
    failed = sum(1 for rc, _ in results if rc)
    cpu = sum(c for _, c in results)
    print(f"cohort fused: {trials} trials of {len(sessions)} sessions in {wall:.1f} s wall ({cpu:.1f} s CPU in the "
          f"children, {cpu / max(trials, 1):.2f} s per trial), {failed} sessions failed")
    print(f"bar: < 120 s on 2 cores: {'met' if wall < 120 and not failed else 'NOT met'} ({wall:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
