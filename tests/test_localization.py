"""Inference API, the shared stereo + RANSAC localization pipeline and the classical matchers."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import paper
from selfsup_jax.data import StereoCalibration
from selfsup_jax.extractor import inference
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization import classical
from selfsup_jax.localization.localize import LocalizationSettings, localize

CONFIG = paper.get_config().model
CONFIG.update(width=1 / 16, image_height=32, image_width=64)


@pytest.fixture(scope="module")
def params():
    model = inference.build_model(CONFIG)
    return jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 32, 64, 3)))["params"]


@pytest.fixture(scope="module")
def extractor(params):
    return inference.make_extractor(params, CONFIG)


def _images(n, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 32, 64, 3), dtype=np.uint8)


def _np_bilinear(image, uv):
    """NumPy bilinear sample at (u, v) with pixel centres at integers (points strictly inside)."""
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    tu, tv = u - u0, v - v0
    u1, v1 = np.minimum(u0 + 1, image.shape[1] - 1), np.minimum(v0 + 1, image.shape[0] - 1)
    return ((1 - tv) * ((1 - tu) * image[v0, u0] + tu * image[v0, u1])
            + tv * ((1 - tu) * image[v1, u0] + tu * image[v1, u1]))


def test_extract_features_matches_network_outputs(params, extractor):
    image = _images(1)[0]
    features = extractor(image)
    apply = jax.jit(inference.build_model(CONFIG).apply)
    out = apply({"params": params}, jnp.asarray(image[None] / 255.0, jnp.float32))
    logits = np.asarray(out.keypoint_logits[0], np.float64)
    # NumPy reference: softmax expectation of (u, v) inside each 16x16 cell, row-major cells.
    expected = []
    for r in range(2):
        for c in range(4):
            cell = logits[16 * r:16 * r + 16, 16 * c:16 * c + 16]
            w = np.exp(cell - cell.max())
            w /= w.sum()
            vv, uu = np.mgrid[0:16, 0:16]
            expected.append([16 * c + (w * uu).sum(), 16 * r + (w * vv).sum()])
    np.testing.assert_allclose(features.keypoints, np.array(expected), atol=1e-3)
    np.testing.assert_allclose(features.scores, _np_bilinear(np.asarray(out.scores[0]), np.array(expected)),
                               atol=1e-4)
    desc = np.asarray(features.descriptors)
    assert desc.shape == (8, 4 + 8 + 16 + 32)
    np.testing.assert_allclose(desc.mean(axis=1), 0, atol=1e-4)
    np.testing.assert_allclose(desc.std(axis=1), 1, atol=1e-2)
    # Float images in [0, 1] give the same features as uint8.
    as_float = extractor((image / 255.0).astype(np.float32))
    np.testing.assert_allclose(as_float.keypoints, features.keypoints, atol=1e-4)


def test_extract_features_inside_user_jit_and_vmap(params, extractor):
    images = _images(3, seed=1)

    @jax.jit
    def user_fn(p, batch):
        f = jax.vmap(lambda im: inference.extract_features(p, im, CONFIG))(batch)
        return f, jnp.sum(f.scores, axis=-1)

    batched, total = user_fn(params, jnp.asarray(images))
    for i, image in enumerate(images):
        single = extractor(image)
        for a, b in zip(batched, single):
            np.testing.assert_allclose(a[i], b, atol=1e-4)
        np.testing.assert_allclose(total[i], np.sum(single.scores), rtol=1e-5)


def test_make_extractor_batches_and_rejects_wrong_size(extractor):
    images = _images(2, seed=2)
    batch = extractor(images)
    np.testing.assert_allclose(batch.descriptors[1], extractor(images[1]).descriptors, atol=1e-4)
    with pytest.raises(inference.ImageSizeError, match=r"64x48.*64x32"):
        extractor(np.zeros((48, 64, 3), np.uint8))


CALIB = StereoCalibration(fu=100.0, fv=100.0, cu=63.5, cv=47.5, baseline=0.24, width=128, height=96)
CAMERA = StereoCamera.from_calibration(CALIB)


def _rot(axis, angle):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(axis, float) * angle)[0]
    return T


def _synthetic_frames(num_outliers=6, seed=0):
    """Live keypoints on integer pixels with known depth; map keypoints by a known T_map_live.

    Each keypoint's disparity fills the 2x2 interpolation cell around it, so bilinear sampling returns
    it exactly.
    """
    rng = np.random.default_rng(seed)
    T_map_live = _rot([0.1, 1.0, 0.2], 0.05)
    T_map_live[:3, 3] = [0.3, -0.05, 0.8]
    uu, vv = np.meshgrid(np.arange(12, 116, 8), np.arange(12, 84, 8))
    live_uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
    n = len(live_uv)
    depth = rng.uniform(4.0, 12.0, n)
    d_live = CALIB.fu * CALIB.baseline / depth
    x = (live_uv[:, 0] - CALIB.cu) * depth / CALIB.fu
    y = (live_uv[:, 1] - CALIB.cv) * depth / CALIB.fv
    p_live = np.stack([x, y, depth], 1)
    p_map = p_live @ T_map_live[:3, :3].T + T_map_live[:3, 3]
    map_uv = np.stack([CALIB.fu * p_map[:, 0] / p_map[:, 2] + CALIB.cu,
                       CALIB.fv * p_map[:, 1] / p_map[:, 2] + CALIB.cv], 1)
    d_map = CALIB.fu * CALIB.baseline / p_map[:, 2]
    inside = (map_uv[:, 0] > 1) & (map_uv[:, 0] < 126) & (map_uv[:, 1] > 1) & (map_uv[:, 1] < 94)
    keep = np.flatnonzero(inside)
    live_uv, d_live, map_uv, d_map = live_uv[keep], d_live[keep], map_uv[keep], d_map[keep]
    n = len(keep)
    live_disp = np.full((96, 128), np.nan, np.float32)
    map_disp = np.zeros((96, 128), np.float32)  # zero = unknown, like NaN
    for (u, v), d in zip(live_uv.astype(int), d_live):
        live_disp[v:v + 2, u:u + 2] = d
    for (u, v), d in zip(map_uv, d_map):
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        map_disp[v0:v0 + 2, u0:u0 + 2] = d
    desc = rng.standard_normal((n, 32))
    desc = (desc - desc.mean(1, keepdims=True)) / desc.std(1, keepdims=True)
    perm = rng.permutation(n)
    map_desc = desc[perm]
    map_kp = map_uv[perm]
    # Outliers: map keypoints moved elsewhere (their descriptors still match the live ones).
    outliers = perm[:num_outliers]
    shifted = map_kp[:num_outliers] + np.array([9.0, 5.0])
    map_kp[:num_outliers] = shifted
    live = inference.Features(jnp.asarray(live_uv, jnp.float32), jnp.asarray(desc, jnp.float32),
                              jnp.full((n,), 0.9))
    map_ = inference.Features(jnp.asarray(map_kp, jnp.float32), jnp.asarray(map_desc, jnp.float32),
                              jnp.full((n,), 0.8))
    return live, map_, jnp.asarray(live_disp), jnp.asarray(map_disp), T_map_live, outliers


localize_jit = jax.jit(localize, static_argnums=6)
SETTINGS = {"stereo": LocalizationSettings(threshold_space="stereo", threshold=1.0, num_hypotheses=64,
                                           chunk_size=32),
            "metric": LocalizationSettings(threshold_space="metric", threshold=0.05, num_hypotheses=64,
                                           chunk_size=32)}


@pytest.mark.parametrize("space", ["stereo", "metric"])
def test_localize_recovers_known_pose_and_inliers(space):
    live, map_, live_disp, map_disp, T_map_live, outliers = _synthetic_frames()
    est = localize_jit(map_, live, map_disp, live_disp, CAMERA, jax.random.key(3), SETTINGS[space])
    assert bool(est.success)
    np.testing.assert_allclose(np.asarray(est.T_ts), T_map_live, atol=2e-3)
    expected = np.ones(live.keypoints.shape[0], bool)
    # Shifted map keypoints sample the disparity of unknown pixels or the wrong place: never inliers.
    expected[outliers] = False
    assert not np.asarray(est.inliers)[outliers].any()
    assert int(est.num_inliers) >= int(expected.sum()) - 2


def test_localize_with_a_prior_gates_matches_around_the_predicted_pixels():
    import dataclasses

    live, map_, live_disp, map_disp, T_map_live, outliers = _synthetic_frames()
    gated = dataclasses.replace(SETTINGS["stereo"], search_radius_px=4.0)
    # The true pose as the prior: the outliers (map keypoints moved by 9 px) are gated out, the rest kept.
    est = localize_jit(map_, live, map_disp, live_disp, CAMERA, jax.random.key(3), gated, jnp.asarray(T_map_live))
    assert bool(est.success)
    np.testing.assert_allclose(np.asarray(est.T_ts), T_map_live, atol=2e-3)
    assert not np.asarray(est.inliers)[outliers].any()
    assert int(est.num_inliers) >= live.keypoints.shape[0] - len(outliers) - 2
    # The identity as the prior: the true motion moves the points by more than 4 px, so too few pass.
    est = localize_jit(map_, live, map_disp, live_disp, CAMERA, jax.random.key(3), gated, jnp.eye(4))
    assert int(est.num_inliers) < 6 and not bool(est.success)


def test_localize_without_valid_points_fails_cleanly():
    live, map_, _, map_disp, _, _ = _synthetic_frames()
    for live_disp in (np.full((96, 128), np.nan, np.float32), np.zeros((96, 128), np.float32)):
        est = localize_jit(map_, live, map_disp, live_disp, CAMERA, jax.random.key(0), SETTINGS["stereo"])
        assert not bool(est.success)
        assert int(est.num_inliers) == 0
        np.testing.assert_array_equal(np.asarray(est.T_ts), np.eye(4))


def _textured(seed=0, shape=(120, 160)):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (shape[0] // 4, shape[1] // 4), dtype=np.uint8)
    grey = cv2.GaussianBlur(cv2.resize(small, shape[::-1], interpolation=cv2.INTER_NEAREST), (3, 3), 0)
    return np.repeat(grey[:, :, None], 3, axis=2)


@pytest.mark.parametrize("method", classical.METHODS)
def test_classical_matches_follow_a_known_shift(method):
    if not classical.available(method):
        with pytest.raises(RuntimeError, match=method):
            classical.make_detector(method, 10)
        pytest.skip(f"{method} is not in this OpenCV build")
    base = _textured(1, (140, 200))
    shift = (7, 4)  # (du, dv) pixels of the live image relative to the map image
    map_image = np.ascontiguousarray(base[10:130, 10:190])
    live_image = np.ascontiguousarray(base[10 - shift[1]:130 - shift[1], 10 - shift[0]:190 - shift[0]])
    detector = classical.make_detector(method, 300)
    live = classical.detect(method, detector, live_image, 300)
    map_ = classical.detect(method, detector, map_image, 300)
    matches = classical.match(method, live, map_)
    ok = matches >= 0
    assert ok.sum() >= 20
    assert not ok[live.count:].any()
    displacement = map_.keypoints[matches[ok]] - live.keypoints[ok]
    correct = np.linalg.norm(displacement - np.array([-shift[0], -shift[1]]), axis=1) < 1.5
    assert correct.mean() > 0.9
    # Mutual: no map keypoint is used twice.
    assert len(set(matches[ok].tolist())) == ok.sum()


def _noisy_stereo_correspondences(seed, sigma_px=0.2, n=60):
    """Live / map 3-D points of a known motion, triangulated from pixels and disparities with noise."""
    rng = np.random.default_rng(seed)
    T_map_live = _rot([0.0, 1.0, 0.1], 0.03)
    T_map_live[:3, 3] = [0.4, 0.0, -1.0]
    depth = rng.uniform(2.0, 20.0, n)  # disparity 12 px down to 1.2 px
    uv = rng.uniform([5, 5], [123, 91], (n, 2))
    p_live = np.stack([(uv[:, 0] - CALIB.cu) * depth / CALIB.fu, (uv[:, 1] - CALIB.cv) * depth / CALIB.fv,
                       depth], 1)
    p_map = p_live @ T_map_live[:3, :3].T + T_map_live[:3, 3]

    def triangulate(p):
        u = CALIB.fu * p[:, 0] / p[:, 2] + CALIB.cu + rng.normal(0, sigma_px, len(p))
        v = CALIB.fv * p[:, 1] / p[:, 2] + CALIB.cv + rng.normal(0, sigma_px, len(p))
        d = CALIB.fu * CALIB.baseline / p[:, 2] + rng.normal(0, sigma_px, len(p))
        z = CALIB.fu * CALIB.baseline / np.maximum(d, 0.05)
        return np.stack([(u - CALIB.cu) * z / CALIB.fu, (v - CALIB.cv) * z / CALIB.fv, z], 1)

    return triangulate(p_live), triangulate(p_map), T_map_live


def _np_weighted_kabsch(src, dst, w):
    """T with dst ≈ R src + t minimising Σ w |R src + t − dst|² (closed form, SVD of the weighted covariance)."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def test_depth_weighting_refit_is_the_inverse_depth_weighted_kabsch():
    from selfsup_jax.localization.localize import pose_from_matches

    p_live, p_map, _ = _noisy_stereo_correspondences(0)
    n = len(p_live)
    settings = LocalizationSettings(threshold_space="metric", threshold=1e3, num_hypotheses=16, chunk_size=16,
                                    min_inliers=3, depth_weighting=True)
    est = pose_from_matches(jnp.asarray(p_live, jnp.float32), jnp.ones(n, bool), jnp.asarray(p_map, jnp.float32),
                            jnp.ones(n, bool), jnp.arange(n), jnp.ones(n), CAMERA, jax.random.key(0), settings)
    assert bool(est.success) and int(est.num_inliers) == n
    expected = _np_weighted_kabsch(p_live, p_map, 1.0 / (p_live[:, 2] * p_map[:, 2]))
    np.testing.assert_allclose(np.asarray(est.T_ts), expected, atol=2e-4)


def test_depth_weighting_reduces_pose_error_with_stereo_noise():
    from selfsup_jax.localization.localize import pose_from_matches

    errors = {True: [], False: []}
    for seed in range(12):
        p_live, p_map, T_true = _noisy_stereo_correspondences(seed)
        n = len(p_live)
        for weighting in (True, False):
            settings = LocalizationSettings(threshold_space="stereo", threshold=3.0, num_hypotheses=64,
                                            chunk_size=32, min_inliers=6, depth_weighting=weighting)
            est = pose_from_matches(jnp.asarray(p_live, jnp.float32), jnp.ones(n, bool),
                                    jnp.asarray(p_map, jnp.float32), jnp.ones(n, bool), jnp.arange(n),
                                    jnp.ones(n), CAMERA, jax.random.key(seed), settings)
            E = np.linalg.inv(T_true) @ np.asarray(est.T_ts, np.float64)
            errors[weighting].append(np.linalg.norm(E[:3, 3]))
    # Far points carry metres of depth noise; weighting by 1 / (z z') keeps them from dominating.
    assert np.median(errors[True]) < 0.5 * np.median(errors[False]), errors


def test_akaze_is_found_in_the_main_module_or_in_contribs_xfeatures2d(monkeypatch):
    import types

    from selfsup_jax.localization import classical

    made = []
    contrib = types.SimpleNamespace(AKAZE_create=lambda **kw: made.append(kw) or "contrib akaze")
    monkeypatch.setattr(classical, "cv2", types.SimpleNamespace(__version__="5.x", xfeatures2d=contrib))
    assert classical.available("akaze") and not classical.available("sift")
    assert classical.make_detector("akaze", 100) == "contrib akaze" and made == [{"threshold": 1e-4}]
    monkeypatch.setattr(classical, "cv2", types.SimpleNamespace(__version__="5.x"))
    assert not classical.available("akaze")
    with pytest.raises(RuntimeError, match="xfeatures2d"):
        classical.make_detector("akaze", 100)


def test_match_information_is_normalised_by_the_frame_median_and_clipped():
    from selfsup_jax.localization.localize import match_information

    rng = np.random.default_rng(3)
    rotation = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # noqa: E731
    values = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [100.0, 0.0], [4.0, 4.0], [7.0, 7.0]])
    frames = np.stack([rotation(a) for a in rng.uniform(0, np.pi, len(values))])
    sharp = np.einsum("nij,nj,nkj->nik", frames, values, frames)
    valid = np.array([True, True, True, True, True, False])
    info = np.asarray(match_information(jnp.asarray(sharp, jnp.float32), jnp.asarray(valid)))
    # NumPy reference: the median over the valid matches of the mean eigenvalue is 2 (1, 2, 2, 50, 4).
    expected = np.einsum("nij,nj,nkj->nik", frames, np.clip(values / 2.0, 0.1, 10.0), frames)
    np.testing.assert_allclose(info[:5], expected[:5], atol=1e-5)
    np.testing.assert_allclose(info[5], np.eye(2), atol=1e-6)
