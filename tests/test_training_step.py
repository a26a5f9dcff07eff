"""The EM training step: losses against NumPy references, learning on a fixed batch, skipped updates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import geometry
from selfsup_jax.data import Experience, load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.training import losses, parallel, state as state_lib
from selfsup_jax.training.data import PairLoader
from training_data import compiled_step, plane_batch, tiny_config, write_plane_dataset


def _rotation(axis, angle):
    return np.array(geometry.exp(jnp.asarray(np.r_[0.0, 0.0, 0.0, np.asarray(axis) * angle], jnp.float32)))


def test_keypoint_loss_matches_numpy_with_cap_and_weights():
    rng = np.random.default_rng(1)
    T = _rotation([0.3, -0.5, 0.8], 0.2)
    T[:3, 3] = [0.5, -0.2, 1.0]
    p_src = rng.normal(size=(20, 3)).astype(np.float32)
    p_trg = (p_src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.6, size=(20, 3))).astype(np.float32)
    mask = rng.random(20) > 0.3
    w = rng.random(20).astype(np.float32)
    err = np.sum((p_src @ T[:3, :3].T + T[:3, 3] - p_trg) ** 2, axis=1)
    capped = np.minimum(err, 0.8 ** 2)
    got = losses.keypoint_loss(jnp.asarray(T, jnp.float32), p_src, p_trg, mask, cap=0.8)
    np.testing.assert_allclose(got, capped[mask].mean(), rtol=1e-5)
    got_w = losses.keypoint_loss(jnp.asarray(T, jnp.float32), p_src, p_trg, mask, w, cap=0.0)
    np.testing.assert_allclose(got_w, np.sum(w[mask] * err[mask]) / np.sum(w[mask]), rtol=1e-5)
    assert float(losses.keypoint_loss(jnp.eye(4), p_src, p_trg, np.zeros(20, bool))) == 0.0
    # A capped point has no gradient; an uncapped one has 2 (T p_s - p_t) / count.
    g = jax.grad(lambda q: losses.keypoint_loss(jnp.asarray(T, jnp.float32), p_src, q, mask, cap=0.8))(p_trg)
    residual = p_src @ T[:3, :3].T + T[:3, 3] - p_trg
    expected = np.where((mask & (err < 0.64))[:, None], -2 * residual / mask.sum(), 0.0)
    np.testing.assert_allclose(g, expected, rtol=1e-4, atol=1e-6)


def test_keypoint_loss_in_stereo_and_image_space_matches_numpy_projection():
    rng = np.random.default_rng(4)
    fu, fv, cu, cv, b = 120.0, 110.0, 63.5, 31.5, 0.24
    camera = geometry.StereoCamera(*(jnp.float32(x) for x in (fu, fv, cu, cv, b)))
    T = _rotation([0.0, 1.0, 0.0], 0.1)
    T[:3, 3] = [0.2, 0.0, -0.4]
    p_src = (rng.normal(size=(12, 3)) + [0, 0, 8]).astype(np.float32)
    p_trg = (p_src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.1, size=(12, 3))).astype(np.float32)
    p_src[0] = [0.0, 0.0, -20.0]  # moved behind the camera by nothing: dropped from the projected losses
    mask = np.ones(12, bool)

    def project(p):
        return np.stack([fu * p[:, 0] / p[:, 2] + cu, fv * p[:, 1] / p[:, 2] + cv, fu * b / p[:, 2]], 1)

    a, t = project(p_src @ T[:3, :3].T + T[:3, 3]), project(p_trg)
    keep = (p_src @ T[:3, :3].T + T[:3, 3])[:, 2] > 0
    for space, dims in (("stereo", 3), ("image", 2)):
        expected = np.sum((a - t)[:, :dims] ** 2, axis=1)[keep].mean()
        got = losses.keypoint_loss(jnp.asarray(T, jnp.float32), p_src, p_trg, mask, space=space, camera=camera)
        np.testing.assert_allclose(got, expected, rtol=1e-4)


def test_sample_disparity_matches_numpy_bilinear_and_masks_invalid():
    rng = np.random.default_rng(2)
    disparity = rng.uniform(1, 20, size=(6, 9)).astype(np.float32)
    valid = np.ones((6, 9), bool)
    valid[2, 3] = False
    uv = np.array([[1.25, 1.5], [3.5, 2.5], [7.0, 4.0], [8.5, 0.0], [0.0, 0.0], [2.9, 2.9]], np.float32)
    values, ok = losses.sample_disparity(jnp.where(valid, disparity, 0), valid, uv)

    def reference(u, v):
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        tu, tv = u - u0, v - v0
        corners = [(v0, u0, (1 - tu) * (1 - tv)), (v0, u0 + 1, tu * (1 - tv)),
                   (v0 + 1, u0, (1 - tu) * tv), (v0 + 1, u0 + 1, tu * tv)]
        used = [(r, c, w) for r, c, w in corners if w > 0]
        if any(not (0 <= r < 6 and 0 <= c < 9) or not valid[r, c] for r, c, _ in used):
            return None
        return sum(w * disparity[r, c] for r, c, w in used)

    for i, (u, v) in enumerate(uv):
        expected = reference(float(u), float(v))
        assert bool(ok[i]) == (expected is not None), (u, v)
        np.testing.assert_allclose(values[i], 0.0 if expected is None else expected, rtol=1e-5)


def test_supervised_loss_vanishes_for_exact_correspondences_and_grows_with_noise():
    rng = np.random.default_rng(3)
    T_gt = _rotation([0.0, 1.0, 0.0], 0.05)
    T_gt[:3, 3] = [0.3, 0.0, -0.5]
    p_src = (rng.normal(size=(16, 3)) + [0, 0, 6]).astype(np.float32)
    p_trg = (p_src @ T_gt[:3, :3].T + T_gt[:3, 3]).astype(np.float32)
    settings = losses.LossSettings(loss="supervised", min_inliers=6)
    camera = geometry.StereoCamera(*(jnp.float32(x) for x in (100.0, 100.0, 64.0, 32.0, 0.24)))

    def loss_of(p_trg, w):
        corr = losses.Correspondences(uv_src=jnp.zeros((16, 2)), uv_trg=jnp.zeros((16, 2)), p_src=p_src,
                                      p_trg=p_trg, weights=w, valid=jnp.ones(16, bool))
        estimate = geometry.PoseEstimate(jnp.eye(4), jnp.zeros(16, bool), jnp.int32(0), jnp.bool_(False))
        return losses.pair_loss(corr, estimate, settings, camera, jnp.asarray(T_gt, jnp.float32))

    w = jnp.asarray(rng.uniform(0.2, 1.0, 16), jnp.float32)
    loss, counts = loss_of(p_trg, w)
    assert bool(counts) and float(loss) < 1e-8
    noisy = p_trg + rng.normal(scale=0.05, size=p_trg.shape).astype(np.float32)
    assert float(loss_of(noisy, w)[0]) > 1e-4
    # The pose term reaches the weights through the SVD: its gradient is finite and non-zero.
    grad_w = jax.grad(lambda w: loss_of(noisy, w)[0])(w)
    assert np.all(np.isfinite(grad_w)) and np.abs(grad_w).max() > 0


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="train.loss"):
        losses.LossSettings(loss="unsupervised")
    with pytest.raises(ValueError, match="ransac_threshold_space"):
        losses.LossSettings(ransac_threshold_space="pixels")
    with pytest.raises(ValueError, match="train.loss_space"):
        losses.LossSettings(loss_space="pixels")
    config = tiny_config(lr=-1.0)
    with pytest.raises(ValueError, match="train.lr"):
        state_lib.create_optimizer(config.train)


def test_learning_rate_decays_linearly_over_the_final_share_of_steps():
    # Adam on a constant gradient moves each step by its learning rate exactly (m / sqrt(v) = 1 after
    # bias correction, up to eps), so the steps trace the schedule: 1e-3 for 6 steps, then 4, 3, 2, 1
    # quarters of it over the last 40 % of 10 steps.
    config = tiny_config(lr=1e-3, grad_clip_norm=0.0, lr_decay_fraction=0.4)
    config.train.num_steps = 10
    tx = state_lib.create_optimizer(config.train)
    params = {"w": jnp.zeros(3)}
    opt_state = tx.init(params)
    grad = {"w": jnp.array([0.5, -2.0, 1.0])}
    steps = []
    for _ in range(10):
        updates, opt_state = tx.update(grad, opt_state, params)
        steps.append(float(-updates["w"][0]))
    expected = [1e-3] * 6 + [1e-3 * k / 4 for k in (4, 3, 2, 1)]
    np.testing.assert_allclose(steps, expected, rtol=1e-4)
    constant = state_lib.create_optimizer(tiny_config(lr=1e-3, grad_clip_norm=0.0).train)
    updates, _ = constant.update(grad, constant.init(params), params)
    np.testing.assert_allclose(-updates["w"], 1e-3 * np.sign(grad["w"]), rtol=1e-4)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="train.lr_decay_fraction"):
            state_lib.create_optimizer(tiny_config(lr_decay_fraction=bad).train)


def test_moving_average_follows_the_steps_and_leaves_them_alone(tmp_path):
    # The average is a_k = d a_(k-1) + (1 - d) p_k from a_0 = p_0 (a NumPy recursion over the parameters
    # each step returns); the parameters themselves are those of a training without an average.
    from selfsup_jax.training import step as step_lib

    decay = 0.75
    config = tiny_config(ema_decay=decay)
    state, model, tx = state_lib.create_state(config, jax.random.key(0))
    plain, _, _ = state_lib.create_state(tiny_config(), jax.random.key(0))
    assert plain.average_params is None and plain.inference_params is plain.params
    for a, p in zip(jax.tree.leaves(state.average_params), jax.tree.leaves(state.params)):
        assert np.asarray(a).tobytes() == np.asarray(p).tobytes()
    mesh = parallel.make_mesh(1)
    settings = losses.settings_from_config(config)
    averaged_step = step_lib.make_train_step(model, tx, settings, mesh, ema_decay=decay)
    plain_step = step_lib.make_train_step(model, tx, settings, mesh)
    batch = plane_batch(np.random.default_rng(0), 2, 32, 64)
    expected = [np.asarray(x, np.float64) for x in jax.tree.leaves(state.params)]
    for k in range(3):
        key = jax.random.key(k)
        state, _ = averaged_step(state, parallel.shard_batch(batch, mesh), key)
        plain, _ = plain_step(plain, parallel.shard_batch(batch, mesh), key)
        params = [np.asarray(x, np.float64) for x in jax.tree.leaves(state.params)]
        expected = [decay * a + (1 - decay) * p for a, p in zip(expected, params)]
        for got, want in zip(jax.tree.leaves(state.average_params), expected):
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-7)
        for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(plain.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)
    moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(p))))
                for a, p in zip(jax.tree.leaves(state.average_params), jax.tree.leaves(state.params)))
    assert moved > 0, "the average should lag behind the parameters"
    assert state.inference_params is state.average_params

    # A step with a non-finite loss leaves the average where it was.
    params = jax.tree.map(np.array, jax.device_get(state.params))
    params["keypoint_decoder"]["head"]["bias"][...] = np.nan
    before = jax.device_get(state.average_params)
    poisoned, metrics = averaged_step(state.replace(params=params), parallel.shard_batch(batch, mesh),
                                      jax.random.key(9))
    assert float(metrics["skipped"]) == 1.0
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(poisoned.average_params)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="train.ema_decay"):
            state_lib.create_state(tiny_config(ema_decay=bad), jax.random.key(0))
    # A state with an average stepped without its decay would only copy the parameters: refused.
    with pytest.raises(ValueError, match="ema_decay"):
        plain_step(state, parallel.shard_batch(batch, mesh), jax.random.key(0))
    # Resuming a work directory with the average switched on or off is refused, naming the field.
    from selfsup_jax.training import checkpoints, train

    for old_decay, new_decay in ((0.0, 0.9), (0.9, 0.0)):
        workdir = tmp_path / f"resume_{old_decay}"
        checkpoints.write_config(workdir, tiny_config(ema_decay=old_decay))
        with pytest.raises(ValueError, match="train.ema_decay"):
            train._check_resumable(workdir, tiny_config(ema_decay=new_decay))
        train._check_resumable(workdir, tiny_config(ema_decay=old_decay))


def test_checkpoint_with_an_average_loads_it_unless_asked_for_the_last_weights(tmp_path, monkeypatch):
    from selfsup_jax.training import checkpoints

    config = tiny_config(ema_decay=0.5)
    state, _, _ = state_lib.create_state(config, jax.random.key(0))
    average = jax.tree.map(lambda x: x + 1.0, state.params)
    state = state.replace(average_params=average)
    checkpoints.write_config(tmp_path, config)
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 5, state, {checkpoints.BEST_METRIC: 1.0})
    manager.close()
    checkpoints.write_checksums(tmp_path / checkpoints.CHECKPOINT_DIR / "5")
    written = []
    monkeypatch.setattr(checkpoints, "write_extractor", lambda path, params, model: written.append(params))
    for averaged, want in ((True, average), (False, state.params)):
        trained = checkpoints.load_learned(tmp_path, "best", averaged=averaged)
        for a, b in zip(jax.tree.leaves(trained.params), jax.tree.leaves(want)):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
        # A missing extractor is written from the network the checkpoint validated: the average.
        checkpoints.export_next_to(trained)
        for a, b in zip(jax.tree.leaves(written[-1]), jax.tree.leaves(average)):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_checkpoint_written_before_the_average_existed_still_loads_and_resumes(tmp_path):
    # A state saved as a dataclass with only the four original fields (written here with Orbax
    # directly, as earlier versions did) reads into today's state, with no average.
    import flax.struct
    import orbax.checkpoint as ocp

    from selfsup_jax.training import checkpoints

    @flax.struct.dataclass
    class EarlierState:
        step: jax.Array
        params: object
        opt_state: object
        skipped_steps: jax.Array

    config = tiny_config()
    state, _, _ = state_lib.create_state(config, jax.random.key(0))
    params = jax.tree.map(lambda x: x + 0.25, state.params)
    earlier = EarlierState(jnp.asarray(7, jnp.int32), params, state.opt_state, jnp.asarray(1, jnp.int32))
    checkpoints.write_config(tmp_path, config)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        checkpointer.save((tmp_path / checkpoints.CHECKPOINT_DIR / "7").absolute(),
                          args=ocp.args.Composite(state=ocp.args.StandardSave(earlier)))
    loaded = checkpoints.load_learned(tmp_path, "latest")
    assert loaded.step == 7
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(params)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    step, resumed = checkpoints.restore_latest(tmp_path, state, warn=lambda message: None)
    assert step == 7 and int(resumed.skipped_steps) == 1 and resumed.average_params is None
    assert isinstance(resumed, state_lib.TrainState)


def _run(num_devices, host_state, batch, steps, key=1):
    fn, mesh, _ = compiled_step(num_devices)
    state = parallel.replicate(host_state, mesh)
    history = []
    for _ in range(steps):
        state, metrics = fn(state, parallel.shard_batch(batch, mesh), jax.random.key(key))
        history.append(jax.device_get(metrics))
    return jax.device_get(state), history


def test_loss_falls_on_a_fixed_batch_with_finite_gradients():
    _, _, host_state = compiled_step(1)
    batch = plane_batch(np.random.default_rng(0), 2, 32, 64)
    state, history = _run(1, host_state, batch, steps=8)
    losses_seen = [float(m["loss"]) for m in history]
    assert all(np.isfinite(m["grad_norm"]) and m["grad_norm"] > 0 for m in history)
    assert all(m["skipped"] == 0 for m in history) and int(state.skipped_steps) == 0
    assert all(m["pairs_in_loss"] == 2 for m in history), history
    assert np.mean(losses_seen[-2:]) < 0.5 * losses_seen[0], losses_seen
    assert int(state.step) == 8


def test_non_finite_gradient_skips_the_update_and_counts_it():
    _, _, host_state = compiled_step(1)
    params = jax.tree.map(np.array, host_state.params)
    params["keypoint_decoder"]["head"]["bias"][...] = np.nan  # a poisoned parameter: NaN keypoints
    poisoned = host_state.replace(params=params)
    batch = plane_batch(np.random.default_rng(0), 2, 32, 64)
    state, history = _run(1, poisoned, batch, steps=2)
    before, after = jax.tree.leaves(poisoned.params), jax.tree.leaves(state.params)
    assert all(np.asarray(a).tobytes() == np.asarray(b).tobytes() for a, b in zip(before, after))
    opt_before, opt_after = jax.tree.leaves(poisoned.opt_state), jax.tree.leaves(state.opt_state)
    assert all(np.asarray(a).tobytes() == np.asarray(b).tobytes() for a, b in zip(opt_before, opt_after))
    assert [m["skipped"] for m in history] == [1.0, 1.0]
    assert [m["skipped_steps"] for m in history] == [1.0, 2.0]
    assert int(state.skipped_steps) == 2 and int(state.step) == 2


def test_selfsup_training_never_reads_ground_truth(tmp_path, monkeypatch):
    root = tmp_path / "plane"
    write_plane_dataset(root, num_experiences=2, num_frames=3, height=32, width=64, disparity=6)
    dataset = load_dataset(root)

    def forbidden(self):
        raise AssertionError(f"ground truth of '{self.name}' read by the training path")

    monkeypatch.setattr(Experience, "ground_truth", forbidden)
    pairs = read_pairs(root / "pairs_train.csv")
    cache = DisparityCache(tmp_path / "cache")
    batch = PairLoader(dataset, pairs, cache).load([0, 1])
    assert batch.T_ts_gt is None
    for name in ("source_disparity", "target_disparity"):
        assert np.all(np.isfinite(getattr(batch, name)))
    _, _, host_state = compiled_step(1)
    state, history = _run(1, host_state, batch, steps=1)
    assert np.isfinite(history[0]["loss"]) and history[0]["skipped"] == 0
    # The supervised ablation does read it, so the patch above is effective.
    with pytest.raises(AssertionError, match="ground truth"):
        PairLoader(dataset, pairs, cache, with_ground_truth=True).load([0])


def test_ablation_switches_route_the_gradient_to_the_weights():
    """EM holds T̂ fixed, so the weights get no gradient unless the loss is weighted or the SVD is
    differentiated."""
    rng = np.random.default_rng(6)
    T = _rotation([0.0, 1.0, 0.0], 0.05)
    T[:3, 3] = [0.2, 0.0, -0.3]
    p_src = (rng.normal(size=(24, 3)) + [0, 0, 6]).astype(np.float32)
    p_trg = (p_src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.02, size=(24, 3))).astype(np.float32)
    p_trg[:4] += 3.0  # outliers
    camera = geometry.StereoCamera(*(jnp.float32(x) for x in (100.0, 100.0, 64.0, 32.0, 0.24)))

    def grad_of(**switches):
        settings = losses.LossSettings(ransac_threshold=0.2, ransac_hypotheses=64, **switches)

        def loss(w):
            corr = losses.Correspondences(uv_src=jnp.zeros((24, 2)), uv_trg=jnp.zeros((24, 2)), p_src=p_src,
                                          p_trg=p_trg, weights=w, valid=jnp.ones(24, bool))
            estimate = losses.e_step(corr, jax.random.key(0), camera, settings)
            assert int(estimate.num_inliers) == 20
            return losses.pair_loss(corr, estimate, settings, camera)[0]

        return jax.grad(loss)(jnp.asarray(rng.uniform(0.2, 1.0, 24), jnp.float32))

    assert float(jnp.abs(grad_of()).max()) == 0.0
    for switches in ({"weighted_loss": True}, {"svd_gradient": True}):
        g = grad_of(**switches)
        assert np.all(np.isfinite(g)) and float(jnp.abs(g[4:]).max()) > 0, switches
        assert float(jnp.abs(g[:4]).max()) == 0.0  # outliers are not in the loss nor in the refit


@pytest.mark.parametrize("depth_weighting", [False, True])
def test_e_step_refit_uses_the_configured_weights(depth_weighting):
    """With every point an inlier, T̂_ts is Horn's closed form with w (paper) or w / (z_s z_t)."""
    from test_geometry_kabsch import _horn

    rng = np.random.default_rng(5)
    n = 40
    p_src = np.stack([rng.uniform(-5, 5, n), rng.uniform(-1, 1, n), rng.uniform(2, 30, n)], 1)
    angle = 0.05
    C = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    p_trg = p_src @ C.T + [0.3, 0.0, -1.0] + rng.normal(0, 0.05, (n, 3)) * p_src[:, 2:] / 10
    w = rng.uniform(0.2, 1.0, n)
    corr = losses.Correspondences(
        uv_src=jnp.zeros((n, 2)), uv_trg=jnp.zeros((n, 2)), p_src=jnp.asarray(p_src, jnp.float32),
        p_trg=jnp.asarray(p_trg, jnp.float32), weights=jnp.asarray(w, jnp.float32), valid=jnp.ones(n, bool))
    settings = losses.LossSettings(ransac_threshold=1e3, ransac_threshold_space="metric", min_inliers=3,
                                   ransac_hypotheses=16, ransac_chunk_size=16, depth_weighting=depth_weighting)
    camera = geometry.StereoCamera(fu=100.0, fv=100.0, cu=64.0, cv=48.0, baseline=0.24)
    estimate = losses.e_step(corr, jax.random.key(0), camera, settings)
    assert bool(estimate.success) and int(estimate.num_inliers) == n
    plain, weighted = _horn(p_src, p_trg, w), _horn(p_src, p_trg, w / (p_src[:, 2] * p_trg[:, 2]))
    assert np.abs(plain - weighted).max() > 1e-2  # the two weightings give different poses here
    np.testing.assert_allclose(np.asarray(estimate.T_ts), weighted if depth_weighting else plain, atol=2e-4)
