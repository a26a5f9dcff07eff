"""The jax.export artifact of the feature extractor: same outputs, loadable without the model code."""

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
    path = export.export_extractor(params, CONFIG, tmp_path_factory.mktemp("export") / export.FILENAME)
    return params, path, inference.make_extractor(params, CONFIG)


def test_exported_matches_in_process_extractor(artifact):
    params, path, in_process = artifact
    image = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    expected = in_process(image)
    got = export.load_exported(path)(image)
    for a, b in zip(got, expected):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    meta = export.read_meta(path)
    assert (meta["num_keypoints"], meta["descriptor_dim"]) == (8, 60)


def test_exported_runs_without_model_code(artifact, tmp_path):
    params, path, in_process = artifact
    image = np.random.default_rng(1).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    np.save(tmp_path / "image.npy", image)
    script = f"""
import sys, numpy as np
from selfsup_jax.extractor.export import load_exported
out = load_exported({str(path)!r})(np.load({str(tmp_path / 'image.npy')!r}))
np.savez({str(tmp_path / 'out.npz')!r}, *[np.asarray(x) for x in out])
loaded = sorted(m for m in sys.modules if m.startswith(('selfsup_jax.features', 'flax')))
assert not loaded, loaded
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, cwd=pathlib.Path(__file__).parents[1])
    expected = in_process(image)
    with np.load(tmp_path / "out.npz") as out:
        for i, b in enumerate(expected):
            np.testing.assert_allclose(out[f"arr_{i}"], np.asarray(b), atol=1e-5)


def test_exported_rejects_wrong_image_and_overwrite(artifact):
    params, path, _ = artifact
    extractor = export.load_exported(path)
    with pytest.raises(ValueError, match=r"\(48, 64, 3\).*\(32, 64, 3\)"):
        extractor(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        extractor(np.zeros((32, 64, 3), np.float32))
    with pytest.raises(FileExistsError, match=str(path)):
        export.export_extractor(params, CONFIG, path)
    bad = path.with_name("bad.npz")
    np.savez(bad, meta=np.frombuffer(json.dumps({"format": "other"}).encode(), np.uint8))
    with pytest.raises(ValueError, match="bad.npz"):
        export.load_exported(bad)
