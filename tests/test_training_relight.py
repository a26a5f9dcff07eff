"""Night re-lighting of a day image from its disparity: inverse-square headlight, ambient, noise."""

import numpy as np
import pytest

from selfsup_jax.training.relight import NightRelight

FU, FV, CU, CV, BASELINE = 100.0, 100.0, 31.5, 15.5, 0.5
_DECODE = lambda x: np.where(x / 255.0 <= 0.04045, x / 255.0 / 12.92, ((x / 255.0 + 0.055) / 1.055) ** 2.4)


def _noiseless(**kw):
    base = dict(ambient=(1e-6, 1e-6), headlight=(0.2, 0.2), pitch_deg=(0.0, 0.0), inner_deg=(30.0, 30.0),
                outer_deg=(40.0, 40.0), sky=(0.0, 0.0), max_exposure=(1.0, 1.0), max_exposure_time=(1.0, 1.0),
                read_noise=(1e-9, 1e-9), full_well=(1e12, 1e12))
    return NightRelight(**(base | kw))


def test_the_headlight_falls_off_with_the_square_of_the_distance():
    # A grey wall on the optical axis; the left half 2 m away, the right half 4 m (by disparity).
    image = np.full((32, 64, 3), 200, np.uint8)
    disparity = np.full((32, 64), FU * BASELINE / 2.0, np.float32)
    disparity[:, 32:] = FU * BASELINE / 4.0
    out = _noiseless()(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    linear = _DECODE(out[..., 0].astype(np.float64))
    near, far = linear[15:17, 28:31].mean(), linear[15:17, 33:36].mean()
    # Rays a few pixels off the axis: distance = z · |ray|; the expected ratio from the same geometry.
    ray = lambda u: np.sqrt(1 + ((u - CU) / FU) ** 2 + ((15.5 - CV) / FV) ** 2)
    expected = (np.mean([(4.0 * ray(u)) ** 2 for u in (33, 34, 35)])
                / np.mean([(2.0 * ray(u)) ** 2 for u in (28, 29, 30)]))
    assert near / far == pytest.approx(expected, rel=0.05)
    # Exposure 1, headlight 0.2 at 1 m: at 2 m the day level × 0.2 / 4 (warm red channel = 1).
    assert near == pytest.approx(_DECODE(200.0) * 0.2 / (4.0 * ray(29) ** 2), rel=0.05)


def test_no_headlight_without_disparity_and_outside_the_cone():
    image = np.full((32, 64, 3), 180, np.uint8)
    disparity = np.full((32, 64), 25.0, np.float32)
    disparity[:, :8] = np.nan  # the border stereo cannot match
    relight = _noiseless(ambient=(0.01, 0.01), inner_deg=(5.0, 5.0), outer_deg=(10.0, 10.0))
    out = relight(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    linear = _DECODE(out[..., 0].astype(np.float64))
    ambient_only = _DECODE(180.0) * 0.01
    assert linear[:, :8].mean() == pytest.approx(ambient_only, rel=0.1)
    assert linear[0, 20] == pytest.approx(ambient_only, rel=0.1)  # ~20° off the axis: outside the cone
    assert linear[16, 32] > 5 * ambient_only  # on the axis, 2 m away


def test_defaults_make_a_dark_noisy_image_and_are_reproducible():
    rng = np.random.default_rng(1)
    image = rng.integers(60, 200, (32, 64, 3)).astype(np.uint8)
    disparity = np.full((32, 64), 10.0, np.float32)
    a = NightRelight()(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(5))
    b = NightRelight()(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(5))
    c = NightRelight()(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(6))
    assert a.dtype == np.uint8 and a.shape == image.shape
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.mean() < 0.8 * image.mean()
    with pytest.raises(ValueError, match="uint8"):
        NightRelight()(image.astype(np.float32), disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    with pytest.raises(ValueError, match="disparity"):
        NightRelight()(image, disparity[:10], FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
