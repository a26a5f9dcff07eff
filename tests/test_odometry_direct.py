"""Direct photometric pose refinement: Jacobians, pose recovery, and disparity refinement."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.geometry import se3
from selfsup_jax.geometry.stereo import StereoCamera
from selfsup_jax.odometry import DirectParams, align_direct, fill_pixels, select_pixels
from selfsup_jax.odometry.direct import _stereo_photometric, stereo_scale

# A small rectified rig (pixel centres at integers).
_FU, _CU, _CV, _B, _W, _H = 64.0, 63.5, 31.5, 0.24, 128, 64
_CAMERA = StereoCamera(*(jnp.float32(x) for x in (_FU, _FU, _CU, _CV, _B)))


def _pose(yaw_deg, pitch_deg, t):
    """T_ts: rotation about the camera y axis (yaw), then x (pitch), and translation t."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    c, s = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx
    T[:3, 3] = t
    return T


def _texture(a, b, seed):
    """Smooth random intensity of in-plane coordinates (metres), 128 ± 80 grey levels."""
    rng = np.random.default_rng(seed)
    value = np.zeros_like(a)
    for _ in range(12):
        fa, fb = rng.uniform(-3.0, 3.0, 2)
        value += np.sin(fa * a + fb * b + rng.uniform(0, 2 * np.pi))
    return 128.0 + 80.0 * value / 12 ** 0.5 * 0.5


def _render(T_cam_world):
    """Image and depth of a camera in a scene of a textured ground plane (y = 1.2) and wall (z = 14).

    The world frame is the source left camera (x right, y down, z forward).
    """
    u, v = np.meshgrid(np.arange(_W, dtype=float), np.arange(_H, dtype=float))
    rays = np.stack([(u - _CU) / _FU, (v - _CV) / _FU, np.ones_like(u)], -1)
    C, r = T_cam_world[:3, :3], T_cam_world[:3, 3]
    origin = -C.T @ r
    direction = rays @ C  # rows: C^T ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(direction[..., 1] > 1e-6, (1.2 - origin[1]) / direction[..., 1], np.inf)
        t_wall = np.where(direction[..., 2] > 1e-6, (14.0 - origin[2]) / direction[..., 2], np.inf)
    t = np.minimum(t_ground, t_wall)
    point = origin + t[..., None] * direction
    ground = t_ground <= t_wall
    image = np.where(ground, _texture(point[..., 0], point[..., 2], 1), _texture(point[..., 0], point[..., 1], 2))
    depth = t * 1.0  # rays have unit camera z
    return image.astype(np.float32), depth


def _right_of(T_cam_world):
    T = np.eye(4)
    T[0, 3] = -_B  # right camera: x_right = x_left − b
    return T @ T_cam_world


def _stereo_frames(T_ts):
    source = tuple(_render(T)[0] for T in (np.eye(4), _right_of(np.eye(4))))
    target = tuple(_render(T)[0] for T in (T_ts, _right_of(T_ts)))
    _, depth = _render(np.eye(4))
    return source, target, _FU * _B / depth


def _errors(T, T_true):
    diff = np.linalg.inv(T) @ T_true
    angle = np.degrees(np.arccos(np.clip((np.trace(diff[:3, :3]) - 1) / 2, -1, 1)))
    return angle, np.linalg.norm(diff[:3, 3])


def test_photometric_jacobians_match_finite_differences():
    # Intensities linear in (u, v) make bilinear sampling and central-difference gradients exact, so
    # the analytic chain rule must equal finite differences of the residuals.
    u, v = np.meshgrid(np.arange(_W, dtype=np.float32), np.arange(_H, dtype=np.float32))
    images = jnp.asarray(np.stack([0.7 * u + 0.3 * v, 0.5 * u - 0.9 * v + 40, -0.4 * u + 0.6 * v + 90]))
    gv, gu = np.gradient(np.asarray(images), axis=(1, 2))
    stack = jnp.asarray(np.stack([np.asarray(images), gu, gv], axis=-1))
    rng = np.random.default_rng(0)
    uv = jnp.asarray(np.stack([rng.uniform(30, 100, 20), rng.uniform(15, 50, 20)], 1), jnp.float32)
    disparity = jnp.asarray(rng.uniform(3.0, 9.0, 20), jnp.float32)
    reference = jnp.asarray(rng.uniform(0, 100, 20), jnp.float32)
    T = jnp.asarray(_pose(1.0, -0.5, [0.05, 0.02, -0.6]), jnp.float32)
    ab = jnp.asarray([[0.05, 2.0], [-0.03, 1.0], [0.02, -3.0]], jnp.float32)

    def residual(xi, ab_flat, d):
        r, _, _, _ = _stereo_photometric(se3.exp(xi) @ T, ab_flat.reshape(3, 2), d, uv, reference, stack, _CAMERA,
                                         1.0)
        return r

    _, J_g, J_d, inside = _stereo_photometric(T, ab, disparity, uv, reference, stack, _CAMERA, 1.0)
    eps = 1e-3  # float32: residuals are exactly linear in (u, v), so only the geometry curves
    xi0 = jnp.zeros(6, jnp.float32)
    numeric = []
    for i in range(12):
        e = jnp.zeros(12, jnp.float32).at[i].set(eps)
        plus = residual(xi0 + e[:6], ab.ravel() + e[6:], disparity)
        minus = residual(xi0 - e[:6], ab.ravel() - e[6:], disparity)
        numeric.append((plus - minus) / (2 * eps))
    numeric = jnp.stack(numeric, -1)
    numeric_d = (residual(xi0, ab.ravel(), disparity + eps) - residual(xi0, ab.ravel(), disparity - eps)) / (2 * eps)
    assert np.asarray(inside).all()
    scale = np.abs(np.asarray(numeric)).max()
    np.testing.assert_allclose(np.asarray(J_g), np.asarray(numeric), rtol=1e-2, atol=2e-3 * scale)
    np.testing.assert_allclose(np.asarray(J_d), np.asarray(numeric_d), rtol=1e-2, atol=2e-3 * scale)
    assert scale > 1.0  # the check is not vacuous

    # The pose-only stages' form, the target left image alone: its residuals, and its Jacobian w.r.t.
    # (ξ, a_1, b_1), against the same finite differences.
    r_left, J_left, J_d_left, inside_left = _stereo_photometric(T, ab, disparity, uv, reference, stack[1:2], _CAMERA,
                                                                1.0, (1,))
    np.testing.assert_allclose(np.asarray(r_left[:, 0]), np.asarray(residual(xi0, ab.ravel(), disparity)[:, 1]),
                               atol=1e-3)
    assert J_left.shape == (20, 1, 8) and np.asarray(inside_left).all()
    expected = np.asarray(numeric)[:, 1][:, [0, 1, 2, 3, 4, 5, 8, 9]]
    np.testing.assert_allclose(np.asarray(J_left[:, 0]), expected, rtol=1e-2, atol=2e-3 * scale)
    np.testing.assert_allclose(np.asarray(J_d_left[:, 0]), np.asarray(numeric_d)[:, 1], rtol=1e-2, atol=2e-3 * scale)


def test_align_direct_recovers_the_pose_from_a_perturbed_start():
    T_true = _pose(1.5, 0.3, [0.06, -0.01, -0.8])
    source, target, disparity = _stereo_frames(T_true)
    start = _pose(-0.6, 0.4, [0.1, 0.03, -0.05]) @ T_true
    uvd = select_pixels(source[0], disparity, _CAMERA)
    assert len(uvd) > 500
    result = align_direct(start, source, target, uvd, _CAMERA)
    angle, translation = _errors(result.T_ts, T_true)
    start_angle, start_translation = _errors(start, T_true)
    assert start_angle > 0.5 and start_translation > 0.09
    assert angle < 0.05 and translation < 0.01
    assert result.improved and result.cost_end < 0.2 * result.cost_start


def test_disparity_refinement_removes_the_scale_bias_of_biased_disparities():
    T_true = _pose(0.5, 0.0, [0.0, 0.0, -1.0])
    source, target, disparity = _stereo_frames(T_true)
    biased = disparity - 0.4  # stereo matching that underestimates every disparity
    uvd = select_pixels(source[0], biased, _CAMERA)
    # The rescale would fit the slope of these biased stereo disparities; this test is of the refinement.
    fixed = align_direct(T_true, source, target, uvd, _CAMERA, DirectParams(refine_depth=False, rescale=False))
    refined = align_direct(T_true, source, target, uvd, _CAMERA, DirectParams(refine_depth=True, rescale=False))
    scale = lambda r: np.linalg.norm(r.T_ts[:3, 3]) / np.linalg.norm(T_true[:3, 3])
    # Depths too large (by 6 % on the road, 50 % on the wall) make the fixed-disparity alignment
    # overestimate the translation; the disparity prior keeps a little of the bias after refinement.
    assert abs(scale(fixed) - 1) > 0.2
    assert abs(scale(refined) - 1) < 0.1 * abs(scale(fixed) - 1)
    assert _errors(refined.T_ts, T_true)[0] < 0.05
    # The refined disparities move back towards the truth.
    truth = disparity[uvd[:, 1].astype(int), uvd[:, 0].astype(int)]
    assert np.median(np.abs(refined.disparity - truth)) < 0.5 * np.median(np.abs(uvd[:, 2] - truth))
    np.testing.assert_array_equal(fixed.disparity, uvd[:, 2])


@pytest.mark.parametrize("seed", [0, 1])
def test_rescale_undoes_part_of_the_translation_shrinkage_from_noisy_disparities(seed):
    T_true = _pose(0.5, 0.0, [0.0, 0.0, -1.0])
    source, target, disparity = _stereo_frames(T_true)
    rng = np.random.default_rng(seed)
    # Zero-mean noise (truncated at 2 σ, so no disparity turns negative) in the stereo disparities.
    noisy = disparity + np.clip(0.4 * rng.standard_normal(disparity.shape), -0.8, 0.8).astype(np.float32)
    uvd = select_pixels(source[0], noisy, _CAMERA)
    scale = lambda r: np.linalg.norm(r.T_ts[:3, 3]) / np.linalg.norm(T_true[:3, 3])
    fixed = align_direct(T_true, source, target, uvd, _CAMERA, DirectParams(refine_depth=False, rescale=False))
    rescaled = align_direct(T_true, source, target, uvd, _CAMERA, DirectParams(refine_depth=False))
    # Errors in the variables: noisy depths shrink the fitted translation.
    assert scale(fixed) < 0.93
    assert abs(scale(rescaled) - 1) < 0.7 * abs(scale(fixed) - 1)
    assert rescaled.scale_correction == pytest.approx(scale(fixed) / scale(rescaled), rel=1e-6)
    np.testing.assert_allclose(rescaled.T_ts[:3, :3], fixed.T_ts[:3, :3], atol=1e-9)  # rotation untouched
    # With noise-free images the disparity refinement already removes most of the shrinkage; the
    # rescale after it does not make the scale worse.
    refined = align_direct(T_true, source, target, uvd, _CAMERA, DirectParams(rescale=False))
    both = align_direct(T_true, source, target, uvd, _CAMERA)
    assert abs(scale(refined) - 1) < 0.05
    assert abs(scale(both) - 1) <= abs(scale(refined) - 1) + 0.005


def test_stereo_scale_is_not_attenuated_by_stereo_noise_and_ignores_outliers():
    rng = np.random.default_rng(3)
    c = 0.97
    truth = rng.uniform(1.0, 12.0, 4000)
    motion = truth / c + 0.02 * rng.standard_normal(4000)  # precise
    stereo = truth + 1.0 * rng.standard_normal(4000)  # noisy, as stereo at night
    stereo[:400] = rng.uniform(0.5, 20.0, 400)  # 10 % gross mismatches
    keep = stereo > 0
    assert stereo_scale(stereo[keep], motion[keep]) == pytest.approx(c, abs=0.01)
    # The reverse fit, motion on stereo (noise in the regressor), is attenuated: its slope is far
    # from 1 / c.
    good = slice(400, None)
    reverse = np.sum(stereo[good] * motion[good]) / np.sum(stereo[good] ** 2)
    assert abs(reverse * c - 1) > 0.01
    assert np.isnan(stereo_scale(np.zeros(0), np.zeros(0)))


def test_align_direct_keeps_the_start_without_enough_pixels():
    T = _pose(1.0, 0.0, [0.0, 0.0, -1.0])
    flat = np.full((_H, _W), 100.0, np.float32)
    disparity = np.full((_H, _W), 5.0, np.float32)
    uvd = select_pixels(flat, disparity, _CAMERA)
    assert len(uvd) == 0  # no gradient anywhere
    result = align_direct(T, (flat, flat), (flat, flat), uvd, _CAMERA)
    np.testing.assert_array_equal(result.T_ts, T)
    assert not result.improved


def test_select_pixels_skips_depth_edges():
    source, _, disparity = _stereo_frames(np.eye(4))
    stepped = disparity.copy()
    stepped[:, 64:] += 3.0  # a depth edge between columns 63 and 64
    keep_all = select_pixels(source[0], stepped, _CAMERA, DirectParams(max_disparity_step=0))
    skip = select_pixels(source[0], stepped, _CAMERA, DirectParams(max_disparity_step=1.0))
    columns = lambda uvd: set(uvd[:, 0].astype(int).tolist())
    assert {63, 64} & columns(keep_all)
    assert not {63, 64} & columns(skip)
    assert len(skip) > 0.8 * len(keep_all)  # smooth ground and wall stay


def test_select_pixels_respects_validity_border_and_budget():
    source, _, disparity = _stereo_frames(np.eye(4))
    disparity = disparity.copy()
    disparity[:, :40] = np.nan
    params = DirectParams(max_pixels=300)
    uvd = select_pixels(source[0], disparity, _CAMERA, params)
    assert len(uvd) == 300
    assert (uvd[:, 0] >= 40).all() and (uvd[:, 0] < _W - params.border).all()
    assert (uvd[:, 1] >= params.border).all() and (uvd[:, 1] < _H - params.border).all()
    np.testing.assert_allclose(uvd[:, 2], disparity[uvd[:, 1].astype(int), uvd[:, 0].astype(int)])


def _half_covered(disparity):
    """The disparity with only the bottom rows (the near ground) valid: 30 % coverage, as at night."""
    covered = np.full_like(disparity, np.nan)
    rows = int(0.3 * _H)
    covered[-rows:] = disparity[-rows:]
    return covered


def test_fill_pixels_match_the_true_disparity_where_stereo_left_none():
    source, _, disparity = _stereo_frames(np.eye(4))
    covered = _half_covered(disparity)
    uvd = fill_pixels(source[0].astype(np.uint8), source[1].astype(np.uint8), covered, _CAMERA)
    assert len(uvd) > 200
    u, v = uvd[:, 0].astype(int), uvd[:, 1].astype(int)
    assert np.isnan(covered[v, u]).all()  # only pixels without a stereo disparity
    # Against the disparity of the rendered depth (the wall at 14 m: 1.1 px, the far ground up to 3 px).
    error = uvd[:, 2] - disparity[v, u]
    assert np.median(np.abs(error)) < 0.1
    assert np.mean(np.abs(error) < 0.5) > 0.9
    assert len(np.unique(u + _W * v)) == len(uvd)
    assert (np.diff(u + _W * v) > 0).all()  # raster order


def test_fill_pixels_only_where_coverage_is_low_and_within_the_budget():
    source, _, disparity = _stereo_frames(np.eye(4))
    left, right = (x.astype(np.uint8) for x in source)
    covered = _half_covered(disparity)
    assert len(fill_pixels(left, right, disparity, _CAMERA)) == 0  # full coverage: nothing to fill
    mostly = disparity.copy()
    mostly[:int(0.4 * _H)] = np.nan  # 60 % covered, above the 0.5 threshold
    assert len(fill_pixels(left, right, mostly, _CAMERA)) == 0
    assert len(fill_pixels(left, right, mostly, _CAMERA, DirectParams(fill_below_coverage=0.7))) > 0
    assert len(fill_pixels(left, right, covered, _CAMERA, DirectParams(fill_pixels=0))) == 0
    budget = fill_pixels(left, right, covered, _CAMERA, DirectParams(fill_pixels=50))
    everything = fill_pixels(left, right, covered, _CAMERA, DirectParams(fill_pixels=100000))
    assert len(budget) == 50 and len(everything) > 50
    # The budget keeps those of largest gradient.
    gy, gx = np.gradient(cv2.GaussianBlur(left.astype(np.float32), (0, 0), DirectParams().blur))
    magnitude = lambda uvd: np.hypot(gx, gy)[uvd[:, 1].astype(int), uvd[:, 0].astype(int)]
    assert magnitude(budget).min() >= np.sort(magnitude(everything))[-50] - 1e-4


def test_filled_pixels_resolve_the_pose_that_the_near_ground_patch_leaves_ambiguous():
    T_true = _pose(1.0, 0.5, [0.05, -0.02, -0.8])
    source, target, disparity = _stereo_frames(T_true)
    covered = _half_covered(disparity)
    params = DirectParams(max_pixels=400, fill_pixels=600)
    uvd = select_pixels(source[0], covered, _CAMERA, params)
    filled = fill_pixels(source[0].astype(np.uint8), source[1].astype(np.uint8), covered, _CAMERA, params)
    assert len(uvd) == 400 and len(filled) > 200
    exact = filled.copy()
    exact[:, 2] = disparity[filled[:, 1].astype(int), filled[:, 0].astype(int)]
    start = _pose(-0.5, 0.3, [0.08, 0.03, -0.05]) @ T_true
    align = lambda pixels: align_direct(start, source, target, pixels, _CAMERA, params)
    ground, with_filled, with_exact = align(uvd), align(np.concatenate([uvd, filled])), align(np.concatenate([uvd, exact]))
    # The ground patch alone trades rotation against translation; the wall and the far ground fix it,
    # as well with the filled disparities as with those of the rendered depth.
    assert _errors(ground.T_ts, T_true)[0] > 0.3
    angle, translation = _errors(with_filled.T_ts, T_true)
    assert angle < 0.25 * _errors(ground.T_ts, T_true)[0] and translation < 0.025
    assert angle <= _errors(with_exact.T_ts, T_true)[0] + 0.02
    assert with_filled.improved and len(with_filled.disparity) == len(uvd) + len(filled)


@pytest.mark.parametrize("field, value", [("fill_pixels", -1), ("fill_below_coverage", 1.5), ("fill_window", 4),
                                          ("fill_max_disparity", 1), ("fill_uniqueness", 0.0),
                                          ("fill_min_gradient", -1.0), ("fill_lk_window", 2)])
def test_direct_params_reject_invalid_fill_settings(field, value):
    with pytest.raises(ValueError, match=field):
        DirectParams(**{field: value})


if __name__ == "__main__":
    pytest.main([__file__])
