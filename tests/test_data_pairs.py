"""Pair manifests: round trip, clear errors, and the ground-truth sampler's distances."""

import numpy as np
import pytest

from selfsup_jax.data import DatasetWriter, StereoCalibration, load_dataset
from selfsup_jax.data.experience import DataError
from selfsup_jax.data.pairs import Pairs, ground_truth_pairs, read_pairs, write_pairs


def _pairs():
    return Pairs.from_rows([("a", 0, "b", 3, 0.25, 1), ("b", 7, "c", 1, 0.5, 2)])


def test_round_trip(tmp_path):
    path = write_pairs(tmp_path / "p.csv", _pairs())
    back = read_pairs(path)
    assert list(back.rows()) == list(_pairs().rows())
    with pytest.raises(FileExistsError):
        write_pairs(path, _pairs())


def test_errors_name_row_and_column(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("source_experience,source_frame,target_experience,target_frame,path_cost,hops\n"
                    "a,0,b,x,0.1,1\n")
    with pytest.raises(DataError, match=r"row 2 column 'target_frame'"):
        read_pairs(path)
    path.write_text("src,trg\n")
    with pytest.raises(DataError, match="header"):
        read_pairs(path)


@pytest.fixture
def line_dataset(tmp_path):
    """Three experiences moving along z at different speeds (ground truth only)."""
    calib = StereoCalibration(20, 20, 15.5, 7.5, 0.2, 32, 16)
    image = np.zeros((16, 32, 3), np.uint8)
    with DatasetWriter(tmp_path / "ds") as writer:
        for e, speed in enumerate((1.0, 0.8, 1.25)):
            with writer.experience(f"e{e}", calib) as ew:
                for k in range(20):
                    T = np.eye(4)
                    T[2, 3] = k * speed
                    ew.add_frame(image, image, float(k), T)
    return load_dataset(tmp_path / "ds")


def test_ground_truth_pairs_are_close_and_valid(line_dataset):
    pairs = ground_truth_pairs(line_dataset, 50, seed=1, max_distance=0.5)
    pairs.validate(line_dataset)
    z = {e.name: e.ground_truth()[:, 2, 3] for e in line_dataset}
    for src, i, trg, j, _, _ in pairs.rows():
        assert src != trg
        assert abs(z[src][i] - z[trg][j]) <= 0.5
        # j is the nearest frame of the target experience.
        assert j == int(np.argmin(np.abs(z[trg] - z[src][i])))


def test_validate_rejects_out_of_range(line_dataset):
    bad = Pairs.from_rows([("e0", 0, "e1", 99, 0.0, 1)])
    with pytest.raises(DataError, match="target_frame"):
        bad.validate(line_dataset)
