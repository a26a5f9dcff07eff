"""Mirror-averaged learned features (`model.flip_average`, `evaluate.learned_flip_average`)."""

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


def _flipped_config():
    return evaluation_model_config(CONFIG, 1, flip_average=True)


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


def test_the_evaluation_config_sets_it_and_leaves_the_rest():
    out = _flipped_config()
    assert out.flip_average and out.cell_size == CONFIG.cell_size and "flip_average" not in CONFIG
    assert evaluation_model_config(CONFIG, 1) is CONFIG
    assert evaluation_model_config(dict(CONFIG), 2, flip_average=True)["flip_average"] is True
