"""Real-time mode: per-frame latency of the online fuser on a replayed MCAP stream, against the offline
filter on the same frames measured in the same run.

    OPENBLAS_NUM_THREADS=1 python bench/bench_realtime.py [--seconds 60]

Two 30 Hz Kinect streams of 25 joints (the synthetic skeleton of tests/test_ukf.py) written as an MCAP
skeleton stream (fusekin.io.mcap), replayed as fast as possible through fusekin.realtime (the full
model: bone constraints at every output, visibility every 0.1 s; output 30 Hz). Prints the per-frame
latency (median, 99th percentile, max), the real-time factor (stream seconds per second of filter work),
the time to decode the file alone, and the offline filter (``fuse_streams(smooth=False)``) per frame on
the same frames, with the ratio of the two. Timings are only comparable within one run on one machine.

Live angles (issue 11, :func:`bench_live_angles`, its own section after the fusion's): the per-tick cost
of the angle step of ``fusekin replay --out OUT.mcap`` (``fusekin.live.LiveAngles``: segment frames and
joint angles of one tick) and of writing the tick's three messages, each as a ratio to the fusion step
per output tick measured in the same run, and the end-to-end live replay against the plain one.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import numpy as np  # noqa: E402
from test_ukf import bone_lengths, make_streams  # noqa: E402

from fusekin.fusion.engine import fuse_streams  # noqa: E402
from fusekin.io.mcap import SensorStream, iter_skeleton_messages, open_skeleton_mcap, write_skeleton_mcap  # noqa: E402
from fusekin.realtime import replay_mcap  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="stream duration (default 60 s)")
    args = ap.parse_args(argv)
    blas = os.environ.get("OPENBLAS_NUM_THREADS")
    print(f"OPENBLAS_NUM_THREADS={blas!r}")
    streams = make_streams(duration=args.seconds, sd=0.01, seed=3)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "stream.mcap"
        write_skeleton_mcap(path, [SensorStream(n, t, t, z, s) for n, t, z, s, _ in streams],
                            {n: pose for n, _, _, _, pose in streams}, bone_lengths(), source="bench")
        size = path.stat().st_size
        header = open_skeleton_mcap(path)
        t0 = time.perf_counter()
        msgs = list(iter_skeleton_messages(path, header))
        decode = time.perf_counter() - t0
        res = replay_mcap(path)
        s = res.latency_summary()
        back = [(k, np.array([m.t for m in msgs if m.sensor == k]), np.array([m.joints for m in msgs if m.sensor == k]),
                 np.array([m.state for m in msgs if m.sensor == k]), header.poses[k]) for k in header.sensors]
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            off = fuse_streams(back, res.skeleton.t, header.bone_lengths, smooth=False)
            runs.append(time.perf_counter() - t0)
        offline = float(np.median(runs))
    same = bool(np.array_equal(off.joints, res.skeleton.joints))
    n = s["frames"]
    print(f"stream: {args.seconds:g} s, {n} frames, {s['outputs']} outputs, {size / 1e6:.1f} MB MCAP "
          f"({size / n:.0f} bytes per frame)")
    print(f"online fuser per frame: median {s['median_us']:.0f} us, p99 {s['p99_us']:.0f} us, max {s['max_us']:.0f} us "
          f"(a frame arrives every {1e6 / 30:.0f} us per sensor)")
    print(f"real-time factor (stream time / filter time): {s['realtime_factor']:.0f}x")
    print(f"MCAP decoding alone: {decode / n * 1e6:.0f} us per frame")
    print(f"offline filter on the same frames: {offline / n * 1e6:.0f} us per frame; "
          f"online / offline = {res.latency_s.sum() / offline:.2f}; outputs identical: {same}")


def bench_live_angles(seconds: float, repeats: int = 3) -> None:
    """The live-angles section: medians of ``repeats`` runs on a stream like the one above; the fusion
    step per tick is the online fuser's latency summed over the frames and divided by the output
    ticks, in the same run."""
    from fusekin.io.live_mcap import fused_mcap_output
    from fusekin.live import LiveAngles, replay_live
    from fusekin.skeleton import SkeletonFrame

    streams = make_streams(duration=seconds, sd=0.01, seed=3)
    fusion, angle, write, plain, live = [], [], [], [], []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "stream.mcap"
        write_skeleton_mcap(path, [SensorStream(n, t, t, z, s) for n, t, z, s, _ in streams],
                            {n: pose for n, _, _, _, pose in streams}, bone_lengths(), source="bench")
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = replay_mcap(path)
            plain.append(time.perf_counter() - t0)
            sk = res.skeleton
            frames = [SkeletonFrame(sk.t[k], sk.joints[k], sk.sd[k], sk.cov[k], int(sk.flags[k]))
                      for k in range(len(sk))]
            fusion.append(res.latency_s.sum() / len(frames))
            la = LiveAngles()
            t0 = time.perf_counter()
            out = [la(f) for f in frames]
            angle.append((time.perf_counter() - t0) / len(frames))
            with fused_mcap_output(Path(d) / "w.mcap", la.names, "TP", 0.0) as w:
                t0 = time.perf_counter()
                for f, (a, sd) in zip(frames, out, strict=True):
                    w.write(f.t, f.joints, f.sd, f.flags, a, sd)
                write.append((time.perf_counter() - t0) / len(frames))
            t0 = time.perf_counter()
            replay_live(path, Path(d) / "live.mcap")
            live.append(time.perf_counter() - t0)
    fu, an, wr = (float(np.median(x)) for x in (fusion, angle, write))
    print(f"live angles (TP), {len(frames)} ticks, median of {repeats} runs: fusion step {fu * 1e6:.0f} us per "
          f"tick; angle step {an * 1e6:.0f} us per tick = {an / fu:.2f} x the fusion step; writing the tick's "
          f"three messages {wr * 1e6:.0f} us = {wr / fu:.2f} x; replay --out OUT.mcap end to end "
          f"{np.median(live) / np.median(plain):.2f} x the plain replay's wall time")


if __name__ == "__main__":
    main()
    _ap = argparse.ArgumentParser(add_help=False)
    _ap.add_argument("--seconds", type=float, default=60.0)
    bench_live_angles(_ap.parse_known_args()[0].seconds)
