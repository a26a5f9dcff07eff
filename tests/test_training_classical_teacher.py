"""The classical teacher: the SIFT stereo pose of a rendered pair, refused when it is not supported.

A map and a live view of the procedural world are rendered at noon, the live vehicle 0.5 m to the
left and turned 3°; disparities are the renderer's exact ones. The teacher must return the true
relative pose; a black live image and an image of another place must not be accepted.
"""

import math

import numpy as np
import pytest

from experiments.configs.world import get_config
from selfsup_jax import geometry
from selfsup_jax.data import StereoCalibration
from selfsup_jax.localization import classical
from selfsup_jax.plain import plain_config
from selfsup_jax.training.classical_teacher import ClassicalTeacher
from selfsup_jax.world import build_world, calibration, conditions_for_hour, make_drives, render_frame
from selfsup_jax.world.render import exact_disparity

pytestmark = pytest.mark.skipif(not classical.available("sift"), reason="OpenCV without SIFT")
WIDTH, HEIGHT = 256, 128


def _planar(x, y, yaw):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


@pytest.fixture(scope="module")
def scene():
    config = plain_config(get_config("tiny"))
    world = build_world(config)
    drive = make_drives(world.route, config)[0]
    T_sv = calibration(config).T_sv
    calib = StereoCalibration(fu=WIDTH / 2, fv=WIDTH / 2, cu=(WIDTH - 1) / 2, cv=(HEIGHT - 1) / 2,
                              baseline=0.24, width=WIDTH, height=HEIGHT, T_sv=T_sv)
    conditions = conditions_for_hour(12.0, config["lighting"], config["sensor"])
    T_vs = np.linalg.inv(T_sv)
    T_map = drive.T_world_vehicle[12] @ T_vs
    T_live = drive.T_world_vehicle[12] @ _planar(0.0, 0.5, math.radians(3.0)) @ T_vs
    T_far = drive.T_world_vehicle[len(drive.T_world_vehicle) // 2 + 12] @ T_vs

    def view(T):
        image, depth = render_frame(world, T, calib, conditions, noise_seed=0, shadows=False)
        disparity = exact_disparity(depth, calib)
        return image, np.where(disparity > 0, disparity, np.nan).astype(np.float32)

    camera = geometry.StereoCamera(*np.asarray([calib.fu, calib.fv, calib.cu, calib.cv, calib.baseline], np.float32))
    return dict(map=view(T_map), live=view(T_live), far=view(T_far), camera=camera,
                T_map_live=np.linalg.inv(T_map) @ T_live, T_sv=T_sv)


def test_the_teacher_recovers_the_pose_of_a_rendered_pair(scene):
    teacher = ClassicalTeacher("sift")  # the shipped gate: 30 inliers, 30 % of the matches
    (live, d_live), (key, d_key) = scene["live"], scene["map"]
    answer = teacher.pose(("live", 0, "map", 0), live, key, d_live, d_key, scene["camera"])
    assert answer.accepted, answer
    # Offset of the estimated against the true live vehicle, in the map vehicle frame.
    T_sv = scene["T_sv"]
    V_true = np.linalg.inv(T_sv) @ scene["T_map_live"] @ T_sv
    V_est = np.linalg.inv(T_sv) @ answer.T_ts @ T_sv
    assert abs(V_true[1, 3] - 0.5) < 1e-6  # the scene is what the test says
    assert abs(V_est[1, 3] - V_true[1, 3]) < 0.03, V_est[:3, 3]
    yaw = lambda V: math.degrees(math.atan2(V[1, 0], V[0, 0]))
    assert abs(yaw(V_est) - yaw(V_true)) < 0.3
    # Cached per pair, and counted.
    again = teacher.pose(("live", 0, "map", 0), live, key, d_live, d_key, scene["camera"])
    assert again is answer and (teacher.asked, teacher.accepted) == (1, 1)


def test_the_teacher_refuses_a_black_frame_and_another_place(scene):
    teacher = ClassicalTeacher("sift")
    (key, d_key), (far, d_far), (live, d_live) = scene["map"], scene["far"], scene["live"]
    black = teacher.pose(("black", 0, "map", 0), np.zeros_like(live), key, d_live, d_key, scene["camera"])
    other = teacher.pose(("far", 0, "map", 0), far, key, d_far, d_key, scene["camera"])
    assert not black.accepted and not other.accepted, (black, other)
    np.testing.assert_array_equal(black.T_ts, np.eye(4))
    # A teacher with an impossible gate refuses the good pair too (the gate is what decides).
    strict = ClassicalTeacher("sift", min_inliers=10_000)
    assert not strict.pose(("live", 0, "map", 0), live, key, d_live, d_key, scene["camera"]).accepted


def test_from_config_names_the_field():
    import ml_collections

    from selfsup_jax.training.classical_teacher import from_config

    assert from_config(ml_collections.ConfigDict({"classical_teacher": ""})) is None
    teacher = from_config(ml_collections.ConfigDict({"classical_teacher": "sift", "classical_min_inliers": 40}))
    assert (teacher.method, teacher.min_inliers, teacher.min_inlier_ratio) == ("sift", 40, 0.3)
    with pytest.raises(ValueError, match="train.classical_teacher"):
        from_config(ml_collections.ConfigDict({"classical_teacher": "surf"}))
