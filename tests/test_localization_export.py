"""The jax.export artifact of the feature extractor: standard serialization, any batch size, the same
outputs as the in-process extractor, loadable with JAX and NumPy alone."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import paper
from selfsup_jax.extractor import export, inference

CONFIG = paper.get_config().model
CONFIG.update(width=1 / 16, image_height=32, image_width=64)


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    model = inference.build_model(CONFIG)
    params = jax.jit(model.init)(jax.random.key(1), jnp.zeros((1, 32, 64, 3)))["params"]
    path = export.export_extractor(params, CONFIG, tmp_path_factory.mktemp("export"))
    return params, path, inference.make_extractor(params, CONFIG)


def _images(seed, *shape):
    return np.random.default_rng(seed).integers(0, 256, (*shape, 32, 64, 3), dtype=np.uint8)


def test_exported_matches_in_process_extractor_for_one_image_and_any_batch(artifact):
    params, path, in_process = artifact
    assert path.name == export.FILENAME and all(p.is_file() for p in export.artifact_paths(path))
    extractor = export.load_exported(path.parent)
    image = _images(0)
    for a, b in zip(extractor(image), in_process(image)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    for batch in (1, 3):  # one artifact, a symbolic batch dimension
        images = _images(batch, batch)
        got = extractor(images)
        assert got.keypoints.shape == (batch, 8, 2) and got.descriptors.shape == (batch, 8, 60)
        for j in range(batch):
            for a, b in zip(got, in_process(images[j])):
                np.testing.assert_allclose(np.asarray(a)[j], np.asarray(b), atol=1e-5)
    meta = export.read_meta(path)
    assert (meta["num_keypoints"], meta["descriptor_dim"]) == (8, 60)
    assert set(meta["platforms"]) == {"cpu", "cuda"}


def test_exported_runs_with_jax_alone_inside_a_users_jit(artifact, tmp_path):
    params, path, in_process = artifact
    images = _images(5, 4)  # the artifact's batch axis is symbolic; (jax.vmap has no rule for an Exported)
    np.save(tmp_path / "images.npy", images)
    files = export.artifact_paths(path)
    # What a user's own code does: no import of this package, no Flax.
    script = f"""
import sys, jax, numpy as np
exported = jax.export.deserialize(open({str(files.module)!r}, "rb").read())
weights = dict(np.load({str(files.weights)!r}))
images = np.load({str(tmp_path / 'images.npy')!r})
@jax.jit
def user_code(weights, images):  # the artifact inside other jitted code
    out = exported.call(weights, images)
    return {{**out, "keypoints": out["keypoints"] + 0.0}}
out = user_code(weights, images)
np.savez({str(tmp_path / 'out.npz')!r}, **{{k: np.asarray(v) for k, v in out.items()}})
loaded = sorted(m for m in sys.modules if m.startswith(('selfsup_jax', 'flax')))
assert not loaded, loaded
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, cwd=tmp_path)
    with np.load(tmp_path / "out.npz") as out:
        for i in range(4):
            for name, b in zip(export.OUTPUTS, in_process(images[i])):
                # Another process, another XLA optimisation level: float rounding apart, the same features.
                np.testing.assert_allclose(out[name][i], np.asarray(b), rtol=1e-4, atol=1e-4)


def test_weights_file_holds_the_parameters_by_name(artifact):
    params, path, _ = artifact
    with np.load(export.artifact_paths(path).weights) as data:
        stored = {k: data[k] for k in data.files}
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    assert len(stored) == len(leaves)
    for key_path, leaf in leaves:
        np.testing.assert_array_equal(stored["/".join(k.key for k in key_path)], np.asarray(leaf))


def test_exported_rejects_wrong_images_damage_and_overwrite(artifact, tmp_path):
    params, path, _ = artifact
    extractor = export.load_exported(path)
    with pytest.raises(ValueError, match=r"\(48, 64, 3\).*\(32, 64, 3\)"):
        extractor(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        extractor(np.zeros((32, 64, 3), np.float32))
    with pytest.raises(FileExistsError, match=str(path)):
        export.export_extractor(params, CONFIG, path)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="bad.json"):
        export.load_exported(bad)
    # A weights file from another export (or cut short) no longer matches the JSON's digest.
    copy = tmp_path / "copy"
    copy.mkdir()
    for p in export.artifact_paths(path):
        (copy / p.name).write_bytes(p.read_bytes())
    weights = export.artifact_paths(copy).weights
    weights.write_bytes(weights.read_bytes()[:-10])
    assert "does not match" in export.check_files(copy)
    with pytest.raises(ValueError, match=r"damaged artifact.*extractor_weights\.npz"):
        export.load_exported(copy)


def test_flatten_and_unflatten_weights_are_inverse():
    tree = {"a": {"b": np.ones(2), "c": {"d": np.zeros(3)}}, "e": np.arange(4)}
    flat = export.flatten_weights(tree)
    assert sorted(flat) == ["a/b", "a/c/d", "e"]
    back = export.unflatten_weights(flat)
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    with pytest.raises(ValueError, match="'x/y'"):
        export.flatten_weights({"x/y": np.ones(1)})
