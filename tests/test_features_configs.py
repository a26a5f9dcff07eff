"""The experiment configs describe networks that build and run at their image size."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import features

CONFIGS = ["paper", "cpu", "tiny"]


def _model(name):
    """A config's model section; a size left to the data (0) is that of the world it is meant for."""
    from experiments.configs import world

    model = importlib.import_module(f"experiments.configs.{name}").get_config().model
    if not model.image_height or not model.image_width:
        assert name == "tiny"
        camera = world.get_config("tiny").camera
        model.image_height, model.image_width = camera.height, camera.width
    return model


@pytest.mark.parametrize("name", CONFIGS)
def test_config_is_consistent(name):
    config = importlib.import_module(f"experiments.configs.{name}").get_config()
    model = _model(name)
    assert model.image_height % 16 == 0 and model.image_width % 16 == 0
    assert model.image_height % model.cell_size == 0 and model.image_width % model.cell_size == 0
    assert model.image_height % model.match_stride == 0 and model.image_width % model.match_stride == 0
    # The paper's learning rate; the from-scratch CPU configs need a larger one (BUILD_NOTES).
    assert config.train.lr == 1e-5 if name == "paper" else 0 < config.train.lr <= 1e-3
    assert isinstance(config.data_dir, str) and isinstance(config.pairs_dir, str)
    net = features.feature_net_from_config(model)
    assert net.width == model.width
    # Shapes only: the network accepts the configured image size.
    images = jnp.zeros((1, model.image_height, model.image_width, 3))
    out = jax.eval_shape(lambda x: net.init_with_output(jax.random.key(0), x)[0], images)
    assert out.keypoint_logits.shape == (1, model.image_height, model.image_width)
    assert sum(m.shape[-1] for m in out.descriptor_maps) == features.descriptor_dim(model.width)
    with pytest.raises(ValueError, match="no option"):
        importlib.import_module(f"experiments.configs.{name}").get_config("bogus")


def test_tiny_config_runs_keypoints_and_matching():
    model = _model("tiny")
    net = features.feature_net_from_config(model)
    images = jax.random.uniform(jax.random.key(0), (2, model.image_height, model.image_width, 3))

    @jax.jit
    def run(images):
        variables = net.init(jax.random.key(1), images)
        out = net.apply(variables, images)
        kp = features.spatial_softmax_keypoints(out.keypoint_logits, model.cell_size, model.softmax_temperature)
        src = features.sample_descriptors([m[0] for m in out.descriptor_maps], kp[0], model.descriptor_eps)
        match = features.soft_match(src, [m[1] for m in out.descriptor_maps], out.scores[1],
                                    model.matching_temperature, model.match_chunk_size, model.match_stride,
                                    model.descriptor_eps)
        return kp, match

    kp, match = run(images)
    cells = (model.image_height // model.cell_size) * (model.image_width // model.cell_size)
    assert kp.shape == (2, cells, 2) and match.uv.shape == (cells, 2)
    assert np.all(np.isfinite(match.uv)) and np.all(np.isfinite(match.descriptors))
    assert np.all(match.uv[:, 0] >= 0) and np.all(match.uv[:, 0] <= model.image_width - 1)
