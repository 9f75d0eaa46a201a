import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusekin.angles import (angle_axes, angle_columns, euler_unwrapped, joint_angles,
                            relative_orientation)
from fusekin.errors import FormatError
from fusekin.models import body_model, joint_names, segment_names

BODY = body_model()
SEGS = segment_names()
JOINTS = joint_names()


def rot(axis, deg):
    """Elementary rotation about a matrix axis (x = eta, y = zeta, z = xi), shape (N, 3, 3)."""
    a = np.radians(np.atleast_1d(np.asarray(deg, dtype=float)))
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    m = {"x": [[o, z, z], [z, c, -s], [z, s, c]],
         "y": [[c, z, s], [z, o, z], [-s, z, c]],
         "z": [[c, -s, z], [s, c, z], [z, z, o]]}[axis]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def frames_for(joint, R_rel, rng):
    """Segment frames (N, 11, 3, 3): all segments share a random orientation except the joint's distal
    segment, which is R_proximal @ R_rel."""
    N = R_rel.shape[0]
    base = Rotation.random(random_state=rng).as_matrix()
    R = np.broadcast_to(base, (N, len(SEGS), 3, 3)).copy()
    R[:, SEGS.index(BODY["joint"][joint]["distal"])] = base @ R_rel
    return R


def test_relative_orientation_is_proximal_transpose_times_distal():
    rng = np.random.default_rng(40)
    A = Rotation.random(7, random_state=rng).as_matrix()
    B = Rotation.random(7, random_state=rng).as_matrix()
    Rab = relative_orientation(A, B)
    np.testing.assert_allclose(A @ Rab, B, atol=1e-14)
    np.testing.assert_allclose(relative_orientation(A, A), np.broadcast_to(np.eye(3), (7, 3, 3)), atol=1e-14)


@pytest.mark.parametrize("axis,col", [("z", 0), ("x", 1), ("y", 2)])
def test_single_axis_rotations_land_in_their_column(axis, col):
    # about xi (matrix z) -> output 0, about eta (x) -> 1, about zeta (y) -> 2
    rng = np.random.default_rng(41)
    deg = np.linspace(-80, 80, 33)
    R = frames_for("knee_r", rot(axis, deg), rng)
    ang = joint_angles(R)
    k = JOINTS.index("knee_r")
    expected = np.zeros((33, 3))
    expected[:, col] = deg
    np.testing.assert_allclose(ang[:, k], expected, atol=1e-9)
    others = [j for j in range(len(JOINTS)) if j != k]
    np.testing.assert_allclose(ang[:, others], 0.0, atol=1e-9)


def test_known_zxy_angles_are_recovered_for_every_joint():
    rng = np.random.default_rng(42)
    s = np.linspace(0, 1, 100)
    a, b, c = 120 * np.sin(2 * np.pi * s), 70 * np.sin(4 * np.pi * s + 1), 150 * np.cos(2 * np.pi * s)
    R_rel = rot("z", a) @ rot("x", b) @ rot("y", c)          # intrinsic Z, then X, then Y
    for joint in JOINTS:
        R = frames_for(joint, R_rel, rng)
        k = JOINTS.index(joint)
        np.testing.assert_allclose(joint_angles(R)[:, k], np.stack([a, b, c], axis=1), atol=1e-9)


def test_reference_pose_gives_zero():
    R = np.broadcast_to(Rotation.random(random_state=np.random.default_rng(43)).as_matrix(), (5, 11, 3, 3))
    ang = joint_angles(R)
    assert ang.shape == (5, 10, 3)
    np.testing.assert_allclose(ang, 0.0, atol=1e-12)


def test_unwrapping_across_180_degrees_and_nan_frames():
    rng = np.random.default_rng(44)
    deg = np.linspace(150, 210, 61)
    R = frames_for("elbow_r", rot("z", deg), rng)
    R[28:33, SEGS.index("forearm_r")] = np.nan              # a gap right where the raw angle wraps
    ang = joint_angles(R)[:, JOINTS.index("elbow_r"), 0]
    ok = np.ones(61, bool)
    ok[28:33] = False
    assert np.isnan(ang[~ok]).all()
    np.testing.assert_allclose(ang[ok], deg[ok], atol=1e-9)
    # the raw decomposition does wrap there, so the unwrapping is doing the work
    raw = Rotation.from_matrix(rot("z", deg)).as_euler("ZXY", degrees=True)[:, 0]
    assert raw.min() < -140


def test_all_nan_and_empty():
    R = np.full((3, 11, 3, 3), np.nan)
    assert np.isnan(joint_angles(R)).all()
    assert joint_angles(np.zeros((0, 11, 3, 3))).shape == (0, 10, 3)


def test_sequence_from_the_model_file():
    model = copy.deepcopy(BODY)
    model["joint"]["shoulder_r"]["euler"] = "YXY"            # ISB-style for the humerus
    rng = np.random.default_rng(45)
    s = np.linspace(0, 1, 50)
    a, b, c = 30 + 40 * s, 60 + 20 * s, -20 + 50 * s
    R = frames_for("shoulder_r", rot("y", a) @ rot("x", b) @ rot("y", c), rng)
    k = JOINTS.index("shoulder_r")
    np.testing.assert_allclose(joint_angles(R, model)[:, k], np.stack([a, b, c], axis=1), atol=1e-9)
    cols = angle_columns(["MB"], model)
    assert cols[3 * k:3 * k + 3] == ["shoulder_r:MB:zeta", "shoulder_r:MB:eta", "shoulder_r:MB:zeta2"]


def test_extrinsic_sequence():
    a, b, c = np.array([20.0]), np.array([-35.0]), np.array([50.0])
    # extrinsic z, x, y = intrinsic y, x, z: R = Ry(c) Rx(b) Rz(a)
    R = rot("y", c) @ rot("x", b) @ rot("z", a)
    np.testing.assert_allclose(euler_unwrapped(R, "zxy"), [[20.0, -35.0, 50.0]], atol=1e-9)
    assert angle_axes("zxy") == ("xi", "eta", "zeta")


def test_angle_axes_and_columns():
    assert angle_axes() == ("xi", "eta", "zeta")
    assert angle_axes("XYZ") == ("eta", "zeta", "xi")
    for bad in ("ZZX", "ZXq", "ZxY", "ZX", "ZXYX"):
        with pytest.raises(FormatError):
            angle_axes(bad)
    cols = angle_columns(["MB", "TP", "HH"])
    assert len(cols) == len(set(cols)) == 10 * 3 * 3
    assert cols[:4] == ["neck:MB:xi", "neck:MB:eta", "neck:MB:zeta", "neck:TP:xi"]
    assert "knee_r:TP:xi" in cols and "knee_r:MB:xi" in cols
    # the documented layout: (N, joints, methods, 3) flattens onto these columns
    A = np.arange(10 * 3 * 3).reshape(1, 10, 3, 3)
    flat = dict(zip(cols, A.reshape(1, -1)[0], strict=True))
    assert flat["hip_l:TP:eta"] == A[0, JOINTS.index("hip_l"), 1, 1]


def test_bad_joint_definition_raises():
    model = copy.deepcopy(BODY)
    model["joint"]["neck"]["proximal"] = "torso"
    with pytest.raises(FormatError, match="torso"):
        joint_angles(np.zeros((1, 11, 3, 3)), model)
    model = copy.deepcopy(BODY)
    model["joint"]["neck"]["euler"] = "ZXX"
    with pytest.raises(FormatError):
        joint_angles(np.zeros((1, 11, 3, 3)), model)


def test_rotations_equal_scipy_from_matrix_at_every_orthogonality_error():
    """The fast path (checks vectorised, then ``assume_valid``) gives scipy's own quaternions, for
    rotations and for matrices off orthogonality by 1e-16 .. 1e-5 (where scipy projects them by SVD),
    and refuses a reflection as scipy does."""
    from fusekin.angles import rotations

    rng = np.random.default_rng(3)
    R = Rotation.random(500, random_state=4).as_matrix()
    for eps in (0.0, 1e-16, 1e-13, 3e-13, 1e-12, 1e-9, 1e-5):
        M = R + eps * rng.normal(size=R.shape)
        for part in (M, M[:1]):                        # a stack that passes, and one that may not
            assert np.array_equal(rotations(part).as_quat(), Rotation.from_matrix(part).as_quat()), eps
    bad = R.copy()
    bad[7] = -bad[7]                                   # determinant -1
    with pytest.raises(ValueError, match="determinant"):
        rotations(bad)
