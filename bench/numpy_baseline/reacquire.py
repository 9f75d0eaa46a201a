"""Re-acquisition after an outage: the bookkeeping of joints that rest on one sensor's view
(``models/motion.toml`` [reacquisition]; docs/faults.md), for :func:`fusekin.fusion.ukf.step`.

ASSUMPTION (fusekin's, not from a source): an occluded-but-Tracked Kinect joint is pulled towards the
occluder by up to ~0.5 m (the simulator's occlusion model and the faults of docs/faults.md), a bias the
sensor repeats frame after frame. While the filter has two sensors, a joint whose estimate rests on one
sensor's view alone - re-acquired after it was lost, or after the other sensor was absent - is
*unconfirmed*: each of its measurements is weighed with an extra bias variance ``unconfirmed_var`` per
axis and its position variance is kept at least that (the bias is not averaged away by the same
sensor's next frames), so the gate cannot reject the other sensor's view against it. A measurement of
another sensor that agrees (innovation within the gate at the two views' own noise) confirms the
joint; one that disagrees is refuted when the visibility model, run on the two hypotheses, finds it
the occluded view, and otherwise takes the joint over, still unconfirmed. The state's sd then covers
both views until they agree.

Per joint: ``reacq`` (the sensor the estimate rests on, -1 for a confirmed joint; None when no joint
is unconfirmed, the common case, which costs one comparison per measurement) and ``reacq_t`` (when it
was set, s). Elementwise over joints, no loop.
"""
from __future__ import annotations

import numpy as np

from .visibility import occluded_joints


def mark(lost, s: int, t: float, reacq, reacq_t):
    """The joints ``lost`` (bool (J,)) now rest on sensor ``s``'s view, from time ``t``."""
    J = lost.shape[0]
    reacq = np.where(lost, s, np.full(J, -1) if reacq is None else reacq)
    reacq_t = np.where(lost, t, np.full(J, -np.inf) if reacq_t is None else reacq_t)
    return reacq, reacq_t


def sensor_returns(usable, reacq, reacq_t, seen: tuple, s: int, t: float, absent_s: float):
    """Record sensor ``s``'s frame at ``t``; if it was absent for over ``absent_s`` s, every joint it
    measures rests on the other sensors' views alone: unconfirmed, on the sensor seen last (if another
    sensor was seen while it was away; else the joints rested on nothing, and those lost are marked
    by :func:`mark`).

    ``seen`` is the time of each sensor's last frame (-inf: none yet; a sensor's first frame is not a
    return). Returns ``reacq, reacq_t, seen``.
    """
    others = [seen[i] if i != s else -np.inf for i in range(len(seen))]
    if t - seen[s] > absent_s and np.isfinite(seen[s]) and max(others) > seen[s]:
        was = np.full(usable.shape[0], -1) if reacq is None else reacq
        back = usable & (was < 0)
        reacq, reacq_t = mark(back, int(np.argmax(others)), t, was, reacq_t)
    return reacq, reacq_t, seen[:s] + (t,) + seen[s + 1:]


def unconfirmed_measurement(PX, frame, R, reacq, reacq_t, s: int, t: float, model):
    """Weigh sensor ``s``'s frame against the unconfirmed joints (:func:`confirm`).

    Returns ``R, PX, gate, reacq, reacq_t``: the noise with the bias variance added and the prior with
    its position variance raised for the joints still unconfirmed (every view of such a joint, the
    first one included, may carry the pull; the smoother's lagged estimate is moved by the first one
    too, so it must not weigh it at its own noise), the gate with the refuted measurements marked as
    absent (-1), and the new bookkeeping.
    """
    reacq, reacq_t, bad = confirm(PX, frame, reacq, reacq_t, s, t, model)
    gate = frame.gate if bad is None else np.where(bad, -1.0, frame.gate)
    if reacq is not None:
        R = R + np.where(reacq >= 0, model.unconfirmed_var, 0.0)[:, None, None] * np.eye(3)
        PX = keep_uncertain(PX, reacq >= 0, model.unconfirmed_var)
    return R, PX, gate, reacq, reacq_t


def confirm(PX, frame, reacq, reacq_t, s: int, t: float, model):
    """The bookkeeping of joints re-acquired from one sensor (``models/motion.toml`` [reacquisition]).

    A measurement of another sensor confirms such a joint when its innovation on the prior ``PX`` is
    within the gate at ``2 R``, R the frame's noise before any inflation (its own noise and, for the
    state, that of the re-acquiring sensor's view: an occluded view's inflated noise would let a
    0.25 m disagreement pass as agreement). When they disagree, one of the two views is occluded, and
    the visibility model, run on the two hypotheses, may say which (:func:`refuted`): a refuted
    measurement is not applied; otherwise the joint is handed to this sensor, still unconfirmed.

    Returns
    -------
    reacq, reacq_t : ndarray or None
        The new bookkeeping (None when no joint is left unconfirmed; :class:`fusekin.fusion.ukf.FilterState`).
    bad : ndarray of bool, shape (J,), or None
        The measurements refuted, not to apply.
    """
    unconf = (reacq >= 0) & (t - reacq_t <= model.params.motion.unconfirmed_max_s)
    other = unconf & frame.usable & (reacq != s)
    bad = None
    if other.any():
        o = PX.shape[1] - 6
        nu = frame.z_pad[other, :, -1] - PX[other, o:o + 3, -1]
        d2 = np.einsum("ji,ji->j", nu, np.linalg.solve(2.0 * frame.R[other], nu[..., None])[..., 0])
        agree = other.copy()
        agree[other] = d2 <= model.params.noise.gate_d2
        unconf &= ~agree
        disagree = other & ~agree
        if disagree.any():
            bad, won = refuted(PX[:, o:o + 3, -1], frame.z_pad[:, :, -1], disagree, reacq, s, model)
            handed = disagree & ~bad
            reacq, reacq_t = np.where(handed, s, reacq), np.where(handed | won, t, reacq_t)
    if not unconf.any():
        return None, None, bad
    return np.where(unconf, reacq, -1), reacq_t, bad


def refuted(x, z, disagree, reacq, s: int, model):
    """Which of two disagreeing views of a joint the visibility model says is the occluded one.

    ``x`` (J, 3) is the estimate, from sensor ``reacq[j]``'s view; ``z`` (J, 3) sensor ``s``'s
    measurement, m. If the estimate is hidden from ``s`` while ``z`` is not hidden from ``reacq[j]``,
    ``s`` sees the joint behind the body and its measurement is refuted; the reverse keeps the hand-off
    (and resets the clock). Otherwise the geometry cannot tell, and neither is refuted.

    Returns ``bad, won``: bool (J,) each, the measurements refuted and those the geometry upheld.
    """
    nm = model.params.noise
    none = np.zeros_like(disagree)
    if not (nm.occlusion and len(nm.capsule_radii)):
        return none, none
    args = (nm.capsule_bones, nm.capsule_radii, model.exclude, nm.margin)
    hid_x = occluded_joints(model.t_cam, x, *args)
    hid_z = occluded_joints(model.t_cam, np.where(disagree[:, None], z, x), *args)
    j = np.arange(len(reacq))
    x_hidden_from_s, z_hidden_from_u = hid_x[s], hid_z[np.maximum(reacq, 0), j]
    return disagree & x_hidden_from_s & ~z_hidden_from_u, disagree & z_hidden_from_u & ~x_hidden_from_s


def keep_uncertain(PX, unconf, var: float):
    """Raise the position variances of the unconfirmed joints to at least ``var`` (m^2) per axis.

    Added to the current state's diagonal only, as process noise would be: the moment matrix stays
    positive semi-definite and the smoother's lag augmentation consistent (it is the model "the
    possibly occluded view's bias is not averaged out by its next frames").
    """
    o = PX.shape[1] - 6
    i = np.arange(o, o + 3)
    PX = PX.copy()                       # the prior may be the previous state's own array
    PX[:, i, i] += np.where(unconf[:, None], np.maximum(var - PX[:, i, i], 0.0), 0.0)
    return PX
