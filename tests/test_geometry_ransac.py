"""RANSAC pose: recovery with 50 % outliers over seeded trials, validity handling, determinism."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.geometry import (
    StereoCamera,
    points_to_stereo,
    ransac_pose,
    rotation_angle,
    se3,
    stereo_to_points,
)
from selfsup_jax.geometry.ransac import _sample_triples, _sample_weighted_triples

N = 100  # correspondences per problem; the first half are inliers


@functools.partial(jax.jit, static_argnames="num")
def _problems(key, num, noise, max_depth=25.0):
    """Random poses (≲ 15°, ≲ 1.5 m) and 3-D correspondences, the second half of them outliers."""
    k_pose, k_src, k_noise, k_out = jax.random.split(key, 4)
    xi = jax.random.normal(k_pose, (num, 6)) * jnp.array([0.8, 0.2, 0.8, 0.05, 0.15, 0.05])
    T_true = se3.exp(xi)
    lo, hi = jnp.array([-8.0, -2.0, 2.0]), jnp.array([8.0, 2.0, max_depth])
    p_src = jax.random.uniform(k_src, (num, N, 3), minval=lo, maxval=hi)
    p_trg = se3.transform_points(T_true, p_src) + noise * jax.random.normal(k_noise, (num, N, 3))
    p_trg = p_trg.at[:, N // 2:].set(jax.random.uniform(k_out, (num, N // 2, 3), minval=lo, maxval=hi))
    return T_true, p_src, p_trg


@functools.partial(jax.jit, static_argnames="chunk_size")
def _solve_batch(p_src, p_trg, weights, valid, keys, thresholds, chunk_size=64):
    """One compiled solver for every metric-space problem in this file ((B, N, ...) inputs)."""
    solve = lambda p, q, w, v, k, t: ransac_pose(p, q, w, v, k, threshold=t, chunk_size=chunk_size)
    return jax.vmap(solve)(p_src, p_trg, weights, valid, keys, thresholds)


def _padded(p_src, p_trg, weights=None, valid=None):
    """Pads an (n, 3) problem to N correspondences with invalid zeros."""
    n = len(p_src)
    weights = np.ones(n) if weights is None else weights
    valid = np.ones(n, bool) if valid is None else valid
    pad = lambda x: np.concatenate([x, np.zeros((N - n,) + x.shape[1:], x.dtype)])
    return pad(p_src), pad(p_trg), pad(weights), pad(valid)


def _apply(T, p):
    T = np.asarray(T)
    return p @ T[:3, :3].T + T[:3, 3]


def _scenarios():
    """name -> (p_src, p_trg, weights, valid, threshold, T_true or None), all with N correspondences."""
    rng = np.random.default_rng(13)
    out = {}
    T_true, p_src, p_trg = (np.asarray(x) for x in _problems(jax.random.key(0), 200, 0.01))
    for i in range(200):
        out[f"trial{i}"] = (p_src[i], p_trg[i], np.ones(N), np.ones(N, bool), 0.08, T_true[i])

    # Fewer than three valid correspondences; an invalid one holds NaN.
    nan_src = p_src[0].copy()
    nan_src[5] = np.nan
    for k in (0, 1, 2):
        out[f"valid{k}"] = (nan_src, p_trg[0], np.ones(N), np.arange(N) < k, 0.08, None)

    # Noise-free problem whose correspondences 10–19 are perfect but flagged invalid (and heavy).
    T_clean, src_clean, trg_clean = (np.asarray(x)[0] for x in _problems(jax.random.key(9), 200, 0.0))
    valid = np.ones(N, bool)
    valid[10:20] = False
    weights = np.where(valid, 1.0, 100.0)
    out["invalid"] = (src_clean, trg_clean, weights, valid, 0.08, T_clean)
    nan_src = src_clean.copy()
    nan_src[10:20] = np.nan
    out["invalid_nan"] = (nan_src, trg_clean, np.where(valid, 1.0, np.inf), valid, 0.08, T_clean)

    # Two equally large rigid groups of 20 with different weights.
    p = rng.uniform([-5, -2, 3], [5, 2, 20], size=(40, 3))
    T_a = se3.exp(np.array([0.5, 0.0, 0.2, 0.0, 0.1, 0.0]))
    T_b = se3.exp(np.array([-1.0, 0.3, 0.5, 0.0, -0.2, 0.05]))
    q = np.concatenate([_apply(T_a, p[:20]), _apply(T_b, p[20:])])
    first = np.arange(40) < 20
    out["ties_a"] = (*_padded(p, q, np.where(first, 1.0, 0.5)), 0.05, T_a)
    out["ties_b"] = (*_padded(p, q, np.where(first, 0.5, 1.0)), 0.05, T_b)

    T = se3.exp(np.array([0.3, 0.1, -0.2, 0.02, 0.05, 0.0]))
    line = np.linspace(0, 1, 30)[:, None] * [1.0, 0.2, 3.0] + [0.0, 0.0, 4.0]
    out["collinear"] = (*_padded(line, _apply(T, line)), 0.05, None)
    p = rng.uniform([-5, -2, 3], [5, 2, 20], size=(30, 3))
    out["zero_weights"] = (*_padded(p, _apply(T, p), np.zeros(30)), 0.05, T)
    q = rng.uniform([-5, -2, 3], [5, 2, 20], size=(30, 3))
    q[:5] = _apply(T, p[:5])
    out["too_few"] = (*_padded(p, q), 0.05, None)
    return out


@pytest.fixture(scope="module")
def solved():
    """name -> (inputs, key data, PoseEstimate), every scenario solved in one vmapped, jitted call."""
    scenarios = _scenarios()
    names = list(scenarios)
    stacked = [np.stack([np.asarray(scenarios[n][i], dtype) for n in names])
               for i, dtype in enumerate((np.float32, np.float32, np.float32, bool, np.float32))]
    keys = jax.random.split(jax.random.key(1), len(names))
    est = jax.tree.map(np.asarray, _solve_batch(*stacked[:4], keys, stacked[4]))
    key_data = np.asarray(jax.random.key_data(keys))
    return {
        name: (scenarios[name], key_data[i], jax.tree.map(lambda x: x[i], est)) for i, name in enumerate(names)
    }


def _pose_errors(T_est, T_true):
    delta = se3.compose(se3.inverse(T_true), T_est)
    return np.degrees(np.asarray(rotation_angle(delta))), np.linalg.norm(np.asarray(delta[..., :3, 3]), axis=-1)


def test_recovers_pose_with_half_outliers_in_200_trials(solved):
    trials = [solved[f"trial{i}"] for i in range(200)]
    T_est = np.stack([est.T_ts for _, _, est in trials])
    T_true = np.stack([inputs[5] for inputs, _, _ in trials])
    rot_deg, trans_m = _pose_errors(T_est, T_true)
    success = np.array([bool(est.success) for _, _, est in trials])
    good = success & (rot_deg < 1.0) & (trans_m < 0.05)
    assert good.mean() >= 0.99, (good.mean(), rot_deg.max(), trans_m.max())
    inliers = np.stack([np.asarray(est.inliers) for _, _, est in trials])
    # Nearly all true inliers are found; random outliers seldom fall within 8 cm.
    assert inliers[:, : N // 2].mean() > 0.95
    assert inliers[:, N // 2:].mean() < 0.02
    np.testing.assert_array_equal([int(est.num_inliers) for _, _, est in trials], inliers.sum(-1))


def test_stereo_space_threshold_and_vmapped_cameras():
    """Correspondences with pixel noise on (u, v, d), cameras vmapped along with the problems."""
    num = 24
    rng = np.random.default_rng(2)
    scale = rng.uniform(0.8, 1.2, num).astype(np.float32)
    cameras = StereoCamera(*(jnp.asarray(v * scale) for v in (388.4, 388.4, 253.5, 196.8, 0.24)))
    T_true, p_src, _ = _problems(jax.random.key(3), num, 0.0, 12.0)

    @jax.jit
    def observe(T_true, p_src, cameras):
        uvd = jax.vmap(points_to_stereo)(se3.transform_points(T_true, p_src), cameras)
        uvd = uvd + 0.1 * jax.random.normal(jax.random.key(4), uvd.shape)
        outliers = jax.random.uniform(jax.random.key(5), (num, N // 2, 3), minval=-60, maxval=60)
        return jax.vmap(stereo_to_points)(uvd.at[:, N // 2:].add(outliers), cameras)

    p_trg, valid = observe(T_true, p_src, cameras)
    solve = jax.jit(jax.vmap(
        lambda p, q, v, key, cam: ransac_pose(p, q, jnp.ones(N), v, key, threshold=1.5,
                                              threshold_space="stereo", calib=cam)
    ))
    est = solve(p_src, p_trg, valid, jax.random.split(jax.random.key(6), num), cameras)
    rot_deg, trans_m = _pose_errors(est.T_ts, T_true)
    assert np.all(np.asarray(est.success))
    assert np.all(rot_deg < 1.0) and np.all(trans_m < 0.15), (rot_deg.max(), trans_m.max())
    inliers = np.asarray(est.inliers)
    assert not np.any(inliers & ~np.asarray(valid))
    assert inliers[:, : N // 2].mean() > 0.9
    assert inliers[:, N // 2:].mean() < 0.05


def test_fewer_than_three_valid_points_fail_cleanly(solved):
    for k in (0, 1, 2):
        _, _, est = solved[f"valid{k}"]
        assert not bool(est.success)
        np.testing.assert_array_equal(est.T_ts, np.eye(4))
        assert int(est.num_inliers) == 0 and not np.any(np.asarray(est.inliers))


def test_invalid_correspondences_are_never_inliers_and_are_ignored(solved):
    (_, _, _, valid, _, T_true), _, est = solved["invalid"]
    _, _, est_nan = solved["invalid_nan"]
    assert bool(est.success)
    assert not np.any(np.asarray(est.inliers)[~np.asarray(valid)])
    assert int(est.num_inliers) == N // 2 - 10
    np.testing.assert_allclose(est.T_ts, T_true, atol=1e-4)
    # Replacing the invalid entries by NaN / inf changes nothing.
    np.testing.assert_allclose(est_nan.T_ts, est.T_ts, atol=1e-6)
    np.testing.assert_array_equal(est_nan.inliers, est.inliers)


def test_deterministic_and_independent_of_chunk_size(solved):
    """256 hypotheses in chunks of 7 (with padding) select exactly what chunks of 64 selected."""
    names = ["trial0", "trial1", "trial2", "ties_a", "valid2", "collinear"]
    inputs = [np.stack([np.asarray(solved[n][0][i]) for n in names]) for i in range(5)]
    keys = jax.random.wrap_key_data(np.stack([solved[n][1] for n in names]))
    est = _solve_batch(*inputs[:4], keys, inputs[4], chunk_size=7)
    for i, name in enumerate(names):
        np.testing.assert_array_equal(est.inliers[i], solved[name][2].inliers, err_msg=name)
        np.testing.assert_allclose(est.T_ts[i], solved[name][2].T_ts, atol=1e-6, err_msg=name)


def test_ties_in_inlier_count_go_to_the_heavier_set(solved):
    for name in ("ties_a", "ties_b"):
        inputs, _, est = solved[name]
        assert int(est.num_inliers) == 20, name
        np.testing.assert_allclose(est.T_ts, inputs[5], atol=1e-4, err_msg=name)


def test_degenerate_and_weightless_inputs(solved):
    _, _, est = solved["collinear"]
    assert not bool(est.success)  # every minimal set is collinear
    np.testing.assert_array_equal(est.T_ts, np.eye(4))
    # All weights zero: the best minimal-set pose is returned instead of an identity refit.
    inputs, _, est = solved["zero_weights"]
    assert bool(est.success)
    np.testing.assert_allclose(est.T_ts, inputs[5], atol=1e-4)
    # Five true correspondences are fewer than min_inliers = 6.
    _, _, est = solved["too_few"]
    assert int(est.num_inliers) >= 5 and not bool(est.success)


def test_gradient_flows_through_the_refit_only():
    _, p_src, p_trg = (np.asarray(x)[0] for x in _problems(jax.random.key(19), 200, 0.02))

    def loss(p_src, weights):
        est = ransac_pose(p_src, p_trg, weights, jnp.ones(N, bool), jax.random.key(20), threshold=0.1)
        return jnp.sum(se3.log(est.T_ts) ** 2), est

    (g_src, g_w), est = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(p_src, jnp.ones(N))
    assert bool(est.success)
    assert np.all(np.isfinite(g_src)) and np.all(np.isfinite(g_w))
    inside = np.asarray(est.inliers)
    assert np.any(np.abs(np.asarray(g_src)[inside]) > 0)
    np.testing.assert_array_equal(np.asarray(g_src)[~inside], 0.0)
    np.testing.assert_array_equal(np.asarray(g_w)[~inside], 0.0)


def test_minimal_sets_are_distinct_and_uniform():
    counts = {}
    for m in (3, 4, 7):
        ranks = np.asarray(jax.jit(_sample_triples, static_argnums=2)(jax.random.key(m), jnp.asarray(m), 4000))
        assert ranks.min() >= 0 and ranks.max() < m
        s = np.sort(ranks, axis=1)
        assert np.all((s[:, 0] < s[:, 1]) & (s[:, 1] < s[:, 2]))
        _, counts[m] = np.unique(s, axis=0, return_counts=True)
    assert len(counts[7]) == 35  # every one of the C(7, 3) triples occurs
    expected = 4000 / 35
    assert np.all(np.abs(counts[7] - expected) < 5 * np.sqrt(expected))


def test_weighted_minimal_sets_follow_the_weights():
    weights = jnp.array([0.0, 1.0, 3.0, 0.0, 6.0])
    idx = np.asarray(jax.jit(_sample_weighted_triples, static_argnums=2)(jax.random.key(3), weights, 20000)).ravel()
    share = np.bincount(idx, minlength=5) / idx.size
    np.testing.assert_allclose(share, np.asarray(weights) / 10.0, atol=0.01)  # binomial std ≈ 0.002


def test_guided_sampling_finds_the_pose_where_uniform_sets_rarely_hold_three_inliers():
    """4 % inliers, 64 hypotheses: uniform sets hold three inliers with probability 64 · 0.04³ ≈ 0.4 %;
    the inliers carrying the larger weights, sets drawn ∝ weight find them."""
    rng = np.random.default_rng(5)
    n, n_in = 100, 4
    T = np.asarray(se3.exp(jnp.array([0.3, -0.1, 0.5, 0.02, 0.05, -0.03])))
    p_src = rng.uniform([-8, -2, 2], [8, 2, 25], (n, 3))
    p_trg = rng.uniform([-8, -2, 2], [8, 2, 25], (n, 3))
    p_trg[:n_in] = _apply(T, p_src[:n_in])
    weights = np.full(n, 0.02)  # an inlier is drawn with probability 4 / (4 + 96 · 0.02) = 0.68
    weights[:n_in] = 1.0
    valid = np.ones(n, bool)
    args = [jnp.asarray(x, jnp.float32) for x in (p_src, p_trg, weights)] + [jnp.asarray(valid)]
    found = {}
    for guided in (0.0, 1.0):
        runs = [ransac_pose(*args, jax.random.key(s), num_hypotheses=64, threshold=0.05, min_inliers=4,
                            guided=guided) for s in range(20)]
        found[guided] = sum(bool(r.success) and np.allclose(np.asarray(r.T_ts), T, atol=1e-3) for r in runs)
    assert found[0.0] <= 2 and found[1.0] >= 18, found
    with pytest.raises(ValueError, match="guided"):
        ransac_pose(*args, jax.random.key(0), guided=1.5)


def test_prior_bound_keeps_the_consensus_near_the_prior():
    """Two consistent sets: 8 points moved by a blunder 5 m away, 6 by the true small motion. Unbounded,
    the larger (wrong) set wins; bounded at 2 m, the true pose does, and a bound that excludes every
    consistent pose leaves no success."""
    rng = np.random.default_rng(8)
    T_true = np.asarray(se3.exp(jnp.array([0.2, 0.0, 0.3, 0.0, 0.03, 0.0])))
    T_far = np.asarray(se3.exp(jnp.array([4.0, 0.5, -3.0, 0.1, 0.4, 0.0])))
    p_src = rng.uniform([-8, -2, 2], [8, 2, 25], (40, 3))
    p_trg = rng.uniform([-8, -2, 2], [8, 2, 25], (40, 3))
    p_trg[:8] = _apply(T_far, p_src[:8])
    p_trg[8:14] = _apply(T_true, p_src[8:14])
    args = [jnp.asarray(x, jnp.float32) for x in (p_src, p_trg, np.ones(40))] + [jnp.ones(40, bool)]
    kw = dict(num_hypotheses=2048, threshold=0.05, min_inliers=5)
    free = ransac_pose(*args, jax.random.key(0), **kw)
    assert np.allclose(np.asarray(free.T_ts), T_far, atol=1e-3)
    bounded = ransac_pose(*args, jax.random.key(0), max_translation=2.0, max_rotation_deg=10.0, **kw)
    assert bool(bounded.success) and np.allclose(np.asarray(bounded.T_ts), T_true, atol=1e-3)
    assert int(bounded.num_inliers) == 6
    tight = ransac_pose(*args, jax.random.key(0), max_translation=0.1, **kw)
    assert not bool(tight.success)
