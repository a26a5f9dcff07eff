"""Training data path: deterministic batch order, host batches without NaN, prefetching, metrics log."""

import json

import numpy as np
import pytest

from selfsup_jax.data import load_dataset
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.training.data import (Prefetcher, make_batch, manifest_rows, relative_ground_truth,
                                      train_indices, training_rows)
from selfsup_jax.training.train import MetricsLog
from training_data import calibration, write_plane_dataset


def test_train_indices_visit_every_pair_once_per_epoch_and_depend_only_on_the_step():
    num_pairs, batch = 10, 4
    stream = np.concatenate([train_indices(s, batch, num_pairs, seed=3) for s in range(10)])
    for epoch in range(4):
        assert sorted(stream[epoch * num_pairs:(epoch + 1) * num_pairs]) == list(range(num_pairs))
    assert not np.array_equal(stream[:num_pairs], stream[num_pairs:2 * num_pairs])  # reshuffled
    np.testing.assert_array_equal(train_indices(7, batch, num_pairs, seed=3), stream[28:32])
    assert not np.array_equal(train_indices(0, batch, num_pairs, seed=4), stream[:4])
    big = train_indices(0, 25, num_pairs, seed=0)  # a batch larger than the manifest wraps epochs
    assert sorted(big[:10]) == list(range(10)) and sorted(big[10:20]) == list(range(10))


def test_training_rows_mix_in_temporal_pairs_deterministically(tmp_path):
    root = tmp_path / "plane"
    write_plane_dataset(root, num_experiences=2, num_frames=5, height=32, width=64, disparity=6)
    dataset, pairs = load_dataset(root), read_pairs(root / "pairs_train.csv")
    plain = training_rows(3, 6, pairs, dataset, seed=1)
    assert plain == manifest_rows(pairs, train_indices(3, 6, len(pairs), seed=1))
    mixed = [training_rows(s, 6, pairs, dataset, seed=1, temporal_fraction=0.5, temporal_max_gap=2)
             for s in range(20)]
    assert mixed[3] == training_rows(3, 6, pairs, dataset, seed=1, temporal_fraction=0.5, temporal_max_gap=2)
    temporal = [r for rows in mixed for r in rows if r[0] == r[2]]  # the manifest pairs two experiences
    assert 0.3 < len(temporal) / 120 < 0.7
    assert all(1 <= abs(r[1] - r[3]) <= 2 and 0 <= min(r[1], r[3]) and max(r[1], r[3]) < 5 for r in temporal)


def test_temporal_pairs_never_touch_what_stage_1_left_out(tmp_path):
    from selfsup_jax.data import DataError
    from selfsup_jax.training.data import read_exclusions

    root = tmp_path / "plane"
    write_plane_dataset(root, num_experiences=3, num_frames=6, height=32, width=64, disparity=6)
    dataset, pairs = load_dataset(root), read_pairs(root / "pairs_train.csv")
    report = tmp_path / "report.json"
    report.write_text(json.dumps({"quality": {"left_out_experiences": ["exp_02"],
                                              "left_out_frames": {"exp_00": [{"frame": 2, "textured_share": 0.0},
                                                                             {"frame": 3, "textured_share": 0.01}]}}}))
    excluded = read_exclusions(report)
    assert excluded == {"exp_02": None, "exp_00": {2, 3}}
    rows = [r for s in range(40) for r in training_rows(s, 6, pairs, dataset, seed=2, temporal_fraction=1.0,
                                                        temporal_max_gap=2, excluded=excluded)]
    assert {r[0] for r in rows} == {"exp_00", "exp_01"}  # every slot temporal; exp_02 never drawn
    assert not [r for r in rows if r[0] == "exp_00" and {r[1], r[3]} & {2, 3}]
    assert [r for r in rows if r[0] == "exp_00"]  # the rest of exp_00 still is
    # No record (no file, or a report without the gate's part): the same pairs as without exclusions.
    assert read_exclusions(tmp_path / "missing.json") == {}
    plain = [training_rows(s, 6, pairs, dataset, seed=2, temporal_fraction=0.5) for s in range(5)]
    assert plain == [training_rows(s, 6, pairs, dataset, seed=2, temporal_fraction=0.5, excluded={}) for s in range(5)]
    report.write_text('{"quality": {"left_out_frames": {"exp_00": [{"frame": "x"}]}}}')
    with pytest.raises(DataError, match="report.json"):
        read_exclusions(report)


def test_make_batch_replaces_nan_by_zero_and_a_mask():
    disparity = np.array([[[1.5, np.nan], [np.inf, 3.0]]], np.float32)
    image = np.full((1, 2, 2, 3), 255, np.uint8)
    batch = make_batch(image, image, disparity, disparity, np.array([[1.0, 1.0, 0.5, 0.5, 0.2]]))
    np.testing.assert_array_equal(batch.source_disparity, [[[1.5, 0.0], [0.0, 3.0]]])
    np.testing.assert_array_equal(batch.source_valid, [[[True, False], [False, True]]])
    assert batch.source_image.dtype == np.float32 and batch.source_image.max() == 1.0
    np.testing.assert_allclose(batch.camera.baseline, [0.2])
    assert batch.T_ts_gt is None


def test_relative_ground_truth_is_the_known_sliding_camera_translation(tmp_path):
    root = tmp_path / "plane"
    write_plane_dataset(root, num_experiences=2, num_frames=3, height=32, width=64, disparity=6, frame_step=3)
    pairs = read_pairs(root / "pairs_train.csv")
    T = relative_ground_truth(load_dataset(root), manifest_rows(pairs, range(len(pairs))))
    calib = calibration(32, 64)
    depth = calib.fu * calib.baseline / 6
    for i in range(len(pairs)):
        o_src = 3 * pairs.source_frame[i] + int(pairs.source_experience[i][-2:])
        o_trg = 3 * pairs.target_frame[i] + int(pairs.target_experience[i][-2:])
        expected = np.eye(4)
        expected[0, 3] = (o_src - o_trg) * depth / calib.fu  # T_ts = T_world_t^-1 T_world_s
        np.testing.assert_allclose(T[i], expected, atol=1e-6)


def test_prefetcher_delivers_steps_in_order_and_reraises_errors():
    def load(step):
        if step == 4:
            raise ValueError("bad frame")
        return step * 10

    prefetch = Prefetcher(load, 2, 6)
    assert [prefetch.get(2), prefetch.get(3)] == [20, 30]
    with pytest.raises(ValueError, match="bad frame"):
        prefetch.get(4)
    prefetch.close()
    prefetch = Prefetcher(load, 0, 3)
    with pytest.raises(RuntimeError, match="expected 0"):
        prefetch.get(1)
    prefetch.close()


def test_metrics_log_truncates_to_the_restored_step_and_drops_a_cut_line(tmp_path):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step in range(5):
        log.write({"step": step, "split": "train", "loss": float(step)})
    log.write({"step": 4, "split": "val", "median_inliers": 3.0})
    with log.path.open("a") as f:
        f.write('{"step": 5, "split": "tr')  # killed mid-line
    assert [r["step"] for r in log.read()] == [0, 1, 2, 3, 4, 4]
    log.truncate(2)
    assert [json.loads(line)["step"] for line in log.path.read_text().splitlines()] == [0, 1, 2]
    log.truncate(None)
    assert log.read() == []
