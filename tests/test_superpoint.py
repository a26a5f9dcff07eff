"""SuperPoint: torch layout -> .npz -> Flax network against a NumPy forward of the published layers; the
demo's post-processing (depth to space, NMS, border, descriptor sampling); the evaluation method."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import evaluate as evaluate_config
from selfsup_jax.evaluation import methods
from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.features import pretrained, superpoint
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization.localize import LocalizationSettings

# MagicLeap's SuperPointNet: (name, out, in, kernel) of each Conv2d, as published (torch OIHW weights).
PUBLISHED = [
    ("conv1a", 64, 1, 3), ("conv1b", 64, 64, 3), ("conv2a", 64, 64, 3), ("conv2b", 64, 64, 3),
    ("conv3a", 128, 64, 3), ("conv3b", 128, 128, 3), ("conv4a", 128, 128, 3), ("conv4b", 128, 128, 3),
    ("convPa", 256, 128, 3), ("convPb", 65, 256, 1), ("convDa", 256, 128, 3), ("convDb", 256, 256, 1),
]


@pytest.fixture(scope="module")
def state_dict():
    rng = np.random.default_rng(0)
    state = {}
    for name, out_c, in_c, k in PUBLISHED:
        scale = np.sqrt(2 / (k * k * in_c))
        state[f"{name}.weight"] = rng.normal(scale=scale, size=(out_c, in_c, k, k)).astype(np.float32)
        state[f"{name}.bias"] = rng.normal(scale=0.1, size=(out_c,)).astype(np.float32)
    return state


@pytest.fixture(scope="module")
def weights_file(state_dict, tmp_path_factory):
    path = tmp_path_factory.mktemp("superpoint") / "superpoint.npz"
    pretrained.save_weights(superpoint.convert_torch_state_dict(state_dict), path)
    return path


def _conv(x, weight, bias):
    """Torch's Conv2d (cross-correlation, zero padding k // 2) on (C, H, W) with OIHW weights, float64."""
    k = weight.shape[-1]
    pad = k // 2
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad)))
    height, width = x.shape[1:]
    out = np.zeros((weight.shape[0], height, width))
    for dy in range(k):
        for dx in range(k):
            out += np.einsum("oi,ihw->ohw", weight[:, :, dy, dx], xp[:, dy:dy + height, dx:dx + width])
    return out + bias[:, None, None]


def _reference_forward(state, image):
    """SuperPointNet on an (H, W) grey image: (semi (65, H/8, W/8), unit descriptors (256, H/8, W/8))."""
    layer = lambda name, x: _conv(x, state[f"{name}.weight"].astype(np.float64),
                                  state[f"{name}.bias"].astype(np.float64))
    relu = lambda x: np.maximum(x, 0.0)
    pool = lambda x: x.reshape(x.shape[0], x.shape[1] // 2, 2, x.shape[2] // 2, 2).max(axis=(2, 4))
    x = image[None].astype(np.float64)
    for block in "1234":
        x = relu(layer(f"conv{block}b", relu(layer(f"conv{block}a", x))))
        if block != "4":
            x = pool(x)
    semi = layer("convPb", relu(layer("convPa", x)))
    desc = layer("convDb", relu(layer("convDa", x)))
    return semi, desc / np.linalg.norm(desc, axis=0, keepdims=True)


def test_converted_weights_reproduce_the_published_network(state_dict, weights_file):
    variables = superpoint.load_superpoint(weights_file)
    kernel = np.asarray(variables["params"]["conv2a"]["kernel"])
    assert kernel.shape == (3, 3, 64, 64)
    np.testing.assert_array_equal(kernel[0, 2, 5, 7], state_dict["conv2a.weight"][7, 5, 0, 2])
    image = np.random.default_rng(1).uniform(size=(16, 24)).astype(np.float32)
    logits, descriptors = jax.jit(superpoint.SuperPointNet().apply)(variables, image[None, :, :, None])
    semi, desc = _reference_forward(state_dict, image)
    assert logits.shape == (1, 2, 3, 65) and descriptors.shape == (1, 2, 3, 256)
    np.testing.assert_allclose(logits[0], semi.transpose(1, 2, 0), rtol=1e-4, atol=1e-4 * np.abs(semi).max())
    np.testing.assert_allclose(descriptors[0], desc.transpose(1, 2, 0), rtol=1e-4, atol=1e-5)


def test_converter_and_loader_errors_name_the_key_layer_and_file(state_dict, weights_file, tmp_path, monkeypatch):
    with pytest.raises(KeyError, match=r"convDa\.bias.*layer convDa"):
        superpoint.convert_torch_state_dict({k: v for k, v in state_dict.items() if k != "convDa.bias"})
    wrong = dict(state_dict, **{"convPb.weight": np.zeros((64, 256, 1, 1), np.float32)})
    with pytest.raises(ValueError, match=r"convPb\.weight.*layer convPb.*\(64, 256, 1, 1\).*\(65, 256, 1, 1\)"):
        superpoint.convert_torch_state_dict(wrong)

    arrays = dict(np.load(weights_file))
    partial = tmp_path / "partial.npz"
    pretrained.save_weights({k: v for k, v in arrays.items() if k != "convDb/kernel"}, partial)
    with pytest.raises(KeyError, match=r"partial\.npz.*convDb/kernel"):
        superpoint.load_superpoint(partial)
    reshaped = tmp_path / "reshaped.npz"
    pretrained.save_weights(dict(arrays, **{"conv3b/bias": np.zeros(64, np.float32)}), reshaped)
    with pytest.raises(ValueError, match=r"reshaped\.npz.*conv3b/bias.*\(64,\).*\(128,\)"):
        superpoint.load_superpoint(reshaped)
    infinite = tmp_path / "infinite.npz"
    pretrained.save_weights(dict(arrays, **{"conv1a/bias": np.full(64, np.inf, np.float32)}), infinite)
    with pytest.raises(ValueError, match=r"infinite\.npz.*conv1a/bias.*non-finite"):
        superpoint.load_superpoint(infinite)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00 not a zip archive")
    with pytest.raises(ValueError, match="garbage.npz"):
        superpoint.load_superpoint(garbage)
    with pytest.raises(FileNotFoundError, match="absent.npz"):
        superpoint.load_superpoint(tmp_path / "absent.npz")

    source = tmp_path / "superpoint_v1.pth"
    source.write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` raise ImportError
    with pytest.raises(SystemExit, match="PyTorch"):
        superpoint.main([f"--torch-state-dict={source}", f"--out={tmp_path / 'out.npz'}"])
    assert not (tmp_path / "out.npz").exists()


def _softmax(x):
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def test_keypoints_from_hand_built_logits_depth_to_space_nms_and_border():
    # A 32x40 image: 4x5 cells. Every cell says "no keypoint" (dustbin 10) except the pixels below, set
    # through channel 8 r + s of cell [i, j] = pixel [8 i + r, 8 j + s] (row, column).
    logits = np.zeros((4, 5, 65), np.float32)
    logits[..., 64] = 10.0
    pixels = {  # (row, col): logit
        (11, 21): 14.0,  # kept
        (10, 24): 13.0,  # 3 px from (11, 21) in max norm: suppressed by it
        (11, 26): 12.5,  # 5 px from (11, 21), 2 px from the suppressed (10, 24): kept
        (22, 9): 12.0,   # kept
        (20, 35): 11.5,  # column W - 5: kept
        (1, 2): 15.0,    # within 4 px of the top-left border: dropped
        (12, 36): 16.0,  # column W - 4: dropped
        (28, 16): 15.5,  # row H - 4: dropped
    }
    for (row, col), value in pixels.items():
        logits[row // 8, col // 8, 8 * (row % 8) + col % 8] = value
    heatmap = np.asarray(jax.jit(superpoint.heatmap_from_logits)(logits))
    assert heatmap.shape == (32, 40)
    probabilities = _softmax(logits.astype(np.float64))
    for (row, col) in pixels:
        expected = probabilities[row // 8, col // 8, 8 * (row % 8) + col % 8]
        assert heatmap[row, col] == pytest.approx(expected, rel=1e-5)
    assert heatmap[10, 21] < 1e-3 and heatmap[21, 11] < 1e-3  # neither the row nor the column swapped
    assert {(r, c) for r, c in zip(*np.nonzero(heatmap >= 0.015))} == set(pixels)

    settings = superpoint.SuperPointSettings(threshold=0.015, nms_radius=4, border=4)
    uv, scores = superpoint.select_keypoints(heatmap, settings, max_keypoints=10)
    kept = [(21, 11), (26, 11), (9, 22), (35, 20)]  # (u, v)
    assert {tuple(p) for p in uv.astype(int).tolist()} == set(kept)
    np.testing.assert_allclose(scores, heatmap[uv[:, 1].astype(int), uv[:, 0].astype(int)])
    assert np.all(np.diff(scores) <= 0)
    top2, _ = superpoint.select_keypoints(heatmap, settings, max_keypoints=2)
    np.testing.assert_array_equal(top2, uv[:2])
    # Without a border every dropped pixel comes back; with radius 2, (10, 24) is no longer suppressed.
    assert len(superpoint.select_keypoints(heatmap, superpoint.SuperPointSettings(border=0), 10)[0]) == 7
    uv_r2, _ = superpoint.select_keypoints(heatmap, superpoint.SuperPointSettings(nms_radius=2), 10)
    assert (24, 10) in {tuple(p) for p in uv_r2.astype(int).tolist()}


def test_descriptor_sampling_is_the_demos_grid_sample():
    rng = np.random.default_rng(2)
    coarse = rng.normal(size=(4, 6, 5)).astype(np.float32)  # of a 32x48 image
    uv = np.array([[13.0, 6.0], [40.0, 25.0], [4.0, 4.0]], np.float32)
    got = np.asarray(superpoint.sample_descriptors(jnp.asarray(coarse), jnp.asarray(uv), (32, 48)))
    for (u, v), g in zip(uv, got):
        # The demo normalises by half the image size; grid_sample with align_corners=True maps -1 and +1
        # to the centres of the first and last coarse cells.
        x = (u / (48 / 2) - 1 + 1) / 2 * (6 - 1)
        y = (v / (32 / 2) - 1 + 1) / 2 * (4 - 1)
        j, i = int(np.floor(x)), int(np.floor(y))
        a, b = x - j, y - i
        d = ((1 - a) * (1 - b) * coarse[i, j] + a * (1 - b) * coarse[i, j + 1]
             + (1 - a) * b * coarse[i + 1, j] + a * b * coarse[i + 1, j + 1])
        np.testing.assert_allclose(g, d / np.linalg.norm(d), rtol=1e-5, atol=1e-6)
    # (13, 6): cell coordinates (65/48, 18/32) = (1.354, 0.5625), between cells [0..1, 1..2].
    assert (13 * 5 / 48, 6 * 3 / 32) == pytest.approx((1.3541667, 0.5625))


def test_detect_pads_and_refuses_sizes_off_the_cell_grid(weights_file):
    variables = superpoint.load_superpoint(weights_file)
    images = np.random.default_rng(3).uniform(size=(2, 32, 48)).astype(np.float32)
    settings = superpoint.SuperPointSettings(threshold=0.0)  # random weights: every pixel a candidate
    f = superpoint.detect(variables, images, 64, settings)
    assert f.keypoints.shape == (2, 64, 2) and f.descriptors.shape == (2, 64, 256) and f.counts.shape == (2,)
    for b in range(2):
        n = int(f.counts[b])
        assert 0 < n <= 64
        kp = f.keypoints[b, :n]
        assert np.all(kp == np.round(kp)) and np.all((kp >= 4) & (kp < np.array([44, 28])))
        np.testing.assert_allclose(np.linalg.norm(f.descriptors[b, :n], axis=-1), 1.0, rtol=1e-5)
        assert not f.descriptors[b, n:].any() and not f.keypoints[b, n:].any()
        # Kept keypoints are more than the NMS radius apart (max norm).
        gap = np.abs(kp[:, None] - kp[None]).max(axis=-1) + np.eye(n) * 100
        assert gap.min() > 4
    with pytest.raises(ValueError, match="multiples of 8.*20x48"):
        superpoint.detect(variables, np.zeros((1, 20, 48), np.float32), 8)


def _config(weights=""):
    config = evaluate_config.get_config("tiny")
    config.methods = ("superpoint", "superpoint:16")
    config.batch_size = 2
    config.superpoint.weights = str(weights)
    config.superpoint.threshold = 0.0
    return config


def test_build_methods_superpoint_unavailable_without_weights_and_runs_with_them(weights_file, tmp_path):
    settings = LocalizationSettings.from_config(_config().localization)
    built, _ = methods.build_methods(_config(), settings, {})
    assert isinstance(built["superpoint"], str) and "superpoint.weights" in built["superpoint"]
    assert isinstance(built["superpoint:16"], str)
    built, _ = methods.build_methods(_config(tmp_path / "absent.npz"), settings, {})
    assert "not found" in built["superpoint"] and "absent.npz" in built["superpoint"]
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not an archive")
    with pytest.raises(EvaluationError, match=r"superpoint\.weights.*garbage\.npz"):
        methods.build_methods(_config(garbage), settings, {})

    built, shared = methods.build_methods(_config(weights_file), settings, {})
    full, small = built["superpoint"], built["superpoint:16"]
    assert isinstance(full, methods.SuperPointMethod) and shared["superpoint"]["budget"] == 200
    rng = np.random.default_rng(4)
    texture = rng.integers(0, 256, size=(32, 49, 3), dtype=np.uint8)
    map_image, live_image = texture[:, :48], texture[:, 1:]  # the live camera one pixel to the right
    map_f = full.features([map_image], [("map", 0)])
    live_f = full.features([live_image, map_image], [("live", 0), ("live", 1)])
    assert map_f[0].keypoints.shape == (200, 2) and map_f[0].descriptors.shape == (200, 256)
    assert map_f[0].descriptors.dtype == np.float32 and map_f[0].count > 0
    np.testing.assert_array_equal(live_f[1].keypoints, map_f[0].keypoints)  # the same image
    sub = small.features([map_image], [("map", 0)])[0]  # from the shared detections
    np.testing.assert_array_equal(sub.keypoints, map_f[0].keypoints[:16])
    assert sub.count == min(map_f[0].count, 16)

    disparity = np.full((32, 48), 6.0, np.float32)
    camera = StereoCamera(*(jnp.float32(x) for x in (40.0, 40.0, 24.0, 16.0, 0.5)))
    keys = np.asarray(jax.vmap(lambda k: jax.random.fold_in(jax.random.PRNGKey(0), k))(jnp.arange(2)))
    est = full.localize([map_f[0], map_f[0]], live_f, [disparity] * 2, [disparity] * 2, camera, list(keys))
    assert np.asarray(est.T_ts).shape == (2, 4, 4) and np.asarray(est.num_inliers).shape == (2,)
    assert np.all(np.isfinite(est.T_ts))
    # The map frame against itself: every L2 match is a keypoint with itself, and they agree on the pose.
    assert bool(est.success[1]) and int(est.num_inliers[1]) >= 6
    np.testing.assert_allclose(est.T_ts[1], np.eye(4), atol=1e-3)
