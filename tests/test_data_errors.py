"""Bad input gets a clear error naming the file or field (docs/CONVENTIONS.md §6)."""

import json
import math

import numpy as np
import pytest

from selfsup_jax.data import (CalibrationError, DatasetWriter, StereoCalibration, image_size,
                              load_dataset, write_image)
from selfsup_jax.data.experience import DataError

W, H = 20, 12
GOOD = dict(fu=30.0, fv=30.0, cu=9.5, cv=5.5, baseline=0.2, width=W, height=H)


def _dataset(root, frames=2):
    rng = np.random.default_rng(0)
    with DatasetWriter(root) as writer:
        with writer.experience("exp", StereoCalibration(**GOOD)) as ew:
            for k in range(frames):
                ew.add_frame(*rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8), float(k))
    return root


@pytest.mark.parametrize("field, value, why", [
    ("fu", -3.0, "positive"), ("fv", 0.0, "positive"), ("baseline", -0.1, "positive"),
    ("cu", 25.0, "outside"), ("cv", -2.0, "outside"), ("cu", math.nan, "finite"),
    ("baseline", math.inf, "finite"), ("width", 0, "positive integer"), ("fu", "abc", "number"),
])
def test_invalid_calibration_names_field(field, value, why):
    with pytest.raises(CalibrationError, match=rf"field '{field}' .*{why}"):
        StereoCalibration(**{**GOOD, field: value})


def test_invalid_calibration_file_is_named(tmp_path):
    root = _dataset(tmp_path / "ds")
    calib_file = root / "exp" / "calib.json"
    calib_file.write_text(json.dumps({**GOOD, "fu": -1.0}))
    with pytest.raises(DataError, match=r"calib\.json.*'fu'"):
        load_dataset(root)
    values = dict(GOOD)
    del values["baseline"]
    calib_file.write_text(json.dumps(values))
    with pytest.raises(DataError, match=r"calib\.json.*missing.*baseline"):
        load_dataset(root)
    calib_file.write_text("{not json")
    with pytest.raises(DataError, match=r"calib\.json.*JSON"):
        load_dataset(root)


def test_missing_image(tmp_path):
    root = _dataset(tmp_path / "ds")
    experience = load_dataset(root)[0]
    (root / "exp" / "left" / "000001.png").unlink()
    with pytest.raises(DataError, match=r"left/000001\.png.*not found"):
        experience.stereo(1)
    with pytest.raises(DataError, match=r"missing .*left/000001\.png"):
        load_dataset(root)


def test_corrupt_image(tmp_path):
    root = _dataset(tmp_path / "ds")
    bad = root / "exp" / "right" / "000000.png"
    bad.write_bytes(b"\x00garbage, not a png" * 10)
    experience = load_dataset(root)[0]
    with pytest.raises(DataError, match=r"right/000000\.png.*cannot decode"):
        experience.stereo(0)
    with pytest.raises(DataError, match=r"000000\.png.*cannot decode"):
        image_size(bad)
    # A PNG signature followed by truncated data is just as corrupt.
    good = (root / "exp" / "left" / "000000.png").read_bytes()
    bad.write_bytes(good[:40])
    with pytest.raises(DataError, match=r"right/000000\.png.*cannot decode"):
        experience.right(0)


def test_left_right_size_mismatch(tmp_path):
    root = _dataset(tmp_path / "ds")
    write_image(root / "exp" / "right" / "000001.png", np.zeros((H, W + 2, 3), np.uint8))
    experience = load_dataset(root)[0]
    with pytest.raises(DataError, match=r"right/000001\.png.*differs from the left image"):
        experience.stereo(1)
    # Both images resized together no longer match the calibration.
    write_image(root / "exp" / "left" / "000001.png", np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(DataError, match=r"left/000001\.png.*calibration says 20x12"):
        experience.stereo(1)


def test_dataset_json_names_missing_experience(tmp_path):
    root = _dataset(tmp_path / "ds")
    index = json.loads((root / "dataset.json").read_text())
    index["experiences"].append({"name": "ghost", "path": "ghost"})
    (root / "dataset.json").write_text(json.dumps(index))
    with pytest.raises(DataError, match=r"dataset\.json.*'ghost'.*missing folder"):
        load_dataset(root)
    index["experiences"] = []
    (root / "dataset.json").write_text(json.dumps(index))
    with pytest.raises(DataError, match=r"dataset\.json.*'experiences'"):
        load_dataset(root)


def test_empty_experience(tmp_path):
    root = _dataset(tmp_path / "ds")
    (root / "exp" / "times.txt").write_text("")
    with pytest.raises(DataError, match=r"'exp' is empty.*times\.txt"):
        load_dataset(root)
    (root / "exp" / "times.txt").write_text("0.0\n1.0\n")
    for image in (root / "exp" / "left").iterdir():
        image.unlink()
    with pytest.raises(DataError, match=r"exp/left: no images"):
        load_dataset(root)


def test_bad_times_and_poses(tmp_path):
    root = _dataset(tmp_path / "ds")
    (root / "exp" / "times.txt").write_text("0.0\nlater\n")
    with pytest.raises(DataError, match=r"times\.txt.*parse"):
        load_dataset(root)
    (root / "exp" / "times.txt").write_text("1.0\n0.0\n")
    with pytest.raises(DataError, match=r"'timestamps'.*non-decreasing"):
        load_dataset(root)
    (root / "exp" / "times.txt").write_text("0.0\n1.0\n")
    (root / "exp" / "vo.txt").write_text(" ".join(["1"] * 11) + "\n")
    with pytest.raises(DataError, match=r"vo\.txt.*12 numbers"):
        load_dataset(root)
    (root / "exp" / "vo.txt").write_text(" ".join(["nan"] * 12) + "\n")
    with pytest.raises(DataError, match=r"vo\.txt.*non-finite"):
        load_dataset(root)


def test_unknown_format_and_missing_root(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="cannot tell the dataset format"):
        load_dataset(tmp_path / "empty")
    with pytest.raises(DataError, match="unknown dataset format 'bogus'"):
        load_dataset(tmp_path / "empty", format="bogus")
