"""Fuzzed inputs: random bytes and truncations of every data file give a DataError naming the file.

Each seeded case damages one file of a small folder-format dataset (or a pair manifest) and runs the
reader that uses it. The reader must either raise `DataError` with the file's path in the message,
or (when the damage left the meaning intact, e.g. only a final newline of calib.json was cut) return
exactly what it returns for the undamaged file. No other exception type may escape.

Overwriting a few bytes in place is fuzzed too, with the weaker rule that only DataError may escape:
a digit changed in a text file of the user's is a different, valid file (manifests, which carry a
digest, and PNGs, whose chunks carry CRCs, still must not read differently).
"""

import json
import pathlib

import numpy as np
import pytest

from selfsup_jax.data import CalibrationError, DatasetWriter, StereoCalibration, image_size, load_dataset
from selfsup_jax.data.experience import DataError
from selfsup_jax.data.pairs import Pairs, read_pairs, write_pairs

W, H = 20, 12
TARGETS = ("calib.json", "times.txt", "vo.txt", "poses_gt.txt", "dataset.json", "pairs.csv", "left.png")
CASES_PER_TARGET = {"random_bytes": 24, "truncate": 24, "overwrite": 12}  # 7 x 60 = 420 cases


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    rng = np.random.default_rng(0)
    calib = StereoCalibration(fu=30.0, fv=30.0, cu=9.5, cv=5.5, baseline=0.2, width=W, height=H)
    with DatasetWriter(root / "ds") as writer:
        with writer.experience("exp", calib) as ew:
            for k in range(3):
                T = np.eye(4)
                T[0, 3] = 0.37 * k
                ew.add_frame(*rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8), 0.1 * k + 0.123, T)
            vo = np.tile(np.eye(4), (2, 1, 1))
            vo[:, 2, 3] = -0.5123
            ew.set_vo(vo)
    write_pairs(root / "pairs.csv", Pairs.from_rows([("exp", 0, "exp", 1, 0.25, 0), ("exp", 2, "exp", 1, 1.5, 1),
                                                     ("exp", 1, "exp", 0, 0.75, 2)]))
    exp = root / "ds" / "exp"
    paths = {"calib.json": exp / "calib.json", "times.txt": exp / "times.txt", "vo.txt": exp / "vo.txt",
             "poses_gt.txt": exp / "poses_gt.txt", "dataset.json": root / "ds" / "dataset.json",
             "pairs.csv": root / "pairs.csv", "left.png": exp / "left" / "000001.png"}
    return root, paths


def _read(target: str, root: pathlib.Path, paths: dict):
    """What the readers make of the files, as plain values."""
    if target == "pairs.csv":
        return list(read_pairs(paths[target]).rows())
    experience = load_dataset(root / "ds")[0]
    if target == "left.png":
        return image_size(paths[target]), experience.stereo(1)[0].tobytes()
    return (experience.calibration.to_dict(), experience.timestamps.tolist(), experience.vo.tolist(),
            experience.ground_truth().tolist())


def _damage(data: bytes, mode: str, rng: np.random.Generator) -> bytes:
    if mode == "random_bytes":
        return rng.integers(0, 256, int(rng.integers(0, 2 * len(data) + 2)), dtype=np.uint8).tobytes()
    if mode == "truncate":
        return data[:int(rng.integers(0, len(data)))]
    damaged = bytearray(data)
    start = int(rng.integers(len(data)))
    span = int(rng.integers(1, 5))
    damaged[start:start + span] = rng.integers(0, 256, len(damaged[start:start + span]), dtype=np.uint8).tobytes()
    return bytes(damaged)


def test_fuzzed_files_raise_data_error_naming_the_file(data):
    root, paths = data
    reference = {t: _read(t, root, paths) for t in TARGETS}
    outcomes = {"data_error": 0, "unchanged": 0, "other_valid": 0}
    for t_index, target in enumerate(TARGETS):
        path = paths[target]
        pristine = path.read_bytes()
        for m_index, (mode, count) in enumerate(CASES_PER_TARGET.items()):
            for case in range(count):
                rng = np.random.default_rng([t_index, m_index, case])
                damaged = _damage(pristine, mode, rng)
                if damaged == pristine:
                    continue
                path.write_bytes(damaged)
                where = f"{target} {mode} case {case}: {damaged[:60]!r}"
                try:
                    result = _read(target, root, paths)
                except DataError as e:
                    assert str(path) in str(e), f"{where}: DataError does not name the file: {e}"
                    outcomes["data_error"] += 1
                    continue
                except Exception as e:  # noqa: BLE001 (the point: nothing but DataError may escape)
                    pytest.fail(f"{where}: {type(e).__name__} escaped: {e}")
                finally:
                    path.write_bytes(pristine)
                if result == reference[target]:
                    outcomes["unchanged"] += 1
                else:
                    # Only an in-place overwrite of a plain text file may read as different valid data.
                    assert mode == "overwrite" and target not in ("pairs.csv", "left.png"), \
                        f"{where}: read without error but differently"
                    outcomes["other_valid"] += 1
    total = sum(outcomes.values())
    assert total >= 400, outcomes
    assert outcomes["data_error"] >= 0.9 * total, outcomes


def test_manifest_cut_at_a_line_boundary_is_refused(data, tmp_path):
    """The case a final-newline rule cannot catch: whole rows missing. The check line does."""
    root, paths = data
    text = paths["pairs.csv"].read_text()
    cut = tmp_path / "pairs.csv"
    cut.write_text(text[:text.rstrip("\n").rindex("\n") + 1])  # the last row removed, newline intact
    with pytest.raises(DataError, match=rf"{cut}.*cut short or changed"):
        read_pairs(cut)
    # A manifest without the check line (written by hand) is read as it is.
    plain = tmp_path / "plain.csv"
    plain.write_text(text.split("\n", 1)[1])
    assert list(read_pairs(plain).rows()) == list(read_pairs(paths["pairs.csv"]).rows())


def test_numbers_beyond_range_are_data_errors_naming_the_file(tmp_path):
    """Numbers that are valid JSON but overflow a float, or have more digits than Python parses."""
    calib = StereoCalibration(fu=30.0, fv=30.0, cu=9.5, cv=5.5, baseline=0.2, width=W, height=H)
    with DatasetWriter(tmp_path / "ds") as writer:
        with writer.experience("exp", calib) as ew:
            ew.add_frame(np.zeros((H, W, 3), np.uint8), np.zeros((H, W, 3), np.uint8), 0.0)
    calib_file, index = tmp_path / "ds" / "exp" / "calib.json", tmp_path / "ds" / "dataset.json"
    good_calib, good_index = calib_file.read_text(), index.read_text()
    values = json.loads(good_calib)
    cases = [
        (calib_file, json.dumps({**values, "fu": 10**400}), r"field 'fu' must be a finite number"),
        (calib_file, json.dumps({**values, "width": 10**400}), r"field 'width' must be a positive integer"),
        (calib_file, json.dumps(values)[:-1] + ', "extra": ' + "7" * 5000 + "}", r"not valid JSON"),
        (index, good_index.rstrip()[:-1] + ', "extra": ' + "7" * 5000 + "}", r"not valid JSON"),
    ]
    for path, text, why in cases:
        path.write_text(text)
        with pytest.raises(DataError, match=rf"{path}: .*{why}"):
            load_dataset(tmp_path / "ds")
        calib_file.write_text(good_calib)
        index.write_text(good_index)
    assert load_dataset(tmp_path / "ds")[0].calibration.to_dict() == calib.to_dict()  # the files were restored
    with pytest.raises(CalibrationError, match=r"field 'baseline' must be a finite number, got 1000.*\(401 "):
        StereoCalibration(**{**values, "baseline": 10**400})
