"""The training-target monitor: which pose each training pair trains against, and how often it is right."""

import numpy as np
import pytest

from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import read_pairs
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import targets
from selfsup_jax.training.classical_teacher import ClassicalPose
from selfsup_jax.training.relight import NightRelight
from training_data import write_plane_dataset


def _shifted(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_summarise_against_hand_counts():
    kinds = ["vo", "vo", "estep", "estep", "classical"]
    in_loss = np.array([True, True, True, False, True])
    errors = [0.05, 0.2, 0.3, 9.0, 0.01]
    T_target = np.stack([_shifted(e) for e in errors])
    night = np.array([False, True, False, True, False])
    out = targets.summarise(kinds, in_loss, T_target, np.tile(np.eye(4), (5, 1, 1)), night)
    assert out["num_pairs"] == 5 and out["night_num_pairs"] == 2
    assert out["vo_share"] == pytest.approx(0.4) and out["vo_in_loss_share"] == pytest.approx(0.4)
    assert out["vo_median_error_m"] == pytest.approx(0.125)
    assert out["vo_right_share"] == pytest.approx(0.5)
    # The E-step pair left out of the loss (9 m off) counts in the share, not in the error.
    assert out["estep_share"] == pytest.approx(0.4) and out["estep_in_loss_share"] == pytest.approx(0.2)
    assert out["estep_median_error_m"] == pytest.approx(0.3) and out["estep_right_share"] == 0.0
    assert out["classical_right_share"] == 1.0 and out["vo_relit_share"] == 0.0
    assert out["vo_relit_median_error_m"] is None
    assert out["night_vo_share"] == pytest.approx(0.5) and out["night_vo_median_error_m"] == pytest.approx(0.2)
    assert out["night_estep_in_loss_share"] == 0.0 and out["night_estep_median_error_m"] is None


def test_target_report_names_each_pairs_target(tmp_path):
    write_plane_dataset(tmp_path / "world", num_frames=5)
    dataset = load_dataset(tmp_path / "world")
    pairs = read_pairs(tmp_path / "world" / "pairs_train.csv")
    odometry = {e.name: np.tile(_shifted(-0.1), (len(e) - 1, 1, 1)) for e in dataset}
    accepted_row = ("exp_00", 2, "exp_01", 2)

    class Teacher:
        def pose(self, row, *args):
            return ClassicalPose(_shifted(0.02), row == accepted_row, 40, 50)

    cache = DisparityCache(tmp_path / "cache")
    loader = data_lib.PairLoader(dataset, pairs, cache, odometry=odometry, teacher=Teacher(),
                                 relight=NightRelight(), relight_fraction=0.5, seed=1)
    plain = data_lib.PairLoader(dataset, pairs, cache)
    rows = [("exp_00", k, "exp_00", k + 1) for k in range(4)] + [("exp_01", k + 1, "exp_01", k) for k in range(4)]
    rows += [accepted_row, ("exp_01", 3, "exp_00", 3)]
    # Which temporal pairs were re-lit, observed on the images themselves.
    a, b = loader.load_rows(rows), plain.load_rows(rows)
    relit = [not (np.array_equal(a.source_image[j], b.source_image[j])
                  and np.array_equal(a.target_image[j], b.target_image[j])) for j in range(len(rows))]
    assert 0 < sum(relit[:8]) < 8 and not any(relit[8:])
    kinds = targets.pair_sources(loader, rows, a.prior_valid)
    assert kinds == ["vo_relit" if r else "vo" for r in relit[:8]] + ["classical", "estep"]
    # With every re-lit temporal pair a same-frame pair and every taught cross-drive pair re-lit, the
    # kinds say so, observed on the images: a same-frame pair's two images are one frame.
    both = data_lib.PairLoader(dataset, pairs, cache, odometry=odometry, teacher=Teacher(), relight=NightRelight(),
                               relight_fraction=0.5, seed=1, relight_self_fraction=1.0, relight_cross_fraction=1.0)
    c = both.load_rows(rows)
    kinds = targets.pair_sources(both, rows, c.prior_valid)
    relit_cross = not (np.array_equal(c.source_image[8], b.source_image[8])
                       and np.array_equal(c.target_image[8], b.target_image[8]))
    assert kinds[:8] == ["relit_self" if r else "vo" for r in relit[:8]]
    assert relit_cross and kinds[8:] == ["classical_relit", "estep"]
    for j in np.flatnonzero(relit[:8]):
        assert both.effective_row(rows[j])[1] == both.effective_row(rows[j])[3]

    def estimate(batch):  # the E-step: 0.3 m off, succeeds with 20 of 100 valid points
        n = batch.size
        return {"T_ts": np.tile(_shifted(0.3), (n, 1, 1)), "num_inliers": np.full(n, 20),
                "num_valid": np.full(n, 100), "success": np.ones(n, bool)}

    T_gt = data_lib.relative_ground_truth(dataset, rows)
    report = targets.target_report(loader, rows, estimate, T_gt, np.zeros(len(rows), bool), 2, 0.1)
    assert report["estep_share"] == pytest.approx(0.1) and report["estep_in_loss_share"] == pytest.approx(0.1)
    assert report["classical_share"] == pytest.approx(0.1)
    assert report["vo_share"] + report["vo_relit_share"] == pytest.approx(0.8)
    # Errors against the plane world's true motion (from its ground truth, not from the targets).
    expected_estep = np.linalg.norm((np.linalg.inv(T_gt[9]) @ _shifted(0.3))[:3, 3])
    assert report["estep_median_error_m"] == pytest.approx(expected_estep, rel=1e-6)
    expected_classical = np.linalg.norm((np.linalg.inv(T_gt[8]) @ _shifted(0.02))[:3, 3])
    assert report["classical_median_error_m"] == pytest.approx(expected_classical, rel=1e-6)
    # The E-step gate: 20 inliers of 100 valid points is below a 25 % inlier ratio.
    gated = targets.target_report(loader, rows, estimate, T_gt, np.zeros(len(rows), bool), 2, 0.25)
    assert gated["estep_share"] == pytest.approx(0.1) and gated["estep_in_loss_share"] == 0.0
