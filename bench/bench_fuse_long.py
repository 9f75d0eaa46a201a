"""The whole `fusekin fuse` command on a long two-Kinect trial against a short one, measured from outside.

    OPENBLAS_NUM_THREADS=1 python bench/bench_fuse_long.py [--minutes 1 10]

Builds, in a temporary folder, a copy of examples/session_S01 without its marker reference (outputs on
the first Kinect's frames, 30 Hz) whose one trial is the knee-flexion trial tiled end to end to the
given length (each tile's times shifted by the trial's span plus one frame; the motion jumps at the
seams, where the gate may reject a few frames). Runs ``fusekin fuse DIR --trial all --method ukf`` on
each in a fresh process (reading, alignment, fusion, writing; the kernels loaded from their cache by a
first short run) and prints its wall time and peak resident set size (``ru_maxrss`` of the child),
its CPU time (``ru_utime + ru_stime``), then the cost per extra fused frame and the extra peak memory of the longest against the shortest.

Then, in another fresh process per session, the same command's stages timed one by one (the split):
reading (``pipeline.read_trials``), clock alignment (``align.session.trial_clocks``: the lags and the
clock models), pose refinement (``refined_poses``), calibration (the joint-offset calibration,
``calibrate_offsets``, and the rest of ``SessionRun``: static pose registration, bone lengths, the
reference's static calibration), fusion (``fusekin.fuse_trial``) and writing (``fusekin.write``), each
in CPU seconds of the process (``time.process_time``: the machine is shared, and wall time there counts
the others' work) with its CPU cost per extra fused frame. The stage functions are wrapped with timers;
nothing else changes.
"""
from __future__ import annotations

import argparse
import gzip
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
EXAMPLE = HERE.parent / "examples" / "session_S01"
TRIAL = "knee_flexion_r_1"
SENSORS = ("kinect_left", "kinect_right")


def tiled_csv(src: Path, dst: Path, seconds: float):
    """The fusekin CSV ``src`` tiled to at least ``seconds`` of frames, written gzipped to ``dst``."""
    lines = gzip.open(src, "rt").read().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    header, rows = body[0], body[1:]
    t = np.array([float(r.split(",", 1)[0]) for r in rows])
    period = t[-1] - t[0] + float(np.median(np.diff(t)))
    n = int(np.ceil(seconds / period))
    out = head + [header]
    for i in range(n):
        out += [f"{ti + i * period:.6f},{r.split(',', 1)[1]}" for ti, r in zip(t, rows)]
    with gzip.open(dst, "wt", compresslevel=1) as fh:
        fh.write("\n".join(out) + "\n")


def build_session(root: Path, minutes: float) -> Path:
    d = root / f"session_{minutes:g}min"
    (d / "static").mkdir(parents=True)
    (d / TRIAL).mkdir()
    toml = ['[session]', 'subject = "S01"', 'height_m = 1.61', 'mass_kg = 49.5', 'markerset = "ccf62"',
            'vertical = "z"', '']
    for s in SENSORS:
        toml += [f"[sensors.{s}]", 'kind = "kinect_v2"', 'format = "fusekin_csv"', ""]
        (d / "static" / f"{s}.csv.gz").write_bytes((EXAMPLE / "static" / f"{s}.csv.gz").read_bytes())
        tiled_csv(EXAMPLE / TRIAL / f"{s}.csv.gz", d / TRIAL / f"{s}.csv.gz", 60 * minutes)
    toml += ["[static]"] + [f'{s} = "static/{s}.csv.gz"' for s in SENSORS] + [""]
    toml += ["[[trial]]", f'id = "{TRIAL}"', 'movement = "knee_flexion"', 'side = "right"', "repetition = 1"]
    toml += [f'{s} = "{TRIAL}/{s}.csv.gz"' for s in SENSORS]
    (d / "session.toml").write_text("\n".join(toml) + "\n")
    return d


def run_fuse(session: Path, out: Path) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds and peak RSS (bytes) of one ``fusekin fuse`` in a child process."""
    probe = ("import resource, subprocess, sys, time; t0 = time.perf_counter(); "
             "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "w = time.perf_counter() - t0; sys.stderr.write(r.stderr[-2000:] if r.returncode else ''); "
             "u = resource.getrusage(resource.RUSAGE_CHILDREN); print(w, u.ru_utime + u.ru_stime, u.ru_maxrss, r.returncode)")
    cmd = [sys.executable, "-m", "fusekin", "fuse", str(session), "--trial", "all", "--method", "ukf",
           "--out", str(out)]
    r = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, check=True)
    wall, cpu, rss, rc = r.stdout.split()
    if rc != "0":
        raise SystemExit(f"fusekin fuse failed on {session}: {r.stderr}")
    return float(wall), float(cpu), int(rss) * 1024


SPLIT = """
import sys, time
import fusekin
from fusekin import pipeline
from fusekin.align import session as als
from fusekin.io.session import read_session
T = dict.fromkeys(["read", "clocks", "poses", "offsets", "run", "fusion", "writing"], 0.0)
def timed(name, f):
    def g(*a, **k):
        t0 = time.process_time()
        try:
            return f(*a, **k)
        finally:
            T[name] += time.process_time() - t0
    return g
pipeline.read_trials = timed("read", pipeline.read_trials)
for name, attr in (("clocks", "trial_clocks"), ("poses", "refined_poses"), ("offsets", "calibrate_offsets")):
    setattr(als, attr, timed(name, getattr(als, attr)))
session = read_session(sys.argv[1])
run = timed("run", pipeline.SessionRun)(session)
for tr in session.trials:
    fused = timed("fusion", fusekin.fuse_trial)(run, tr, "ukf")
    timed("writing", fusekin.write)(fused, sys.argv[2])
T["calibration"] = T.pop("run") - T["read"] - T["clocks"] - T["poses"]
print(" ".join(f"{k}={v:.4f}" for k, v in T.items()))
"""
STAGES = ("read", "clocks", "poses", "calibration", "fusion", "writing")


def split_fuse(session: Path, out: Path) -> dict:
    """CPU seconds of each stage of one ``fusekin fuse`` (the module docstring's split), in a fresh process."""
    r = subprocess.run([sys.executable, "-c", SPLIT, str(session), str(out)], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"the split failed on {session}: {r.stderr[-2000:]}")
    return {k: float(v) for k, v in (kv.split("=") for kv in r.stdout.split())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 10.0])
    ap.add_argument("--no-split", action="store_true", help="skip the per-stage split (one run less per length)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        warm = build_session(root, 0.1)
        run_fuse(warm, root / "out_warm")
        rows = []
        for m in args.minutes:
            s = build_session(root, m)
            wall, cpu, rss = run_fuse(s, root / f"out_{m:g}")
            fused = root / f"out_{m:g}" / f"{TRIAL}_fused.csv"
            K = sum(1 for ln in open(fused) if ln[:1].isdigit())
            split = {} if args.no_split else split_fuse(s, root / f"split_{m:g}.csv")
            rows.append((m, K, wall, cpu, rss, split))
            print(f"{m:5g} min trial: {K} fused frames, wall {wall:6.1f} s, CPU {cpu:6.1f} s, "
                  f"peak RSS {rss / 2**20:6.0f} MiB" + (" | split, CPU: " + ", ".join(
                      f"{k} {split[k]:.2f} s" for k in STAGES) if split else ""))
    (m0, k0, w0, c0, r0, s0), (m1, k1, w1, c1, r1, s1) = rows[0], rows[-1]
    print(f"{m1:g} min against {m0:g} min, per extra fused frame: {(w1 - w0) / (k1 - k0) * 1e6:.0f} us wall, "
          f"{(c1 - c0) / (k1 - k0) * 1e6:.0f} us CPU (bar <= 300); {(r1 - r0) / 1e6:.0f} MB more peak memory "
          f"(bar <= 60)")
    if s0 and s1:
        print("  per extra fused frame, by stage (CPU): " + ", ".join(
            f"{k} {(s1[k] - s0[k]) / (k1 - k0) * 1e6:.0f} us" for k in STAGES))


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"(bench wall time {time.perf_counter() - t0:.0f} s)")
