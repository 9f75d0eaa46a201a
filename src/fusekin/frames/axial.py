"""Axial rotation that the Kinect can see: a limb segment's frame from the plane of its long axis and the
next segment's, where the joint between them is flexed.

A segment's long axis alone cannot show rotation about itself, and Three Points' third joint for the
upper arm and the thigh lies on the trunk (the shoulder or the hip line), so shoulder and hip axial
rotation stay unseen. ISB's second humerus frame (Wu et al. 2005, "ISB recommendation on definitions of
joint coordinate systems of various joints for the reporting of human joint motion - Part II: shoulder,
elbow, wrist and hand", J Biomech 38(5):981-992, the second of its two humerus frames) takes its mediolateral axis
normal to the plane of the humerus's and the forearm's long axes, which is defined once the elbow is
flexed. fusekin does the same with Kinect joints, and the same for the thigh from the shank (the knee's
flexion plane), as the body model's ``axial_plane`` / ``axial_sign`` keys say:

    xi_plane = axial_sign * unit(zeta_segment x zeta_partner), made orthogonal to zeta_segment

Near extension the plane is undefined (the cross product vanishes), so the frame is handed over to the
technique's own frame by a weight that ramps linearly from 0 at ``ramp_deg[0]`` to 1 at ``ramp_deg[1]``
of the angle between the two long axes, then the nearest rotation of the weighted sum
(:func:`blend_frames`): continuous in the flexion angle. Thresholds and techniques are fusekin's choices
(``[axial]`` in ``models/body11.toml``). R = [eta zeta xi].
"""
from __future__ import annotations

import numpy as np

from fusekin.errors import FormatError
from fusekin.frames.orthogonalization import _unit
from fusekin.geometry import nearest_rotation


def axes_angle_deg(zeta_a, zeta_b) -> np.ndarray:
    """Angle between two unit long axes, degrees (...): 0 when the limb is straight."""
    c = np.sum(np.asarray(zeta_a) * np.asarray(zeta_b), axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def handover_weight(angle_deg, lo: float, hi: float) -> np.ndarray:
    """0 below ``lo``, 1 above ``hi``, linear between (degrees); NaN angles give 0."""
    if not hi > lo:
        raise ValueError(f"axial hand-over: ramp_deg must rise, got [{lo}, {hi}]")
    a = np.asarray(angle_deg, dtype=float)
    return np.where(np.isfinite(a), np.clip((a - lo) / (hi - lo), 0.0, 1.0), 0.0)


def plane_frame(zeta, zeta_partner, sign: float) -> np.ndarray:
    """[eta zeta xi] with zeta kept and xi = sign * unit(zeta x zeta_partner) (normal to the plane of the
    two long axes); (..., 3, 3), NaN where the axes are parallel or unknown."""
    xi = _unit(sign * np.cross(zeta, zeta_partner))
    return np.stack([np.cross(zeta, xi), zeta, xi], axis=-1)


def blend_frames(R_a, R_b, w) -> np.ndarray:
    """The rotation nearest to (1 - w) R_a + w R_b, (..., 3, 3); R_a where w = 0 (even if R_b is NaN),
    R_b where w = 1 (even if R_a is NaN)."""
    w = np.asarray(w, dtype=float)[..., None, None]
    Ra, Rb = np.asarray(R_a, dtype=float), np.asarray(R_b, dtype=float)
    M = np.where(w > 0, w * np.nan_to_num(Rb, nan=0.0), 0.0) + np.where(w < 1, (1 - w) * np.nan_to_num(Ra, nan=0.0), 0.0)
    bad = ((w > 0) & ~np.isfinite(Rb).all(axis=(-2, -1), keepdims=True)) | \
          ((w < 1) & ~np.isfinite(Ra).all(axis=(-2, -1), keepdims=True))
    bad = bad[..., 0, 0]
    out = np.full(M.shape, np.nan)
    ok = ~bad
    if ok.any():
        out[ok] = nearest_rotation(M[ok])
    # exactly one frame: keep its bits (no SVD round-off), so that straight limbs change nothing
    out = np.where(w == 0, Ra, out)
    return np.where(w == 1, Rb, out)


def axial_table(model: dict, segments) -> list[tuple[int, int, float, float, float]]:
    """(segment index, partner index, sign, ramp lo, ramp hi) for each segment with ``axial_plane``."""
    where = f"body model {model.get('name', '?')!r}"
    default = model.get("axial", {}).get("ramp_deg", [30.0, 60.0])
    idx = {n: i for i, n in enumerate(segments)}
    out = []
    for name, seg in model.get("segment", {}).items():
        partner = seg.get("axial_plane")
        if partner is None:
            continue
        if partner not in idx:
            raise FormatError(where, f"segment {name!r}: axial_plane {partner!r} is not a segment")
        lo, hi = (float(v) for v in seg.get("axial_ramp_deg", default))
        out.append((idx[name], idx[partner], float(seg.get("axial_sign", 1.0)), lo, hi))
    return out


def axial_frames(R, zeta, model: dict, method: str) -> np.ndarray:
    """The technique's frames with every ``axial_plane`` segment handed over to its plane frame where
    the joint is flexed (see the module); ``R`` unchanged for a technique not in ``[axial] techniques``.

    Parameters
    ----------
    R : ndarray, shape (N, S, 3, 3)
        The technique's frames.
    zeta : ndarray, shape (N, S, 3)
        Each segment's unit long axis (from its ``kinect_axis`` joints).
    model : dict
        Parsed body model.
    method : str

    Returns
    -------
    ndarray, shape (N, S, 3, 3)
    """
    if method not in model.get("axial", {}).get("techniques", []):
        return R
    out = R.copy()
    for s, p, sign, lo, hi in axial_table(model, list(model.get("segment", {}))):
        w = handover_weight(axes_angle_deg(zeta[:, s], zeta[:, p]), lo, hi)
        out[:, s] = blend_frames(R[:, s], plane_frame(zeta[:, s], zeta[:, p], sign), w)
    return out


__all__ = ["axes_angle_deg", "axial_frames", "axial_table", "blend_frames", "handover_weight", "plane_frame"]
