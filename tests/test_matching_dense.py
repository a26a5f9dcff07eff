"""Dense matching, the soft assignment's spread and validity mask, and the depth-edge rule.

References are NumPy computations of the formulas (one softmax over every target at once).
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax.features import descriptors, matching, sampling
from selfsup_jax.localization.localize import LocalizationSettings, keypoint_points


def _normalised(x):
    x = x - x.mean(-1, keepdims=True)
    return (x / x.std(-1, keepdims=True)).astype(np.float32)


def _grid(height, width, stride):
    rows = np.arange(height // stride) * stride + (stride - 1) / 2
    cols = np.arange(width // stride) * stride + (stride - 1) / 2
    u, v = np.meshgrid(cols, rows, indexing="xy")
    return np.stack([u, v], -1).reshape(-1, 2)


@pytest.mark.parametrize("stride", [1, 2])
def test_spread_and_mask_equal_the_dense_formula(stride):
    rng = np.random.default_rng(stride)
    height, width, channels = 8, 12, 6
    maps = (jnp.asarray(rng.normal(size=(height, width, channels)).astype(np.float32)),)
    src = _normalised(rng.normal(size=(5, channels)))
    valid = rng.random((height, width)) > 0.3
    targets = rng.uniform(0, 10, size=(5, 2)).astype(np.float32)
    temperature, cap = 0.05, 3.0
    uv, spread = matching.soft_assign_maps(jnp.asarray(src), maps, temperature, chunk_size=10, stride=stride,
                                           trg_valid=jnp.asarray(valid), targets=jnp.asarray(targets), cap=cap)
    # Reference: descriptors on the grid, a grid point valid when its whole cell is valid.
    coords = _grid(height, width, stride)
    desc = np.asarray(descriptors.sample_descriptors(maps, jnp.asarray(coords, jnp.float32)), np.float64)
    cell_ok = valid.reshape(height // stride, stride, width // stride, stride).all(axis=(1, 3)).reshape(-1)
    logits = src.astype(np.float64) @ desc.T / channels / temperature
    logits = np.where(cell_ok[None], logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    d2 = np.minimum(((coords[None] - targets[:, None]) ** 2).sum(-1), cap * cap)
    np.testing.assert_allclose(uv, p @ coords, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(spread, (p * d2).sum(-1), rtol=1e-4, atol=1e-3)


def test_spread_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    maps = (jnp.asarray(rng.normal(size=(6, 8, 4)).astype(np.float32)),)
    src = jnp.asarray(_normalised(rng.normal(size=(3, 4))))
    targets = jnp.asarray(rng.uniform(0, 7, size=(3, 2)).astype(np.float32))

    def f(x):
        return jnp.sum(matching.soft_assign_maps(src, (x,), 0.5, chunk_size=16, targets=targets, cap=4.0)[1])

    grad = jax.grad(f)(maps[0])
    direction = jnp.asarray(rng.normal(size=maps[0].shape).astype(np.float32))
    h = 1e-2
    numeric = (f(maps[0] + h * direction) - f(maps[0] - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(grad * direction), numeric, rtol=2e-2)


def test_peaked_assignment_at_the_target_has_no_spread():
    rng = np.random.default_rng(4)
    maps = (jnp.asarray(rng.normal(size=(8, 8, 32)).astype(np.float32)),)
    points = jnp.asarray([[2.0, 3.0], [6.0, 1.0]])
    src = descriptors.sample_descriptors(maps, points)
    _, spread = matching.soft_assign_maps(src, maps, 1e-3, targets=points, cap=5.0)
    np.testing.assert_allclose(spread, 0.0, atol=1e-4)
    _, off = matching.soft_assign_maps(src, maps, 1e-3, targets=points + 2.0, cap=5.0)
    np.testing.assert_allclose(off, 8.0, atol=1e-3)  # |(2, 2)|^2


def test_dense_match_finds_integer_points_and_respects_the_mask():
    rng = np.random.default_rng(5)
    height, width = 16, 24
    # Smooth maps, like a network's: the coarse grid (stride 2, between pixels) then sees the peak.
    smooth = lambda x: cv2.GaussianBlur(x, (0, 0), 1.2)
    maps = (jnp.asarray(smooth(rng.normal(size=(height, width, 16)).astype(np.float32))),
            jnp.asarray(smooth(rng.normal(size=(height // 2, width // 2, 16)).astype(np.float32))))
    truth = np.stack([rng.integers(0, width, 20), rng.integers(0, height, 20)], -1).astype(np.float32)
    src = descriptors.sample_descriptors(maps, jnp.asarray(truth))
    match = matching.dense_match(src, maps, temperature=1e-4, coarse_stride=2, radius=2)
    np.testing.assert_allclose(match.uv, truth, atol=1e-3)
    np.testing.assert_allclose(match.similarity, 1.0, atol=1e-4)
    assert bool(match.valid.all())
    # Masking the true pixel of the first point moves its match elsewhere; an all-invalid target
    # gives no match at all.
    valid = np.ones((height, width), bool)
    valid[int(truth[0, 1]), int(truth[0, 0])] = False
    masked = matching.dense_match(src, maps, 1e-4, 2, 2, trg_valid=jnp.asarray(valid))
    assert np.linalg.norm(np.asarray(masked.uv[0]) - truth[0]) > 0.5
    np.testing.assert_allclose(masked.uv[1:], truth[1:], atol=1e-3)
    none = matching.dense_match(src, maps, 1e-4, 2, 2, trg_valid=jnp.zeros((height, width), bool))
    assert not bool(none.valid.any())
    assert np.all(np.isfinite(np.asarray(none.uv)))


def test_dense_match_is_sub_pixel_between_two_equal_pixels():
    # A descriptor equally similar to two neighbouring pixels lands half-way between them.
    height, width = 8, 8
    base = np.random.default_rng(6).normal(size=(height, width, 8)).astype(np.float32)
    base[4, 5] = base[4, 4]
    maps = (jnp.asarray(base),)
    src = descriptors.sample_descriptors(maps, jnp.asarray([[4.0, 4.0]]))
    match = matching.dense_match(src, maps, temperature=1e-4, coarse_stride=1, radius=2)
    np.testing.assert_allclose(match.uv[0], [4.5, 4.0], atol=1e-3)


def test_cell_spread_and_the_depth_edge_rule():
    disparity = np.full((10, 10), 20.0, np.float32)
    disparity[:, 5:] = 5.0  # a depth edge between columns 4 and 5
    uv = jnp.asarray([[2.3, 4.0], [4.5, 4.0], [7.2, 4.0]])
    np.testing.assert_allclose(sampling.cell_spread(jnp.asarray(disparity), uv), [0.0, 15.0, 0.0])
    camera = dict(fu=100.0, fv=100.0, cu=5.0, cv=5.0, baseline=0.5)
    from selfsup_jax.geometry import StereoCamera

    calib = StereoCamera(**{k: jnp.float32(v) for k, v in camera.items()})
    _, plain = keypoint_points(uv, disparity, calib, LocalizationSettings())
    points, edged = keypoint_points(uv, disparity, calib, LocalizationSettings(depth_edge_px=1.0))
    assert plain.tolist() == [True, True, True]
    assert edged.tolist() == [True, False, True]
    np.testing.assert_allclose(points[0, 2], 100.0 * 0.5 / 20.0, rtol=1e-5)


def test_dense_match_prior_window_bounds_where_a_match_can_land():
    rng = np.random.default_rng(7)
    height, width = 16, 32
    base = cv2.GaussianBlur(rng.normal(size=(height, width, 16)).astype(np.float32), (0, 0), 1.0)
    # A decoy: the descriptor of (26, 8) copied, slightly perturbed, to (6, 8), 20 px to the left.
    base[8, 6] = base[8, 26] + 0.05 * rng.normal(size=16).astype(np.float32)
    maps = (jnp.asarray(base),)
    src = descriptors.sample_descriptors(maps, jnp.asarray([[26.0, 8.0]]))
    whole = matching.dense_match(src, maps, 1e-4, coarse_stride=1, radius=1)
    np.testing.assert_allclose(whole.uv[0], [26.0, 8.0], atol=1e-3)
    # With the window centred at (8, 8) and radius 5, the true point is out of reach: the decoy wins,
    # and no match ever lands outside the window (plus the fine step's radius).
    near = matching.dense_match(src, maps, 1e-4, coarse_stride=1, radius=1,
                                src_uv=jnp.asarray([[8.0, 8.0]]), search_radius=5.0)
    np.testing.assert_allclose(near.uv[0], [6.0, 8.0], atol=1e-2)
    many = descriptors.sample_descriptors(maps, jnp.asarray(rng.uniform(0, [31, 15], (40, 2)), jnp.float32))
    centres = jnp.asarray(rng.uniform(0, [31, 15], (40, 2)), jnp.float32)
    windowed = matching.dense_match(many, maps, 1e-4, 2, 2, src_uv=centres, search_radius=4.0)
    assert np.all(np.abs(np.asarray(windowed.uv) - np.asarray(centres)).max(-1) <= 4.0 + 0.5 + 2.0 + 1e-4)
    with pytest.raises(ValueError, match="src_uv"):
        matching.dense_match(many, maps, 1e-4, 2, 2, search_radius=4.0)


def test_localization_settings_refuse_negative_windows():
    for name in ("search_radius_px", "dense_temperature", "cycle_check_px"):
        with pytest.raises(ValueError, match=name):
            LocalizationSettings(**{name: -1.0})


def _window_offsets(radius=2):
    r = np.arange(-radius, radius + 1, dtype=np.float32)
    du, dv = np.meshgrid(r, r, indexing="xy")
    return np.stack([du.ravel(), dv.ravel()], -1)


def test_window_sharpness_recovers_the_curvature_of_a_quadratic_surface():
    offsets = _window_offsets()
    rng = np.random.default_rng(11)
    A = rng.normal(size=(3, 2, 2))
    curvature = np.einsum("nij,nkj->nik", A, A) + 0.05 * np.eye(2)  # positive definite
    # An indefinite one: its negative direction is set to 0 (NumPy's eigen-decomposition as reference).
    indefinite = np.array([[0.3, 0.1], [0.1, -0.2]])
    curvature = np.concatenate([curvature, indefinite[None]])
    peak = rng.normal(size=(4, 2)) * 0.4
    x = offsets[None] - peak[:, None]
    sim = 0.9 - 0.5 * np.einsum("nki,nij,nkj->nk", x, curvature, x)
    ok = np.ones(sim.shape, bool)
    ok[1, [0, 7, 13]] = False  # a partly masked window fits the same surface
    got = np.asarray(matching.window_sharpness(jnp.asarray(sim, jnp.float32), jnp.asarray(ok), jnp.asarray(offsets)))
    np.testing.assert_allclose(got[:3], curvature[:3], atol=2e-4)
    values, vectors = np.linalg.eigh(indefinite)
    np.testing.assert_allclose(got[3], vectors @ np.diag(np.maximum(values, 0)) @ vectors.T, atol=2e-4)
    # Fewer than six usable pixels: no curvature.
    few = np.zeros(sim.shape, bool)
    few[:, :5] = True
    none = matching.window_sharpness(jnp.asarray(sim, jnp.float32), jnp.asarray(few), jnp.asarray(offsets))
    np.testing.assert_array_equal(np.asarray(none), 0.0)


def test_dense_match_sharpness_is_low_along_an_edge():
    # Descriptors that vary with u only (a vertical edge pattern): a match is located in u, not in v.
    height, width = 16, 24
    u = np.arange(width, dtype=np.float32)
    channels = np.stack([np.cos(0.7 * u + k) for k in range(8)], -1)
    maps = (jnp.asarray(np.broadcast_to(channels[None], (height, width, 8)).copy()),)
    src = descriptors.sample_descriptors(maps, jnp.asarray([[10.0, 8.0]]))
    match = matching.dense_match(src, maps, temperature=1e-3, coarse_stride=1, radius=2,
                                 src_uv=jnp.asarray([[10.0, 8.0]]), search_radius=3.0, with_sharpness=True)
    s = np.asarray(match.sharpness[0])
    assert s[0, 0] > 0.05 and abs(s[1, 1]) < 1e-4 and abs(s[0, 1]) < 1e-4
