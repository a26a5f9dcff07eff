"""A same-frame pair seen through a rotated rig: the homography view, its disparity, and the loader's
exact pose (R, 0) for it."""

import math

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import geometry
from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import losses
from selfsup_jax.training.relight import NightRelight, rotate_view, rotation_matrix
from training_data import write_plane_dataset

FU, FV, CU, CV, B = 120.0, 118.0, 63.5, 31.5, 0.4
H, W = 64, 128
# A tilted plane n . p = c in the old camera frame (depth 6-12 m over the image).
NORMAL = np.array([0.15, -0.25, 1.0]) / np.linalg.norm([0.15, -0.25, 1.0])
OFFSET = 8.0


def _plane_scene():
    """(image affine in (u, v), exact disparity of the plane) in the old view."""
    v, u = np.mgrid[:H, :W].astype(np.float64)
    ray = np.stack([(u - CU) / FU, (v - CV) / FV, np.ones_like(u)], axis=-1)
    z = OFFSET / (ray @ NORMAL)
    image = np.repeat((40.0 + 0.8 * u + 1.5 * v)[..., None], 3, axis=-1)
    image[..., 1] = 200.0 - 0.6 * u
    return np.round(image).astype(np.uint8), (FU * B / z).astype(np.float32)


def test_rotation_matrix_is_rodrigues_closed_form():
    a = 0.3
    np.testing.assert_allclose(rotation_matrix([0.0, 0.0, a]),
                               [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], atol=1e-12)
    R = rotation_matrix([0.1, -0.2, 0.05])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R @ np.array([0.1, -0.2, 0.05]), [0.1, -0.2, 0.05], atol=1e-12)  # the axis stays
    np.testing.assert_array_equal(rotation_matrix(np.zeros(3)), np.eye(3))


def test_rotated_view_of_a_plane_against_ray_plane_intersection():
    image, disparity = _plane_scene()
    R = rotation_matrix(np.radians([1.5, -4.0, 2.0]))
    new_image, new_disparity = rotate_view(image, disparity, R, FU, FV, CU, CV, B)
    # Independently: each new pixel's ray meets the plane, whose normal in the new frame is R n.
    v, u = np.mgrid[:H, :W].astype(np.float64)
    ray = np.stack([(u - CU) / FU, (v - CV) / FV, np.ones_like(u)], axis=-1)
    z_new = OFFSET / (ray @ (R @ NORMAL))
    q = ray * z_new[..., None]
    p = q @ R  # back into the old frame: R^T q
    u_old, v_old = FU * p[..., 0] / p[..., 2] + CU, FV * p[..., 1] / p[..., 2] + CV
    inside = (u_old >= 0) & (u_old <= W - 1) & (v_old >= 0) & (v_old <= H - 1)
    interior = (u_old >= 1) & (u_old <= W - 2) & (v_old >= 1) & (v_old <= H - 2)
    assert 0.75 < interior.mean() < 0.97  # the rotation moves a border of a few pixels out of view
    known = np.isfinite(new_disparity)
    assert np.all(known[interior]) and not np.any(known[~inside])
    # The disparity of a plane is affine in (u, v), so bilinear sampling is exact up to float32.
    np.testing.assert_allclose(new_disparity[interior], (FU * B / z_new)[interior], rtol=2e-5)
    # The image, affine in the old pixel, at the old pixel of each new one (8-bit rounding).
    expected = np.stack([40.0 + 0.8 * u_old + 1.5 * v_old, 200.0 - 0.6 * u_old], axis=-1)
    np.testing.assert_allclose(new_image[..., :2][interior], expected[interior], atol=1.01)
    assert np.all(new_image[~inside] == 0)


def test_identity_rotation_and_unknown_disparity():
    image, disparity = _plane_scene()
    disparity[10:20, 30:40] = np.nan
    same_image, same_disparity = rotate_view(image, disparity, np.eye(3), FU, FV, CU, CV, B)
    np.testing.assert_array_equal(same_image, image)
    np.testing.assert_allclose(same_disparity, disparity, rtol=1e-6)  # NaN where it was NaN
    # A pure yaw shifts by about fu * tan(angle); the unknown block moves with it and stays unknown.
    _, shifted = rotate_view(image, disparity, rotation_matrix([0.0, math.radians(3.0), 0.0]), FU, FV, CU, CV, B)
    shift = FU * math.tan(math.radians(3.0))  # 6.3 px: a point straight ahead moves right (+u)
    assert np.all(np.isnan(shifted[12:18, 30 + int(shift) + 1:40 + int(shift) - 1]))
    assert np.all(np.isfinite(shifted[12:18, 30 + int(shift) + 11:]))
    assert np.all(np.isnan(shifted[:, :int(shift)])) and np.all(np.isfinite(shifted[2:-2, int(shift) + 2:30]))
    with pytest.raises(ValueError, match="rotate_view"):
        rotate_view(image, disparity[:-1], np.eye(3), FU, FV, CU, CV, B)


def test_loader_rotates_the_target_of_same_frame_pairs_with_an_exact_pose(tmp_path):
    write_plane_dataset(tmp_path / "world", num_frames=5)
    dataset = load_dataset(tmp_path / "world")
    odometry = {e.name: np.tile(np.eye(4), (len(e) - 1, 1, 1)) for e in dataset}
    manifest, cache = read_pairs(tmp_path / "world" / "pairs_train.csv"), DisparityCache(tmp_path / "cache")
    kwargs = dict(odometry=odometry, relight=NightRelight(), relight_fraction=1.0, seed=3, relight_self_fraction=1.0)
    plain = data_lib.PairLoader(dataset, manifest, cache, **kwargs)
    bounds = (1.0, 5.0, 1.0)
    rotated = data_lib.PairLoader(dataset, manifest, cache, self_rotation_deg=bounds, **kwargs)
    rows = [("exp_00", 1, "exp_00", 3), ("exp_00", 2, "exp_01", 2), ("exp_01", 4, "exp_01", 0)]
    a, r = plain.load_rows(rows), rotated.load_rows(rows)
    camera = data_lib.intrinsics_of(dataset[0].calibration)
    for j in (0, 2):
        R = rotated.view_rotation(rows[j])
        angles = np.degrees(np.abs([math.atan2(R[2, 1], R[2, 2]), math.asin(-R[2, 0]), math.atan2(R[1, 0], R[0, 0])]))
        assert np.all(angles <= np.asarray(bounds) * 1.01) and angles.max() > 0.05
        np.testing.assert_allclose(r.T_ts_prior[j][:3, :3], R, atol=1e-6)
        np.testing.assert_allclose(r.T_ts_prior[j][:3, 3], 0.0, atol=1e-9)
        # The target is the unrotated pair's target seen through the rotated rig; the source is unchanged.
        disparity = np.where(a.target_valid[j], a.target_disparity[j], np.nan)
        image, expected = rotate_view(np.round(a.target_image[j] * 255).astype(np.uint8), disparity, R, *camera)
        np.testing.assert_allclose(r.target_image[j], image / 255.0, atol=1e-6)
        np.testing.assert_allclose(np.where(r.target_valid[j], r.target_disparity[j], np.nan), expected, rtol=1e-6)
        np.testing.assert_array_equal(r.source_image[j], a.source_image[j])
        # The pose is exact: under it, nearly every source point is visible in the rotated target
        # (`visible_projections`: disparity within 0.25 px), and the rotated target there shows what the
        # unrotated one shows at the source pixel (same frame, same light); the identity pose does not.
        uv = np.stack(np.meshgrid(np.arange(8.0, 120.0, 4.0), np.arange(8.0, 56.0, 4.0)), -1).reshape(-1, 2)
        d = a.source_disparity[j][uv[:, 1].astype(int), uv[:, 0].astype(int)]
        cam = geometry.StereoCamera(*(jnp.float32(x) for x in camera))
        p_src, ok = geometry.stereo_to_points(jnp.asarray(np.c_[uv, d], jnp.float32), cam)
        uv_j = jnp.asarray(uv, jnp.float32)
        corr = losses.Correspondences(uv_src=uv_j, uv_trg=uv_j, p_src=p_src, p_trg=p_src,
                                      weights=jnp.ones(len(uv)), valid=ok, valid_src=ok)
        errors = []
        for T in (r.T_ts_prior[j], np.eye(4)):
            t, seen = losses.visible_projections(jnp.asarray(T, jnp.float32), corr, r.target_disparity[j],
                                                 r.target_valid[j], cam, 0.25)
            t, seen = np.asarray(t), np.asarray(seen)
            if T is r.T_ts_prior[j]:
                assert seen.sum() >= 0.85 * len(uv), seen.sum()
            sampled = np.stack([cv2.remap(r.target_image[j][..., c], t[:, 0:1].astype(np.float32),
                                          t[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)[:, 0] for c in range(3)], -1)
            truth = a.target_image[j][uv[:, 1].astype(int), uv[:, 0].astype(int)]
            errors.append(float(np.mean(np.abs(sampled - truth)[seen])))
        assert errors[0] < 0.03 and errors[1] > 3 * errors[0], errors
        # Monitoring's ground truth of what was loaded: the rotation times the identity of one frame.
        np.testing.assert_allclose(rotated.ground_truth([rows[j]])[0], rotated.view_pose(rows[j]), atol=1e-6)
    assert rotated.view_rotation(rows[1]) is None  # a cross-drive pair is not rotated
    np.testing.assert_array_equal(r.target_image[1], a.target_image[1])
    assert data_lib.PairLoader(dataset, manifest, cache, **kwargs).view_rotation(rows[0]) is None
    for bad in ((1.0, 2.0), (-1.0, 0.0, 0.0), (0.0, 45.0, 0.0)):
        with pytest.raises(ValueError, match="self_rotation_deg"):
            data_lib.PairLoader(dataset, manifest, cache, self_rotation_deg=bad, **kwargs)
