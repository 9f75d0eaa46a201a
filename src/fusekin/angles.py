"""Joint angles: relative orientations of adjacent segments and their Euler decomposition.

R_B^A = (R_A)^T R_B, A proximal, B distal (the study's eq. 13), decomposed per joint with the body model's
sequence (``[joint.*] euler``, default intrinsic ``"ZXY"``) by ``scipy.spatial.transform.Rotation``.
The matrices' columns are [eta zeta xi], so scipy's x, y, z are eta, zeta, xi: ``"ZXY"`` is a rotation
about xi, then eta, then zeta. Angles are raw (no sign flips, FORMATS sec. 6), degrees, unwrapped over
time.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusekin import models
from fusekin.errors import FormatError

# scipy's matrix axes -> segment axes (R = [eta zeta xi]).
_LETTER_AXIS = {"x": "eta", "y": "zeta", "z": "xi"}
DEFAULT_SEQUENCE = "ZXY"


def relative_orientation(R_proximal, R_distal) -> np.ndarray:
    """R_B^A = (R_A)^T R_B: the distal segment's axes in the proximal segment's frame (eq. 13).

    Parameters
    ----------
    R_proximal, R_distal : array_like, shape (..., 3, 3)
        Segment frames [eta zeta xi] in a common space (broadcast).

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    A = np.asarray(R_proximal, dtype=float)
    return np.swapaxes(A, -1, -2) @ np.asarray(R_distal, dtype=float)


def _check_sequence(seq: str, where: str = "body model") -> str:
    s = str(seq)
    if (len(s) != 3 or not (s.isupper() or s.islower()) or set(s.lower()) - set("xyz")
            or s[0].lower() == s[1].lower() or s[1].lower() == s[2].lower()):
        raise FormatError(where, f"Euler sequence {seq!r} is not a valid scipy sequence "
                                 "(3 of xyz, no axis twice in a row; upper case intrinsic, lower extrinsic)")
    return s


def angle_axes(sequence: str = DEFAULT_SEQUENCE) -> tuple[str, ...]:
    """Output names of the three angles of a sequence: the segment axis of each rotation, in order.

    ``"ZXY"`` -> ``("xi", "eta", "zeta")``. For a proper Euler sequence (first axis = third, e.g. the
    ISB shoulder ``"YXY"``) the repeated axis's second name gets a ``2``: ``("zeta", "eta", "zeta2")``,
    so that column names stay unique.
    """
    s = _check_sequence(sequence)
    names = [_LETTER_AXIS[c] for c in s.lower()]
    if names[2] == names[0]:
        names[2] += "2"
    return tuple(names)


def _joint_table(model: dict):
    seg_index = {n: i for i, n in enumerate(model.get("segment", {}))}
    where = f"body model {model.get('name', '?')!r}"
    rows = []
    for name, j in model.get("joint", {}).items():
        try:
            rows.append((name, seg_index[j["proximal"]], seg_index[j["distal"]],
                         _check_sequence(j.get("euler", DEFAULT_SEQUENCE), where)))
        except KeyError as exc:
            raise FormatError(where, f"joint {name!r}: missing or unknown segment {exc.args[0]!r}") from None
    return rows


def _is_rotation(M: np.ndarray) -> np.ndarray:
    """(K,) bool: scipy's own test of (K, 3, 3) matrices (1.17, ``Rotation.from_matrix``): the gramian
    ``M M^T`` within ``isclose(rtol=1e-5, atol=1e-12)`` of the identity, and a positive determinant.
    Entry by entry over the stack (a matrix product per 3 x 3 matrix costs ten times more)."""
    C = np.moveaxis(M, 0, -1)                                   # (3, 3, K)
    ok = np.ones(M.shape[0], dtype=bool)
    for i in range(3):
        for j in range(i, 3):
            g = C[i, 0] * C[j, 0] + C[i, 1] * C[j, 1] + C[i, 2] * C[j, 2]
            ok &= np.abs(g - (i == j)) <= 1e-12 + 1e-5 * (i == j)
    det = (C[0, 0] * (C[1, 1] * C[2, 2] - C[1, 2] * C[2, 1]) - C[0, 1] * (C[1, 0] * C[2, 2] - C[1, 2] * C[2, 0])
           + C[0, 2] * (C[1, 0] * C[2, 1] - C[1, 1] * C[2, 0]))
    return ok & (det > 0)


def rotations(M) -> Rotation:
    """``scipy.spatial.transform.Rotation.from_matrix(M)`` for (K, 3, 3) matrices, at a tenth of its cost
    when they are rotations already.

    Without ``assume_valid``, scipy (1.17) refuses a non-positive determinant and replaces each matrix whose
    gramian ``M M^T`` is not the identity within ``isclose(atol=1e-12)`` by its nearest rotation (SVD);
    every other matrix gets the conversion of ``assume_valid=True``. Segment frames built from unit
    vectors and their products pass both tests; so the tests are made here, vectorised
    (:func:`_is_rotation`), and only a stack that fails one goes through the full ``from_matrix`` (same
    quaternions either way: checked against scipy at orthogonality errors from 1e-16 to 1e-5 in
    ``tests/test_angles.py``).
    """
    M = np.asarray(M, dtype=float)
    return Rotation.from_matrix(M, assume_valid=bool(_is_rotation(M.reshape(-1, 3, 3)).all()))


def _unwrap_each(out: np.ndarray, ang: np.ndarray, ok: np.ndarray, ks) -> None:
    """``out[:, k] = degrees(unwrap(ang[:, i]))`` over each column's finite frames ``ok[:, i]``, for
    ``k = ks[i]``; the columns that share their finite frames in one call (unwrap is per column)."""
    ks = np.asarray(ks)
    packed = np.ascontiguousarray(np.packbits(ok, axis=0).T)              # (C, ceil(N / 8)): a mask's key
    _, first, inverse = np.unique(packed.view(np.dtype((np.void, packed.shape[1]))).ravel(),
                                  return_index=True, return_inverse=True)
    for g, c0 in enumerate(first):
        rows, cols = np.flatnonzero(ok[:, c0]), np.flatnonzero(np.ravel(inverse) == g)
        if rows.size:
            out[np.ix_(rows, ks[cols])] = np.degrees(np.unwrap(ang[np.ix_(rows, cols)], axis=0))


def euler_unwrapped(R, sequence: str = DEFAULT_SEQUENCE) -> np.ndarray:
    """Euler angles of a time series of rotation matrices, unwrapped over time, degrees.

    Parameters
    ----------
    R : array_like, shape (N, 3, 3)
        Rotation matrices, time on axis 0. Frames with any NaN are skipped: they stay NaN, and the
        unwrapping runs over the remaining frames as one sequence.
    sequence : str
        scipy sequence (upper case intrinsic, lower case extrinsic).

    Returns
    -------
    ndarray, shape (N, 3)
        Angles of the first, second and third rotation, degrees (``np.unwrap`` in radians).
    """
    R = np.asarray(R, dtype=float)
    out = np.full(R.shape[:-2] + (3,), np.nan)
    ok = np.isfinite(R).all(axis=(-2, -1))
    if ok.any():
        ang = rotations(R[ok]).as_euler(_check_sequence(sequence))
        out[ok] = np.degrees(np.unwrap(ang, axis=0))
    return out


def joint_angles(R_segments, body_model: dict | None = None) -> np.ndarray:
    """Joint angles of every joint of the body model.

    Parameters
    ----------
    R_segments : array_like, shape (N, ..., S, 3, 3)
        Segment frames [eta zeta xi] in the body model's segment order (S = 11 for body11); axes between
        time and the segments (e.g. the six techniques' frames stacked) are a batch, each member
        unwrapped over time on its own, all in one scipy call per Euler sequence.
    body_model : dict, optional
        Parsed body model; default ``models/body11.toml``.

    Returns
    -------
    ndarray, shape (N, ..., J, 3)
        Degrees, per joint (J = 10, the model's joint order) the rotations of its Euler sequence, named by
        :func:`angle_axes` (``xi, eta, zeta`` for ``ZXY``). Zero in the reference pose when the segment
        frames coincide there. NaN where either segment frame is NaN.

    Examples
    --------
    Segment frames that all coincide give zero angles; a distal segment turned 30 degrees about its
    proximal segment's xi (the flexion axis of a Z-X-Y sequence) gives 30 degrees of flexion:

    >>> import numpy as np
    >>> from scipy.spatial.transform import Rotation
    >>> R = np.tile(np.eye(3), (1, 11, 1, 1))                 # (N=1, S=11, 3, 3)
    >>> float(np.abs(joint_angles(R)).max())
    0.0
    >>> from fusekin.models import body_model
    >>> knee = list(body_model()["joint"]).index("knee_r")
    >>> shank = list(body_model()["segment"]).index(body_model()["joint"]["knee_r"]["distal"])
    >>> R[0, shank] = Rotation.from_euler("z", 30, degrees=True).as_matrix()   # about column 3 = xi
    >>> np.round(joint_angles(R)[0, knee], 6)
    array([30.,  0.,  0.])
    """
    model = body_model if body_model is not None else models.body_model()
    R = np.asarray(R_segments, dtype=float)
    rows = _joint_table(model)
    N, batch, J = R.shape[0], R.shape[1:-3], len(rows)
    B = int(np.prod(batch))
    R = R.reshape((N, B) + R.shape[-3:])                        # (N, B, S, 3, 3)
    out = np.full((N, B * J, 3), np.nan)                         # column b * J + joint
    groups: dict = {}
    for k, row in enumerate(rows):
        groups.setdefault(row[3], []).append(k)
    # one scipy call per Euler sequence, not per joint (the calls dominate a single frame's cost); each
    # joint (of each batch member) is then unwrapped over its own finite frames, as euler_unwrapped does
    for seq, ks in groups.items():
        prox, dist = [rows[k][1] for k in ks], [rows[k][2] for k in ks]
        rel = relative_orientation(R[:, :, prox], R[:, :, dist]).reshape(N, B * len(ks), 3, 3)
        ok = np.isfinite(rel).all(axis=(-2, -1))
        if not ok.any():
            continue
        ang = np.full((N, B * len(ks), 3), np.nan)
        ang[ok] = rotations(rel[ok]).as_euler(seq)
        _unwrap_each(out, ang, ok, [b * J + k for b in range(B) for k in ks])
    return out.reshape((N,) + batch + (J, 3))


def angle_columns(methods, body_model: dict | None = None) -> list[str]:
    """``angles.csv`` column names ``<joint>:<method>:<axis>`` (FORMATS sec. 7), without ``time_s``.

    Order: joints (body model order), then ``methods`` in the given order, then the joint's three axes.
    An array ``A`` of shape (N, J, n_methods, 3) with that layout flattens to these columns by
    ``A.reshape(N, -1)``.
    """
    model = body_model if body_model is not None else models.body_model()
    return [f"{name}:{m}:{ax}" for name, _, _, seq in _joint_table(model)
            for m in methods for ax in angle_axes(seq)]


__all__ = ["DEFAULT_SEQUENCE", "angle_axes", "angle_columns", "euler_unwrapped", "joint_angles",
           "relative_orientation", "rotations"]
