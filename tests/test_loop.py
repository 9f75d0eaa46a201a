"""The compiled event loop (fusekin.fusion.loop) is the filter of ukf.step, event by event, to the bit.

The offline fuser runs its events through the loop and hands the re-acquisition events back to
``step``; these tests drive ``step`` alone over the same events and compare every output and every
per-frame count, on sessions built to reach each hand-back: an outage (joints lost), a sensor absent
for a second (its return), a frame stamped out of order (late), NaN and NotTracked joints, the bone
constraints and the visibility model.
"""
from __future__ import annotations

import numpy as np
import pytest
from test_ukf import POSES, bone_lengths, look_pose, make_streams

from fusekin.fusion import passes, ukf
from fusekin.fusion.engine import _check_stream, _merge_streams, fuse_streams

PARAMS = ukf.load_params()


def _hard_session():
    """Three sensors over 4 s with every path of the filter in it."""
    streams = make_streams(duration=4.0, sd=0.01, seed=5, offsets=(0.0, 0.011, 0.023),
                           poses=POSES + (look_pose([-2.5, 0.3, 1.0]),))
    out = []
    for i, (name, t, z, state, pose) in enumerate(streams):
        t, z, state = t.copy(), z.copy(), state.copy()
        state[(t >= 0.4) & (t < 2.0), :8] = 0              # an outage of eight joints: lost, re-acquired
        if i == 0:
            z[(t >= 2.0) & (t < 2.2), 7] = np.nan           # NaN coordinates
            t[50], t[51] = t[51], t[50]                     # two frames stamped out of order: one is late
        if i == 1:
            keep = ~((t >= 2.2) & (t < 3.3))                # absent for 1.1 s: a sensor's return
            t, z, state = t[keep], z[keep], state[keep]
        if i == 2:
            state[::7, 3:12] = 1                            # Inferred joints
        out.append((name, t, z, state, pose))
    return out


def _step_by_step(streams, t_out, model):
    """The filtered outputs and the per-sensor counts from ukf.step alone."""
    S, J = len(streams), 25
    events = sorted([(t, 0, s, i) for s, st_ in enumerate(streams) for i, t in enumerate(st_[1])]
                    + [(t, 1, -1, k) for k, t in enumerate(t_out)], key=lambda e: (e[0], e[1]))
    state, pos = None, np.zeros((len(t_out), J, 3))
    counts = np.zeros((S, 4, J), np.int64)
    for t, kind, s, i in events:
        if kind == 0:
            st_ = streams[s]
            state, info = ukf.step(state, ukf.Measurement(t, s, st_[2][i], st_[3][i]), model)
            frame = ukf.prepare_frames(st_[2][i], st_[3][i], s, model)
            counts[s, 1] += frame.usable
            if state is not None:
                counts[s, 0] += info.accepted
                counts[s, 2] += info.occluded
                counts[s, 3] += info.accepted & (st_[3][i] == 1)
        else:
            state, _ = ukf.step(state, ukf.Tick(t), model)
            if state is not None:
                pos[i] = state.x[:, :3]
    return pos, counts


def test_the_loop_is_step_by_step_to_the_bit_and_reaches_every_hand_back():
    streams = _hard_session()
    t_out = np.arange(0.02, 4.0, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=False)
    model = ukf.make_model([s[4] for s in streams], bone_lengths(), PARAMS, track_lag=False)
    pos, counts = _step_by_step(streams, t_out, model)
    np.testing.assert_array_equal(fs.joints, pos)
    np.testing.assert_array_equal(fs.info["updates"], counts[:, 0])
    np.testing.assert_array_equal(fs.info["gated"], counts[:, 1] - counts[:, 0])
    np.testing.assert_array_equal(fs.info["occluded"], counts[:, 2])
    np.testing.assert_array_equal(fs.info["inferred"], counts[:, 3])
    assert fs.info["occluded"].sum() > 0 and fs.info["inferred"].sum() > 0
    # the session reaches the loop's hand-backs (a sensor's return, lost joints), which a session
    # without the outage and the absence does not, and most events stay in the loop
    hard, plain = _runner(streams, t_out, model), _runner(make_streams(4.0, 0.01, 5, (0.0, 0.011, 0.023),
                                                                      POSES + (look_pose([-2.5, 0.3, 1.0]),)),
                                                         t_out, model)
    assert hard.python_events >= plain.python_events + 2
    assert hard.compiled_events + hard.python_events == len(hard.ev.kind)
    assert hard.compiled_events > 0.95 * len(hard.ev.kind)
    np.testing.assert_array_equal(hard.out_pos, pos)


def _runner(streams, t_out, model):
    streams = [_check_stream(i, s) for i, s in enumerate(streams)]
    run = passes.Runner(_merge_streams(streams, t_out), streams, model, t_out, smooth=False)
    run.forward()
    return run


@pytest.mark.parametrize("segment", [1, 7, 1024])
def test_the_segment_length_changes_no_bit(segment, monkeypatch):
    streams = _hard_session()
    t_out = np.arange(0.02, 4.0, 1 / 30)
    ref = fuse_streams(streams, t_out, bone_lengths(), PARAMS)
    monkeypatch.setattr(passes, "_SEGMENT", segment)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS)
    np.testing.assert_array_equal(fs.joints, ref.joints)
    np.testing.assert_array_equal(fs.cov, ref.cov)
    for key in ("updates", "gated", "occluded", "inferred", "frames"):
        np.testing.assert_array_equal(fs.info[key], ref.info[key])


def test_every_cached_kernel_is_stamped_by_all_kernel_sources(tmp_path):
    """numba keys a cached function on its own file; the loop compiles the kernels of other files into
    itself, so every cached function here is stamped by all of them (fusekin.fusion.jit_cache)."""
    import pathlib

    from fusekin.fusion import jit_cache, kernels, noise, smoother
    from fusekin.fusion import loop as loop_mod

    here = pathlib.Path(jit_cache.__file__).parent
    cached = {p.name for p in here.glob("*.py") if "_JIT)" in p.read_text() or "cache=True" in p.read_text()}
    cached.discard("jit_cache.py")
    assert cached == set(jit_cache.KERNEL_SOURCES)
    for fn in (loop_mod.run, kernels.measure, smoother.node_terms, noise._lab):
        assert isinstance(fn._cache._impl._locator, jit_cache._AllKernelSources), fn
    # the stamp changes with a byte of any one of the files
    files = [tmp_path / f"{i}.py" for i in range(3)]
    for f in files:
        f.write_text("x = 1\n")
    before = jit_cache.sources_stamp(files)
    files[1].write_text("x = 2\n")
    assert jit_cache.sources_stamp(files) != before
    files[1].write_text("x = 1\n")
    assert jit_cache.sources_stamp(files) == before
