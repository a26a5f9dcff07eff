"""The trivial "no motion" reference: identity row, slopes, share better than identity, validation, match report."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
from training_data import write_plane_dataset

from experiments.configs import evaluate as evaluate_config
from selfsup_jax import plotting
from selfsup_jax.data import Dataset, load_dataset
from selfsup_jax.data.calibration import default_T_sv
from selfsup_jax.evaluation import methods, runner
from selfsup_jax.evaluation import report as report_lib
from selfsup_jax.localization import metrics
from selfsup_jax.training.train import validation_pose_metrics

T_SV = default_T_sv(1.5, 15.0)
T_VS = np.linalg.inv(T_SV)


def _T(yaw=0.0, xyz=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(axis, float) * yaw)[0]
    T[:3, 3] = xyz
    return T


def _scene(lateral, yaw, seed=0):
    """Camera poses of map and live frames whose live vehicle sits (0.2, lateral, 0) m and `yaw` rad off the map's."""
    rng = np.random.default_rng(seed)
    T_world_map, T_world_live, V = [], [], []
    for y, a in zip(lateral, yaw):
        W = _T(rng.uniform(-np.pi, np.pi), (*rng.uniform(-50, 50, 2), 0.0))  # map vehicle in the world
        V.append(_T(a, (0.2, y, 0.0)))  # live vehicle in the map vehicle's frame
        T_world_map.append(W @ T_VS)
        T_world_live.append(W @ V[-1] @ T_VS)
    return np.stack(T_world_map), np.stack(T_world_live), np.stack(V)


def _camera_pose(V):
    """The camera-frame T_map_live of vehicle-frame relative poses V."""
    return T_SV @ V @ T_VS


LATERAL = np.array([0.5, -0.3, 0.8, -0.1, 0.25, -0.6, 0.05, 0.4])
YAW = np.radians([2.0, -3.0, 1.0, 4.0, -1.5, 0.5, -2.5, 3.5])


def test_true_offsets_are_the_vehicle_frame_lateral_offset_and_yaw():
    T_world_map, T_world_live, _ = _scene(LATERAL, YAW)
    lateral, yaw = report_lib.true_offsets(T_world_map, T_world_live, T_SV)
    np.testing.assert_allclose(lateral, LATERAL, atol=1e-4)
    np.testing.assert_allclose(yaw, YAW, atol=1e-5)


def test_slopes_and_share_of_perfect_identity_and_doubled_estimates():
    T_world_map, T_world_live, V = _scene(LATERAL, YAW)
    true = report_lib.true_offsets(T_world_map, T_world_live, T_SV)
    n = len(LATERAL)
    _, identity_lateral, _ = report_lib.frame_errors(np.tile(np.eye(4), (n, 1, 1)), T_world_map, T_world_live, T_SV)

    def summary(T_est, success):
        _, lateral, heading = report_lib.frame_errors(T_est, T_world_map, T_world_live, T_SV)
        _, est_lateral, est_yaw = metrics.vehicle_offsets(T_est, T_SV)
        return report_lib.summarize(success, np.full(n, 50), lateral, heading, true_offset=true,
                                  estimated_offset=(est_lateral, est_yaw), identity_lateral=identity_lateral)

    every = np.ones(n, bool)
    perfect = summary(_camera_pose(V), every)
    assert perfect["lateral_slope"] == pytest.approx(1.0, abs=1e-4)
    assert perfect["heading_slope"] == pytest.approx(1.0, abs=1e-4)
    assert perfect["share_lateral_below_identity"] == 1.0  # every true offset is nonzero
    assert perfect["lateral_rmse_over_identity"] == pytest.approx(0.0, abs=1e-3)

    identity = summary(np.tile(np.eye(4), (n, 1, 1)), every)
    assert identity["lateral_slope"] == 0.0 and identity["heading_slope"] == 0.0
    assert identity["share_lateral_below_identity"] == 0.0
    assert identity["lateral_rmse_over_identity"] == pytest.approx(1.0)

    doubled = np.stack([_T(2 * a, (0.2, 2 * y, 0.0)) for y, a in zip(LATERAL, YAW)])
    twice = summary(_camera_pose(doubled), every)
    assert twice["lateral_slope"] == pytest.approx(2.0, abs=1e-4)
    assert twice["heading_slope"] == pytest.approx(2.0, abs=1e-4)

    # Failed frames are out of the slope and count as not better than the identity.
    failed = every.copy()
    failed[[1, 4]] = False
    wrong = V.copy()
    wrong[[1, 4], 1, 3] = 5.0  # far off, but failed
    partial = summary(_camera_pose(wrong), failed)
    assert partial["lateral_slope"] == pytest.approx(1.0, abs=1e-4)
    assert partial["share_lateral_below_identity"] == pytest.approx(6 / 8)
    assert partial["successes"] == 6


def test_identity_lateral_rmse_is_the_rms_of_the_true_offsets():
    # No yaw: the identity's lateral error is minus the true lateral offset.
    T_world_map, T_world_live, _ = _scene(LATERAL, np.zeros_like(YAW))
    T_id, success, inliers = methods.identity_estimates(len(LATERAL))
    assert success.all() and not inliers.any() and np.array_equal(T_id, np.tile(np.eye(4), (len(LATERAL), 1, 1)))
    _, lateral, heading = report_lib.frame_errors(T_id, T_world_map, T_world_live, T_SV)
    s = report_lib.summarize(success, inliers, lateral, heading)
    assert s["lateral_rmse_m"] == pytest.approx(np.sqrt(np.mean(LATERAL ** 2)), rel=1e-5)
    assert s["heading_rmse_deg"] == pytest.approx(0.0, abs=1e-4)
    # With yaw, the map vehicle seen from the live one: y of V⁻¹ = −cos(yaw) · lateral (V's x is 0.2 m).
    T_world_map, T_world_live, V = _scene(LATERAL, YAW)
    _, lateral, heading = report_lib.frame_errors(T_id, T_world_map, T_world_live, T_SV)
    by_hand = -(np.cos(YAW) * LATERAL - np.sin(YAW) * 0.2)
    np.testing.assert_allclose(lateral, by_hand, atol=1e-4)
    assert report_lib.summarize(success, inliers, lateral, heading)["heading_rmse_deg"] == pytest.approx(
        np.sqrt(np.mean(np.degrees(YAW) ** 2)), rel=1e-4)


def test_metric_helpers_edge_cases():
    assert metrics.slope_through_origin(np.ones(3), np.zeros(3)) is None
    assert metrics.slope_through_origin(np.ones(3), np.ones(3), np.zeros(3, bool)) is None
    assert metrics.slope_through_origin([2.0, 4.0, 100.0], [1.0, 2.0, 3.0], [True, True, False]) == pytest.approx(2.0)
    assert metrics.share_below(np.zeros(0), np.zeros(0)) is None
    assert metrics.share_below([0.1, -0.1, 0.3], [0.2, 0.2, -0.2]) == pytest.approx(2 / 3)
    assert metrics.share_below([0.1, 0.1], [0.2, 0.2], [True, False]) == 0.5
    s = report_lib.summarize(np.zeros(0, bool), np.zeros(0), np.zeros(0), np.zeros(0), true_offset=(np.zeros(0),) * 2,
                           estimated_offset=(np.zeros(0),) * 2, identity_lateral=np.zeros(0))
    assert s["lateral_slope"] is None and s["share_lateral_below_identity"] is None
    assert s["lateral_rmse_over_identity"] is None
    # One success where the drives coincide: the identity is exact there, and no ratio to it is given.
    lateral = np.array([0.44, 0.1])
    success = np.array([True, False])
    s = report_lib.summarize(success, np.array([12, 0]), lateral, np.zeros(2), identity_lateral=np.array([6e-10, 0.3]))
    assert s["lateral_rmse_m"] == pytest.approx(0.44) and s["lateral_rmse_over_identity"] is None
    s = report_lib.summarize(success, np.array([12, 0]), lateral, np.zeros(2), identity_lateral=np.array([0.02, 0.3]))
    assert s["lateral_rmse_over_identity"] == pytest.approx(22.0)


def test_validation_pose_metrics_against_identity():
    rng = np.random.default_rng(3)
    k = 9
    T_gt = np.stack([_T(rng.uniform(0.05, 0.3), rng.normal(0, 1.0, 3), rng.normal(size=3) / np.sqrt(3))
                     for _ in range(k)])
    for T in T_gt:  # unit rotation axes for the angle by hand below
        T[:3, :3] = cv2.Rodrigues(cv2.Rodrigues(T[:3, :3])[0])[0]
    offsets = rng.uniform(0.0, 3.0, k)  # translation error of each estimate
    T_est = T_gt.copy()
    T_est[:, 0, 3] += offsets
    success = np.array([True, True, False, True, True, True, False, True, True])
    got = validation_pose_metrics(T_est, T_gt, success)
    t_norm = np.linalg.norm(T_gt[:, :3, 3], axis=1)
    angle = np.degrees([np.linalg.norm(cv2.Rodrigues(T[:3, :3])[0]) for T in T_gt])
    assert got["median_translation_error_m"] == pytest.approx(np.median(offsets))
    assert got["median_rotation_error_deg"] == pytest.approx(0.0, abs=1e-5)
    assert got["success_median_translation_error_m"] == pytest.approx(np.median(offsets[success]))
    assert got["median_identity_translation_error_m"] == pytest.approx(np.median(t_norm))
    assert got["median_identity_rotation_error_deg"] == pytest.approx(np.median(angle), rel=1e-6)
    assert got["share_beats_identity"] == pytest.approx(np.mean(success & (offsets < t_norm)))
    assert 0 < got["share_beats_identity"] < np.mean(success)  # the draw has both kinds of pair


def test_val_pose_error_curve_has_a_flat_identity_reference(tmp_path, monkeypatch):
    from selfsup_jax.training import curves

    drawn = {}
    line_plot = plotting.line_plot

    def capture(series, title="", *args, **kwargs):
        drawn[title] = series
        return line_plot(series, title, *args, **kwargs)

    monkeypatch.setattr(curves.plotting, "line_plot", capture)
    val = lambda step, t, identity: {"step": step, "split": "val", "median_inliers": 10.0, "mean_inliers": 11.0,
                                     "median_translation_error_m": t, "median_rotation_error_deg": 2 * t,
                                     **({} if identity is None else {"median_identity_translation_error_m": identity})}
    # The first line comes from a run logged before the identity figures existed.
    paths = curves.write_curves(tmp_path, [val(0, 3.0, None), val(4, 2.0, 1.5), val(8, 1.0, 1.5)])
    assert tmp_path / "val_pose_error.png" in paths
    steps, identity = drawn["validation median pose error (all pairs)"]["identity translation (m)"]
    np.testing.assert_array_equal(steps, [0, 4, 8])
    np.testing.assert_array_equal(identity, [1.5, 1.5, 1.5])


def test_target_visibility_leaves_out_points_outside_or_behind():
    disparity = np.full((10, 20), 4.0)  # fu·b / d = 100 · 0.2 / 4 = 5 m everywhere
    valid = np.ones((10, 20), bool)
    valid[:, 15:] = False
    uv = np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0], [-0.6, 4.0], [19.4, 9.4], [19.6, 2.0], [17.0, 3.0],
                   [5.0, 5.0]])
    depth = np.array([5.0, 5.3, 5.5, 5.0, 5.0, 5.0, 50.0, -1.0])
    in_view, occluded = metrics.target_visibility(uv, depth, disparity, valid, 100.0, 0.2)
    # 5 · 1.05 + 0.1 = 5.35 m is the limit; unknown target disparity (column 17) is not an occlusion.
    np.testing.assert_array_equal(in_view, [True, True, True, False, True, False, True, False])
    np.testing.assert_array_equal(occluded, [False, False, True, False, False, False, False, False])


def test_scatter_plot_draws_points_and_diagonal():
    image = plotting.scatter_plot({"a": ([0.0, 0.5, -0.3], [0.1, 0.4, np.nan])}, "t", "x", "y", diagonal=True)
    assert image.shape == (480, 560, 3) and image.dtype == np.uint8
    assert (image != 255).any()


@pytest.fixture(scope="module")
def side_mounted(tmp_path_factory):
    """The plane dataset with a forward-looking camera mount: its sideways (camera x) offsets are lateral."""
    root = tmp_path_factory.mktemp("plane_baselines") / "data"
    write_plane_dataset(root, num_experiences=2, num_frames=6)
    dataset = load_dataset(root)
    mount = lambda e: dataclasses.replace(e, calibration=dataclasses.replace(e.calibration, T_sv=T_SV))
    return Dataset(tuple(mount(e) for e in dataset), name=dataset.name)


def _config(methods):
    config = evaluate_config.get_config("tiny")
    config.pairs = ("exp_00:exp_01",)
    config.methods = methods
    config.associations = ("ground_truth",)
    config.max_frames = 0
    config.frame_stride = 1
    config.classical.max_keypoints = 300
    return config


def test_identity_row_needs_no_features(side_mounted, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the identity must not detect features")

    monkeypatch.setattr(methods.classical, "detect", refuse)
    monkeypatch.setattr(methods.classical, "make_detector", refuse)
    report, frames = runner.run_evaluation(_config(()), side_mounted, cache_root=tmp_path / "cache")
    assert report["methods"] == [] and report["reference_methods"] == {"identity": "identity (no motion)"}
    row = report["results"]["ground_truth"]["all"]["exp_00_exp_01"]["identity"]
    prefix = "ground_truth/exp_00_exp_01/identity"
    np.testing.assert_array_equal(frames[f"{prefix}/T_map_live"], np.tile(np.eye(4), (6, 1, 1)))
    assert frames[f"{prefix}/success"].all() and not frames[f"{prefix}/num_inliers"].any()
    # By hand: the true relative poses in the vehicle frame (no yaw here, so the identity's error is −y).
    teach, repeat = side_mounted["exp_00"].ground_truth(), side_mounted["exp_01"].ground_truth()
    assoc = frames["ground_truth/exp_00_exp_01/teach_frames"]
    V = T_VS @ np.linalg.inv(teach[assoc]) @ repeat[np.arange(6)] @ T_SV
    assert np.abs(V[:, 1, 3]).min() > 0.01  # one pixel sideways at 3 m: about 0.03 m
    np.testing.assert_allclose(frames["ground_truth/exp_00_exp_01/true_lateral"], V[:, 1, 3], atol=1e-6)
    assert row["lateral_rmse_m"] == pytest.approx(np.sqrt(np.mean(V[:, 1, 3] ** 2)), rel=1e-4)
    assert row["success_rate"] == 1.0 and row["median_inliers"] == 0.0
    assert row["lateral_slope"] == 0.0 and row["share_lateral_below_identity"] == 0.0
    assert row["heading_slope"] is None  # every true yaw is zero


def test_sift_next_to_identity(side_mounted, tmp_path):
    report, frames = runner.run_evaluation(_config(("sift",)), side_mounted, cache_root=tmp_path / "cache")
    rows = report["results"]["ground_truth"]["all"]["exp_00_exp_01"]
    sift, identity = rows["sift"], rows["identity"]
    assert sift["success_rate"] == 1.0
    assert sift["lateral_slope"] == pytest.approx(1.0, abs=0.15)
    assert sift["share_lateral_below_identity"] == 1.0
    assert sift["lateral_rmse_over_identity"] == pytest.approx(sift["lateral_rmse_m"] / identity["lateral_rmse_m"])
    assert sift["lateral_rmse_over_identity"] < 0.3
    true = frames["ground_truth/exp_00_exp_01/true_lateral"]
    est = frames["ground_truth/exp_00_exp_01/sift/estimated_lateral"]
    assert sift["lateral_slope"] == pytest.approx(np.sum(est * true) / np.sum(true ** 2))
    out = report_lib.write_outputs(tmp_path / "eval", report, frames, 6)
    text = (out / "report.md").read_text()
    assert "| identity (no motion) |" in text and "| sift |" in text and "Δy RMSE ÷ identity's" in text
    saved = json.loads((out / "report.json").read_text())
    assert saved["results"]["ground_truth"]["all"]["exp_00_exp_01"]["identity"]["lateral_slope"] == 0.0
    assert (out / "offsets_ground_truth_exp_00_exp_01_sift.png").is_file()
    assert not (out / "offsets_ground_truth_exp_00_exp_01_identity.png").exists()
    with np.load(out / "frames.npz") as saved_frames:
        assert "ground_truth/exp_00_exp_01/identity/lateral" in saved_frames


def test_rmse_ratio_compares_the_same_frames():
    # A method that succeeds only on the small-offset frames must not look better than the identity
    # there: the identity's RMSE is taken over the same successful frames.
    lateral_identity = np.array([0.1, -0.1, 2.0, -2.0])
    lateral = np.array([0.1, -0.1, 0.0, 0.0])  # as bad as the identity where it succeeds
    success = np.array([True, True, False, False])
    s = report_lib.summarize(success, np.zeros(4), lateral, np.zeros(4), identity_lateral=lateral_identity)
    assert s["lateral_rmse_over_identity"] == pytest.approx(1.0)


def test_learned_cell_divisor_takes_one_keypoint_per_smaller_cell_of_the_same_logits():
    # The extractor with divisor 4 (cells of 16 // 4 = 4 px) against a NumPy softmax expectation over
    # every 4x4 block of the network's own per-pixel logits.
    import jax

    from selfsup_jax.extractor.inference import _network_outputs, make_extractor
    from selfsup_jax.training.state import init_params
    from training_data import tiny_config

    config = tiny_config()
    model = config.model
    assert model.cell_size == 16
    params = init_params(config, jax.random.key(0))
    image = np.random.default_rng(3).integers(0, 256, (model.image_height, model.image_width, 3), dtype=np.uint8)
    small = methods.evaluation_model_config(model, 4)
    assert small.cell_size == 4 and model.cell_size == 16  # the training's config is left as it is
    keypoints = np.asarray(make_extractor(params, small)(image).keypoints)
    out = _network_outputs(params, image, model)  # the network's per-pixel logits
    logits = np.asarray(out.keypoint_logits[0], np.float64) / float(model.softmax_temperature)
    expected = []
    for r in range(0, model.image_height, 4):
        for c in range(0, model.image_width, 4):
            block = logits[r:r + 4, c:c + 4]
            w = np.exp(block - block.max())
            w /= w.sum()
            vv, uu = np.mgrid[r:r + 4, c:c + 4]
            expected.append(((w * uu).sum(), (w * vv).sum()))
    assert keypoints.shape == (model.image_height * model.image_width // 16, 2)
    np.testing.assert_allclose(keypoints, np.array(expected), atol=2e-3)
    assert methods.evaluation_model_config(model, 1) is model
    assert methods.evaluation_model_config(dict(model), 16)["cell_size"] == 1
    for bad in (0, 3, 32):
        with pytest.raises(methods.EvaluationError, match="learned_cell_divisor"):
            methods.evaluation_model_config(model, bad)
    # The evaluation's learned method takes the divisor from its config.
    config = evaluate_config.get_config("tiny")
    config.methods, config.learned_cell_divisor = ("learned",), 4
    settings = methods.LocalizationSettings.from_config(config.localization)
    built, _ = methods.build_methods(config, settings, {"learned": (params, model)})
    np.testing.assert_allclose(np.asarray(built["learned"].features([image])[0].keypoints), np.array(expected),
                               atol=2e-3)
