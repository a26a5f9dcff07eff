"""The data-quality gate's texture measure and verdicts, against independent computations."""

import numpy as np
import pytest

from experiments.configs.pairs import get_config
from selfsup_jax.place_recognition import quality

SETTINGS = quality.QualitySettings()


def _reference_share(image, min_gradient, block):
    """Scalar loops: luma per pixel, block means, central differences, count (no vector code)."""
    image = np.asarray(image, np.float64)
    h, w = image.shape[0] // block, image.shape[1] // block
    grey = [[0.299 * image[y, x, 0] + 0.587 * image[y, x, 1] + 0.114 * image[y, x, 2] if image.ndim == 3
             else image[y, x] for x in range(image.shape[1])] for y in range(image.shape[0])]
    means = [[sum(grey[by * block + i][bx * block + j] for i in range(block) for j in range(block)) / block**2
              for bx in range(w)] for by in range(h)]
    count = total = 0
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            gx = (means[y][x + 1] - means[y][x - 1]) / 2
            gy = (means[y + 1][x] - means[y - 1][x]) / 2
            count += (gx * gx + gy * gy) ** 0.5 >= min_gradient
            total += 1
    return count / total


@pytest.mark.parametrize("seed", range(4))
def test_share_matches_scalar_reference_on_random_images(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(20, 40, 2)
    # Blocky texture of random amplitude, plus noise: shares spread over (0, 1).
    coarse = rng.normal(size=(h // 3 + 1, w // 3 + 1, 3)) * rng.uniform(5, 40)
    image = np.clip(120 + np.kron(coarse, np.ones((3, 3, 1)))[:h, :w] + rng.normal(0, 3, (h, w, 3)), 0, 255)
    image = image.astype(np.uint8)
    for block, threshold in ((1, 8.0), (2, 5.0), (4, 8.0), (3, 12.0)):
        assert quality.textured_share(image, threshold, block) == pytest.approx(
            _reference_share(image, threshold, block), abs=1e-12)
    grey = image[..., 1]
    assert quality.textured_share(grey, 8.0, 4) == pytest.approx(_reference_share(grey, 8.0, 4), abs=1e-12)


@pytest.mark.parametrize("value", [0, 1, 100, 254, 255])
def test_constant_images_have_no_texture(value):
    # Black (a capped lens), saturated white, any flat image.
    for shape in ((128, 256, 3), (64, 128, 3), (37, 53)):
        assert quality.textured_share(np.full(shape, value, np.uint8)) == 0.0


def test_checkerboard_and_ramps():
    y, x = np.mgrid[:128, :256]
    board = (((y // 8) + (x // 8)) % 2 * 255).astype(np.uint8)  # 8 px squares = 2 blocks of 4
    assert quality.textured_share(board) == 1.0
    low = (((y // 8) + (x // 8)) % 2 * 10 + 100).astype(np.uint8)  # 10 grey levels: gradient 5 < 8
    assert quality.textured_share(low) == 0.0
    # A horizontal ramp of g grey levels per pixel has a gradient of 4 g per 4 x 4 block.
    assert quality.textured_share((x * 3.0).clip(0, 255)[:, :80]) == 1.0  # 12 per block
    assert quality.textured_share((x * 1.0).clip(0, 255)[:, :200]) == 0.0  # 4 per block


def test_noise_of_low_amplitude_stays_below_the_threshold_and_texture_above():
    rng = np.random.default_rng(0)
    for sigma in (1.0, 3.0, 6.0, 10.0):
        noise = np.clip(rng.normal(30, sigma, (128, 256, 3)), 0, 255).astype(np.uint8)
        assert quality.textured_share(noise) < SETTINGS.min_textured_share / 5, sigma
    # Dark texture (a night image: contrast of about 40 grey levels at a mean of 20) passes.
    coarse = rng.uniform(0, 40, (128 // 6 + 1, 256 // 6 + 1))
    dark = np.kron(coarse, np.ones((6, 6)))[:128, :256].astype(np.uint8)
    assert quality.textured_share(dark) > 4 * SETTINGS.min_textured_share


def test_verdicts():
    s = quality.QualitySettings(min_textured_share=0.1, min_usable_frame_share=0.5, max_vo_fallback_share=0.5)
    usable, reason = quality.texture_verdict(np.array([0.3, 0.0, 0.2, 0.05]), s)
    assert usable.tolist() == [True, False, True, False] and reason is None  # half usable: kept
    usable, reason = quality.texture_verdict(np.array([0.3, 0.0, 0.0, 0.05]), s)
    assert reason.startswith("3 of 4 frames have too little texture")
    assert quality.fallback_verdict(None, s) == (None, None)
    share, reason = quality.fallback_verdict(np.array([True, False, True, True]), s)
    assert share == 0.75 and "3 of 4 steps" in reason
    assert quality.fallback_verdict(np.array([True, False]), s) == (0.5, None)
    assert quality.frame_ranges(np.array([3, 4, 5, 9, 12, 13])) == "3-5, 9, 12-13"


def test_settings_from_the_pairs_config():
    config = get_config()
    assert quality.QualitySettings.from_config(config.quality) == quality.QualitySettings()
    assert quality.QualitySettings.from_config(None) == quality.QualitySettings()
    with pytest.raises(ValueError, match="unknown quality config keys.*min_share"):
        quality.QualitySettings.from_config({"min_share": 0.1})
    with pytest.raises(ValueError, match="min_textured_share"):
        quality.QualitySettings(min_textured_share=1.5)
    with pytest.raises(ValueError, match="block_size"):
        quality.QualitySettings(block_size=0)


def test_data_quality_command_prints_the_figures(tmp_path):
    import json
    import pathlib
    import subprocess
    import sys

    from training_data import write_plane_dataset

    write_plane_dataset(tmp_path / "plane", num_experiences=2, num_frames=4, height=32, width=64)
    repo = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "experiments.data_quality", f"--data={tmp_path / 'plane'}",
                          f"--json={tmp_path / 'q.json'}"], cwd=repo, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "exp_00: textured share min" in out.stdout and "lowest frame: exp_" in out.stdout
    record = json.loads((tmp_path / "q.json").read_text())
    assert record["settings"]["min_textured_share"] == 0.05
    assert record["experiences"]["exp_01"]["usable_frames"] == 4
