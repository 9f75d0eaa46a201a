"""The offline smoother (fusekin.fusion.smoother.Intervals) against an independent backward pass, on
the full model (bone constraints, visibility) that the filterpy reference cannot run.

The reference replays the merged events one at a time through `ukf.step` with the lag-augmented state
and runs its own RTS backward pass over the output nodes in float64 with `np.linalg.inv` (the gains
are float64 in the offline path too since the compiled kernels; they were stored as float32 before,
which this reference modelled with `records`). It shares neither the gains (the closed-form 6x6
inverses of `smoother.node_terms`) nor the backward pass (the checkpointed chunks of the offline path)
with the offline path. (Written by a speed attempt that was not kept; this part of it tests the
smoother as it is.)
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_ukf import POSES, bone_lengths, look_pose, make_streams

from fusekin.fusion import ukf
from fusekin.fusion.engine import fuse_streams

PARAMS = ukf.load_params()
COMPARABLE = ukf.FusionParams(replace(PARAMS.motion, constraints=False), replace(PARAMS.noise, occlusion=False))


def replay_smoother(streams, t_out, lengths, params, records=np.float64):
    """Smoothed positions and position covariances (K, J, 3), (K, J, 3, 3) at the outputs from the first
    one after initialisation on (NaN before), and that first index."""
    model = ukf.make_model([s[4] for s in streams], lengths, params, track_lag=True)
    events = sorted([(t, 0, s, i) for s, st in enumerate(streams) for i, t in enumerate(st[1]) if np.isfinite(t)]
                    + [(t, 1, -1, k) for k, t in enumerate(t_out)])
    state, nodes = None, []
    for t, kind, s, i in events:
        if kind == 0:
            state, _ = ukf.step(state, ukf.Measurement(t, s, streams[s][2][i], streams[s][3][i]), model)
        else:
            state, info = ukf.step(state, ukf.Tick(t), model)
            if info is not None:       # the lag of the interval this tick closes, its state before constraints
                lag = info.lag
                nodes.append((i, lag.m.copy(), lag.Pk.copy(), lag.C.copy(), info.x_prior.copy(), info.P_prior.copy()))
    K, J = len(t_out), state.x.shape[0]
    pos, cov = np.full((K, J, 3), np.nan), np.full((K, J, 3, 3), np.nan)
    x_s, P_s = state.lag.m.copy(), state.lag.Pk.copy()     # the last node given all the data
    k = nodes[-1][0]
    pos[k], cov[k] = x_s[:, :3], P_s[:, :3, :3]
    for n in range(len(nodes) - 1, 0, -1):
        _, m, Pk, C, x_pre, P_pre = nodes[n]
        G = C @ np.linalg.inv(P_pre)
        D = Pk - G @ np.swapaxes(C, 1, 2)
        G, D = np.swapaxes(np.swapaxes(G, 1, 2).astype(records), 1, 2).astype(float), D.astype(records).astype(float)
        x_s = m + (G @ (x_s - x_pre)[..., None])[..., 0]
        P_s = D + G @ P_s @ np.swapaxes(G, 1, 2)
        k = nodes[n - 1][0]
        pos[k], cov[k] = x_s[:, :3], P_s[:, :3, :3]
    return pos, cov, nodes[0][0]


def scenarios():
    messy = make_streams(duration=1.6, sd=0.015, seed=7, offsets=(0.2, 0.23))
    rng = np.random.default_rng(3)
    st1 = messy[1][3].copy()
    st1[5:15, 6] = 0                                  # NotTracked
    st1[20:25, 3] = 1                                 # Inferred
    z0 = messy[0][2].copy()
    z0[20, 10] += [0.0, 0.0, 0.3]                     # gated
    z0[30:34, 4] = np.nan
    t0 = messy[0][1] + rng.normal(scale=0.004, size=len(messy[0][1]))     # jitter, out of order
    messy = [(messy[0][0], t0, z0) + messy[0][3:], messy[1][:3] + (st1,) + messy[1][4:]]
    side = make_streams(duration=1.2, sd=0.01, seed=9, poses=(POSES[0], look_pose([0.0, -2.5, 1.3], (0.0, 0.0, 1.3))))
    return {
        # outputs before the first frame, frames after the last output, gates, dropouts, 25 Hz outputs
        "comparable": (messy, np.arange(0.0, 1.5, 1 / 25), None, COMPARABLE),
        # bone constraints at every tick and the visibility model (a sensor seeing the body side on)
        "full": (side, np.arange(0.0, 1.2, 1 / 30), bone_lengths(), PARAMS),
        # 4 Hz outputs: intervals of 15 frames; with 120 Hz outputs most intervals hold no frame
        "sparse": (messy, np.arange(0.05, 1.6, 0.25), bone_lengths(), PARAMS),
        "dense": (messy[:1], np.arange(0.1, 1.0, 1 / 120), bone_lengths(),
                  ukf.FusionParams(replace(PARAMS.motion, constraint_period=0.1), PARAMS.noise)),
    }


def _check(fs, pos, cov, first, atol, rtol):
    assert fs.info["first_output"] == first
    np.testing.assert_allclose(fs.joints[first:], pos[first:], atol=atol, rtol=0)
    scale = np.abs(cov[first:]).max(axis=(-1, -2), keepdims=True)
    assert np.abs(fs.cov[first:] - cov[first:]).max() <= rtol * scale.min()
    assert (np.abs(fs.cov[first:] - cov[first:]) <= rtol * scale).all()


@pytest.mark.parametrize("name", list(scenarios()))
def test_offline_smoother_is_the_replay_with_the_lag(name):
    streams, t_out, lengths, params = scenarios()[name]
    fs = fuse_streams(streams, t_out, lengths, params, smooth=True)
    pos, cov, first = replay_smoother(streams, t_out, lengths, params)
    _check(fs, pos, cov, first, atol=1e-12, rtol=1e-9)     # float64 gains on both sides (were 1e-9, 1e-7 with float32)
    # before the first output after initialisation: the smoothed first estimate, held
    if first:
        np.testing.assert_array_equal(fs.joints[:first], np.broadcast_to(fs.joints[first], fs.joints[:first].shape))


@pytest.mark.parametrize("name", ["comparable", "full", "dense"])
@pytest.mark.parametrize("chunk", [1, 4, 7])
def test_checkpointed_smoother_is_bit_identical_to_one_chunk(name, chunk, monkeypatch):
    """Chunks of a few outputs (the filter re-run from each checkpoint in the backward pass) give the
    same bits as the whole session in one chunk (the default for sessions this short)."""
    from fusekin.fusion import smoother

    streams, t_out, lengths, params = scenarios()[name]
    whole = fuse_streams(streams, t_out, lengths, params, smooth=True)
    monkeypatch.setattr(smoother, "chunk_length", lambda n: chunk)
    chunked = fuse_streams(streams, t_out, lengths, params, smooth=True)
    np.testing.assert_array_equal(chunked.joints, whole.joints)
    np.testing.assert_array_equal(chunked.cov, whole.cov)
    np.testing.assert_array_equal(chunked.flags, whole.flags)
    for key in ("updates", "gated", "occluded", "inferred", "frames"):
        np.testing.assert_array_equal(chunked.info[key], whole.info[key])
