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


def _plane_disparity(normal, offset, height=32, width=64):
    """Disparity of the plane n · X = offset (camera frame) at every pixel, by ray–plane intersection."""
    v, u = np.mgrid[:height, :width].astype(np.float64)
    ray = np.stack([(u - CU) / FU, (v - CV) / FV, np.ones_like(u)], axis=-1)
    z = offset / (ray @ np.asarray(normal, np.float64))  # the ray's z is 1, so its scale is the depth
    return (FU * BASELINE / z).astype(np.float32)


def test_surface_normals_of_a_tilted_plane_and_none_across_a_depth_edge():
    from selfsup_jax.training.relight import surface_normals

    n = np.array([0.4, -0.5, -1.0]) / np.linalg.norm([0.4, -0.5, -1.0])  # facing the camera, tilted
    disparity = _plane_disparity(n, -5.0)
    normal, known = surface_normals(disparity, FU, FV, CU, CV, BASELINE)
    interior = known[6:-6, 6:-6]
    assert interior.all()
    np.testing.assert_allclose(normal[6:-6, 6:-6], np.broadcast_to(n, normal[6:-6, 6:-6].shape), atol=2e-3)
    # A wall 3 m away whose right half is 6 m away: no normal spans the edge, each side is the wall's.
    wall = np.full((32, 64), FU * BASELINE / 3.0, np.float32)
    wall[:, 32:] = FU * BASELINE / 6.0
    wall[:4] = np.nan
    normal, known = surface_normals(wall, FU, FV, CU, CV, BASELINE)
    assert not known[:, 30:34].any() and not known[:4].any()
    np.testing.assert_allclose(normal[10:20, 8:26], np.broadcast_to([0, 0, -1.0], (10, 18, 3)), atol=1e-5)
    np.testing.assert_allclose(normal[10:20, 40:56], np.broadcast_to([0, 0, -1.0], (10, 16, 3)), atol=1e-5)


def test_headlight_incidence_follows_lamberts_cosine():
    # Two walls 3 m ahead at the image centre: the left facing the camera, the right turned by 60°
    # about the vertical; with the incidence term the right one gets cos of its incidence angle.
    left = _plane_disparity([0.0, 0.0, -1.0], -3.0)
    tilt = np.radians(60.0)
    n_right = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    # The plane through the point (0.2, 0, 3) with that normal.
    right = _plane_disparity(n_right, float(n_right @ [0.2, 0.0, 3.0]))
    disparity = np.where(np.arange(64)[None, :] < 32, left, right)
    image = np.full((32, 64, 3), 200, np.uint8)
    # Bright enough that 8-bit rounding stays well under 1 % of the level.
    plain = _noiseless(headlight=(2.0, 2.0))(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    lit = _noiseless(headlight=(2.0, 2.0), incidence=True)(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    ratio = _DECODE(lit[..., 0].astype(np.float64)) / _DECODE(plain[..., 0].astype(np.float64))
    v, u = 15, np.array([20, 44])
    ray = np.stack([(u - CU) / FU, np.full(2, (v - CV) / FV), np.ones(2)], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    expected = [-(ray[0] @ [0.0, 0.0, -1.0]), -(ray[1] @ n_right)]
    np.testing.assert_allclose(ratio[v, u], expected, rtol=0.02)


def test_reshading_by_a_light_from_straight_above():
    # Ground plane below the camera (lower half) and a fronto-parallel wall (upper half); a light at
    # 90° elevation lights the ground fully and the wall not at all.
    ground = _plane_disparity([0.0, -1.0, 0.0], -1.5)  # y = 1.5 m below (camera y points down)
    wall = np.full((32, 64), FU * BASELINE / 8.0, np.float32)
    rows = np.arange(32)[:, None]
    disparity = np.where(rows >= 22, ground, wall)
    disparity = np.where(rows >= 22, np.maximum(disparity, 1e-3), disparity).astype(np.float32)
    image = np.full((32, 64, 3), 150, np.uint8)
    kw = dict(headlight=(1e-9, 1e-9), ambient=(0.5, 0.5), shading_elevation_deg=(90.0, 90.0))
    flat = _noiseless(**kw)(image, disparity, FU, FV, CU, CV, BASELINE, np.random.default_rng(0))
    shaded = _noiseless(shading=(0.5, 0.5), **kw)(image, disparity, FU, FV, CU, CV, BASELINE,
                                                  np.random.default_rng(0))
    from selfsup_jax.training.relight import surface_normals
    _, known = surface_normals(disparity, FU, FV, CU, CV, BASELINE)
    share = known[22:].sum() / known.sum()  # mean of the Lambert term: 1 on the ground, 0 on the wall
    ratio = _DECODE(shaded[..., 1].astype(np.float64)) / _DECODE(flat[..., 1].astype(np.float64))
    assert ratio[10, 20] == pytest.approx(0.5, rel=0.03)  # (1 - a) on the wall
    assert ratio[28, 20] == pytest.approx(0.5 + 0.5 / share, rel=0.03)  # (1 - a) + a / mean on the ground
    with pytest.raises(ValueError, match="shading"):
        NightRelight(shading=(0.0, 1.5))


def test_the_training_config_sets_the_night_model():
    from selfsup_jax.training.train import _night_model

    assert _night_model({}) == NightRelight()
    model = _night_model({"relight_incidence": True, "relight_shading": 0.6})
    assert model.incidence and model.shading == (0.0, 0.6)
    with pytest.raises(ValueError, match="train.relight_shading"):
        _night_model({"relight_shading": 2.0})
