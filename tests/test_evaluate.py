"""Teach & repeat evaluation: pair selection, keyframe association, errors, report, bad input."""

import gc
import json

import cv2
import numpy as np
import pytest
from training_data import write_plane_dataset

from experiments.configs import evaluate as evaluate_config
from selfsup_jax.data import Dataset, Experience, StereoCalibration, load_dataset
from selfsup_jax.data.calibration import default_T_sv
from selfsup_jax.data.pairs import Pairs, write_pairs
from selfsup_jax.evaluation import associations, runner
from selfsup_jax.evaluation import report as report_lib
from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.training import checkpoints

CALIB = StereoCalibration(fu=100.0, fv=100.0, cu=63.5, cv=31.5, baseline=0.24, width=128, height=64,
                          T_sv=default_T_sv(1.5, 15.0))


def _experience(name, hour=None, centres=None):
    n = 5 if centres is None else len(centres)
    poses = None
    if centres is not None:
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, 3] = centres
    return Experience(name, CALIB, [f"/nonexistent/{name}/{k}.png" for k in range(n)],
                      [f"/nonexistent/{name}/r{k}.png" for k in range(n)], np.arange(n, dtype=float),
                      metadata={} if hour is None else {"hour": hour},
                      ground_truth_loader=None if poses is None else (lambda p=poses: p))


def test_select_pairs_follows_table_one_hours():
    hours = [5.0, 6.0, 7.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 19.0, 20.0, 21.0, 22.0]
    dataset = Dataset(tuple(_experience(f"e{i}", h) for i, h in enumerate(hours)))
    pairs = associations.select_pairs(dataset, "auto", 6)
    # Table I: 09:42-06:44, 12:29-21:58, 20:44-12:29, 21:48-21:58, 21:58-05:34, 06:44-11:26, by nearest hour
    # (a repeat never equals its teach: 21:48 and 21:58 both map to 22:00, so the repeat is 21:00).
    expected = [(10.0, 7.0), (12.0, 22.0), (21.0, 12.0), (22.0, 21.0), (22.0, 6.0), (7.0, 12.0)]
    assert [(hours[t], hours[r]) for t, r in pairs] == expected
    assert associations.select_pairs(dataset, ["e1:e3", "4:0"], 0) == [(1, 3), (4, 0)]
    with pytest.raises(EvaluationError, match=r"pairs\[0\].*'nope'"):
        associations.select_pairs(dataset, ["nope:e1"])
    with pytest.raises(EvaluationError, match="same"):
        associations.select_pairs(dataset, ["e2:2"])


def test_ground_truth_association_is_nearest_centre():
    rng = np.random.default_rng(0)
    teach = _experience("t", centres=np.cumsum(rng.uniform(0.5, 1.5, (20, 3)), axis=0))
    repeat = _experience("r", centres=np.cumsum(rng.uniform(0.5, 1.5, (15, 3)), axis=0))
    got = associations.ground_truth_association(teach, repeat)
    c_t, c_r = teach.ground_truth()[:, :3, 3], repeat.ground_truth()[:, :3, 3]
    for k in range(15):
        assert got[k] == min(range(20), key=lambda j: np.sum((c_t[j] - c_r[k]) ** 2))


def _T(yaw=0.0, xyz=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
    T[:3, 3] = xyz
    return T


def test_frame_errors_measure_vehicle_frame_offsets():
    T_sv = CALIB.T_sv
    T_vs = np.linalg.inv(T_sv)
    # Map and live vehicles 0.4 m apart with 3 degrees of yaw between them; cameras on the same mount.
    T_world_map = (_T(0.3, (10.0, 5.0, 0.0)) @ T_vs)[None]
    T_world_live = (_T(0.35, (10.5, 5.4, 0.0)) @ T_vs)[None]
    T_true = np.linalg.inv(T_world_map[0]) @ T_world_live[0]
    lon, lat, head = report_lib.frame_errors(T_true[None], T_world_map, T_world_live, T_sv)
    np.testing.assert_allclose([lon[0], lat[0], head[0]], 0.0, atol=1e-5)
    # An estimate whose live vehicle sits 0.1 m left and 2 degrees anticlockwise of the true one.
    offset = _T(np.radians(2.0), (0.0, 0.1, 0.0))
    T_est = T_true @ T_sv @ offset @ T_vs
    lon, lat, head = report_lib.frame_errors(T_est[None], T_world_map, T_world_live, T_sv)
    np.testing.assert_allclose([lon[0], lat[0], np.degrees(head[0])], [0.0, 0.1, 2.0], atol=1e-4)


def test_summarize_matches_numpy():
    rng = np.random.default_rng(1)
    success = rng.random(40) > 0.3
    inliers = rng.integers(0, 50, 40)
    lateral, heading = rng.normal(0, 0.1, 40), rng.normal(0, 0.02, 40)
    s = report_lib.summarize(success, inliers, lateral, heading)
    assert s["success_rate"] == pytest.approx(success.mean())
    assert s["median_inliers"] == pytest.approx(np.median(inliers))
    assert s["lateral_rmse_m"] == pytest.approx(np.sqrt(np.mean(lateral[success] ** 2)))
    assert s["heading_rmse_deg"] == pytest.approx(np.sqrt(np.mean(np.degrees(heading[success]) ** 2)))
    empty = report_lib.summarize(success[:0], inliers[:0], lateral[:0], heading[:0])
    assert empty["frames"] == 0 and empty["lateral_rmse_m"] is None


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    root = tmp_path_factory.mktemp("plane") / "data"
    write_plane_dataset(root, num_experiences=2, num_frames=6)
    return root


def test_evaluation_of_known_plane_motion(plane, tmp_path):
    """Two traversals of a textured plane, one pixel apart: every frame localizes with ~zero error."""
    config = evaluate_config.get_config("tiny")
    config.pairs = ("exp_00:exp_01",)
    config.methods = ("sift", "akaze")
    config.associations = ("ground_truth",)
    config.max_frames = 0
    config.frame_stride = 1
    config.classical.max_keypoints = 300
    dataset = load_dataset(plane)
    held_out = tmp_path / "pairs_train.csv"
    # Frame 5 of both experiences appears in no training pair: the only held-out frame.
    write_pairs(held_out, Pairs.from_rows([("exp_00", k, "exp_01", k, 0.0, 1) for k in range(5)]))
    report, frames = runner.run_evaluation(config, dataset, None, train_pairs=held_out,
                                             cache_root=tmp_path / "cache")
    result = report["results"]["ground_truth"]["all"]["exp_00_exp_01"]["sift"]
    assert result["frames"] == 6 and result["success_rate"] == 1.0
    assert result["median_inliers"] >= 30
    for field in ("longitudinal", "lateral", "heading"):
        assert np.abs(frames[f"ground_truth/exp_00_exp_01/sift/{field}"]).max() < 0.01
    np.testing.assert_array_equal(frames["ground_truth/exp_00_exp_01/teach_frames"], np.arange(6))
    assert report["results"]["ground_truth"]["held_out"]["exp_00_exp_01"]["sift"]["frames"] == 1
    out = report_lib.write_outputs(tmp_path / "eval", report, frames, 6)
    text = (out / "report.md").read_text()
    assert "| sift |" in text and "held-out" in text
    assert json.loads((out / "report.json").read_text())["methods"] == ["sift", "akaze"]
    assert (out / "inliers_ground_truth_exp_00_exp_01.png").is_file()
    with pytest.raises(FileExistsError, match="eval"):
        report_lib.write_outputs(out, report, frames, 6)


def test_missing_inputs_are_clear_errors(plane, tmp_path):
    dataset = load_dataset(plane)
    with pytest.raises(EvaluationError, match="correspondences.npz.*not found"):
        associations.load_stage1_graph(tmp_path / "correspondences.npz", dataset)
    np.savez(tmp_path / "other.npz", names=np.array(["a", "b"]), edges=np.zeros((0, 2), np.int64))
    with pytest.raises(EvaluationError, match=r"other.npz: experiences \[.a., .b.\] are not among the dataset.s"):
        associations.load_stage1_graph(tmp_path / "other.npz", dataset)
    # The dataset's own experiences, but not in its order: stage 1 of another dataset too.
    np.savez(tmp_path / "swapped.npz", names=np.array(["exp_01", "exp_00"]), edges=np.zeros((0, 2), np.int64))
    with pytest.raises(EvaluationError, match="swapped.npz.*in its order"):
        associations.load_stage1_graph(tmp_path / "swapped.npz", dataset)
    with pytest.raises(checkpoints.CheckpointError, match="config.json.*not found"):
        checkpoints.load_learned(tmp_path / "no_such_workdir")
    workdir = tmp_path / "train"
    workdir.mkdir()
    (workdir / "config.json").write_text(json.dumps({"model": {"width": 0.25, "image_height": 64}}))
    with pytest.raises(checkpoints.CheckpointError, match=r"model\.width: 0\.25 \(saved\) vs 0\.5"):
        checkpoints.load_learned(workdir, requested_model={"width": 0.5, "image_height": 64})
    with pytest.raises(checkpoints.CheckpointError, match="checkpoints: no checkpoint found"):
        checkpoints.load_learned(workdir)
    config = evaluate_config.get_config("tiny")
    with pytest.raises(EvaluationError, match="needs --workdir"):
        runner.evaluate(config, None, plane, tmp_path / "out")
    config.methods = ("surf",)
    with pytest.raises(EvaluationError, match="unknown method 'surf'"):
        runner.run_evaluation(config, dataset)


# Orbax reports the failed array read from a background coroutine as well as raising it.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_checkpoint_from_another_config_names_the_field(tmp_path):
    import jax

    from experiments.configs import tiny
    from selfsup_jax.training.state import create_state

    config = tiny.get_config()
    config.model.image_height, config.model.image_width = 32, 64  # tiny.py takes them from the data
    state = create_state(config, jax.random.key(0))[0]
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, state, {checkpoints.BEST_METRIC: 1.0})
    manager.close()
    checkpoints.write_config(tmp_path, config)
    assert checkpoints.load_learned(tmp_path).step == 1
    # config.json now describes a wider network than the one saved.
    config.model.width = 1 / 8
    checkpoints.write_config(tmp_path, config)
    with pytest.raises(checkpoints.CheckpointError, match=r"model\.width: .*4 channels.*0\.0625.*0\.125"):
        checkpoints.load_learned(tmp_path)
    gc.collect()  # inside this test's warning filter: collects Orbax's abandoned read coroutine
