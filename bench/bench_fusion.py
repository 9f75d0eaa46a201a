"""Fusion speed: the compiled kernels against the frozen numpy filter and filterpy, in one run.

    OPENBLAS_NUM_THREADS=1 python bench/bench_fusion.py [--quick]

Synthetic 30 Hz Kinect streams (the skeleton of tests/test_ukf.py, 1 cm camera-space noise) of 2, 3 and
4 sensors (the two of the tests, and sensors behind the subject) fused onto a 30 Hz output grid, filter
+ RTS smoother, 25 joints (one body) and 50 joints (two bodies 1 m apart in one filter). Prints the
median CPU microseconds per fused (output) frame of

* the kernels (``fusekin.fusion``, this tree),
* the numpy filter as it was before them (bench/numpy_baseline, a frozen copy), same events,
* filterpy 2.0.0 running the comparable model joint by joint (tests/test_ukf.py `filterpy_reference`;
  a shorter session: its cost per frame does not depend on the length),

for the comparable model (what filterpy can run: no bone constraints, no visibility) and, at 25 joints,
the full model (constraints at every output, visibility every 0.1 s). 25 joints go through
``fuse_streams`` (the offline fuser); 50 joints through the offline fuser's passes and backward pass
driven here for the kernels (:func:`loop_fuse`; ``fuse_streams`` takes Kinect skeletons of 25 joints)
and through the frozen filter's ``step`` loop and smoother record for the numpy baseline.
Timings are only comparable within one run on one machine; run with OPENBLAS_NUM_THREADS=1 (one
core, the target; the line printed first says whether it was set).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from numpy_baseline import engine as np_engine  # noqa: E402
from numpy_baseline import smoother as np_smoother  # noqa: E402
from numpy_baseline import ukf as np_ukf  # noqa: E402
from test_ukf import POSES, bone_lengths, filterpy_reference, look_pose, make_streams  # noqa: E402

from fusekin.fusion import engine as k_engine  # noqa: E402
from fusekin.fusion import passes as k_passes  # noqa: E402
from fusekin.fusion import ukf as k_ukf  # noqa: E402

ALL_POSES = POSES + (look_pose([-2.5, 1.2, 1.0]), look_pose([-2.5, -1.2, 1.0]))
OFFSETS = (0.0, 0.0137, 0.007, 0.021)


def cpu_us_per_frame(fn, n_frames, repeats):
    runs = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        runs.append((time.process_time() - t0) / n_frames * 1e6)
    return statistics.median(runs)


def streams_for(S, J, duration, seed=1):
    """S sensors; J = 25 (one body) or 50 (a second body 1 m to the side, in the same frames)."""
    out = make_streams(duration=duration, sd=0.01, seed=seed, offsets=OFFSETS[:S], poses=ALL_POSES[:S])
    if J == 25:
        return out
    other = make_streams(duration=duration, sd=0.01, seed=seed + 100, offsets=OFFSETS[:S], poses=ALL_POSES[:S])
    shift = np.array([0.0, 1.0, 0.0])
    return [(n, t, np.concatenate([z, z2 + shift @ pose.R], axis=1), np.concatenate([st, st2], axis=1), pose)
            for (n, t, z, st, pose), (_, _, z2, st2, _) in zip(out, other)]


def widened(ukf_mod, model, J):
    """The comparable model for J = 25 m joints (the per-joint constants repeated)."""
    m = J // 25
    q = np.tile(model.q, m)
    return replace(model, q=q, predictor=ukf_mod.make_predictor(q, model.track_lag),
                   exclude=np.tile(model.exclude, (m, 1)), nobody=np.zeros(J, bool))


def step_fuse(ukf_mod, streams, t_out, params, record):
    """Filter + smoother through ``ukf_mod.step`` for any number of joints (the comparable model):
    ``record(K, J, first)`` returns (add(prior), finish(state, pos, cov))."""
    J = streams[0][2].shape[1]
    model = widened(ukf_mod, ukf_mod.make_model([s[4] for s in streams], None, params, track_lag=True), J)
    kind, src, idx = k_engine.merge_events([s[1] for s in streams], t_out)
    K = len(t_out)
    pos, cov = np.zeros((K, J, 3)), np.zeros((K, J, 3, 3))
    state, add = None, None
    for kd, s, i in zip(kind.tolist(), src.tolist(), idx.tolist()):
        if kd == 0:
            st = streams[s]
            state, _ = ukf_mod.step(state, ukf_mod.Measurement(st[1][i], s, st[2][i], st[3][i]), model)
            continue
        state, info = ukf_mod.step(state, ukf_mod.Tick(t_out[i]), model)
        if state is None:
            continue
        if add is None:
            add, finish = record(K, J, i)
        else:
            add(info.prior)
    finish(state, pos, cov)
    return pos


def loop_fuse(streams, t_out, params):
    """Filter + smoother of any number of joints (the comparable model) through the offline fuser's own
    passes (``fusekin.fusion.passes.Runner``: the compiled event loop) and backward pass, as
    ``fuse_streams`` runs them for 25 joints (which takes Kinect skeletons only)."""
    J = streams[0][2].shape[1]
    model = widened(k_ukf, k_ukf.make_model([s[4] for s in streams], None, params, track_lag=True), J)
    ss = [k_engine.Stream(n, np.asarray(t, float), z, st.astype(np.int8), pose) for n, t, z, st, pose in streams]
    run = k_passes.Runner(k_engine._merge_streams(ss, t_out), ss, model, t_out, smooth=True)
    state = run.forward()
    k_engine._complete_outputs(run, state, t_out, model, True, np.zeros(len(t_out), np.uint8))
    return run.out_pos


def numpy_record(K, J, first):
    iv = np_smoother.Intervals(K, J, first, 64)

    def finish(state, pos, cov):
        lag = state.lag
        iv.backward(lag.m, lag.Pk, pos, cov)
    return iv.add, finish


def filterpy_us(S, J, params, duration):
    streams = streams_for(S, 25, duration)
    t = np.arange(0.0, duration, 1 / 30)
    us = cpu_us_per_frame(lambda: filterpy_reference(streams, t, params, smooth=True), len(t), 1)
    return us * (J // 25)            # joint by joint: two bodies cost twice one


def row(S, J, name, params, lengths, dur, dur_fp, reps):
    streams = streams_for(S, J, dur)
    t = np.arange(0.0, dur, 1 / 30)
    if J == 25:
        kern = lambda: k_engine.fuse_streams(streams, t, lengths, params, smooth=True)        # noqa: E731
        base = lambda: np_engine.fuse_streams(streams, t, lengths, params, smooth=True)       # noqa: E731
    else:
        kern = lambda: loop_fuse(streams, t, params)                                         # noqa: E731
        base = lambda: step_fuse(np_ukf, streams, t, params, numpy_record)                    # noqa: E731
    a, b = kern(), base()
    diff = float(np.abs((a.joints - b.joints) if J == 25 else (a - b)).max())
    k_us = cpu_us_per_frame(kern, len(t), reps)
    b_us = cpu_us_per_frame(base, len(t), reps)
    fp = filterpy_us(S, J, params, dur_fp) if lengths is None else float("nan")
    print(f"  {S}  {J:2d}  {name:10s} {k_us:9.1f} {b_us:9.1f} {b_us / k_us:7.1f}x {fp:10.0f} "
          f"{fp / k_us:8.0f}x   {diff:.1e}")
    return k_us, b_us


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter sessions (a smoke run)")
    args = ap.parse_args(argv)
    blas = os.environ.get("OPENBLAS_NUM_THREADS")
    print(f"OPENBLAS_NUM_THREADS={blas!r} ({'set to 1: one core' if blas == '1' else 'NOT set to 1'})")
    full = k_ukf.load_params()
    comparable = k_ukf.FusionParams(replace(full.motion, constraints=False), replace(full.noise, occlusion=False))
    dur, dur_fp, reps = (3.0, 0.5, 1) if args.quick else (20.0, 2.0, 3)
    t0 = time.perf_counter()
    k_engine.fuse_streams(streams_for(2, 25, 1.0), np.arange(0, 1.0, 1 / 30), bone_lengths(), full)
    print(f"first call in this process (kernels loaded from the cache or compiled): "
          f"{time.perf_counter() - t0:.2f} s")
    print("CPU us per fused frame, filter + RTS smoother; kernels vs the frozen numpy filter vs filterpy")
    print("  S   J  model        kernels     numpy   ratio   filterpy    ratio   max |kernels - numpy| m")
    res = {}
    for J in (25, 50):
        for S in (2, 3, 4):
            res[S, J, "comparable"] = row(S, J, "comparable", comparable, None, dur, dur_fp, reps)
    for S in (2, 3, 4):
        res[S, 25, "full"] = row(S, 25, "full", full, bone_lengths(), dur, dur_fp, reps)
    kc, bc = res[2, 25, "comparable"]
    kf, _ = res[2, 25, "full"]
    print(f"bars (2 sensors, 25 joints): comparable <= 30 us: {'met' if kc <= 30 else 'NOT met'} ({kc:.1f}); "
          f">= 5x numpy: {'met' if bc / kc >= 5 else 'NOT met'} ({bc / kc:.1f}x); full <= 80 us: "
          f"{'met' if kf <= 80 else 'NOT met'} ({kf:.1f})")


if __name__ == "__main__":
    main()
