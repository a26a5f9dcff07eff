"""Recompile guards: the jitted cores are traced once per shape and static setting, not once per call.

A retrace per call costs a full compile every step (seconds on these machines) and shows only as a
slow run, so each guard counts traces directly: a counting wrapper is put around the Python function
before it is jitted, or around a function the traced body calls (it runs only while tracing). Every
guard first shows that its counter does see a retrace (a changed static argument or shape), so that
a counter which never moves cannot pass for a function that never recompiles.

The shapes are unusual on purpose: nothing else in the session has compiled them, so the first call
of each guard must trace.
"""

import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.extractor import inference
from selfsup_jax.geometry import ransac

# The module, not the function of the same name that the package re-exports.
seqslam_lib = importlib.import_module("selfsup_jax.place_recognition.seqslam")


class TraceCounter:
    """Wraps a function and counts its calls (under jit: its traces)."""

    def __init__(self, fn):
        self.fn, self.count = fn, 0
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        self.count += 1
        return self.fn(*args, **kwargs)


def _correspondences(rng, n):
    p_src = rng.normal(size=(n, 3)).astype(np.float32) + np.float32([0, 0, 6])
    p_trg = p_src + np.float32([0.1, 0.0, -0.2])
    return p_src, p_trg, np.ones(n, np.float32), np.ones(n, bool)


def test_ransac_pose_is_traced_once_per_shape_and_setting(monkeypatch):
    # `_ransac_pose` (the jitted core) calls `weighted_kabsch` only while it is traced.
    counter = TraceCounter(ransac.weighted_kabsch)
    monkeypatch.setattr(ransac, "weighted_kabsch", counter)
    rng = np.random.default_rng(0)
    options = dict(num_hypotheses=24, chunk_size=8, threshold=0.05, min_inliers=5)
    for seed in range(3):  # new values and keys, same shapes and settings
        estimate = ransac.ransac_pose(*_correspondences(rng, 37), jax.random.key(seed), **options)
        assert bool(estimate.success)
    traces = counter.count
    assert traces > 0
    ransac.ransac_pose(*_correspondences(rng, 37), jax.random.key(3), **options)
    assert counter.count == traces, "ransac_pose was traced again for the same shapes and settings"
    # The counter sees a retrace: another static setting, then another shape.
    ransac.ransac_pose(*_correspondences(rng, 37), jax.random.key(4), **(options | {"min_inliers": 4}))
    assert counter.count > traces
    traces = counter.count
    ransac.ransac_pose(*_correspondences(rng, 38), jax.random.key(5), **options)
    assert counter.count > traces


def test_seqslam_is_traced_once_per_shape_and_setting(monkeypatch):
    # `_seqslam` (the jitted core) calls `difference_matrix` only while it is traced.
    counter = TraceCounter(seqslam_lib.difference_matrix)
    monkeypatch.setattr(seqslam_lib, "difference_matrix", counter)
    rng = np.random.default_rng(1)

    def images(n):
        return rng.integers(0, 256, (n, 24, 40, 3), dtype=np.uint8)

    options = dict(size=(16, 8), ds=4, rwindow=3)
    reference = images(23)
    for _ in range(3):
        seqslam_lib.seqslam(reference, images(19), **options)
    assert counter.count == 1, f"seqslam traced {counter.count} times for one shape"
    # The counter sees a retrace: another static setting, then another query length.
    seqslam_lib.seqslam(reference, images(19), **(options | {"rwindow": 2}))
    assert counter.count == 2
    seqslam_lib.seqslam(reference, images(17), **options)
    assert counter.count == 3


def _tiny_model_config():
    from experiments.configs import tiny

    config = tiny.get_config().model
    config.image_height, config.image_width = 32, 64  # tiny.py takes them from the data
    return config


def test_extract_features_is_traced_once_per_shape(monkeypatch):
    counter = TraceCounter(inference.extract_features)
    monkeypatch.setattr(inference, "extract_features", counter)  # before make_extractor jits it
    config = _tiny_model_config()
    height, width = int(config.image_height), int(config.image_width)
    params = inference.build_model(config).init(jax.random.key(0), jnp.zeros((1, height, width, 3)))["params"]
    extractor = inference.make_extractor(params, config)
    rng = np.random.default_rng(2)
    for _ in range(3):
        extractor(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
    assert counter.count == 1, f"extract_features traced {counter.count} times for one image shape"
    for _ in range(2):
        extractor(rng.integers(0, 256, (3, height, width, 3), dtype=np.uint8))
    assert counter.count == 2, "the batched extractor traces once for its batch size"
    # The counter sees a retrace: another batch size.
    extractor(rng.integers(0, 256, (2, height, width, 3), dtype=np.uint8))
    assert counter.count == 3


@pytest.mark.filterwarnings("ignore:Some donated buffers were not usable")
def test_train_step_is_traced_once_for_a_fixed_batch_shape(monkeypatch):
    from training_data import plane_batch, tiny_config

    from selfsup_jax.training import losses, parallel
    from selfsup_jax.training import step as step_lib
    from selfsup_jax.training.state import create_state

    counter = TraceCounter(step_lib.train_step)
    monkeypatch.setattr(step_lib, "train_step", counter)  # before make_train_step jits it
    config = tiny_config()
    state, model, tx = create_state(config, jax.random.key(0))
    mesh = parallel.make_mesh(1)
    train_step = step_lib.make_train_step(model, tx, losses.settings_from_config(config), mesh)
    state = parallel.replicate(state, mesh)
    rng = np.random.default_rng(3)
    height, width = int(config.model.image_height), int(config.model.image_width)
    for step in range(1, 4):  # new pairs and keys each step, the shapes of the loop
        batch = parallel.shard_batch(plane_batch(rng, int(config.train.batch_size), height, width), mesh)
        state, _ = train_step(state, batch, jax.random.key(step))
    assert int(state.step) == 3
    assert counter.count == 1, f"train_step traced {counter.count} times for one batch shape"
