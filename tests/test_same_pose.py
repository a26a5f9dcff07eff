"""Offsets between two renders of one pose (`evaluation.offsets`, the analysis `experiments.same_pose`)."""

import cv2
import jax.numpy as jnp
import numpy as np

from selfsup_jax.evaluation import offsets
from selfsup_jax.extractor.inference import DenseFeatures, Features
from selfsup_jax.features import descriptors


def _texture(seed, shape=(96, 160)):
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 1.5)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def test_sift_offsets_are_zero_between_identical_renders_and_follow_a_shift():
    image = _texture(0)
    depth = np.full(image.shape[:2], 20.0, np.float32)
    depth[:, :40] = np.inf  # the sky
    e, z = offsets.sift_offsets(image, image, depth)
    assert len(e) > 50
    np.testing.assert_allclose(e, 0.0, atol=1e-6)
    # A map render moved 3 px to the right: every map keypoint is 3 px right of its live one.
    shifted = np.roll(image, 3, axis=1)
    e, z = offsets.sift_offsets(shifted, image, depth)
    close = np.linalg.norm(e - [3.0, 0.0], axis=1) < 0.5  # the ratio test keeps a few wrong matches
    assert close.mean() > 0.9
    assert abs(np.median(e[close, 0]) - 3.0) < 0.05 and abs(np.median(e[close, 1])) < 0.05
    assert set(np.unique(z)) <= {np.float32(20.0), np.inf}


def test_learned_offsets_follow_the_descriptor_field_and_skip_pixels_without_depth():
    height, width = 32, 48
    rng = np.random.default_rng(1)
    field = cv2.GaussianBlur(rng.normal(size=(height, width, 16)).astype(np.float32), (0, 0), 1.2)
    keypoints = np.stack(np.meshgrid(np.arange(8.0, 40.0, 4.0), np.arange(6.0, 26.0, 4.0)), -1).reshape(-1, 2)

    def features(maps):
        kp = jnp.asarray(keypoints, jnp.float32)
        return DenseFeatures(Features(kp, descriptors.sample_descriptors(maps, kp), jnp.ones(len(kp))), maps,
                             jnp.ones((height, width)))

    # The "network" of each render: the map render sees the field moved 2 px left (u − 2).
    outputs = {0: features((jnp.asarray(np.roll(field, -2, axis=1)),)), 1: features((jnp.asarray(field),))}
    dense = lambda image: outputs[int(image[0, 0, 0])]  # noqa: E731  the render's tag
    map_image, live_image = np.zeros((height, width, 3), np.uint8), np.ones((height, width, 3), np.uint8)
    depth = np.full((height, width), 12.0, np.float32)
    depth[:10] = np.inf  # no depth in the top rows: their live keypoints have no offset
    e, z = offsets.learned_offsets(dense, 1e-4, map_image, live_image, depth)
    live_rows = keypoints[:, 1] >= 10
    assert len(e) == live_rows.sum() and np.all(z == 12.0)
    np.testing.assert_allclose(e[:, 0], -2.0, atol=1e-3)
    np.testing.assert_allclose(e[:, 1], 0.0, atol=1e-3)
