"""VGG16 weights: torchvision layout -> .npz -> encoder, checked against convolutions on the OIHW arrays."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import features
from selfsup_jax.features import pretrained, unet

# torchvision vgg16().features: (index, out, in) of each Conv2d; ReLU / MaxPool entries in between.
TORCHVISION_CONVS = [
    (0, 64, 3), (2, 64, 64),
    (5, 128, 64), (7, 128, 128),
    (10, 256, 128), (12, 256, 256), (14, 256, 256),
    (17, 512, 256), (19, 512, 512), (21, 512, 512),
    (24, 512, 512), (26, 512, 512), (28, 512, 512),
]


@pytest.fixture(scope="module")
def state_dict():
    rng = np.random.default_rng(0)
    state = {}
    for index, out_c, in_c in TORCHVISION_CONVS:
        state[f"features.{index}.weight"] = rng.normal(scale=np.sqrt(2 / (9 * in_c)), size=(out_c, in_c, 3, 3)).astype(np.float32)
        state[f"features.{index}.bias"] = rng.normal(scale=0.1, size=(out_c,)).astype(np.float32)
    state["classifier.0.weight"] = np.zeros((4, 8), np.float32)  # ignored
    return state


@pytest.fixture(scope="module")
def weights_file(state_dict, tmp_path_factory):
    path = tmp_path_factory.mktemp("vgg") / "vgg16.npz"
    pretrained.save_weights(pretrained.convert_torchvision_state_dict(state_dict), path)
    return path


def _reference_encoder(state, images):
    """VGG16 features in NCHW with the OIHW arrays as given (torch's layout), block outputs."""
    x = (images - np.array(unet.IMAGENET_MEAN)) / np.array(unet.IMAGENET_STD)
    x = jnp.asarray(x.transpose(0, 3, 1, 2), jnp.float32)
    outputs = []
    for index, _, _ in TORCHVISION_CONVS:
        if index in (5, 10, 17, 24):
            outputs.append(x)
            n, c, h, w = x.shape
            x = x.reshape(n, c, h // 2, 2, w // 2, 2).max(axis=(3, 5))
        x = jax.lax.conv_general_dilated(
            x, jnp.asarray(state[f"features.{index}.weight"]), (1, 1), "SAME",
            dimension_numbers=("NCHW", "OIHW", "NCHW"), precision="highest")
        x = jax.nn.relu(x + state[f"features.{index}.bias"][None, :, None, None])
    outputs.append(x)
    return [np.asarray(o).transpose(0, 2, 3, 1) for o in outputs]


def test_converted_weights_reproduce_torch_layout_convolutions(state_dict, weights_file):
    net = features.FeatureNet(width=1.0)
    images = np.random.default_rng(1).uniform(size=(1, 16, 16, 3)).astype(np.float32)
    variables = jax.jit(lambda k, x: net.init(k, x, method=features.FeatureNet.encode))(jax.random.key(0), images)
    loaded = features.load_vgg16_weights(weights_file, variables)
    assert set(loaded) == set(variables)
    kernel = np.asarray(loaded["params"]["encoder"]["conv3_2"]["kernel"])
    np.testing.assert_array_equal(kernel[1, 2, 5, 7], state_dict["features.12.weight"][7, 5, 1, 2])
    encode = jax.jit(lambda v, x: net.apply(v, x, method=features.FeatureNet.encode))
    got = encode(loaded, images)
    expected = _reference_encoder(state_dict, images)
    for b, (g, e) in enumerate(zip(got, expected)):
        np.testing.assert_allclose(g, e, rtol=1e-3, atol=1e-3 * np.abs(e).max(), err_msg=f"block {b + 1}")
    # The bare 'params' tree works too, and the input tree is left as it was.
    bare = features.load_vgg16_weights(weights_file, variables["params"])
    np.testing.assert_array_equal(bare["encoder"]["conv1_1"]["bias"], state_dict["features.0.bias"])
    assert not np.array_equal(variables["params"]["encoder"]["conv1_1"]["bias"], state_dict["features.0.bias"])


def test_width_mismatch_names_the_layer(weights_file):
    net = features.FeatureNet(width=0.5)
    shapes = jax.eval_shape(lambda k: net.init(k, jnp.zeros((1, 16, 16, 3)), method=features.FeatureNet.encode),
                            jax.random.key(0))
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    with pytest.raises(ValueError, match=r"conv1_1/kernel.*width 1\.0"):
        features.load_vgg16_weights(weights_file, params)


def test_missing_arrays_and_files_are_clear_errors(state_dict, tmp_path, weights_file):
    broken = {k: v for k, v in state_dict.items() if k != "features.19.bias"}
    with pytest.raises(KeyError, match=r"features\.19\.bias.*conv4_2"):
        pretrained.convert_torchvision_state_dict(broken)
    partial = dict(np.load(weights_file))
    del partial["conv5_3/kernel"]
    path = tmp_path / "partial.npz"
    pretrained.save_weights(partial, path)
    net = features.FeatureNet(width=1.0)
    shapes = jax.eval_shape(lambda k: net.init(k, jnp.zeros((1, 16, 16, 3)), method=features.FeatureNet.encode),
                            jax.random.key(0))
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    with pytest.raises(KeyError, match=r"partial\.npz.*conv5_3/kernel"):
        features.load_vgg16_weights(path, params)
    with pytest.raises(FileNotFoundError, match="absent.npz"):
        features.load_vgg16_weights(tmp_path / "absent.npz", params)
    with pytest.raises(FileExistsError, match="partial.npz"):
        pretrained.save_weights(partial, path)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00 not a zip archive")
    with pytest.raises(ValueError, match="garbage.npz"):
        features.load_vgg16_weights(garbage, params)
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(ValueError, match="not an .npz"):
        features.load_vgg16_weights(single, params)


def test_cli_without_torch_fails_clearly(tmp_path, monkeypatch):
    source = tmp_path / "vgg16.pth"
    source.write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` raise ImportError
    with pytest.raises(SystemExit, match="PyTorch"):
        pretrained.main([f"--torch-state-dict={source}", f"--out={tmp_path / 'out.npz'}"])
    assert not (tmp_path / "out.npz").exists()
    existing = tmp_path / "existing.npz"
    existing.write_bytes(b"keep")
    with pytest.raises(SystemExit, match="--overwrite"):
        pretrained.main([f"--torch-state-dict={source}", f"--out={existing}"])
    assert existing.read_bytes() == b"keep"
