"""Real-time mode: per-frame latency (decode + fuse) of the online fuser replaying an MCAP stream, the
kernels against the frozen numpy filter in the same run.

    OPENBLAS_NUM_THREADS=1 python bench/bench_realtime.py [--seconds 60]

Two 30 Hz Kinect streams of 25 joints (the synthetic skeleton of tests/test_ukf.py) written as an MCAP
skeleton stream (fusekin.io.mcap), replayed as fast as possible: per frame, the time to decode the next
message (``iter_skeleton_messages``) plus ``OnlineFuser.push`` (the full model: bone constraints at
every output, visibility every 0.1 s; outputs at 30 Hz, whose ticks run inside the push that passes
them). Prints the median, 99th percentile and maximum per frame, as wall time (perf_counter: includes
being preempted on a shared machine) and as this process's CPU time (process_time), the real-time
factor (stream seconds per second of decode + fuse), and the same with the frozen numpy filter
(bench/numpy_baseline, driven per event as ``OnlineFuser`` drove ``step`` before the compiled loop:
:class:`NumpyOnline`). Also checks that
the online outputs equal ``fuse_streams(smooth=False)`` on the same frames. One process, one thread:
one core. Timings are only comparable within one run on one machine.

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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from numpy_baseline import ukf as np_ukf  # noqa: E402
from test_ukf import bone_lengths, make_streams  # noqa: E402

from fusekin import realtime  # noqa: E402
from fusekin.fusion.engine import fuse_streams  # noqa: E402
from fusekin.io.mcap import SensorStream, iter_skeleton_messages, open_skeleton_mcap, write_skeleton_mcap  # noqa: E402


class NumpyOnline:
    """The online fuser's filter as it was before the kernels and the compiled loop: ``step`` of the
    frozen numpy filter per event (the ticks a frame passes, then the frame), the same events and
    output times as ``OnlineFuser`` (no offsets, no self-calibration: the plain fuser)."""

    def __init__(self, header, rate_hz: float = 30.0):
        self.model = np_ukf.make_model([header.poses[s] for s in header.sensors], header.bone_lengths,
                                       np_ukf.load_params(), track_lag=False)
        self.index = {s: i for i, s in enumerate(header.sensors)}
        self.state, self.t0, self.k, self.period = None, None, 0, 1.0 / rate_hz

    def _tick(self, tau):
        self.state, _ = np_ukf.step(self.state, np_ukf.Tick(tau), self.model)
        self.k += 1
        return self.state.PX[:, :3, -1].copy()

    def push(self, t, sensor, joints, state):
        out = []
        if self.t0 is not None:
            while self.t0 + self.k * self.period < t:
                out.append(self._tick(self.t0 + self.k * self.period))
        before = self.state
        self.state, _ = np_ukf.step(self.state, np_ukf.Measurement(float(t), self.index[sensor], np.asarray(joints, float),
                                                                   np.asarray(state)), self.model)
        if before is None and self.state is not None:
            self.t0, self.k = float(self.state.t), 0
        return out

    def flush(self, t_end):
        out = []
        if self.t0 is not None:
            while self.t0 + self.k * self.period <= t_end + 1e-12:
                out.append(self._tick(self.t0 + self.k * self.period))
        return out


def replay_timed(path, header, use_numpy: bool):
    """Decode + push per frame; returns wall and CPU seconds per frame (N,), the outputs, the stream span."""
    fuser = NumpyOnline(header) if use_numpy else realtime.OnlineFuser(header.sensors, header.poses,
                                                                        header.bone_lengths)
    it = iter_skeleton_messages(path, header)
    wall, cpu, frames, ts = [], [], [], []
    while True:
        w0, c0 = time.perf_counter(), time.process_time()
        m = next(it, None)
        if m is None:
            break
        frames += fuser.push(m.t, m.sensor, m.joints, m.state)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        ts.append(m.t)
    frames += fuser.flush(ts[-1])
    return np.array(wall), np.array(cpu), frames, ts[-1] - ts[0]


def summary(name, wall, cpu, span):
    us = lambda a, q: np.percentile(a, q) * 1e6  # noqa: E731
    print(f"  {name:8s} wall: median {us(wall, 50):6.0f}  p99 {us(wall, 99):6.0f}  max {wall.max() * 1e6:7.0f} | "
          f"CPU: median {us(cpu, 50):6.0f}  p99 {us(cpu, 99):6.0f} | real-time factor {span / wall.sum():5.0f}x wall, "
          f"{span / cpu.sum():5.0f}x CPU")
    return us(cpu, 99), span / cpu.sum()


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
        header = open_skeleton_mcap(path)
        replay_timed(path, header, False)                 # kernels loaded (from the cache or compiled)
        wall, cpu, frames, span = replay_timed(path, header, False)
        wall_np, cpu_np, _, _ = replay_timed(path, header, True)
        t0 = time.process_time()
        msgs = list(iter_skeleton_messages(path, header))
        decode = (time.process_time() - t0) / len(msgs)
    back = [(k, np.array([m.t for m in msgs if m.sensor == k]), np.array([m.joints for m in msgs if m.sensor == k]),
             np.array([m.state for m in msgs if m.sensor == k]), header.poses[k]) for k in header.sensors]
    off = fuse_streams(back, np.array([f.t for f in frames]), header.bone_lengths, smooth=False)
    same = bool(np.array_equal(off.joints, np.array([f.joints for f in frames])))
    print(f"stream: {args.seconds:g} s, {len(wall)} frames, {len(frames)} outputs; per frame: decode + push "
          f"(MCAP decoding alone {decode * 1e6:.0f} us CPU)")
    p99, rtf = summary("kernels", wall, cpu, span)
    p99_np, rtf_np = summary("numpy", wall_np, cpu_np, span)
    print(f"  ratio numpy / kernels: p99 CPU {p99_np / p99:.1f}x, real-time factor {rtf / rtf_np:.1f}x; "
          f"online outputs identical to fuse_streams(smooth=False): {same}")
    print(f"bars: p99 <= 200 us: {'met' if p99 <= 200 else 'NOT met'} ({p99:.0f} us CPU); >= 500x real time: "
          f"{'met' if rtf >= 500 else 'NOT met'} ({rtf:.0f}x CPU)")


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
            res = realtime.replay_mcap(path)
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
