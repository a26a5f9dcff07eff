"""SGBM disparity: accuracy on Middlebury, invalid handling, parameters, and the on-disk cache."""

import cv2
import numpy as np
import pytest

from selfsup_jax.data import (DatasetWriter, DisparityCache, DisparityParams, StereoCalibration,
                              compute_disparity, experience_disparity, load_dataset,
                              params_for_width)
from selfsup_jax.data import disparity as disparity_module
from selfsup_jax.data.experience import DataError, read_image

H, W, SHIFT = 48, 96, 7


def _shifted_pair(seed=0, shift=SHIFT):
    """Textured pair with left[v, u] == right[v, u - shift] (constant disparity `shift`)."""
    rng = np.random.default_rng(seed)
    wide = cv2.GaussianBlur(rng.integers(0, 256, (H, W + shift), dtype=np.uint8), (3, 3), 0.8)
    left = np.repeat(wide[:, :W, None], 3, axis=2)
    right = np.repeat(wide[:, shift:, None], 3, axis=2)
    return left, right


def _calib(fu=100.0, baseline=0.5):
    return StereoCalibration(fu=fu, fv=fu, cu=W / 2, cv=H / 2, baseline=baseline, width=W, height=H)


def test_constant_shift_is_recovered_and_left_border_invalid():
    left, right = _shifted_pair()
    params = DisparityParams(num_disparities=16)
    d = compute_disparity(left, right, params)
    assert d.dtype == np.float32 and d.shape == (H, W)
    interior = d[5:-5, 20:-5]
    assert np.mean(np.abs(interior - SHIFT) < 0.25) > 0.95
    # No right pixel matches the leftmost columns for the full search range: reported invalid.
    assert np.all(np.isnan(d[:, :params.num_disparities - 1]))
    # Colour input is converted to grey: the grey pair gives the same map.
    np.testing.assert_array_equal(d, compute_disparity(left[..., 0], right[..., 0], params))


def test_depth_range_invalidates():
    left, right = _shifted_pair()
    params = DisparityParams(num_disparities=16)
    # depth = fu b / d = 100 * 0.5 / 7 = 7.1 m: valid by default, outside [0.1, 5] m.
    d = compute_disparity(left, right, params, calibration=_calib())
    assert np.nanmedian(d) == pytest.approx(SHIFT, abs=0.1)
    assert np.all(np.isnan(compute_disparity(left, right, params, calibration=_calib(),
                                             max_depth=5.0)))
    near = compute_disparity(left, right, params, calibration=_calib(fu=0.001, baseline=0.1))
    assert np.all(np.isnan(near))  # depth 1.4e-5 m < min_depth


def test_params_scale_with_width_and_validate():
    assert params_for_width(512) == DisparityParams()
    assert DisparityParams() == DisparityParams(0, 48, 5, 30, 20, 200, 800, 200, 1)
    for width, expected in ((512, 48), (741, 64), (752, 64), (1241, 112), (1024, 96), (100, 16)):
        params = params_for_width(width)
        assert params.num_disparities == expected
        assert abs(params.num_disparities - 48 * width / 512) <= 8 or expected == 16
    assert params_for_width(741, block_size=7).block_size == 7
    with pytest.raises(ValueError, match="'num_disparities'"):
        DisparityParams(num_disparities=50)
    with pytest.raises(ValueError, match="'block_size'"):
        DisparityParams(block_size=4)
    with pytest.raises(ValueError, match="'mode'"):
        DisparityParams(mode="fast")
    with pytest.raises(ValueError, match="'min_depth'"):
        DisparityParams(min_depth=10.0, max_depth=1.0)


def test_bad_pairs_are_rejected():
    left, right = _shifted_pair()
    with pytest.raises(DataError, match="sizes differ"):
        compute_disparity(left, right[:, :-1])
    with pytest.raises(DataError, match="uint8"):
        compute_disparity(left.astype(np.float32), right.astype(np.float32))
    with pytest.raises(DataError, match="is for 48x96|is for 96x48"):
        compute_disparity(left, right, calibration=StereoCalibration(
            fu=1.0, fv=1.0, cu=1.0, cv=1.0, baseline=1.0, width=48, height=96))


def test_middlebury_motorcycle_accuracy(shared_data):
    root = shared_data / "middlebury_motorcycle"
    left = read_image(root / "motorcycle_left.png")
    right = read_image(root / "motorcycle_right.png")
    truth = np.load(root / "motorcycle_disp.npz")["arr_0"]
    # 741 px wide: numDisparities 48 * 741 / 512 -> 64, enough for the scene's ~60 px maximum.
    params = params_for_width(left.shape[1])
    d = compute_disparity(left, right, params)
    known = np.isfinite(truth)
    both = known & np.isfinite(d)
    coverage = both.sum() / known.sum()
    error = np.median(np.abs(d[both] - truth[both]))
    assert coverage >= 0.80, coverage
    assert error <= 0.5, error


def test_cache_hits_and_keys(tmp_path):
    left, right = _shifted_pair()
    cache = DisparityCache(tmp_path / "cache", params=DisparityParams(num_disparities=16))
    first = cache.get(left, right)
    assert (cache.computes, cache.hits) == (1, 0)
    second = cache.get(left.copy(), right.copy())
    assert (cache.computes, cache.hits) == (1, 1)
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first, compute_disparity(left, right, cache.params))
    files = list((tmp_path / "cache").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"  # no temporary file left behind

    key = cache.key(left, right)
    other_params = DisparityParams(num_disparities=32)
    assert cache.key(left, right, params=other_params) != key
    assert cache.key(left, right, calibration=_calib()) != key
    assert cache.key(right, left) != key
    touched = left.copy()
    touched[0, 0, 0] ^= 1
    assert cache.key(touched, right) != key
    cache.get(left, right, params=other_params)
    assert cache.computes == 2

    # A damaged entry is recomputed and replaced, not returned.
    cache.path(key).write_bytes(b"not an npz file")
    np.testing.assert_array_equal(cache.get(left, right), first)
    assert cache.computes == 3 and cache.discarded == 1
    with np.load(cache.path(key)) as entry:
        assert np.array_equal(entry["disparity"], first, equal_nan=True)


def test_experience_disparity_and_default_directory(tmp_path, monkeypatch):
    left, right = _shifted_pair()
    for name in ("a", "b"):
        with DatasetWriter(tmp_path / name) as writer:
            with writer.experience(f"exp_{name}", _calib()) as ew:
                ew.add_frame(left, right, 0.0)
    monkeypatch.setenv("SELFSUP_JAX_CACHE", str(tmp_path / "env_cache"))
    assert disparity_module.default_cache_dir() == tmp_path / "env_cache" / "disparity"
    cache = DisparityCache()
    assert cache.directory == tmp_path / "env_cache" / "disparity"
    d_a = experience_disparity(load_dataset(tmp_path / "a")[0], 0, cache)
    # Same pixels under other file names and another dataset: served from the cache.
    d_b = experience_disparity(load_dataset(tmp_path / "b")[0], 0, cache)
    assert (cache.computes, cache.hits) == (1, 1)
    np.testing.assert_array_equal(d_a, d_b)
    np.testing.assert_array_equal(d_a, compute_disparity(left, right, calibration=_calib()))
    monkeypatch.delenv("SELFSUP_JAX_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert disparity_module.default_cache_dir() == tmp_path / "home" / ".cache" / "selfsup_jax" / "disparity"
