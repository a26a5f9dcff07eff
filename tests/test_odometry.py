"""Stereo visual odometry: matching, refinement, drift metric, real static frames, synthetic world."""

import dataclasses
import pathlib

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs.world import get_config as get_world_config
from selfsup_jax.data import DisparityCache, Experience, StereoCalibration, load_dataset, write_image
from selfsup_jax.geometry.stereo import StereoCamera
from selfsup_jax.odometry import (chain_odometry, estimate_odometry, match_ratio, odometry_drift, per_frame_errors,
                                  refine_pose)
from selfsup_jax.odometry.stereo_vo import (descriptor_distances, forward_motion, guided_candidates, nearest_two,
                                            refine_disparity, track_klt)
from selfsup_jax.world.generate import generate_world


# The `:tiny` stage-1 settings, so that the jitted pose step compiles once for the whole test run.
_TINY = {"max_features": 400, "num_hypotheses": 128}


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _pose(axis, angle, t):
    T = np.eye(4)
    T[:3, :3] = _rotation(axis, angle)
    T[:3, 3] = t
    return T


def _project(p, fu, fv, cu, cv, b):
    return np.stack([fu * p[:, 0] / p[:, 2] + cu, fv * p[:, 1] / p[:, 2] + cv, fu * b / p[:, 2]], 1)


def test_refine_pose_recovers_true_pose_from_a_perturbed_start():
    rng = np.random.default_rng(0)
    calib = StereoCalibration(fu=200.0, fv=210.0, cu=128.0, cv=64.0, baseline=0.24, width=256, height=128)
    camera = StereoCamera.from_calibration(calib)
    p_src = np.stack([rng.uniform(-4, 4, 80), rng.uniform(-1, 1.5, 80), rng.uniform(3, 25, 80)], 1)
    T_true = _pose([0.1, 1.0, 0.05], 0.03, [0.05, -0.02, -0.9])
    p_trg = p_src @ T_true[:3, :3].T + T_true[:3, 3]
    uvd_src = _project(p_src, 200.0, 210.0, 128.0, 64.0, 0.24)
    uvd_trg = _project(p_trg, 200.0, 210.0, 128.0, 64.0, 0.24)
    T_start = _pose([1.0, 0.2, 0.0], 0.01, [0.0, 0.0, 0.1]) @ T_true
    inliers = np.ones(80, bool)
    inliers[:5] = False
    uvd_trg[:5] += 40.0  # outliers, masked out
    T = np.asarray(refine_pose(jnp.asarray(T_start, jnp.float32), jnp.asarray(uvd_src, jnp.float32),
                               jnp.asarray(uvd_trg, jnp.float32), jnp.asarray(inliers), camera, 8, 1.0))
    assert np.abs(T[:3, 3] - T_true[:3, 3]).max() < 2e-3
    assert np.abs(T[:3, :3] - T_true[:3, :3]).max() < 2e-4
    assert np.abs(T_start - T_true).max() > 5e-2


def test_match_ratio_keeps_unambiguous_nearest_neighbours():
    rng = np.random.default_rng(1)
    target = rng.normal(size=(40, 16)).astype(np.float32)
    source = target[[3, 7, 11, 20]] + 0.01 * rng.normal(size=(4, 16)).astype(np.float32)
    ambiguous = (target[30] + target[31]) / 2  # equidistant from two targets: fails the ratio test
    matches = match_ratio(np.vstack([source, ambiguous[None]]), target, 0.8)
    np.testing.assert_array_equal(matches, [[0, 3], [1, 7], [2, 11], [3, 20]])
    assert match_ratio(None, target, 0.8).shape == (0, 2)
    # Guided: the ambiguous descriptor becomes unique once only target 30 is allowed for it.
    allowed = np.ones((5, 40), bool)
    allowed[4] = False
    allowed[4, 30] = True
    np.testing.assert_array_equal(match_ratio(np.vstack([source, ambiguous[None]]), target, 0.8, allowed)[-1],
                                  [4, 30])


def test_descriptor_distances_match_brute_force():
    rng = np.random.default_rng(2)
    a, b = rng.integers(0, 256, (6, 32), dtype=np.uint8), rng.integers(0, 256, (9, 32), dtype=np.uint8)
    hamming = np.array([[sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(u, v)) for v in b] for u in a])
    np.testing.assert_array_equal(descriptor_distances(a, b), hamming)
    fa, fb = rng.normal(size=(6, 8)).astype(np.float32), rng.normal(size=(9, 8)).astype(np.float32)
    np.testing.assert_allclose(descriptor_distances(fa, fb), np.linalg.norm(fa[:, None] - fb[None], axis=-1),
                               rtol=1e-5, atol=1e-5)


def test_nearest_two_equals_sorted_brute_force_distances_with_and_without_a_mask():
    rng = np.random.default_rng(5)
    binary = (rng.integers(0, 256, (30, 32), dtype=np.uint8), rng.integers(0, 256, (25, 32), dtype=np.uint8))
    real = (rng.normal(size=(30, 8)).astype(np.float32), rng.normal(size=(25, 8)).astype(np.float32))
    allowed = rng.random((30, 25)) < 0.15
    allowed[0], allowed[1] = False, False
    allowed[1, 4] = True  # a lone candidate: its second distance is inf
    for a, b in (binary, real):
        hamming = a.dtype == np.uint8
        full = (np.array([[sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(u, v)) for v in b] for u in a],
                         np.float64) if hamming else np.linalg.norm(a[:, None].astype(np.float64) - b[None], axis=-1))
        for mask in (None, allowed):
            dist = full if mask is None else np.where(mask, full, np.inf)
            two, best = nearest_two(a, b, mask)
            np.testing.assert_allclose(two, np.sort(dist, axis=1)[:, :2], rtol=1e-5)
            has = np.isfinite(dist).any(axis=1)
            assert np.array_equal(best[~has], -np.ones((~has).sum()))
            np.testing.assert_allclose(dist[has, best[has]], dist[has].min(axis=1), rtol=1e-5)
    two, best = nearest_two(binary[0], binary[1][:1])  # a single target: no second neighbour
    assert np.isinf(two[:, 1]).all() and (best == 0).all()


def test_guided_candidates_are_the_targets_within_the_radius_of_the_predicted_position():
    rng = np.random.default_rng(6)
    fu, cu, cv, b = 200.0, 128.0, 64.0, 0.5
    camera = StereoCamera(*(np.float32(x) for x in (fu, fu, cu, cv, b)))
    uvd = np.stack([rng.uniform(0, 256, 200), rng.uniform(0, 128, 200), rng.uniform(1, 30, 200)], 1)
    uvd = uvd.astype(np.float32)
    valid = rng.random(200) < 0.9
    uv_trg = np.stack([rng.uniform(0, 256, 300), rng.uniform(0, 128, 300)], 1).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.05, -0.8]
    allowed = guided_candidates(uvd, valid, uv_trg, T, camera, radius=20.0)
    # Independent prediction: back-project, move, project, in float64.
    z = fu * b / uvd[:, 2].astype(np.float64)
    points = np.stack([(uvd[:, 0] - cu) * z / fu, (uvd[:, 1] - cv) * z / fu, z], 1) + T[:3, 3]
    predicted = np.stack([fu * points[:, 0] / points[:, 2] + cu, fu * points[:, 1] / points[:, 2] + cv], 1)
    gap = np.linalg.norm(predicted[:, None] - uv_trg[None], axis=-1)
    expected = valid[:, None] & (points[:, 2:] > 1e-3) & (gap <= 20.0)
    near_edge = np.abs(gap - 20.0) < 1e-3  # float32 rounding may decide these either way
    assert np.array_equal(allowed[~near_edge], expected[~near_edge])
    assert 0 < expected.sum() < expected.size  # neither vacuous nor trivial


def test_forward_motion_moves_the_camera_along_the_vehicle_x_axis():
    from selfsup_jax.data.calibration import default_T_sv

    T_sv = default_T_sv(height=1.5, pitch_down_deg=15.0)
    T = forward_motion(T_sv, 2.0)
    # Independently: the vehicle moves 2 m along its x axis, T_{k+1,k} = T_sv T_{v'v} T_vs.
    T_vv = np.eye(4)
    T_vv[0, 3] = -2.0
    np.testing.assert_allclose(T, T_sv @ T_vv @ np.linalg.inv(T_sv), atol=1e-12)
    assert T[1, 3] > 0.4  # pitched down: part of the motion is along the image's y axis
    np.testing.assert_allclose(forward_motion(np.eye(4), 1.0)[:3, 3], [0.0, 0.0, -1.0])  # no T_sv: optical axis


def test_without_a_previous_motion_tracking_also_starts_from_forward_motions():
    """The first frame pair (no prior): Lucas-Kanade rounds start from no motion and from each forward
    guess, and the candidate with most inliers wins; with a prior, they start from it alone."""
    from selfsup_jax.odometry import stereo_vo

    params = stereo_vo.VOParams(guided_radius=0.0, klt_rounds=2, start_forward=(0.5, 1.0))
    truth = forward_motion(np.eye(4), 1.0)

    class Stub:
        def __init__(self):
            self.params, self.camera, self.starts = params, None, []

        def forward(self, distance):
            return forward_motion(np.eye(4), distance)

        def acceptable(self, candidate, prior):
            return candidate.success

        def pose(self, src, trg, k, kind, allowed=None, T_pred=None):
            if kind != "klt":  # descriptor matching finds nothing (night)
                return stereo_vo._PairPose(kind, np.eye(4), 0, False, 0, 0)
            self.starts.append(None if T_pred is None else float(-T_pred[2, 3]))
            start = np.eye(4) if T_pred is None else T_pred
            inliers = int(100 - 80 * np.abs(start[2, 3] - truth[2, 3]))  # more inliers nearer the truth
            return stereo_vo._PairPose("klt", start, inliers, True, inliers, inliers)

    stub = Stub()
    chosen = stereo_vo._select_pose(stub, stereo_vo._candidate_poses(stub, None, None, 0, None), None)
    assert stub.starts == [None, 0.0, 0.5, 0.5, 1.0, 1.0]  # each start, then a round from its result
    np.testing.assert_allclose(chosen.T_ts, truth)
    stub = Stub()
    stereo_vo._candidate_poses(stub, None, None, 5, forward_motion(np.eye(4), 0.7))
    assert stub.starts == [0.7, 0.7]


@pytest.mark.parametrize("track_inliers, expected_kinds", [
    (60, ["klt", "klt"]),  # enough: no descriptor matching
    (20, ["klt", "klt", "guided", "unguided"]),  # too few: matches too, tracks not repeated
])
def test_after_a_tracked_pose_tracks_come_first(track_inliers, expected_kinds, monkeypatch):
    from selfsup_jax.odometry import stereo_vo

    params = stereo_vo.VOParams(klt_below=40, klt_rounds=2)
    prior = forward_motion(np.eye(4), 1.0)

    class Stub:
        def __init__(self):
            self.params, self.camera, self.kinds = params, None, []

        def acceptable(self, candidate, prior):
            return candidate.success

        def pose(self, src, trg, k, kind, allowed=None, T_pred=None):
            self.kinds.append(kind)
            if kind == "klt":
                return stereo_vo._PairPose(kind, prior, track_inliers, True, 100, 100)
            return stereo_vo._PairPose(kind, np.eye(4), 0, False, 0, 0)

    stub = Stub()
    monkeypatch.setattr(stereo_vo, "guided_candidates", lambda *args: None)
    previous = type("Frame", (), {"uv": np.zeros((0, 2)), "uvd": np.zeros((0, 3)), "valid": np.zeros(0, bool)})()
    candidates = stereo_vo._candidate_poses(stub, previous, previous, 5, prior, last_kind="klt")
    assert stub.kinds == expected_kinds
    assert [c.kind for c in candidates] == expected_kinds
    stub.kinds = []  # after a pose from matches the order is matches first
    stereo_vo._candidate_poses(stub, previous, previous, 5, prior, last_kind="matches")
    assert stub.kinds == ["guided", "unguided", "klt", "klt"]


def test_refine_disparity_and_tracking_recover_subpixel_shifts():
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (120, 200)).astype(np.float32), (0, 0), 1.5)
    grid = np.mgrid[0:80, 0:160].astype(np.float32)

    def shifted(du, dv):  # image(v, u) = texture(v + 20 + dv, u + 20 + du), bicubic
        return cv2.remap(texture, grid[1] + 20 + du, grid[0] + 20 + dv, cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)

    left, right = shifted(0.0, 0.0), shifted(3.3, 0.0)  # left[v, u] = right[v, u - 3.3]: disparity 3.3
    uv = np.array([[40.0, 30.0], [80.5, 40.0], [120.0, 55.25]], np.float32)
    uvd = np.concatenate([uv, np.full((3, 1), 3.0, np.float32)], 1)  # integer-locked SGBM-like guess
    refined, valid = refine_disparity(left, right, uvd, np.ones(3, bool), 11)
    np.testing.assert_allclose(refined[:, 2], 3.3, atol=0.05)
    nxt = shifted(1.7, -0.6)  # the scene moves by (-1.7, +0.6) px in the next frame
    tracked, ok = track_klt(left, nxt, uv, 11, 1)
    assert ok.all()
    np.testing.assert_allclose(tracked - uv, np.tile([-1.7, 0.6], (3, 1)), atol=0.05)


def test_odometry_drift_of_a_scaled_straight_line():
    n, step = 51, 0.5
    T_world_cam = np.tile(np.eye(4), (n, 1, 1))
    T_world_cam[:, 2, 3] = step * np.arange(n)
    vo = np.linalg.inv(T_world_cam[1:]) @ T_world_cam[:-1]
    exact = odometry_drift(vo, T_world_cam)
    assert exact["path_length_m"] == pytest.approx(25.0)
    assert exact["end_translation_drift_pct"] == pytest.approx(0.0, abs=1e-9)
    scaled = vo.copy()
    scaled[:, :3, 3] *= 1.02
    drift = odometry_drift(scaled, T_world_cam)
    assert drift["end_translation_drift_pct"] == pytest.approx(2.0, rel=1e-6)
    assert drift["segment_translation_drift_pct"] == pytest.approx(2.0, rel=1e-3)
    assert drift["end_rotation_drift_deg_per_m"] == pytest.approx(0.0, abs=1e-9)
    # A constant yaw error of 0.01 rad per step: end rotation error 0.5 rad over 25 m.
    yawed = vo @ _pose([0, 1, 0], 0.01, [0, 0, 0])
    assert odometry_drift(yawed, T_world_cam)["end_rotation_drift_deg_per_m"] == pytest.approx(
        np.degrees(0.5) / 25.0, rel=1e-6)


def test_per_frame_errors_of_known_perturbations():
    n, step = 6, 1.0
    T_world_cam = np.tile(np.eye(4), (n, 1, 1))
    T_world_cam[:, 2, 3] = step * np.arange(n)
    true = np.linalg.inv(T_world_cam[1:]) @ T_world_cam[:-1]
    vo = true.copy()
    vo[1, :3, 3] *= 0.9  # 10 % short: 0.1 m error, scale 0.9
    vo[3] = true[3] @ _pose([0, 1, 0], np.radians(2.0), [0, 0, 0])  # 2° yaw error
    errors = per_frame_errors(vo, T_world_cam)
    np.testing.assert_allclose(errors["scale"], [1, 0.9, 1, 1, 1], atol=1e-12)
    np.testing.assert_allclose(errors["translation_m"], [0, 0.1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(errors["rotation_deg"], [0, 0, 0, 2.0, 0], atol=1e-6)
    with pytest.raises(ValueError, match="ground truth"):
        per_frame_errors(vo[:3], T_world_cam)


def test_static_euroc_frames_give_near_identity_odometry(shared_data, tmp_path):
    dataset = load_dataset(shared_data / "euroc_v101_micro", format="euroc")
    experience = dataset[0]
    vo, info = estimate_odometry(experience, DisparityCache(tmp_path / "disparity"), progress=False,
                                 **_TINY)
    assert vo.shape == (len(experience) - 1, 4, 4)
    assert not info["fallback"].any()
    T_last_first = chain_odometry(vo)[-1]
    assert np.linalg.norm(T_last_first[:3, 3]) < 0.02
    angle = np.degrees(np.arccos(np.clip((np.trace(T_last_first[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.5


def _constant_experience(root: pathlib.Path, n=4, size=(48, 64)):
    calib = StereoCalibration(fu=40.0, fv=40.0, cu=31.5, cv=23.5, baseline=0.24, width=size[1], height=size[0])
    lefts, rights = [], []
    for k in range(n):
        for side, paths in (("l", lefts), ("r", rights)):
            path = root / f"{side}{k}.png"
            write_image(path, np.full(size + (3,), 128, np.uint8))
            paths.append(path)
    return Experience("flat", calib, lefts, rights, np.arange(n, dtype=float))


def test_constant_images_fall_back_without_nan_and_results_are_cached(tmp_path):
    experience = _constant_experience(tmp_path)
    cache = DisparityCache(tmp_path / "cache")
    vo, info = estimate_odometry(experience, cache, progress=False, **_TINY)
    assert info["fallback"].all() and not info["cached"]
    np.testing.assert_array_equal(vo, np.tile(np.eye(4), (3, 1, 1)))
    again, info2 = estimate_odometry(experience, cache, progress=False, **_TINY)
    assert info2["cached"]
    np.testing.assert_array_equal(again, vo)
    with pytest.raises(ValueError, match="detector"):
        estimate_odometry(experience, cache, detector="surf")


def test_vo_on_the_tiny_world(tmp_path):
    config = get_world_config("tiny")
    config.hours = (12.0, 22.0)
    generate_world(config, tmp_path / "world", workers=1)
    dataset = load_dataset(tmp_path / "world")
    cache = DisparityCache(tmp_path / "disparity")
    noon, night = dataset
    vo, info = estimate_odometry(noon, cache, progress=False, **_TINY)
    drift = odometry_drift(vo, noon.ground_truth())
    # 128x64 images, 30 one-metre steps: far looser than the default world's ~1 %.
    assert drift["segment_translation_drift_pct"] < 10.0
    assert drift["segment_rotation_drift_deg_per_m"] < 1.0
    assert info["fallback"].sum() <= 5
    vo_night, info_night = estimate_odometry(night, cache, progress=False, **_TINY)
    assert np.all(np.isfinite(vo_night)) and vo_night.shape == (len(night) - 1, 4, 4)

    # Two worker processes, one per core, fresh results: each experience's VO as alone. An experience
    # with a closure that cannot be sent to a worker (its rectification, here the identity) runs in
    # this process: the first 10 frames of the noon drive, whose VO is the first 9 steps of the whole.
    from selfsup_jax.odometry.parallel import estimate_odometry_all
    start = dataclasses.replace(noon, left_paths=noon.left_paths[:10], right_paths=noon.right_paths[:10],
                                timestamps=noon.timestamps[:10], vo=None, transform=lambda left, right: (left, right))
    results = estimate_odometry_all([noon, night, start], cache, 2, result_dir=tmp_path / "vo_workers",
                                    progress=False, **_TINY)
    alone = [(vo, info["fallback"]), (vo_night, info_night["fallback"]), (vo[:9], info["fallback"][:9])]
    for (vo_worker, info_worker), (vo_alone, fallback_alone) in zip(results, alone):
        assert not info_worker["cached"]
        np.testing.assert_allclose(vo_worker, vo_alone, atol=1e-5)
        np.testing.assert_array_equal(info_worker["fallback"], fallback_alone)


def test_reprojection_jacobian_matches_forward_differentiation():
    from selfsup_jax.geometry import se3
    from selfsup_jax.geometry.stereo import stereo_to_points
    from selfsup_jax.odometry.stereo_vo import _reprojection_residuals
    rng = np.random.default_rng(3)
    calib = StereoCalibration(fu=200.0, fv=210.0, cu=128.0, cv=64.0, baseline=0.24, width=256, height=128)
    camera = StereoCamera.from_calibration(calib)
    p = np.stack([rng.uniform(-4, 4, 30), rng.uniform(-1, 1.5, 30), rng.uniform(3, 25, 30)], 1)
    with jax.enable_x64(True):
        T = jnp.asarray(_pose([0.1, 1.0, 0.05], 0.05, [0.05, -0.02, -0.9]), jnp.float64)
        uvd_src = jnp.asarray(_project(p, 200.0, 210.0, 128.0, 64.0, 0.24)) + 0.3
        uvd_trg = jnp.asarray(_project(p + [0.2, 0.0, -1.0], 200.0, 210.0, 128.0, 64.0, 0.24)) - 0.2
        p_src, _ = stereo_to_points(uvd_src, camera)
        p_trg, _ = stereo_to_points(uvd_trg, camera)
        _, _, J = _reprojection_residuals(T, uvd_src, uvd_trg, p_src, p_trg, camera, with_jacobian=True)
        numeric = jax.jacfwd(lambda xi: _reprojection_residuals(se3.exp(xi) @ T, uvd_src, uvd_trg, p_src, p_trg,
                                                                camera)[0])(jnp.zeros(6, jnp.float64))
    assert J.shape == (60, 3, 6)
    np.testing.assert_allclose(np.asarray(J), np.asarray(numeric), rtol=1e-7, atol=1e-7)
    assert np.abs(np.asarray(numeric)).max() > 1.0


def _worker_state(_):
    """What a worker process sees: its pid, its CPU cores, its BLAS thread setting."""
    import os
    return os.getpid(), frozenset(os.sched_getaffinity(0)), os.environ.get("OPENBLAS_NUM_THREADS")


def test_worker_pool_pins_each_worker_to_one_core():
    import os

    from selfsup_jax.odometry.parallel import available_cores, worker_pool

    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    with worker_pool(2) as pool:
        states = list(pool.map(_worker_state, range(6)))
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # the parent's environment is restored
    assert all(pid != os.getpid() for pid, _, _ in states)
    assert all(len(cores) == 1 and cores <= set(available_cores()) for _, cores, _ in states)
    assert all(blas == "1" for _, _, blas in states)
    if len(available_cores()) >= 2:  # two workers on two different cores
        assert len({pid for pid, _, _ in states}) <= 2
        by_pid = {pid: cores for pid, cores, _ in states}
        assert len(by_pid) == 1 or len(set(by_pid.values())) == 2
