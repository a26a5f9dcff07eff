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


@pytest.mark.parametrize("mode", ["mean", "concat"])
def test_a_mirrored_image_gives_the_mirrored_keypoints(params, mode):
    # Pixel geometry, not just an index reversal: the keypoint of a cell of the mirrored image lies at
    # u' = W - 1 - u of the image's keypoint in the mirrored cell, with the same descriptor (its halves
    # swapped for 'concat') and score. Cells of 4 px (divisor 2) so that keypoints fall between pixels.
    config = evaluation_model_config(CONFIG, 2, mirror=mode)
    image = np.random.default_rng(2).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    a = inference.extract_features(params, image, config)
    b = inference.extract_features(params, image[:, ::-1].copy(), config)
    rows, cols = 32 // 4, 64 // 4
    grid = lambda x: np.asarray(x).reshape(rows, cols, *np.shape(x)[1:])
    ka, kb = grid(a.keypoints), grid(b.keypoints)[:, ::-1]
    np.testing.assert_allclose(kb[..., 0], 63.0 - ka[..., 0], atol=1e-4)
    np.testing.assert_allclose(kb[..., 1], ka[..., 1], atol=1e-4)
    np.testing.assert_allclose(grid(b.scores)[:, ::-1], grid(a.scores), atol=1e-5)
    da, db = grid(a.descriptors), grid(b.descriptors)[:, ::-1]
    if mode == "concat":  # each block's channels are (image's, mirror's): swap them block by block
        parts, start = [], 0
        for block in inference.extract_dense_features(params, image, CONFIG).descriptor_maps:
            c = block.shape[-1]
            parts += [db[..., start + c:start + 2 * c], db[..., start:start + c]]
            start += 2 * c
        db = np.concatenate(parts, axis=-1)
    np.testing.assert_allclose(db, da, atol=1e-4)


def test_the_evaluation_localizes_a_frame_against_itself_with_the_mirror(params):
    from experiments.configs import evaluate as evaluate_config
    from selfsup_jax.evaluation import methods

    config = evaluate_config.get_config("tiny")
    config.methods, config.learned_mirror, config.localization.matcher = ("learned",), "concat", "dense"
    settings = methods.LocalizationSettings.from_config(config.localization)
    built, _ = methods.build_methods(config, settings, {"learned": (params, CONFIG)})
    learned = built["learned"]
    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    disparity = (6.0 + 0.05 * np.arange(64)[None, :] + 0.1 * np.arange(32)[:, None]).astype(np.float32)
    live = learned.features([image], [("live", 0)])
    mapped = learned.features([image], [("map", 0)])
    assert mapped[0].descriptor_maps[0].shape[-1] == 2 * inference.extract_dense_features(
        params, image, CONFIG).descriptor_maps[0].shape[-1]
    from selfsup_jax.geometry import StereoCamera
    camera = StereoCamera(*(np.float32(x) for x in (50.0, 50.0, 31.5, 15.5, 0.5)))
    est = learned.localize(mapped, live, [disparity], [disparity], camera, [np.asarray(jax.random.PRNGKey(0))])
    assert bool(np.asarray(est.success)[0])
    # An untrained network's sub-pixel matches: within a few millimetres and a tenth of a degree.
    T = np.asarray(est.T_ts)[0]
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=5e-3)
    np.testing.assert_allclose(T[:3, 3], 0.0, atol=0.02)
