"""Fusion memory: peak memory of the offline fuser (filter + checkpointed smoother) against session length.

    OPENBLAS_NUM_THREADS=1 python bench/bench_memory.py [--minutes 1 10 60] [--baseline-minutes 1 10]

Two 30 Hz Kinect streams of 25 joints (the synthetic skeleton of tests/test_ukf.py, 1 cm noise; 60
minutes = 108,000 frames per sensor) fused onto a 30 Hz grid with the full model (bone constraints,
visibility), ``fuse_streams(smooth=True)``. Each session runs in a fresh process:

1. the input streams are built and the kernels loaded (a 2 s fusion first);
2. the peak resident set size is reset (``/proc/self/clear_refs``, Linux) and the current RSS noted;
3. the session is fused; the new peak (``VmHWM``) minus that RSS is the fusion's peak memory, and
   minus the output arrays (joints, cov, sd, flags: what the caller keeps) what it needed beyond them.

RSS, not tracemalloc: the kernels' arrays come from numba's allocator, which tracemalloc does not see.
The same for the frozen numpy filter (bench/numpy_baseline), whose smoother kept a record per output.
"""
from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _status(key: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def child(minutes: float, impl: str) -> dict:
    sys.path.insert(0, str(HERE.parent / "tests"))
    sys.path.insert(0, str(HERE))
    import numpy as np
    from test_ukf import bone_lengths, make_streams

    if impl == "numpy":
        from numpy_baseline.engine import fuse_streams
    else:
        from fusekin.fusion.engine import fuse_streams
    from fusekin.fusion.ukf import load_params

    params, lengths = load_params(), bone_lengths()
    fuse_streams(make_streams(duration=2.0, sd=0.01, seed=2), np.arange(0.0, 2.0, 1 / 30), lengths, params)
    streams = make_streams(duration=60 * minutes, sd=0.01, seed=2)
    t_out = np.arange(0.0, 60 * minutes, 1 / 30)
    gc.collect()
    open("/proc/self/clear_refs", "w").write("5")
    base = _status("VmRSS")
    t0 = time.process_time()
    fs = fuse_streams(streams, t_out, lengths, params, smooth=True)
    cpu = time.process_time() - t0
    peak = _status("VmHWM") - base
    out = fs.joints.nbytes + fs.cov.nbytes + fs.sd.nbytes + fs.flags.nbytes
    return {"minutes": minutes, "impl": impl, "outputs": len(t_out), "frames": sum(len(s[1]) for s in streams),
            "peak": peak, "out": out, "beyond": peak - out, "cpu_s": cpu}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 10.0, 60.0])
    ap.add_argument("--baseline-minutes", type=float, nargs="*", default=[1.0, 10.0])
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(float(args.child[0]), args.child[1])))
        return
    runs = [(m, "kernels") for m in args.minutes] + [(m, "numpy") for m in args.baseline_minutes]
    print("session   impl      outputs  frames   peak MiB  outputs MiB  beyond MiB  kB/output beyond  CPU s")
    for m, impl in runs:
        r = subprocess.run([sys.executable, __file__, "--child", str(m), impl], capture_output=True, text=True,
                           check=True)
        d = json.loads(r.stdout.strip().splitlines()[-1])
        mib = 2 ** 20
        print(f"{m:5g} min  {impl:8s} {d['outputs']:8d} {d['frames']:7d} {d['peak'] / mib:9.1f} "
              f"{d['out'] / mib:11.1f} {d['beyond'] / mib:11.1f} {d['beyond'] / d['outputs'] / 1e3:17.2f} "
              f"{d['cpu_s']:6.1f}")
    print("bar: a 60 min two-sensor session under 300 MB beyond its output arrays")


if __name__ == "__main__":
    main()
