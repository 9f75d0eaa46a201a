"""Behaviour of the fusion engine on synthetic two-sensor data (generator in tests/test_ukf.py)."""
from __future__ import annotations

import tracemalloc
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ukf import POSES, TEMPLATE, bone_lengths, look_pose, make_streams, skeleton

from fusekin.fusion import ukf
from fusekin.fusion.engine import Stream, fuse_streams
from fusekin.fusion.motion import load_motion_model
from fusekin.fusion.noise import measurement_variance
from fusekin.fusion.visibility import capsule_exclusion, occluded_joints
from fusekin.geometry import RigidTransform, segment_segment_distance, sight_blocked
from fusekin.models import models_dir
from fusekin.skeleton import FLAG_BEFORE_FIRST, FLAG_PREDICTED

PARAMS = ukf.load_params()
NO_VIS = ukf.FusionParams(PARAMS.motion, replace(PARAMS.noise, occlusion=False))


def with_frames(stream, joints=None, state=None, keep=None):
    name, t, z, s, pose = stream
    z = z if joints is None else joints
    s = s if state is None else state
    if keep is not None:
        t, z, s = t[keep], z[keep], s[keep]
    return (name, t, z, s, pose)


# --------------------------------------------------------------------------------------------------
# gating


def test_gate_rejects_a_30_cm_single_frame_jump():
    streams = make_streams(duration=2.0, sd=0.01, seed=11)
    z = streams[0][2].copy()
    z[30, 6] += [0.3, 0.0, 0.0]                       # left wrist, one frame, 30 cm across the image
    streams[0] = with_frames(streams[0], joints=z)
    t_out = np.arange(0.1, 1.9, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS)
    assert fs.info["gated"][0, 6] == 1
    err = np.linalg.norm(fs.joints[:, 6] - skeleton(t_out)[:, 6], axis=-1)
    assert err.max() < 0.03                           # the jump did not leak into the estimate
    # without the gate the same jump does leak
    loose = ukf.FusionParams(PARAMS.motion, replace(PARAMS.noise, gate_d2=np.inf))
    fs2 = fuse_streams(streams, t_out, bone_lengths(), loose)
    assert np.linalg.norm(fs2.joints[:, 6] - skeleton(t_out)[:, 6], axis=-1).max() > 0.05


def test_gate_rejects_a_left_right_swap():
    streams = make_streams(duration=2.0, sd=0.01, seed=12, arm=False)
    z = streams[1][2].copy()
    knees, ankles = [13, 17], [14, 18]
    for a, b in (knees, ankles):                      # SDK label swap for 5 frames (the legs are 20 cm apart)
        z[30:35, [a, b]] = z[30:35, [b, a]]
    streams[1] = with_frames(streams[1], joints=z)
    t_out = np.arange(0.1, 1.9, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS)
    g = fs.info["gated"][1]
    assert (g[knees + ankles] == 5).all() and g.sum() == 20
    err = np.linalg.norm(fs.joints - skeleton(t_out, arm=False), axis=-1)
    assert err[:, knees + ankles].max() < 0.03


# --------------------------------------------------------------------------------------------------
# dropouts


def test_sensor_dropped_for_two_seconds_is_survived_with_growing_sd():
    streams = make_streams(duration=5.0, sd=0.01, seed=13)
    t0 = streams[0][1]
    streams[0] = with_frames(streams[0], keep=(t0 < 1.5) | (t0 >= 3.5))       # sensor 0 absent 2 s
    t1 = streams[1][1]
    streams[1] = with_frames(streams[1], keep=(t1 < 2.0) | (t1 >= 2.5))       # both absent 0.5 s
    t_out = np.arange(0.2, 4.8, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=False)
    assert np.isfinite(fs.joints).all() and np.isfinite(fs.sd).all()
    sd = fs.sd.mean(axis=1)
    before = sd[(t_out > 1.0) & (t_out < 1.5)].mean()
    one = sd[(t_out > 1.6) & (t_out < 2.0)].mean()
    gap = (t_out > 2.0) & (t_out < 2.5)
    assert one > 1.1 * before                          # one sensor: larger uncertainty
    assert np.all(np.diff(sd[gap]) > 0)                # no sensor: it grows at every output
    assert sd[gap][-1] > 2 * one
    flagged = (fs.flags & FLAG_PREDICTED) > 0
    assert flagged[gap].all() and not flagged[~gap & (t_out > 0.3)].any()
    # the remaining sensor keeps the estimate on the body, within a few cm outside the double gap
    err = np.linalg.norm(fs.joints - skeleton(t_out), axis=-1)
    assert err[~gap].max() < 0.06
    # offline, the smoother bridges the double gap from both sides
    fss = fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=True)
    errs = np.linalg.norm(fss.joints - skeleton(t_out), axis=-1)
    assert errs[gap].mean() < err[gap].mean()
    assert (fss.sd[gap] <= fs.sd[gap] + 1e-12).all()


def test_outputs_before_the_first_frame_are_flagged_and_finite():
    streams = make_streams(duration=1.0, sd=0.01, seed=14, offsets=(0.4, 0.45))
    t_out = np.arange(0.0, 1.0, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS)
    before = t_out < 0.4
    assert ((fs.flags[before] & FLAG_BEFORE_FIRST) > 0).all()
    assert not (fs.flags[~before] & FLAG_BEFORE_FIRST).any()
    assert np.isfinite(fs.joints).all()
    # the further from the first frame, the less certain
    assert np.all(np.diff(fs.sd[before].mean(axis=1)) < 0)


# --------------------------------------------------------------------------------------------------
# fusion gain


def test_two_sensors_beat_each_alone_by_about_sqrt2():
    """Static body, noise only: two independent sensors of equal quality give about sqrt(2) lower error
    than either alone (smoothed; the filter's own sd agrees)."""
    rng = np.random.default_rng(15)
    streams = []
    for i, ((R, c), off) in enumerate(zip(POSES, (0.0, 0.0137))):
        t = np.arange(off, 5.0, 1 / 30)
        z = np.broadcast_to((TEMPLATE - c) @ R, (len(t), 25, 3))
        s = np.full((len(t), 25), 2, np.int8)
        var, _ = measurement_variance(z, s, None, NO_VIS.noise)
        streams.append((f"k{i}", t, z + rng.normal(size=z.shape) * np.sqrt(var), s, RigidTransform(R, c)))
    t_out = np.arange(0.5, 4.5, 1 / 30)

    def rmse_sd(st_):
        fs = fuse_streams(st_, t_out, None, NO_VIS, smooth=True)
        return np.sqrt(((fs.joints - TEMPLATE) ** 2).sum(-1).mean()), fs.sd.mean()

    both, a, b = rmse_sd(streams), rmse_sd(streams[:1]), rmse_sd(streams[1:])
    for single in (a, b):
        assert 1.25 < single[0] / both[0] < 1.6
        assert 1.3 < single[1] / both[1] < 1.55


# --------------------------------------------------------------------------------------------------
# visibility


def test_specialised_visibility_matches_the_generic_sight_test():
    rng = np.random.default_rng(16)
    bones, radii = PARAMS.noise.capsule_bones, PARAMS.noise.capsule_radii
    ex = capsule_exclusion(bones, 25)
    hits = 0
    for _ in range(40):
        pos = TEMPLATE + rng.normal(scale=0.15, size=(25, 3))
        eyes = rng.normal(scale=2.0, size=(2, 3))
        mine = occluded_joints(eyes, pos, bones, radii * 2, ex, 0.05)
        # a joint inside a capsule is not hidden by it: distance of each joint to each capsule, as points
        inside = segment_segment_distance(pos[:, None], pos[:, None], pos[bones[:, 0]][None],
                                          pos[bones[:, 1]][None]) < radii * 2
        ref = sight_blocked(eyes, np.broadcast_to(pos, (2, 25, 3)), np.broadcast_to(pos[bones[:, 0]], (2, 24, 3)),
                            np.broadcast_to(pos[bones[:, 1]], (2, 24, 3)), radii * 2, exclude=ex | inside,
                            margin=0.05)
        np.testing.assert_array_equal(mine, ref)
        hits += mine.sum()
    assert hits > 100                                  # the comparison saw both outcomes


def test_occluded_but_tracked_joint_gets_inflated_noise():
    # a sensor on the subject's right, level with the chest: the left shoulder and elbow are behind the trunk
    R, c = look_pose([0.0, -2.5, 1.3], target=(0.0, 0.0, 1.3))
    model = ukf.make_model([RigidTransform(R, c)], None, PARAMS)
    occ = occluded_joints(model.t_cam, TEMPLATE, PARAMS.noise.capsule_bones, PARAMS.noise.capsule_radii,
                          model.exclude, PARAMS.noise.margin)[0]
    assert occ[[4, 5]].all()                           # ShoulderLeft, ElbowLeft hidden
    assert not occ[[8, 9, 3]].any()                    # right shoulder, right elbow, head visible
    z = (TEMPLATE - c) @ R
    s = np.full(25, 2, np.int8)
    st0, _ = ukf.step(None, ukf.Measurement(0.0, 0, z, s), model)
    st1, _ = ukf.step(st0, ukf.Tick(1 / 30), model)    # the tick evaluates the visibility
    np.testing.assert_array_equal(st1.occluded[0], occ)
    st2, info = ukf.step(st1, ukf.Measurement(2 / 30, 0, z, s), model)
    assert info.occluded[[4, 5]].all() and not info.occluded[[8, 9]].any()
    # same frame without the visibility model: the hidden joints gain more from it
    m_off = ukf.make_model([RigidTransform(R, c)], None, NO_VIS)
    st2_off, _ = ukf.step(st1, ukf.Measurement(2 / 30, 0, z, s), m_off)
    tr = lambda P: np.trace(P[:, :3, :3], axis1=1, axis2=2)
    assert (tr(st2.P)[[4, 5]] > 1.2 * tr(st2_off.P)[[4, 5]]).all()
    np.testing.assert_allclose(tr(st2.P)[[8, 9]], tr(st2_off.P)[[8, 9]], rtol=1e-12)
    # the variance the noise model gives an occluded Tracked joint is scaled by occluded_sd_scale^2
    v0, _ = measurement_variance(z, s, None, PARAMS.noise)
    v1, _ = measurement_variance(z, s, occ, PARAMS.noise)
    np.testing.assert_allclose(v1[occ], v0[occ] * PARAMS.noise.occluded_scale ** 2)
    np.testing.assert_array_equal(v1[~occ], v0[~occ])


def test_noise_grows_with_depth_and_for_inferred_joints():
    nm = PARAMS.noise
    z = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 4.0], [0.0, 0.0, 2.0], [0.0, 0.0, 2.0],
                  [np.nan, 0.0, 2.0]])
    s = np.array([2, 2, 2, 1, 0, 2])
    var, usable = measurement_variance(z, s, None, nm)
    np.testing.assert_array_equal(usable, [True, True, True, True, False, False])
    sd = np.sqrt(var)
    np.testing.assert_allclose(sd[1], nm.sd_ref)                        # reference depth
    np.testing.assert_allclose(sd[2] / sd[1], 2.0 ** nm.exponent)       # 4 m vs 2 m
    np.testing.assert_allclose(sd[3], nm.inferred_scale * nm.sd_ref)
    assert sd[2, 2] > sd[2, 0]                                         # depth axis worst far away


# --------------------------------------------------------------------------------------------------
# robustness


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_no_nan_escapes(data):
    seed = data.draw(st.integers(0, 2 ** 16))
    rng = np.random.default_rng(seed)
    streams = make_streams(duration=0.6, sd=0.02, seed=seed)
    out = []
    for s_ in streams:
        n = len(s_[1])
        keep = rng.random(n) > data.draw(st.sampled_from([0.0, 0.3, 0.9, 1.0]))
        state = rng.choice(np.array([0, 1, 2], np.int8), size=(n, 25), p=data.draw(
            st.sampled_from([(0.0, 0.0, 1.0), (0.3, 0.3, 0.4), (0.9, 0.05, 0.05)])))
        z = s_[2].copy()
        z[rng.random((n, 25)) < 0.1] = np.nan
        z[state == 0] = np.where(rng.random() < 0.5, np.nan, 99.0)           # NotTracked: NaN or stale junk
        t = s_[1] + (rng.normal(scale=0.01, size=n) if data.draw(st.booleans()) else 0.0)  # jitter, out of order
        out.append((s_[0], t[keep], z[keep], state[keep], s_[4]))      # dropped frames, even all
    t_out = np.sort(rng.uniform(-0.2, 0.9, size=data.draw(st.integers(1, 12))))
    smooth = data.draw(st.booleans())
    if not any(((s_[3] > 0) & np.isfinite(s_[2]).all(-1)).any() for s_ in out):
        with pytest.raises(ValueError):
            fuse_streams(out, t_out, bone_lengths(), PARAMS, smooth=smooth)
        return
    fs = fuse_streams(out, t_out, bone_lengths(), PARAMS, smooth=smooth)
    assert np.isfinite(fs.joints).all() and np.isfinite(fs.cov).all() and np.isfinite(fs.sd).all()
    assert (fs.sd > 0).all()
    np.testing.assert_allclose(fs.cov, np.swapaxes(fs.cov, -1, -2), atol=1e-12)
    assert (np.linalg.eigvalsh(fs.cov) > -1e-12).all()


def test_bad_input_is_refused():
    streams = make_streams(duration=0.3)
    with pytest.raises(ValueError, match="rotation"):
        fuse_streams([with_frames(streams[0])[:4] + (RigidTransform(2 * np.eye(3), np.zeros(3)),)], [0.1], None, PARAMS)
    with pytest.raises(ValueError, match="non-decreasing"):
        fuse_streams(streams, [0.2, 0.1], None, PARAMS)
    with pytest.raises(ValueError, match=r"\(9, 25, 3\)"):
        fuse_streams([(streams[0][0], streams[0][1], streams[0][2][:, :20]) + tuple(streams[0][3:])], [0.1])
    empty = with_frames(streams[0], state=np.zeros_like(streams[0][3]))
    with pytest.raises(ValueError, match="usable"):
        fuse_streams([empty], [0.1], None, PARAMS)
    with pytest.raises(ValueError, match="24 entries"):
        fuse_streams(streams, [0.1], np.ones(5), PARAMS)


def test_stream_namedtuple_and_nonfinite_times():
    streams = make_streams(duration=0.5, sd=0.01, seed=17)
    t = streams[0][1].copy()
    t[3] = np.nan
    s0 = Stream(*with_frames(streams[0]))._replace(t_ref=t)
    t_out = np.linspace(0.1, 0.4, 9)
    fs = fuse_streams([s0, streams[1]], t_out, bone_lengths(), PARAMS)
    assert fs.info["dropped_frames"].tolist() == [1, 0]
    assert fs.info["frames"].tolist() == [len(t) - 1, len(streams[1][1])]
    assert fs.joints.shape == (9, 25, 3) and fs.cov.shape == (9, 25, 3, 3) and fs.flags.shape == (9,)
    assert fs.info["frames_per_output"].shape == (9, 2)
    assert fs.info["frames_per_output"][1:].sum() <= fs.info["frames"].sum()


def test_step_is_the_offline_filter():
    """Replaying the events one at a time through step() reproduces the offline filtered output to the bit."""
    streams = make_streams(duration=0.8, sd=0.01, seed=18)
    t_out = np.arange(0.05, 0.8, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=False)
    model = ukf.make_model([s[4] for s in streams], bone_lengths(), PARAMS, track_lag=False)
    events = sorted([(t, 0, s, i) for s, st_ in enumerate(streams) for i, t in enumerate(st_[1])]
                    + [(t, 1, -1, k) for k, t in enumerate(t_out)])
    state, online = None, {}
    for t, kind, s, i in events:
        if kind == 0:
            state, _ = ukf.step(state, ukf.Measurement(t, s, streams[s][2][i], streams[s][3][i]), model)
        else:
            state, _ = ukf.step(state, ukf.Tick(t), model)
            online[i] = state.x[:, :3].copy()
    np.testing.assert_array_equal(np.array([online[k] for k in range(len(t_out))]), fs.joints)


def test_memory_grows_with_the_output_not_with_the_frames():
    t_out = np.arange(0.5, 299.5, 10.0)                # 30 outputs
    peaks = {}
    for rate in (3.0, 30.0):
        # 300 s: even at 3 Hz the streams fill the engine's segments of prepared frames, whose (bounded)
        # size must not count as memory per frame
        streams = make_streams(duration=300.0, sd=0.01, seed=19)
        step_ = round(30 / rate)
        streams = [with_frames(s, keep=slice(None, None, step_)) for s in streams]
        n_frames = sum(len(s[1]) for s in streams)
        tracemalloc.start()
        fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=True)
        peaks[rate] = (tracemalloc.get_traced_memory()[1], n_frames)
        tracemalloc.stop()
    extra = (peaks[30.0][0] - peaks[3.0][0]) / (peaks[30.0][1] - peaks[3.0][1])
    # storing a (25, 6, 6) covariance per frame would cost 7.2 kB; the events cost well under 1 kB each
    assert extra < 1000


def test_filtered_outputs_before_the_first_frame_hold_the_first_estimate():
    streams = make_streams(duration=1.0, sd=0.01, seed=21, offsets=(0.4, 0.45))
    t_out = np.arange(0.0, 1.0, 1 / 30)
    fs = fuse_streams(streams, t_out, bone_lengths(), PARAMS, smooth=False)
    k0 = fs.info["first_output"]
    assert k0 > 0 and (fs.flags[:k0] & FLAG_BEFORE_FIRST).all()
    np.testing.assert_array_equal(fs.joints[:k0], np.broadcast_to(fs.joints[k0], fs.joints[:k0].shape))
    # the first output's covariance, grown backwards by the motion model
    assert (fs.sd[:k0] > fs.sd[k0]).all()


def test_constraint_period_is_read_from_the_motion_model(tmp_path):
    text = (models_dir() / "motion.toml").read_text()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith("period_s")]
    i = lines.index("[constraints]")
    (tmp_path / "without.toml").write_text("\n".join(lines))
    (tmp_path / "with.toml").write_text("\n".join(lines[:i + 1] + ["period_s = 0.25"] + lines[i + 1:]))
    assert load_motion_model(str(tmp_path / "without.toml")).constraint_period == 0.0   # every tick
    assert load_motion_model(str(tmp_path / "with.toml")).constraint_period == 0.25


def test_constraint_period_skips_the_pseudo_measurements_between_applications():
    streams = make_streams(duration=0.5, sd=0.01, seed=22)
    poses = [s[4] for s in streams]
    every = ukf.make_model(poses, bone_lengths(), PARAMS, track_lag=False)
    sparse = ukf.make_model(poses, bone_lengths(), ukf.FusionParams(replace(PARAMS.motion, constraint_period=0.09),
                                                                    PARAMS.noise), track_lag=False)
    none = ukf.make_model(poses, None, PARAMS, track_lag=False)
    st0, _ = ukf.step(None, ukf.Measurement(0.0, 0, streams[0][2][0], streams[0][3][0]), every)
    applied = []
    state = st0
    for k, t in enumerate(np.arange(1, 10) / 30):
        nxt, _ = ukf.step(state, ukf.Tick(t), sparse)
        with_, _ = ukf.step(state, ukf.Tick(t), every)
        without, _ = ukf.step(state, ukf.Tick(t), none)
        if np.array_equal(nxt.PX, with_.PX):
            applied.append(k)
        else:
            np.testing.assert_array_equal(nxt.PX, without.PX)
        state = nxt
    # the first tick applies them, then every third one (at least 0.09 s apart at 30 Hz)
    assert applied == [0, 3, 6]


def test_a_joint_inside_a_capsule_is_not_hidden_by_it():
    # the trunk joints sit inside the trunk's capsules; seen from straight ahead nothing hides them
    R, c = look_pose([2.5, 0.0, 1.0], target=(0.0, 0.0, 1.0))     # the template faces +x
    model = ukf.make_model([RigidTransform(R, c)], None, PARAMS)
    occ = occluded_joints(model.t_cam, TEMPLATE, PARAMS.noise.capsule_bones, PARAMS.noise.capsule_radii,
                          model.exclude, PARAMS.noise.margin)[0]
    trunk = [0, 1, 2, 20, 12, 16]            # SpineBase, SpineMid, Neck, SpineShoulder, hips
    assert not occ[trunk].any()
