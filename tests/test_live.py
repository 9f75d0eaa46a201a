"""Live angles: ``fusekin replay --out OUT.mcap`` read back with the real mcap reader, every channel
decoded with the schema stored in the file (JSON Schema validated by jsonschema, protobuf parsed by the
foxglove class and by a class built from the file's own descriptors), the output's causality, and the
per-tick angles against the batch functions."""
import hashlib
import json

import jsonschema
import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

from fusekin.angles import joint_angles
from fusekin.cli import main
from fusekin.frames.kinect import kinect_segment_frames
from fusekin.io.live_mcap import ANGLES_TOPIC, LIVE_RECORD, SCENE_TOPIC, SKELETON_TOPIC
from fusekin.io.mcap import SensorStream, write_skeleton_mcap
from fusekin.live import LiveAngles, angle_names, replay_live, tick_angles
from fusekin.models import kinect_model
from fusekin.pipeline import technique_space
from fusekin.realtime import replay_mcap
from fusekin.skeleton import SkeletonFrame
from test_realtime import offline_filter
from test_ukf import bone_lengths, make_streams


def write_stream(path, duration=2.0, seed=0, after=None, corrupt=None):
    """A two-sensor synthetic stream; with ``after``, every frame later than it passed through
    ``corrupt(t, joints, state) -> (t, joints, state)`` (row-wise masks allowed: drop by filtering)."""
    streams = make_streams(duration=duration, seed=seed)
    out = []
    for name, t, z, state, _ in streams:
        t, z, state = t + 50.125, z.copy(), state.copy()
        if after is not None:
            t, z, state = corrupt(t, z, state, t > after)
        out.append(SensorStream(name, t, t, z, state))
    write_skeleton_mcap(path, out, {s[0]: s[4] for s in streams}, bone_lengths(), source="test")


def read_back(path):
    """Every message of an output MCAP decoded with its channel's schema from the file: topic -> list of
    (log_time, decoded), plus the summary and the metadata."""
    msgs = {}
    with open(path, "rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        decoders = {}
        for schema, channel, message in r.iter_messages(log_time_order=True):
            if channel.id not in decoders:
                decoders[channel.id] = _decoder(schema, channel)
            msgs.setdefault(channel.topic, []).append((message.log_time, decoders[channel.id](message.data)))
    return msgs, summary, meta


def _decoder(schema, channel):
    if schema.encoding == "jsonschema":
        assert channel.message_encoding == "json"
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))

        def decode(data):
            doc = json.loads(data)
            validator.validate(doc)
            return doc
        return decode
    assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
    assert schema.name == "foxglove.SceneUpdate"
    pool = descriptor_pool.DescriptorPool()
    for f in FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    own = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))

    def decode(data):
        a, b = own.FromString(data), SceneUpdate.FromString(data)      # the file's schema and foxglove's
        assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)
        return b
    return decode


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    write_stream(d / "in.mcap", duration=3.0)
    return d / "in.mcap", replay_live(d / "in.mcap", d / "out.mcap")


def test_every_channel_decodes_with_its_schema_one_message_per_tick(live):
    src, res = live
    msgs, summary, meta = read_back(res.out)
    n = len(res.replay.skeleton)
    assert n == pytest.approx(90, abs=2)
    assert set(msgs) == {SKELETON_TOPIC, ANGLES_TOPIC, SCENE_TOPIC}
    counts = {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}
    assert counts == {SKELETON_TOPIC: n, ANGLES_TOPIC: n, SCENE_TOPIC: n}
    record = json.loads(meta[LIVE_RECORD]["json"])
    assert record["technique"] == "TP" and record["angles"] == angle_names() and len(record["angles"]) == 30
    assert record["frame_id"] == "lab" and record["input"] == src.name
    # the three channels share each tick's log time, on the input's clock
    times = [[lt for lt, _ in msgs[t]] for t in (SKELETON_TOPIC, ANGLES_TOPIC, SCENE_TOPIC)]
    assert times[0] == times[1] == times[2]
    np.testing.assert_allclose(np.array(times[0]) * 1e-9 + record["time_origin_s"], res.replay.skeleton.t,
                               atol=1e-9, rtol=0)


def test_output_skeleton_is_the_online_fuser_and_the_offline_filter(live):
    src, res = live
    msgs, _, _ = read_back(res.out)
    skel = [m for _, m in msgs[SKELETON_TOPIC]]
    joints = np.array([m["joints"] for m in skel], float)
    ref = replay_mcap(src).skeleton                      # the same fuser without the live output
    np.testing.assert_array_equal(joints, ref.joints)     # JSON floats round-trip exactly
    np.testing.assert_array_equal(np.array([m["sd"] for m in skel], float), ref.sd)
    assert [m["flags"] for m in skel] == ref.flags.tolist()
    np.testing.assert_array_equal([m["t_s"] for m in skel], ref.t)
    np.testing.assert_array_equal(joints, offline_filter(src, ref.t).joints)


def test_output_angles_are_what_the_live_path_computed(live):
    _, res = live
    msgs, _, _ = read_back(res.out)
    for (_, m), a in zip(msgs[ANGLES_TOPIC], res.angles, strict=True):
        assert [x["name"] for x in m["angles"]] == res.names and m["technique"] == "TP"
        np.testing.assert_array_equal(np.array([x["value_deg"] for x in m["angles"]], float), a.ravel())
        sd = np.array([np.nan if x["sd_deg"] is None else x["sd_deg"] for x in m["angles"]], float)
        assert (np.isfinite(sd) == np.isfinite(a.ravel())).all() and (sd[np.isfinite(sd)] > 0).all()
    assert np.isfinite(res.angles).all() and np.abs(res.angles).max() > 1.0


def test_scene_has_a_sphere_per_joint_and_the_bones_in_the_lab_frame(live):
    _, res = live
    msgs, _, _ = read_back(res.out)
    bones = kinect_model().bones
    for k, (lt, up) in enumerate(msgs[SCENE_TOPIC][::15]):
        (e,) = up.entities
        assert e.frame_id == "lab" and e.id == "fused_skeleton" and e.timestamp.ToNanoseconds() == lt
        pos = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in e.spheres])
        np.testing.assert_array_equal(pos, res.replay.skeleton.joints[15 * k])
        (line,) = e.lines
        pts = np.array([[p.x, p.y, p.z] for p in line.points])
        assert line.type == line.LINE_LIST and len(pts) == 2 * len(bones)
        np.testing.assert_array_equal(pts[0::2], pos[[a for a, _ in bones]])
        np.testing.assert_array_equal(pts[1::2], pos[[b for _, b in bones]])


def test_live_angles_equal_the_batch_functions_on_the_skeleton_up_to_each_tick(live):
    _, res = live
    sk = res.replay.skeleton
    space = technique_space("z")
    for k in [0, 1, 17, 44, len(sk) - 1]:
        R, _ = kinect_segment_frames(sk.joints[:k + 1] @ space.T, "TP")
        np.testing.assert_allclose(res.angles[k], joint_angles(R)[-1], atol=1e-9, rtol=0)


def test_unwrapping_across_ticks_matches_the_batch_unwrap_with_gaps():
    """A skeleton tumbling at random: its angles cross +-180 degrees, joints vanish for a while; tick by
    tick the live angles are the batch angles of the whole series (unwrapped over its defined frames)."""
    rng = np.random.default_rng(4)
    J = rng.normal(scale=0.3, size=(25, 3)) + np.cumsum(rng.normal(scale=0.08, size=(300, 25, 3)), axis=0)
    J[100:130, 5] = np.nan                                  # an elbow missing: two joints' angles undefined
    for method in ("TP", "HH"):
        live = LiveAngles(method, vertical="y")
        got = np.array([live(SkeletonFrame(0.0, j, np.ones(25), np.zeros((25, 3, 3)), 0))[0] for j in J])
        want = joint_angles(kinect_segment_frames(J @ technique_space("y").T, method)[0])
        np.testing.assert_allclose(got, want, atol=1e-8, rtol=0, equal_nan=True)
        assert np.nanmax(np.abs(want)) > 180.0               # the unwrapping was exercised
        assert np.isnan(got[100:130]).any() and np.isfinite(got[130:]).all()


def test_tick_angles_applies_a_segment_calibration_on_the_right():
    """The identity calibration changes nothing; a calibration C gives the angles of the frames R C, and
    turning the shank's frame alone changes the knee's angles and no hip angle."""
    from scipy.spatial.transform import Rotation

    from fusekin.models import body_model
    j = np.random.default_rng(2).normal(size=(1, 25, 3))
    raw, sd = tick_angles(j, np.zeros((1, 25, 3, 3)))
    assert np.nanmax(sd) == 0.0                                        # no joint uncertainty, no angle sd
    model = body_model()
    segs, joints = list(model["segment"]), list(model["joint"])
    knee, hip = joints.index("knee_r"), joints.index("hip_r")
    C = np.tile(np.eye(3), (len(segs), 1, 1))
    np.testing.assert_array_equal(tick_angles(j, None, C)[0], raw)
    C[segs.index(model["joint"]["knee_r"]["distal"])] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    cal = tick_angles(j, None, C)[0]
    np.testing.assert_allclose(cal, joint_angles(kinect_segment_frames(j, "TP")[0] @ C), atol=1e-9, rtol=0)
    assert np.abs(cal[0, knee] - raw[0, knee]).max() > 1.0
    np.testing.assert_array_equal(cal[0, hip], raw[0, hip])


# --------------------------------------------------------------------------------------- causality

def _garbage(t, z, state, late):
    rng = np.random.default_rng(9)
    z[late] = rng.uniform(-2.0, 2.0, size=z[late].shape)
    state[late] = rng.integers(0, 3, size=state[late].shape)
    return t, z, state


def _dropped(t, z, state, late):
    keep = ~late
    keep[-1] = True                  # one last frame, much later: the replay's end is not the cut
    return t[keep], z[keep], state[keep]


@pytest.mark.parametrize("corrupt", [_garbage, _dropped], ids=["garbage", "dropped"])
def test_corrupting_every_message_after_t_leaves_the_output_up_to_t_unchanged(tmp_path, corrupt):
    cut = 50.125 + 1.3173                                       # between frames and between ticks
    write_stream(tmp_path / "a.mcap", duration=2.5)
    write_stream(tmp_path / "b.mcap", duration=2.5, after=cut, corrupt=corrupt)
    a, b = (replay_live(tmp_path / f"{x}.mcap", tmp_path / f"{x}_out.mcap") for x in "ab")
    ma, _, _ = read_back(a.out)
    mb, _, _ = read_back(b.out)
    before = a.replay.skeleton.t <= cut
    assert before.sum() == pytest.approx(1.3173 * 30, abs=2) and (b.replay.skeleton.t[:before.sum()] <= cut).all()
    k = int(before.sum())
    for topic in (SKELETON_TOPIC, ANGLES_TOPIC):
        assert [json.dumps(m) for _, m in ma[topic][:k]] == [json.dumps(m) for _, m in mb[topic][:k]]
    np.testing.assert_array_equal(a.angles[:k], b.angles[:k])
    np.testing.assert_array_equal(a.replay.skeleton.joints[:k], b.replay.skeleton.joints[:k])
    # and the corruption did reach the output after the cut
    n = min(len(a.angles), len(b.angles))
    assert not np.array_equal(a.replay.skeleton.joints[k:n], b.replay.skeleton.joints[k:n])


# --------------------------------------------------------------------------------------------- CLI

def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_cli_replay_to_mcap_quiet_errors_and_inputs_untouched(tmp_path, capsys):
    src = tmp_path / "in.mcap"
    write_stream(src, duration=1.0)
    before = _sha(src)
    out = tmp_path / "out.mcap"
    assert main(["replay", str(src), "--out", str(out), "--technique", "HH"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and str(out) in cap.out and "HH angles at" in cap.out     # no terminal: no status
    msgs, _, meta = read_back(out)
    assert json.loads(meta[LIVE_RECORD]["json"])["technique"] == "HH"
    assert {m["technique"] for _, m in msgs[ANGLES_TOPIC]} == {"HH"}
    assert main(["replay", str(src), "--out", str(out), "--quiet"]) == 0       # replaced, as every output
    cap = capsys.readouterr()
    assert cap.out == cap.err == ""
    assert json.loads(read_back(out)[2][LIVE_RECORD]["json"])["technique"] == "TP"
    assert main(["replay", str(src), "--out", str(src)]) == 2                 # never over its input
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is the input stream" in err[0]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    assert main(["replay", str(bad), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.mcap" in err[0] and not (tmp_path / "x.mcap").exists()
    assert _sha(src) == before
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(src), "--out", str(out), "--technique", "XX"])
    assert exc.value.code == 2 and "invalid choice: 'XX'" in capsys.readouterr().err
    assert main(["replay", str(src), "--out", str(tmp_path / "f.csv"), "--technique", "HH"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no angles" in err[0] and not (tmp_path / "f.csv").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []   # no partial output left


def test_scene_leaves_out_missing_joints_and_their_bones_and_colours_predicted_ticks(tmp_path):
    from fusekin.io.live_mcap import COLOR_MEASURED, COLOR_PREDICTED, fused_mcap_output
    rng = np.random.default_rng(3)
    J = rng.normal(size=(4, 25, 3))
    J[1:3, 6] = np.nan                                  # WristLeft missing in ticks 1 and 2
    names = angle_names()
    with fused_mcap_output(tmp_path / "w.mcap", names, "TP", 10.0) as w:
        for k, flags in enumerate([0, 1, 0, 0]):
            w.write(10.0 + k / 30, J[k], np.ones(25), flags, np.zeros((10, 3)), np.full((10, 3), np.nan))
    msgs, _, _ = read_back(tmp_path / "w.mcap")
    bones = kinect_model().bones
    for k, (_, up) in enumerate(msgs[SCENE_TOPIC]):
        (e,) = up.entities
        ok = np.isfinite(J[k]).all(axis=1)
        pos = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in e.spheres])
        np.testing.assert_array_equal(pos, J[k][ok])
        kept = [(a, b) for a, b in bones if ok[a] and ok[b]]
        assert len(e.lines[0].points) == 2 * len(kept) < 2 * len(bones) or ok.all()
        c = e.spheres[0].color
        assert (c.r, c.g, c.b, c.a) == pytest.approx(COLOR_PREDICTED if k == 1 else COLOR_MEASURED)
    skel = [m for _, m in msgs[SKELETON_TOPIC]]
    assert skel[1]["joints"][6] == [None, None, None] and skel[1]["flags"] == 1
    assert [lt for lt, _ in msgs[SKELETON_TOPIC]] == [round(k / 30 * 1e9) for k in range(4)]


def test_status_sees_every_frame_and_the_output_lag(tmp_path):
    src = tmp_path / "in.mcap"
    write_stream(src, duration=1.0)
    calls = []
    res = replay_live(src, tmp_path / "out.mcap", status=lambda *a: calls.append((a[0], a[1], a[2], len(a[3]))))
    n = res.replay.latency_s.size
    assert [c[0] for c in calls] == list(range(1, n + 1)) and all(c[3] == c[0] for c in calls)
    outs = [c[1] for c in calls]
    assert outs == sorted(outs) and 0 < outs[-1] <= len(res.replay.skeleton)       # the flush comes after
    lags = np.array([c[2] for c in calls[5:]])
    assert (lags >= 0).all() and lags.max() <= 2 / 30 + 1e-9      # the output trails by at most two ticks


def test_without_the_live_extra_the_mcap_output_is_one_line_and_nothing_written(tmp_path, capsys, monkeypatch):
    import sys
    src = tmp_path / "in.mcap"
    write_stream(src, duration=0.3)
    monkeypatch.setitem(sys.modules, "foxglove_schemas_protobuf.SceneUpdate_pb2", None)   # import fails
    assert main(["replay", str(src), "--out", str(tmp_path / "out.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fusekin[live]" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]
    assert main(["replay", str(src), "--out", str(tmp_path / "fused.csv"), "--quiet"]) == 0   # the rest works


def test_a_camera_space_stream_gets_its_camera_frame_id_and_the_y_vertical(tmp_path):
    (name, t, z, state, pose), = make_streams(duration=0.5)[:1]
    write_skeleton_mcap(tmp_path / "c.mcap", [SensorStream("k0", t, t, z, state)], {"k0": pose}, space="k0 camera")
    res = replay_live(tmp_path / "c.mcap", tmp_path / "o.mcap", method="HH")
    msgs, _, meta = read_back(res.out)
    assert json.loads(meta[LIVE_RECORD]["json"])["frame_id"] == "k0_camera"
    assert {up.entities[0].frame_id for _, up in msgs[SCENE_TOPIC]} == {"k0_camera"}
    sk = res.replay.skeleton
    R, _ = kinect_segment_frames(sk.joints @ technique_space("y").T, "HH")
    np.testing.assert_allclose(res.angles, joint_angles(R), atol=1e-9, rtol=0)


def test_tick_sd_is_the_offline_unscented_transform_of_that_tick():
    """The live sd of a tick is the offline angle sd (fusekin.angle_sd through the technique's path)
    of the same skeleton and covariance, calibrated or not."""
    from fusekin.angle_sd import angle_sd
    from fusekin.kinematics import technique_angles_of
    rng = np.random.default_rng(5)
    j = rng.normal(scale=0.3, size=(1, 25, 3)) + [0.0, 0.0, 1.0]
    A = rng.normal(scale=0.01, size=(1, 25, 3, 3))
    cov = A @ np.swapaxes(A, -1, -2)
    Q = technique_space("z")
    a, sd = tick_angles(j, cov, space=Q)
    ref = angle_sd(j, cov, technique_angles_of("TP", vertical="z"), memoryless=True)
    np.testing.assert_allclose(sd, ref, rtol=1e-9, atol=1e-12)
    assert np.nanmin(sd) > 0.0
