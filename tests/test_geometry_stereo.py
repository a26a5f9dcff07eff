"""Stereo camera model: closed form, inverse, validity, batching, Middlebury metric depth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.data.calibration import StereoCalibration
from selfsup_jax.geometry import StereoCamera, points_to_stereo, stereo_to_points

CALIB = StereoCalibration(fu=388.4, fv=380.2, cu=253.5, cv=196.8, baseline=0.24, width=512, height=384)


def _random_points(rng, n):
    return np.stack(
        [rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 80.0, n)], axis=-1
    ).astype(np.float32)


def test_points_to_stereo_matches_pinhole_formula():
    p = _random_points(np.random.default_rng(0), 50).astype(np.float64)
    x, y, z = p.T
    expected = np.stack(
        [CALIB.fu * x / z + CALIB.cu, CALIB.fv * y / z + CALIB.cv, CALIB.fu * CALIB.baseline / z], -1
    )
    np.testing.assert_allclose(points_to_stereo(jnp.asarray(p, jnp.float32), CALIB), expected, rtol=1e-5)


def test_stereo_to_points_inverts_points_to_stereo():
    p = _random_points(np.random.default_rng(1), 200)
    points, valid = stereo_to_points(points_to_stereo(p, CALIB), CALIB)
    assert bool(jnp.all(valid))
    np.testing.assert_allclose(points, p, rtol=2e-5, atol=1e-5)
    # And the other way round, from image coordinates.
    uvd = np.stack([np.linspace(0, 511, 20), np.linspace(0, 383, 20), np.linspace(0.5, 40, 20)], -1)
    uvd = uvd.astype(np.float32)
    points, valid = stereo_to_points(uvd, CALIB)
    assert bool(jnp.all(valid))
    np.testing.assert_allclose(points_to_stereo(points, CALIB), uvd, rtol=1e-5, atol=1e-4)


def test_invalid_disparities_are_masked_and_finite():
    fb = CALIB.fu * CALIB.baseline
    d = np.array([10.0, 0.0, -3.0, np.inf, np.nan, fb / 0.05, fb / 500.0, fb / 0.1, fb / 400.0], np.float32)
    uvd = np.stack([np.full_like(d, 100.0), np.full_like(d, 50.0), d], -1)
    uvd[0, 0] = np.nan  # non-finite u invalidates a point with a good disparity
    uvd = np.concatenate([uvd, [[100.0, 50.0, 10.0]]]).astype(np.float32)
    points, valid = stereo_to_points(uvd, CALIB, min_depth=0.1, max_depth=400.0)
    # Rows 5 and 6 have depths 0.05 < min and 500 > max; rows 7 and 8 sit on the bounds, where
    # float32 rounding may go either way.
    assert not np.any(np.asarray(valid[:7]))
    assert bool(valid[9])
    assert np.all(np.isfinite(points))
    np.testing.assert_array_equal(np.asarray(points)[~np.asarray(valid)], 0.0)
    grad = jax.grad(lambda x: jnp.sum(stereo_to_points(x, CALIB)[0] ** 2))(jnp.asarray(uvd))
    assert np.all(np.isfinite(grad))
    assert np.all(np.asarray(grad)[~np.asarray(valid)] == 0.0)


def test_depth_range_bounds_are_respected():
    fb = CALIB.fu * CALIB.baseline
    depth = np.array([0.5, 1.0, 2.0, 9.0, 11.0])
    uvd = np.stack([np.full(5, 10.0), np.full(5, 20.0), fb / depth], -1).astype(np.float32)
    _, valid = stereo_to_points(uvd, CALIB, min_depth=0.9, max_depth=10.0)
    np.testing.assert_array_equal(valid, depth_ok := (depth >= 0.9) & (depth <= 10.0))
    assert depth_ok.sum() == 3


def test_stereo_camera_and_vmap():
    camera = StereoCamera.from_calibration(CALIB)
    p = _random_points(np.random.default_rng(2), 30)
    np.testing.assert_allclose(points_to_stereo(p, camera), points_to_stereo(p, CALIB), rtol=1e-6)

    # vmap over point batches.
    batch = np.stack([p, p * 1.5])
    out = jax.vmap(lambda q: points_to_stereo(q, camera))(batch)
    np.testing.assert_allclose(out[1], points_to_stereo(batch[1], CALIB), rtol=1e-6)

    # vmap over calibrations, traced through jit.
    scales = np.array([0.5, 1.0, 2.0], np.float32)
    cameras = StereoCamera(*(jnp.asarray(getattr(CALIB, n) * scales) for n in StereoCamera._fields))
    uvd = jax.jit(jax.vmap(points_to_stereo, in_axes=(None, 0)))(p, cameras)
    points, valid = jax.jit(jax.vmap(stereo_to_points, in_axes=(0, 0)))(uvd, cameras)
    for i, scale in enumerate(scales):
        scaled = StereoCalibration(
            fu=CALIB.fu * scale, fv=CALIB.fv * scale, cu=CALIB.cu * scale, cv=CALIB.cv * scale,
            baseline=CALIB.baseline * scale, width=2048, height=2048,
        )
        np.testing.assert_allclose(uvd[i], points_to_stereo(p, scaled), rtol=1e-5)
    np.testing.assert_allclose(points, np.broadcast_to(p, points.shape), rtol=2e-5, atol=1e-5)
    assert bool(jnp.all(valid))


def test_bad_calibration_object_is_a_clear_error():
    with pytest.raises(TypeError, match="fu, fv, cu, cv, baseline"):
        points_to_stereo(jnp.ones((2, 3)), object())


def _read_middlebury_calib(path):
    values = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, value = line.split()
            values[name] = float(value)
    return values


def test_middlebury_ground_truth_disparity_gives_metric_depth(shared_data):
    root = shared_data / "middlebury_motorcycle"
    values = _read_middlebury_calib(root / "calib.txt")
    disparity = np.load(root / "motorcycle_disp.npz")["arr_0"].astype(np.float64)
    height, width = disparity.shape
    calib = StereoCalibration(
        fu=values["f_px"], fv=values["f_px"], cu=values["cx_px"], cv=values["cy_px"],
        baseline=values["baseline_mm"] / 1000.0, width=width, height=height, source=str(root / "calib.txt"),
    )
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    # Middlebury disparities are relative to the principal-point offset doffs between the two cameras.
    uvd = np.stack([u, v, disparity + values["doffs_px"]], axis=-1)
    points, valid = stereo_to_points(jnp.asarray(uvd, jnp.float32), calib, min_depth=0.1, max_depth=400.0)
    points, valid = np.asarray(points, np.float64), np.asarray(valid)

    known = np.isfinite(disparity)
    np.testing.assert_array_equal(valid, known)
    # The data's own formula (calib.txt): depth_mm = f_px * baseline_mm / (disp + doffs_px).
    depth_mm = values["f_px"] * values["baseline_mm"] / (disparity[known] + values["doffs_px"])
    np.testing.assert_allclose(points[known, 2] * 1000.0, depth_mm, rtol=1e-5)
    np.testing.assert_allclose(
        points[known, 0], (u[known] - values["cx_px"]) * depth_mm / 1000.0 / values["f_px"], rtol=1e-4, atol=1e-5
    )
    lo, hi = np.percentile(points[known, 2], [1, 99])
    assert 2.1 <= lo < hi <= 5.0, (lo, hi)
