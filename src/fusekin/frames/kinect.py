"""Segment frames from Kinect v2 joints (the six techniques) and from the SDK's own joint orientations.

Everything about which joints make which segment comes from the body model (``models/body11.toml``):
``kinect_axis`` (zeta and the origin), ``tp_aux`` / ``tp_aux_axis`` (Three Points) and ``[axis_only]``
(which of t, b becomes xi and eta). R = [eta zeta xi]: the segment's axes as columns in the joints' space
(camera or lab), FORMATS sec. 6.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusekin.errors import FormatError
from fusekin.frames.axial import axial_frames
from fusekin.frames.orthogonalization import (AXIS_ONLY, METHODS, _unit, continuous_tangent,
                                              tangents, three_points)
from fusekin.frames.segment import SegmentFrames
from fusekin.models import body_model, kinect_model

# Column order of R = [eta zeta xi].
COLUMNS = ("eta", "zeta", "xi")


def _where(model) -> str:
    return f"body model {model.get('name', '?')!r}"


def parse_axis(spec: str, allowed=COLUMNS, where: str = "body model") -> tuple[str, float]:
    """``"xi"``, ``"-eta"``, ... -> (axis name, sign). Raises FormatError on anything else."""
    s = str(spec).strip()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in allowed:
        raise FormatError(where, f"axis {spec!r} is not one of {', '.join(allowed)} (optionally signed)")
    return name, sign


@dataclass(frozen=True)
class _KinectTable:
    names: tuple[str, ...]
    bottom: np.ndarray          # (S,) joint indices
    top: np.ndarray
    aux_from: np.ndarray
    aux_to: np.ndarray
    aux_sign: np.ndarray        # (S,) +-1
    aux_is_xi: np.ndarray       # (S,) bool: tp_aux approximates xi (else eta)
    t_axis: str                 # [axis_only]: the axis t becomes ("xi" or "eta")
    t_sign: float
    b_sign: float


def _kinect_table(model: dict) -> _KinectTable:
    km = kinect_model()
    where = _where(model)
    segs = model.get("segment", {})
    names, bottom, top, af, at, sign, is_xi = [], [], [], [], [], [], []
    for name, seg in segs.items():
        missing = [k for k in ("kinect_axis", "tp_aux", "tp_aux_axis") if k not in seg]
        if missing:
            raise FormatError(where, f"segment {name!r} lacks {', '.join(missing)}")
        try:
            (b, t), (f, to) = seg["kinect_axis"], seg["tp_aux"]
            idx = [km.index(j) for j in (b, t, f, to)]
        except KeyError as exc:
            raise FormatError(where, f"segment {name!r}: {exc.args[0]}") from None
        except (TypeError, ValueError):
            raise FormatError(where, f"segment {name!r}: kinect_axis and tp_aux must be [joint, joint]") from None
        axis, sg = parse_axis(seg["tp_aux_axis"], ("xi", "eta"), where)
        for lst, i in zip((bottom, top, af, at), idx, strict=True):
            lst.append(i)
        names.append(name)
        sign.append(sg)
        is_xi.append(axis == "xi")
    ao = model.get("axis_only", {"t": "xi", "b": "eta"})
    t_axis, t_sign = parse_axis(ao.get("t", "xi"), ("xi", "eta"), where)
    b_axis, b_sign = parse_axis(ao.get("b", "eta"), ("xi", "eta"), where)
    # (t, b, zeta) is right-handed, and so must (xi, eta, zeta) be.
    handed = t_sign * b_sign * (1.0 if t_axis == "xi" else -1.0)
    if t_axis == b_axis or handed < 0:
        raise FormatError(where, f"[axis_only] t = {ao.get('t')!r}, b = {ao.get('b')!r} does not give a "
                                 "right-handed (xi, eta, zeta)")
    ints = [np.asarray(v, dtype=int) for v in (bottom, top, af, at)]
    return _KinectTable(tuple(names), *ints, np.asarray(sign, dtype=float), np.asarray(is_xi),
                        t_axis, t_sign, b_sign)


def tangent_seeds(joints, method: str, model: dict | None = None) -> np.ndarray:
    """The axis-only technique's own tangent t of each segment's mean long axis over ``joints`` (N, 25, 3),
    (S, 3): a fixed starting tangent for :func:`kinect_segment_frames` ``seeds`` (NaN where undefined).
    Seeding a static trial and the movement trials alike keeps a frame calibration's offsets valid for
    the axis-only techniques under ``continuous``, whose own start is arbitrary near their switch."""
    model = body_model() if model is None else model
    tab = _kinect_table(model)
    j = np.asarray(joints, dtype=float)
    with np.errstate(invalid="ignore"):
        zeta = _unit(np.nanmean(_unit(j[:, tab.top] - j[:, tab.bottom]), axis=0))
    return tangents(method, zeta)[0]


def kinect_segment_frames(joints, method: str, model: dict | None = None, continuous: bool = False,
                          axial: bool = False, seeds=None):
    """Segment frames from Kinect joints with one of the six orthogonalisation techniques.

    zeta = unit(top - bottom) of the segment's ``kinect_axis``; origin = their midpoint. Then
    - ``TP``: u = the ``tp_aux`` vector projected onto the plane normal to zeta (via :func:`three_points`,
      u = -b), is the segment axis ``tp_aux_axis`` (xi or eta, with sign); the third axis completes the
      right-handed frame. The study's eqs. 1-4 are the case ``"-xi"``.
    - ``HH EB SP SF PM``: (t, b) of the technique applied to zeta, mapped onto xi and eta by
      ``[axis_only]`` (default t -> xi, b -> eta).

    Parameters
    ----------
    joints : array_like, shape (N, 25, 3)
        Joint positions (camera or lab space), metres, JointType order. NaN where unknown.
    method : str
        ``TP HH EB SP SF PM``.
    model : dict, optional
        Parsed body model; default ``models/body11.toml``.
    continuous : bool
        Axis-only methods: use :func:`continuous_tangent` (the previous frame's tangent carried forward,
        started from ``method``'s tangent) instead of the memoryless rule. No effect on ``TP``, whose
        frame is fixed by the third joint.
    axial : bool
        Limb-plane frames for the ``axial_plane`` segments where the joint is flexed, for the ``[axial]
        techniques`` (:func:`fusekin.frames.axial.axial_frames`). Off by default: the study's frames.
    seeds : array_like, shape (S, 3), optional
        With ``continuous``: each segment's starting tangent (:func:`tangent_seeds`).

    Returns
    -------
    SegmentFrames
        ``R`` (N, S, 3, 3): [eta zeta xi] per segment (S = 11 for body11, in the model's segment order),
        NaN where any joint the frame needs is NaN or the frame is undefined (zero-length segment, TP
        auxiliary parallel to zeta, SP/SF exactly on their singular point). ``origin`` (N, S, 3):
        midpoint of the ``kinect_axis`` joints, metres; NaN only where those joints are.

    Examples
    --------
    >>> import numpy as np
    >>> joints = np.random.default_rng(0).normal(size=(2, 25, 3))    # two frames of any skeleton, m
    >>> R, origin = kinect_segment_frames(joints, "TP")
    >>> R.shape, origin.shape
    ((2, 11, 3, 3), (2, 11, 3))
    >>> bool(np.allclose(R[0, 0].T @ R[0, 0], np.eye(3))), bool(np.isclose(np.linalg.det(R[0, 0]), 1.0))
    (True, True)
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    model = body_model() if model is None else model
    tab = _kinect_table(model)
    joints = np.asarray(joints, dtype=float)
    if joints.ndim != 3 or joints.shape[1:] != (25, 3):
        raise ValueError(f"joints must be (N, 25, 3), got {joints.shape}")
    lo, hi = joints[:, tab.bottom], joints[:, tab.top]
    zeta = _unit(hi - lo)
    origin = 0.5 * (lo + hi)
    if method == "TP":
        _, b = three_points(zeta, joints[:, tab.aux_to] - joints[:, tab.aux_from])
        u = -b * tab.aux_sign[:, None]
        is_xi = tab.aux_is_xi[:, None]
        xi = np.where(is_xi, u, np.cross(u, zeta))       # eta x zeta = xi
        eta = np.where(is_xi, np.cross(zeta, u), u)      # zeta x xi = eta
    else:
        if continuous:
            t0 = [None] * zeta.shape[1] if seeds is None else [
                x if np.isfinite(x).all() else None for x in np.asarray(seeds, dtype=float)]
            t = np.stack([continuous_tangent(zeta[:, k], t0=t0[k], method=method)[0]
                          for k in range(zeta.shape[1])], axis=1)
            b = np.cross(zeta, t)
        else:
            t, b = tangents(method, zeta)
        t, b = tab.t_sign * t, tab.b_sign * b
        xi, eta = (t, b) if tab.t_axis == "xi" else (b, t)
    R = np.stack([eta, zeta, xi], axis=-1)
    if axial:
        R = axial_frames(R, zeta, model, method)
    R[~np.isfinite(R).all(axis=(-2, -1))] = np.nan
    return SegmentFrames(R, origin)


_SDK_AXES = ("x", "y", "z")


def _sdk_table(model: dict):
    """Per segment: the SDK joint whose orientation it takes and the signed-permutation matrix C with
    R_segment = R_sdk C."""
    km = kinect_model()
    where = _where(model)
    bones = {(int(p), int(c)) for p, c in km.bones}
    has_child = {int(p) for p, _ in km.bones}
    joint_idx, C = [], []
    for name, seg in model.get("segment", {}).items():
        lo, hi = (km.index(j) for j in seg["kinect_axis"])
        if (lo, hi) in bones:
            start, end = lo, hi
        elif (hi, lo) in bones:
            start, end = hi, lo
        elif "sdk_joint" in seg and "sdk_axes" in seg:
            start = end = None
        else:
            raise FormatError(where, f"segment {name!r}: kinect_axis is not an SDK bone; set sdk_joint "
                                     "and sdk_axes")
        if "sdk_joint" in seg:
            j = km.index(seg["sdk_joint"])
        elif end in has_child:
            j = end
        else:
            # RECONSTRUCTION: the SDK leaves end joints (Head, hand tips, thumbs, feet) at the zero
            # quaternion; the start joint's own bone (from its parent) stands in: the neck for the head.
            j = start
        # RECONSTRUCTION (default when the model gives no sdk_axes): y runs along the bone from parent to
        # child, so y = +zeta when the bone starts at the segment's bottom joint (trunk, head) and -zeta
        # for the limbs, whose bones run distally; z (the bone normal) is taken as eta, as the SDK's
        # reference orientation (w,x,y,z) = (0,0,1,0) at SpineBase gives for a subject facing the sensor
        # (z_sdk = -z_camera = anterior); x completes the right-handed frame.
        default = ["z", "y", "-x"] if start == lo else ["z", "-y", "x"]
        spec = seg.get("sdk_axes", default)
        c = np.zeros((3, 3))
        for col, s in enumerate(spec):
            ax, sg = parse_axis(s, _SDK_AXES, where)
            c[_SDK_AXES.index(ax), col] = sg
        if abs(np.linalg.det(c) - 1.0) > 1e-9:
            raise FormatError(where, f"segment {name!r}: sdk_axes {spec!r} is not a proper rotation")
        joint_idx.append(j)
        C.append(c)
    return np.asarray(joint_idx, dtype=int), np.asarray(C)


def sdk_segment_frames(orientations, model: dict | None = None) -> np.ndarray:
    """Segment frames from the Kinect SDK's own joint orientations (the thesis's SDK baseline).

    The SDK gives each joint an absolute orientation in camera space: that of the bone from the joint's
    parent to the joint, with y along the bone (toward the child), z the bone normal and x the binormal
    (Kinect for Windows SDK 2.0 ``JointOrientation``: "the direction of the joint relative to the parent
    joint"; Microsoft's forum answer: "Bone direction (Y green) - always matches the skeleton; Normal
    (Z blue) - joint roll, perpendicular to the bone; Binormal (X orange)"; Microsoft's
    JointOrientationBasics sample draws each joint's orientation on the bone from its parent). A segment
    therefore takes the orientation of the child end of its ``kinect_axis`` bone (the model's
    ``sdk_joint`` if set; the head, whose end joint the SDK leaves at zero, takes the Neck's), permuted
    to [eta zeta xi] by the model's ``sdk_axes`` (default: a reconstruction, see ``_sdk_table``).

    Parameters
    ----------
    orientations : array_like, shape (N, 25, 4)
        Quaternions (w, x, y, z), JointType order. Zero (leaf joints, untracked) or NaN quaternions give
        NaN frames.
    model : dict, optional
        Parsed body model; default ``models/body11.toml``.

    Returns
    -------
    R : ndarray, shape (N, S, 3, 3)
        [eta zeta xi] per segment in camera space.
    """
    model = body_model() if model is None else model
    q = np.asarray(orientations, dtype=float)
    if q.ndim != 3 or q.shape[1:] != (25, 4):
        raise ValueError(f"orientations must be (N, 25, 4), got {q.shape}")
    j, C = _sdk_table(model)
    qs = q[:, j]                                            # (N, S, 4)
    norm = np.linalg.norm(qs, axis=-1)
    ok = np.isfinite(norm) & (norm > 1e-6)
    R_sdk = np.full(qs.shape[:2] + (3, 3), np.nan)
    if ok.any():
        R_sdk[ok] = Rotation.from_quat(qs[ok][:, [1, 2, 3, 0]]).as_matrix()
    return R_sdk @ C


__all__ = ["AXIS_ONLY", "COLUMNS", "METHODS", "kinect_segment_frames", "parse_axis", "sdk_segment_frames",
           "tangent_seeds"]
