"""Teach & repeat tracking: localization with a pose prior (`localize`, `localization.tracking`)."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization import tracking
from selfsup_jax.localization.localize import (Correspondences, LocalizationSettings, pose_from_matches,
                                               predicted_pixels, prior_gate)

CAMERA = StereoCamera(fu=jnp.float32(100.0), fv=jnp.float32(100.0), cu=jnp.float32(63.5), cv=jnp.float32(47.5),
                      baseline=jnp.float32(0.24))


def _pose(rotvec, xyz):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, np.float64))[0]
    T[:3, 3] = xyz
    return T


def _project(p):
    """NumPy pinhole reference: (N, 3) → (N, 2) pixels of CAMERA."""
    return np.stack([100.0 * p[:, 0] / p[:, 2] + 63.5, 100.0 * p[:, 1] / p[:, 2] + 47.5], 1)


def test_predicted_pixels_project_through_the_prior_and_fall_back_without_depth():
    rng = np.random.default_rng(0)
    points = np.stack([rng.uniform(-3, 3, 20), rng.uniform(-1, 1, 20), rng.uniform(4, 20, 20)], 1)
    valid = np.ones(20, bool)
    valid[[2, 7]] = False
    own = _project(points)
    prior = _pose((0.01, -0.04, 0.02), (0.3, -0.1, 0.8))
    got = np.asarray(predicted_pixels(jnp.asarray(points, jnp.float32), jnp.asarray(valid),
                                      jnp.asarray(own + 5.0, jnp.float32), jnp.asarray(prior), CAMERA))
    moved = points @ prior[:3, :3].T + prior[:3, 3]
    np.testing.assert_allclose(got[valid], _project(moved)[valid], atol=1e-3)
    np.testing.assert_allclose(got[~valid], own[~valid] + 5.0, atol=1e-5)  # no depth: the fallback
    # The identity prior predicts each point at its own pixel: the keyframe prior.
    same = predicted_pixels(jnp.asarray(points, jnp.float32), jnp.asarray(valid), jnp.zeros((20, 2)),
                            jnp.eye(4), CAMERA)
    np.testing.assert_allclose(np.asarray(same)[valid], own[valid], atol=1e-3)
    # A point the prior puts behind the map camera falls back too.
    behind = predicted_pixels(jnp.asarray([[0.0, 0.0, 1.0]]), jnp.asarray([True]), jnp.asarray([[9.0, 9.0]]),
                              jnp.asarray(_pose((0, 0, 0), (0, 0, -3.0))), CAMERA)
    np.testing.assert_allclose(np.asarray(behind), [[9.0, 9.0]])


def test_prior_gate_keeps_matches_within_the_radius_in_max_norm():
    map_uv = jnp.asarray([[10.0, 10.0], [30.0, 12.0], [50.0, 50.0]])
    predicted = jnp.asarray([[14.0, 9.0], [10.0, 10.0], [49.0, 61.0], [0.0, 0.0]])
    matches = jnp.asarray([0, 1, 2, -1])
    # Offsets (max norm): 4, 20, 11, none.
    np.testing.assert_array_equal(np.asarray(prior_gate(matches, map_uv, predicted, 12.0)), [0, -1, 2, -1])
    np.testing.assert_array_equal(np.asarray(prior_gate(matches, map_uv, predicted, 4.0)), [0, -1, -1, -1])
    np.testing.assert_array_equal(np.asarray(prior_gate(matches, map_uv, predicted, 0.0)), [0, 1, 2, -1])


def _correspondences(T_map_live, n=60, outliers=10, seed=0):
    rng = np.random.default_rng(seed)
    live = np.stack([rng.uniform(-4, 4, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 25, n)], 1)
    map_ = live @ T_map_live[:3, :3].T + T_map_live[:3, 3]
    map_[:outliers] += rng.uniform(-2, 2, (outliers, 3))
    return jnp.asarray(live, jnp.float32), jnp.asarray(map_, jnp.float32)


SETTINGS = LocalizationSettings(threshold_space="stereo", threshold=1.0, num_hypotheses=256, chunk_size=64,
                                max_translation=0.3, max_rotation_deg=2.0)


def _solve(T_true, prior, settings=SETTINGS):
    live, map_ = _correspondences(T_true)
    n = live.shape[0]
    ones = jnp.ones(n, bool)
    return jax.jit(pose_from_matches, static_argnums=8)(
        live, ones, map_, ones, jnp.arange(n), jnp.ones(n), CAMERA, jax.random.key(0), settings,
        None if prior is None else jnp.asarray(prior, jnp.float32))


def test_the_bound_is_measured_from_the_prior():
    # The true pose is 1 m and 5 degrees from the keyframe: beyond a 0.3 m / 2 degree bound around the
    # keyframe, within it around a prior 0.2 m / 1 degree off the truth.
    T_true = _pose((0.0, np.radians(5.0), 0.0), (0.8, 0.0, 0.6))
    prior = T_true @ _pose((np.radians(1.0), 0.0, 0.0), (0.1, 0.05, -0.15))
    assert not bool(_solve(T_true, None).success)
    est = _solve(T_true, prior)
    assert bool(est.success) and int(est.num_inliers) >= 48
    np.testing.assert_allclose(np.asarray(est.T_ts), T_true, atol=2e-3)
    # A prior that is itself beyond the bound from the truth gives no success.
    far = T_true @ _pose((0.0, 0.0, 0.0), (0.6, 0.0, 0.0))
    assert not bool(_solve(T_true, far).success)


def test_the_identity_prior_is_the_keyframe_prior():
    T_true = _pose((0.0, np.radians(1.0), 0.0), (0.2, 0.0, 0.1))
    a, b = _solve(T_true, None), _solve(T_true, np.eye(4))
    assert bool(a.success) and bool(b.success)
    np.testing.assert_array_equal(np.asarray(a.inliers), np.asarray(b.inliers))
    np.testing.assert_allclose(np.asarray(a.T_ts), np.asarray(b.T_ts), atol=1e-5)


def _drives(n=40):
    """Teach and repeat world poses along x (the repeat 0.4 m to the side), and their exact VO T_{k,0}."""
    teach = np.stack([_pose((0, 0.01 * np.sin(k), 0), (k * 1.0, 0.0, 0.0)) for k in range(n)])
    repeat = np.stack([_pose((0, 0.03, 0), (k * 1.0 + 0.3, 0.4, 0.0)) for k in range(n)])
    chain = lambda T_w: np.linalg.inv(T_w) @ T_w[0]  # noqa: E731
    return teach, repeat, chain(teach), chain(repeat)


def test_track_feeds_each_frame_the_last_accepted_localization_carried_along_the_vo():
    teach, repeat, teach_vo, repeat_vo = _drives()
    live = np.arange(0, 30, 3)
    keyframes = live.copy()
    truth = [np.linalg.inv(teach[k]) @ repeat[l] for k, l in zip(keyframes, live)]
    calls = []
    fails = {4}  # the tracked search fails on frame 4, and so does its fallback

    def localize_one(i, prior):
        calls.append((i, None if prior is None else prior.copy()))
        return truth[i], i not in fails, 20

    settings = tracking.TrackingSettings(window=6, fallback=True)
    out = tracking.track(localize_one, keyframes, live, teach_vo, repeat_vo, settings)
    first_calls = {}
    for i, prior in calls:
        first_calls.setdefault(i, prior)
    assert first_calls[0] is None  # nothing to track from yet
    for i in (1, 2, 3, 5, 6):  # frame 5 is 6 repeat frames after frame 3, the last accepted one
        assert first_calls[i] is not None
        # The exact VO carries an exact localization to the next frame's exact one.
        np.testing.assert_allclose(first_calls[i], truth[i], atol=1e-9)
    # Frame 4 failed tracked, then was retried with the keyframe prior.
    assert [p is None for i, p in calls if i == 4] == [False, True]
    np.testing.assert_array_equal(out.success, [i not in fails for i in range(len(live))])
    np.testing.assert_array_equal(out.tracked, [i not in (0, 4) for i in range(len(live))])
    np.testing.assert_array_equal(out.attempted, [i != 0 for i in range(len(live))])

    # A window shorter than the gap after a failure restarts with the keyframe prior.
    calls.clear()
    tracking.track(localize_one, keyframes, live, teach_vo, repeat_vo,
                   tracking.TrackingSettings(window=3, fallback=True))
    frame_5 = [prior for i, prior in calls if i == 5]
    assert len(frame_5) == 1 and frame_5[0] is None


def test_track_without_fallback_reports_the_tracked_failure():
    teach, repeat, teach_vo, repeat_vo = _drives()
    live = np.arange(0, 12, 3)
    calls = []

    def localize_one(i, prior):
        calls.append((i, prior is None))
        return np.eye(4), i != 2, 5

    out = tracking.track(localize_one, live, live, teach_vo, repeat_vo,
                         tracking.TrackingSettings(window=6, fallback=False))
    assert calls == [(0, True), (1, False), (2, False), (3, False)]  # frame 3 tracks from frame 1
    np.testing.assert_array_equal(out.success, [True, True, False, True])
    assert out.supports == (None,) * 4  # localize_one returned no inliers

    # The inliers a success returns are kept with it; a failure keeps none.
    def with_support(i, prior):
        return np.eye(4), i != 2, 5, f"inliers of {i}"

    out = tracking.track(with_support, live, live, teach_vo, repeat_vo, tracking.TrackingSettings(window=6))
    assert out.supports == ("inliers of 0", "inliers of 1", None, "inliers of 3")


def test_tracking_settings_are_validated():
    with pytest.raises(ValueError, match="window"):
        tracking.TrackingSettings(window=-1)
    with pytest.raises(ValueError, match="search_radius_px"):
        tracking.TrackingSettings(window=3, search_radius_px=0.0)
    with pytest.raises(ValueError, match="unknown"):
        tracking.TrackingSettings.from_config({"window": 2, "radius": 3})
    with pytest.raises(ValueError, match="increasing"):
        identities = np.tile(np.eye(4), (4, 1, 1))
        tracking.track(lambda i, p: (np.eye(4), True, 0), np.arange(3), np.array([3, 2, 1]), identities, identities,
                       tracking.TrackingSettings(window=2))


def test_blend_moves_the_given_share_along_the_geodesic():
    a = _pose((0.1, -0.2, 0.05), (1.0, 2.0, 0.5))
    step = (0.0, np.radians(6.0), 0.0), (0.4, 0.0, -0.2)
    # Two half steps along the geodesic make the whole step, and a half step turns by half the angle.
    b = a @ _pose(*step)
    half = tracking.blend(a, b, 0.5)
    np.testing.assert_allclose(half @ np.linalg.inv(a) @ half, b, atol=1e-5)  # a (a⁻¹ half)² = b
    np.testing.assert_allclose(np.degrees(np.arccos((np.trace((np.linalg.inv(a) @ half)[:3, :3]) - 1) / 2)), 3.0,
                               atol=1e-3)
    np.testing.assert_allclose(tracking.blend(a, b, 1.0), b, atol=1e-5)


def test_a_gain_below_one_filters_tracked_successes_only():
    teach, repeat, teach_vo, repeat_vo = _drives()
    live = np.arange(0, 12, 3)
    truth = [np.linalg.inv(teach[k]) @ repeat[l] for k, l in zip(live, live)]
    offset = _pose((0, 0, 0), (0.2, 0.0, 0.0))

    def localize_one(i, prior):  # every estimate 0.2 m off the truth in x
        return truth[i] @ offset, True, 20

    out = tracking.track(localize_one, live, live, teach_vo, repeat_vo, tracking.TrackingSettings(window=6, gain=0.5))
    # Frame 0 is untracked (reported as is); frame 1's prior is frame 0 carried (0.2 m off, exact VO),
    # so the blend is 0.2 m off too; with the offset the same on every frame every output is 0.2 m off.
    for i in range(4):
        np.testing.assert_allclose(out.T_map_live[i], truth[i] @ offset, atol=1e-5)

    def alternating(i, prior):  # +0.2 m, then -0.2 m, ...
        return truth[i] @ _pose((0, 0, 0), (0.2 * (-1) ** i, 0.0, 0.0)), True, 20

    out = tracking.track(alternating, live, live, teach_vo, repeat_vo, tracking.TrackingSettings(window=6, gain=0.5))
    # The carried prior of frame 1 is +0.2 m, the estimate -0.2 m: the blend is on the truth; then
    # frame 2: prior 0, estimate +0.2 -> +0.1; frame 3: prior +0.1, estimate -0.2 -> -0.05.
    x_err = [(np.linalg.inv(truth[i]) @ out.T_map_live[i])[0, 3] for i in range(4)]
    np.testing.assert_allclose(x_err, [0.2, 0.0, 0.1, -0.05], atol=1e-5)
    with pytest.raises(ValueError, match="gain"):
        tracking.TrackingSettings(window=3, gain=0.0)


def test_a_prior_without_a_bound_changes_nothing():
    # RANSAC on the live points moved by any prior, composed back with it, is RANSAC on the points
    # themselves: same minimal sets, same residuals, and the depth weights of the unmoved points.
    T_true = _pose((0.02, np.radians(4.0), -0.01), (0.6, -0.05, 0.9))
    live, map_ = _correspondences(T_true, n=80, outliers=15, seed=3)
    rng = np.random.default_rng(4)
    map_ = map_ + jnp.asarray(rng.normal(0.0, 0.02, map_.shape), jnp.float32)  # stereo-like noise
    n = live.shape[0]
    ones = jnp.ones(n, bool)
    settings = LocalizationSettings(threshold_space="stereo", threshold=2.0, num_hypotheses=256, chunk_size=64,
                                    depth_weighting=True)
    run = jax.jit(pose_from_matches, static_argnums=8)
    args = (live, ones, map_, ones, jnp.arange(n), jnp.asarray(rng.uniform(0.5, 1.0, n), jnp.float32), CAMERA,
            jax.random.key(1), settings)
    plain = run(*args)
    moved = run(*args, jnp.asarray(_pose((0.1, -0.3, 0.2), (2.0, -1.0, 3.0)), jnp.float32))
    assert bool(plain.success) and bool(moved.success)
    np.testing.assert_array_equal(np.asarray(moved.inliers), np.asarray(plain.inliers))
    np.testing.assert_allclose(np.asarray(moved.T_ts), np.asarray(plain.T_ts), atol=2e-4)


# --- the sliding-window refit -------------------------------------------------------------------------

def _forward_drives(n=12, step=0.5):
    """Teach and repeat cameras driving along their optical axis (z), the repeat 0.3 m to the side and
    turned 2°; world = the teach drive's first camera. Returns world poses and exact VO T_{k,0}."""
    teach = np.stack([_pose((0, 0.004 * k, 0), (0.0, 0.0, k * step)) for k in range(n)])
    repeat = np.stack([_pose((0, np.radians(2.0) + 0.004 * k, 0), (0.3, 0.02, k * step + 0.1)) for k in range(n)])
    chain = lambda T_w: np.linalg.inv(T_w) @ T_w[0]  # noqa: E731
    return teach, repeat, chain(teach), chain(repeat)


def _stereo(p):
    """NumPy stereo projection of CAMERA: (N, 3) → (N, 3) (u, v, d)."""
    return np.concatenate([_project(p), (100.0 * 0.24 / p[:, 2])[:, None]], 1)


def _unstereo(uvd):
    z = 100.0 * 0.24 / uvd[:, 2]
    return np.stack([(uvd[:, 0] - 63.5) * z / 100.0, (uvd[:, 1] - 47.5) * z / 100.0, z], 1)


def _frame_correspondences(rng, teach_w, repeat_w, n=60, noise_px=0.0):
    """Correspondences of one live frame with its keyframe: world points 3-15 m ahead of the live camera,
    in each camera's frame, the map points' stereo coordinates with Gaussian noise (pixels)."""
    ahead = np.stack([rng.uniform(-3, 3, n), rng.uniform(-0.5, 1.4, n), rng.uniform(3, 15, n)], 1)
    world = ahead @ repeat_w[:3, :3].T + repeat_w[:3, 3]
    to = lambda T_w, p: (p - T_w[:3, 3]) @ T_w[:3, :3]  # noqa: E731  world → camera
    live, map_ = to(repeat_w, world), _unstereo(_stereo(to(teach_w, world)) + noise_px * rng.standard_normal((n, 3)))
    weights = 1.0 / (live[:, 2] * map_[:, 2])
    return Correspondences(live.astype(np.float32), map_.astype(np.float32), weights.astype(np.float32),
                           np.ones(n, bool))


def _carry(teach_vo, repeat_vo, k_j, l_j, k_n, l_n):
    return np.stack([teach_vo[k_n] @ np.linalg.inv(teach_vo[k_j]), repeat_vo[l_n] @ np.linalg.inv(repeat_vo[l_j])])


def test_window_refit_minimises_the_stereo_residuals_of_every_frame_where_it_was_observed():
    rng = np.random.default_rng(0)
    teach, repeat, teach_vo, repeat_vo = _forward_drives()
    n, frames = 9, (3, 5, 7)
    own = _frame_correspondences(rng, teach[n], repeat[n], noise_px=0.5)
    observed = [(n, own)] + [(j, _frame_correspondences(rng, teach[j], repeat[j], noise_px=0.5)) for j in frames]
    earlier = [(c, _carry(teach_vo, repeat_vo, j, j, n, n)) for j, c in observed[1:]]
    truth = np.linalg.inv(teach[n]) @ repeat[n]
    start = truth @ _pose((0.0, np.radians(0.4), 0.0), (0.03, 0.0, 0.02))

    def cost(T):
        """Σ ‖(u, v, d) residual‖² of every frame under T carried back with the world poses (NumPy)."""
        total = 0.0
        for j, c in observed:
            back = np.linalg.inv(teach[j]) @ teach[n] @ T @ np.linalg.inv(repeat[n]) @ repeat[j]
            moved = c.live_points.astype(np.float64) @ back[:3, :3].T + back[:3, 3]
            total += np.sum(np.square(_stereo(moved) - _stereo(c.map_points.astype(np.float64))))
        return total

    # A threshold that keeps every correspondence: the refit is then the least-squares pose.
    T, count = tracking.window_refit(start, own, earlier, CAMERA, threshold_px=1e6)
    assert count == 4 * 60
    assert cost(T) < cost(truth) < cost(start)
    # A stationary point of the NumPy cost: central differences along the 6 pose directions are tiny
    # against those at the truth.
    def gradient(T, h=1e-5):
        g = []
        for axis in range(6):
            delta = np.zeros(6)
            delta[axis] = h
            step = lambda d: _pose(d[3:], d[:3]) @ T  # noqa: E731
            g.append((cost(step(delta)) - cost(step(-delta))) / (2 * h))
        return np.array(g)
    assert np.linalg.norm(gradient(T)) < 0.02 * np.linalg.norm(gradient(truth))
    # Padding the window to more frames (one compiled program for every frame) changes nothing.
    T_padded, _ = tracking.window_refit(start, own, earlier, CAMERA, threshold_px=1e6, size=6)
    np.testing.assert_allclose(T_padded, T, atol=1e-6)


def test_window_refit_drops_an_earlier_frame_that_its_pose_does_not_explain():
    rng = np.random.default_rng(1)
    teach, repeat, teach_vo, repeat_vo = _forward_drives()
    n = 9
    own = _frame_correspondences(rng, teach[n], repeat[n], noise_px=0.3)
    good = (_frame_correspondences(rng, teach[6], repeat[6], noise_px=0.3), _carry(teach_vo, repeat_vo, 6, 6, n, n))
    wrong = _frame_correspondences(rng, teach[7], repeat[7])
    # A consistent set of wrong matches: frame 7's map points as if its pose were 0.5 m to the side.
    wrong = wrong._replace(map_points=wrong.map_points + np.float32([0.5, 0.0, 0.0]))
    wrong = (wrong, _carry(teach_vo, repeat_vo, 7, 7, n, n))
    truth = np.linalg.inv(teach[n]) @ repeat[n]
    own_pose = tracking.window_refit(truth, own, [], CAMERA, threshold_px=2.0)[0]
    T_good, count_good = tracking.window_refit(own_pose, own, [good], CAMERA, threshold_px=2.0)
    T_both, count_both = tracking.window_refit(own_pose, own, [good, wrong], CAMERA, threshold_px=2.0)
    np.testing.assert_allclose(T_both, T_good, atol=1e-6)
    assert count_both == count_good
    # Had it been kept, the fit would have moved by centimetres.
    T_kept, _ = tracking.window_refit(own_pose, own, [good, wrong], CAMERA, threshold_px=1e6)
    assert np.linalg.norm(T_kept[:3, 3] - T_good[:3, 3]) > 0.05


def test_track_refits_each_success_with_the_earlier_frames_inliers():
    """Each frame's own estimate is 0.5° and 5 cm off the truth while the correspondences are exact: the
    refit with the earlier frames' correspondences, carried by the exact VO, lands on the truth (carried
    the wrong way they would pull it off); without it the estimates stay off; a failed frame lends
    nothing (its correspondences here are 5 m off, and would pull frames 4 and 5 off)."""
    rng = np.random.default_rng(2)
    teach, repeat, teach_vo, repeat_vo = _forward_drives()
    live = np.arange(0, 12, 2)
    keyframes = live.copy()
    truth = [np.linalg.inv(teach[k]) @ repeat[l] for k, l in zip(keyframes, live)]
    support = [_frame_correspondences(rng, teach[k], repeat[l]) for k, l in zip(keyframes, live)]
    support[3] = support[3]._replace(map_points=support[3].map_points + np.float32([5.0, 0.0, 0.0]))
    off = _pose((0, np.radians(0.5), 0), (0.05, 0.0, 0.0))

    def localize_one(i, prior):
        return truth[i] @ off, i != 3, 60, support[i]

    def errors(settings):
        out = tracking.track(localize_one, keyframes, live, teach_vo, repeat_vo, settings, CAMERA)
        return [np.linalg.norm(out.T_map_live[i][:3, 3] - truth[i][:3, 3]) for i in range(len(live))]

    plain = errors(tracking.TrackingSettings(window=6))
    np.testing.assert_allclose(plain, np.linalg.norm((truth[0] @ off)[:3, 3] - truth[0][:3, 3]), rtol=1e-3)
    refit = errors(tracking.TrackingSettings(window=6, refit_frames=2, refit_threshold_px=50.0))
    # Frame 0 is refit with its own correspondences alone (in (u, v, d), as every success is).
    assert max(refit[:3] + refit[4:]) < 1e-3
    with pytest.raises(ValueError, match="camera"):
        tracking.track(localize_one, keyframes, live, teach_vo, repeat_vo, tracking.TrackingSettings(window=6,
                       refit_frames=2))
    with pytest.raises(ValueError, match="inlier correspondences"):
        tracking.track(lambda i, p: (truth[i], True, 60), keyframes, live, teach_vo, repeat_vo,
                       tracking.TrackingSettings(window=6, refit_frames=2), CAMERA)
    with pytest.raises(ValueError, match="refit_frames"):
        tracking.TrackingSettings(refit_frames=-1)


def test_a_refit_beyond_the_tracked_bound_is_not_taken():
    rng = np.random.default_rng(3)
    teach, repeat, teach_vo, repeat_vo = _forward_drives()
    # In `track`: a refit beyond the tracked bound around the prior keeps the frame's own estimate.
    # Frame 0's correspondences (and estimate) are those of a pose 0.4 m off, so frame 1's prior is
    # 0.4 m off; frame 1's estimate is 5 cm off and its correspondences exact, so its refit (frame 0's
    # are not explained) lands on the truth, 0.4 m from the prior.
    live, keyframes = np.array([0, 2]), np.array([0, 2])
    poses = [np.linalg.inv(teach[k]) @ repeat[l] for k, l in zip(keyframes, live)]
    support = [_frame_correspondences(rng, teach[k], repeat[l]) for k, l in zip(keyframes, live)]
    support[0] = support[0]._replace(map_points=support[0].map_points + np.float32([0.4, 0.0, 0.0]))
    estimates = [_pose((0, 0, 0), (0.4, 0.0, 0.0)) @ poses[0], poses[1] @ _pose((0, 0, 0), (0.05, 0.0, 0.0))]

    def localize_one(i, prior):
        return estimates[i], True, 60, support[i]

    def frame_1(bound):
        settings = tracking.TrackingSettings(window=6, refit_frames=2, refit_threshold_px=2.0, max_translation=bound)
        return tracking.track(localize_one, keyframes, live, teach_vo, repeat_vo, settings, CAMERA).T_map_live[1]

    np.testing.assert_allclose(frame_1(0.5)[:3, 3], poses[1][:3, 3], atol=1e-3)  # within the bound: the refit
    np.testing.assert_allclose(frame_1(0.35), estimates[1], atol=1e-9)  # beyond it: the frame's own estimate


def test_window_refit_weighs_each_residual_by_its_information():
    """With per-correspondence (u, v) information Λ the refit is a stationary point of the NumPy cost
    Σ r_uvᵀ Λ r_uv + r_d², not of the unweighted one."""
    rng = np.random.default_rng(4)
    teach, repeat, teach_vo, repeat_vo = _forward_drives()
    n = 9

    def informed(c):
        # Random information: strong along one random direction, weak along the other.
        a = rng.uniform(0, np.pi, len(c.valid))
        e = np.stack([np.cos(a), np.sin(a)], -1)
        f = np.stack([-np.sin(a), np.cos(a)], -1)
        info = (rng.uniform(2, 8, (len(a), 1, 1)) * e[:, :, None] * e[:, None, :]
                + rng.uniform(0.05, 0.3, (len(a), 1, 1)) * f[:, :, None] * f[:, None, :])
        return c._replace(information=info.astype(np.float32))

    observed = [(j, informed(_frame_correspondences(rng, teach[j], repeat[j], noise_px=0.7))) for j in (n, 4, 6)]
    earlier = [(c, _carry(teach_vo, repeat_vo, j, j, n, n)) for j, c in observed[1:]]
    truth = np.linalg.inv(teach[n]) @ repeat[n]
    start = truth @ _pose((0.0, np.radians(0.4), 0.0), (0.03, 0.0, 0.02))

    def cost(T, weighted=True):
        total = 0.0
        for j, c in observed:
            back = np.linalg.inv(teach[j]) @ teach[n] @ T @ np.linalg.inv(repeat[n]) @ repeat[j]
            moved = c.live_points.astype(np.float64) @ back[:3, :3].T + back[:3, 3]
            r = _stereo(moved) - _stereo(c.map_points.astype(np.float64))
            info = c.information.astype(np.float64) if weighted else np.eye(2)
            total += np.einsum("ni,nij,nj->", r[:, :2], info * np.ones((len(r), 1, 1)), r[:, :2]) + np.sum(r[:, 2] ** 2)
        return total

    def gradient(T, weighted, h=1e-5):
        g = []
        for axis in range(6):
            delta = np.zeros(6)
            delta[axis] = h
            step = lambda d: _pose(d[3:], d[:3]) @ T  # noqa: E731
            g.append((cost(step(delta), weighted) - cost(step(-delta), weighted)) / (2 * h))
        return np.array(g)

    T, _ = tracking.window_refit(start, observed[0][1], earlier, CAMERA, threshold_px=1e6)
    plain, _ = tracking.window_refit(start, observed[0][1]._replace(information=None),
                                     [(c._replace(information=None), t) for c, t in earlier], CAMERA, threshold_px=1e6)
    assert cost(T) < cost(plain) and cost(plain, False) < cost(T, False)
    assert np.linalg.norm(gradient(T, True)) < 0.02 * np.linalg.norm(gradient(truth, True))
    assert np.linalg.norm(gradient(plain, True)) > 0.1 * np.linalg.norm(gradient(truth, True))
