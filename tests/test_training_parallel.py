"""Data parallelism: the step sharded over two host devices equals the single-device step."""

import jax
import numpy as np
import pytest

from selfsup_jax.training import parallel
from training_data import compiled_step, plane_batch


def test_two_devices_give_the_single_device_loss_and_update():
    assert len(jax.devices()) >= 2, "tests/conftest.py should provide two host devices"
    batch = plane_batch(np.random.default_rng(5), 2, 32, 64)
    results = {}
    for n in (1, 2):
        fn, mesh, host_state = compiled_step(n)
        state = parallel.replicate(host_state, mesh)
        sharded = parallel.shard_batch(batch, mesh)
        assert len(sharded.source_image.sharding.device_set) == n
        metrics = []
        for _ in range(2):
            state, m = fn(state, sharded, jax.random.key(7))
            metrics.append(jax.device_get(m))
        results[n] = (jax.device_get(state), metrics)
    (state1, metrics1), (state2, metrics2) = results[1], results[2]
    for m1, m2 in zip(metrics1, metrics2):
        assert m1["pairs_in_loss"] == m2["pairs_in_loss"] >= 1
        # Per-pair RANSAC keys come from the global pair index, so both runs find the same inliers.
        assert m1["num_inliers"] == m2["num_inliers"]
        # float32 sums split over devices round differently: same tolerance as the gradient norm.
        np.testing.assert_allclose(m1["loss"], m2["loss"], rtol=1e-4)
        np.testing.assert_allclose(m1["grad_norm"], m2["grad_norm"], rtol=1e-4)
    a = np.concatenate([np.ravel(x) for x in jax.tree.leaves(state1.params)])
    b = np.concatenate([np.ravel(x) for x in jax.tree.leaves(state2.params)])
    # Adam normalises each coordinate's step to about lr, so where a gradient coordinate is near zero
    # float32 rounding differences between the partitioned sums can change that step noticeably (how
    # many such coordinates there are depends on the CPU's vector width and XLA's optimisations: 0.2 %
    # beyond lr / 100 with JAX_DISABLE_MOST_OPTIMIZATIONS on an AVX2 machine, 0.01 % without). Nearly
    # every coordinate must still agree within a hundredth of a step, and none by more than two steps;
    # a step that used only its device's half of the batch moves most coordinates by about lr.
    lr = 3e-3  # training_data's config
    assert np.mean(np.abs(a - b) <= lr / 100) > 0.995
    assert float(np.abs(a - b).max()) <= 2 * lr
    moved = max(float(np.abs(a - b).max()) for a, b in
                zip(jax.tree.leaves(state1.params), jax.tree.leaves(compiled_step(1)[2].params)))
    assert moved > 1e-4  # the comparison is between updated parameters, not two copies of the init


def test_batch_size_must_divide_over_devices():
    mesh = parallel.make_mesh(2)
    with pytest.raises(ValueError, match="train.batch_size.*multiple of the number of devices"):
        parallel.check_batch_size(3, mesh)
    with pytest.raises(ValueError, match="train.num_devices"):
        parallel.make_mesh(len(jax.devices()) + 1)
