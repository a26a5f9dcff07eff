"""Learned features with the mirrored image (`model.mirror`, `evaluate.learned_mirror`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import paper
from selfsup_jax.evaluation.methods import evaluation_model_config
from selfsup_jax.extractor import inference

CONFIG = paper.get_config().model
CONFIG.update(width=1 / 16, image_height=32, image_width=64, cell_size=8)


@pytest.fixture(scope="module")
def params():
    model = inference.build_model(CONFIG)
    return jax.jit(model.init)(jax.random.key(3), jnp.zeros((1, 32, 64, 3)))["params"]


def _flipped_config(mode="mean"):
    return evaluation_model_config(CONFIG, 1, mirror=mode)


def test_mirror_averaged_outputs_mirror_with_the_image(params):
    image = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    mirror = image[:, ::-1].copy()
    plain = [inference.extract_dense_features(params, x, CONFIG) for x in (image, mirror)]
    sym = [inference.extract_dense_features(params, x, _flipped_config()) for x in (image, mirror)]
    for a, b in zip(sym[0].descriptor_maps, sym[1].descriptor_maps):
        np.testing.assert_allclose(np.asarray(a)[:, ::-1], np.asarray(b), atol=1e-5)
    np.testing.assert_allclose(np.asarray(sym[0].score_map)[:, ::-1], np.asarray(sym[1].score_map), atol=1e-6)
    # A network with random filters is not mirror-symmetric by itself.
    gap = max(float(np.abs(np.asarray(a)[:, ::-1] - np.asarray(b)).max())
              for a, b in zip(plain[0].descriptor_maps, plain[1].descriptor_maps))
    assert gap > 1e-2
    # Each block map is the mean of the image's and the flipped-back mirror's.
    for a, p, m in zip(sym[0].descriptor_maps, plain[0].descriptor_maps, plain[1].descriptor_maps):
        np.testing.assert_allclose(np.asarray(a), 0.5 * (np.asarray(p) + np.asarray(m)[:, ::-1]), atol=1e-5)


def test_concatenated_maps_hold_both_and_mirror_as_a_channel_swap(params):
    image = np.random.default_rng(1).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    mirror = image[:, ::-1].copy()
    plain = [inference.extract_dense_features(params, x, CONFIG) for x in (image, mirror)]
    cat = [inference.extract_dense_features(params, x, _flipped_config("concat")) for x in (image, mirror)]
    for c, c_m, p, p_m in zip(cat[0].descriptor_maps, cat[1].descriptor_maps, plain[0].descriptor_maps,
                              plain[1].descriptor_maps):
        half = p.shape[-1]
        assert c.shape[-1] == 2 * half
        np.testing.assert_allclose(np.asarray(c[..., :half]), np.asarray(p), atol=1e-5)
        np.testing.assert_allclose(np.asarray(c[..., half:]), np.asarray(p_m)[:, ::-1], atol=1e-5)
        # The mirrored image's maps are the image's, mirrored, with the two halves swapped.
        swapped = np.concatenate([np.asarray(c_m[..., half:]), np.asarray(c_m[..., :half])], axis=-1)
        np.testing.assert_allclose(swapped[:, ::-1], np.asarray(c), atol=1e-5)
    # Keypoints and scores as with 'mean'; sparse descriptors have both halves.
    mean = inference.extract_dense_features(params, image, _flipped_config("mean"))
    np.testing.assert_allclose(np.asarray(cat[0].features.keypoints), np.asarray(mean.features.keypoints), atol=1e-4)
    assert cat[0].features.descriptors.shape[-1] == 2 * plain[0].features.descriptors.shape[-1]


def test_the_evaluation_config_sets_it_and_leaves_the_rest():
    from selfsup_jax.evaluation.errors import EvaluationError

    out = _flipped_config()
    assert out.mirror == "mean" and out.cell_size == CONFIG.cell_size and "mirror" not in CONFIG
    assert evaluation_model_config(CONFIG, 1) is CONFIG
    assert evaluation_model_config(dict(CONFIG), 2, mirror="concat")["mirror"] == "concat"
    with pytest.raises(EvaluationError, match="learned_mirror"):
        evaluation_model_config(CONFIG, 1, mirror="both")
    with pytest.raises(ValueError, match="mirror"):
        inference.extract_features({}, np.zeros((32, 64, 3), np.uint8), dict(CONFIG, mirror="both"))
