"""The inlier-residual analysis: residuals under the true pose and their linearised pose shares."""

import numpy as np
import pytest

from selfsup_jax.geometry import StereoCamera

from selfsup_jax.evaluation.inlier_residuals import depth_table, frame_residuals

CAMERA = StereoCamera(*(np.float32(x) for x in (128.0, 128.0, 127.5, 63.5, 0.24)))


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def _scene(seed=0, n=400):
    rng = np.random.default_rng(seed)
    z = np.concatenate([rng.uniform(3, 8, n // 2), rng.uniform(20, 40, n // 2)])
    u, v = rng.uniform(10, 245, n), rng.uniform(10, 117, n)
    live = np.stack([(u - 127.5) / 128 * z, (v - 63.5) / 128 * z, z], axis=-1)
    T_true = _rot_y(np.radians(1.5))
    T_true[:3, 3] = [0.3, 0.02, 0.5]
    return live, T_true


def _project(points):
    z = points[:, 2]
    return np.stack([128 * points[:, 0] / z + 127.5, 128 * points[:, 1] / z + 63.5, 128 * 0.24 / z], axis=-1)


def _unproject(uvd):
    z = 128 * 0.24 / uvd[:, 2]
    return np.stack([(uvd[:, 0] - 127.5) / 128 * z, (uvd[:, 1] - 63.5) / 128 * z, z], axis=-1)


def test_exact_matches_have_no_residual_and_no_share():
    live, T_true = _scene()
    exact = live @ T_true[:3, :3].T + T_true[:3, 3]
    f = frame_residuals(live, exact, T_true, CAMERA)
    assert np.abs(f.residual).max() < 2e-3
    assert np.abs(f.share.sum(axis=0)).max() < 1e-5


def test_a_rotated_map_gives_its_rotation_as_the_summed_share():
    # Map points as a pose rotated by 0.2° about the camera's y axis would see them: the shares of
    # the linearised correction add up to that rotation, and the translation stays put.
    live, T_true = _scene(1)
    angle = np.radians(0.2)
    T_other = _rot_y(angle) @ T_true
    f = frame_residuals(live, live @ T_other[:3, :3].T + T_other[:3, 3], T_true, CAMERA)
    total = f.share.sum(axis=0)
    assert total[4] == pytest.approx(angle, rel=0.02)  # (translation, rotation)
    assert np.abs(total[[3, 5]]).max() < 0.02 * angle and np.abs(total[:3]).max() < 2e-4


def test_far_matches_shifted_sideways_read_in_their_depth_bin():
    live, T_true = _scene(2)
    uvd = _project(live @ T_true[:3, :3].T + T_true[:3, 3])
    far = live[:, 2] > 15
    uvd[far, 0] += 0.5  # far matches land 0.5 px to the right of the truth in the map image
    f = frame_residuals(live, _unproject(uvd), T_true, CAMERA)
    rows = depth_table([f], bins=(0.0, 15.0, np.inf))
    assert rows[0]["inliers"] == (~far).sum() and rows[1]["inliers"] == far.sum()
    assert rows[0]["mean_residual_px"][0] == pytest.approx(0.0, abs=2e-3)
    assert rows[1]["mean_residual_px"][0] == pytest.approx(-0.5, abs=2e-3)
    # Both bins' shares add up to the frame's whole correction.
    whole = np.degrees(f.share[:, 4].sum())
    assert rows[0]["yaw_share_deg"] + rows[1]["yaw_share_deg"] == pytest.approx(whole, abs=1e-9)
    # Far points moved right in the map image read as the map camera turned: mostly a rotation, carried
    # by the far bin (0.5 px at f = 128 is 0.22°).
    assert rows[1]["yaw_share_deg"] > 0.1
