"""UTIAS multi-experience reader on small files written in that layout."""

import cv2
import numpy as np
import pytest

from selfsup_jax.data import experience as experience_module
from selfsup_jax.data import load_dataset, write_image
from selfsup_jax.data.experience import DataError
from training_data import assert_damaged_text_names_the_file

# Predecessor's Grizzly vehicle -> camera transform, as printed in its code.
GRIZZLY = np.array([[0.000796327, -1.0, 0.0, 0.119873],
                    [-0.330472, -0.000263164, -0.943816, 1.49473],
                    [0.943815, 0.000751586, -0.330472, 0.354804],
                    [0.0, 0.0, 0.0, 1.0]])
W, H = 128, 96  # a quarter of 512x384, same aspect ratio


def _rigid(rng, scale=1.0, angle=0.3):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(-angle, angle)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    T[:3, 3] = rng.normal(scale=scale, size=3)
    return T


def _row(ids, T):
    return ", ".join([str(i) for i in ids] + [repr(float(x)) for x in T[:3, :].ravel()])


def _images(run_dir, poses, rng, size=(W, H)):
    for side in ("left", "right"):
        (run_dir / "images" / side).mkdir(parents=True)
        for p in poses:
            write_image(run_dir / "images" / side / f"{p:06d}.png",
                        rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))


def _write_utias(root, rng, T_sv):
    """Teach run 0 (poses 0-3, loop-closing edge 3 -> 0), repeat 1 (poses 0-2, pose 2 not
    localised), repeat 2 (pose 5 localised against repeat 1). Returns camera-frame truth."""
    T_vs = np.linalg.inv(T_sv)
    teach = [np.eye(4)]
    for _ in range(3):
        teach.append(teach[-1] @ _rigid(rng, 0.5, 0.1))
    repeat = [teach[q] @ _rigid(rng, 0.2, 0.05) for q in (0, 1, 2)]
    repeat2 = repeat[0] @ _rigid(rng, 0.2, 0.05)

    def vehicle(T_cam_next_this):
        return T_vs @ T_cam_next_this @ T_sv

    run0 = root / "run_000000"
    _images(run0, range(4), rng)
    rows = [_row((0, k, 0, k + 1), vehicle(np.linalg.inv(teach[k + 1]) @ teach[k])) for k in range(3)]
    rows.append(_row((0, 3, 0, 0), vehicle(np.linalg.inv(teach[0]) @ teach[3])))
    (run0 / "transforms_temporal.txt").write_text("\n".join(rows) + "\n")
    run1 = root / "run_000001"
    _images(run1, range(3), rng)
    rows = [_row((1, p, 0, p), vehicle(np.linalg.inv(teach[p]) @ repeat[p])) for p in (0, 1)]
    (run1 / "transforms_spatial.txt").write_text("\n".join(rows) + "\n")
    (run1 / "timestamps_images.txt").write_text("0,1500000000000000000\n1,1500000000250000000\n"
                                                "2,1500000000500000000\n")
    run2 = root / "run_000002"
    _images(run2, [5], rng)
    (run2 / "transforms_spatial.txt").write_text(
        _row((2, 5, 1, 0), vehicle(np.linalg.inv(repeat[0]) @ repeat2)) + "\n")
    return teach, repeat, repeat2


def test_reads_runs_vo_and_ground_truth(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    root = tmp_path / "multiseason_small"
    teach, repeat, repeat2 = _write_utias(root, rng, GRIZZLY)
    decoded = []
    real_imread = cv2.imread
    monkeypatch.setattr(experience_module.cv2, "imread",
                        lambda *a, **k: decoded.append(a[0]) or real_imread(*a, **k))
    ds = load_dataset(root)  # format and calibration both inferred
    assert decoded == []  # frames stay on disk until asked for
    assert ds.names == ["run_000000", "run_000001", "run_000002"]
    run0, run1, run2 = ds
    assert run0.metadata["role"] == "teach" and run1.metadata["role"] == "repeat"

    # Multiseason calibration scaled by 1/4 with pixel centres at integers.
    c = run0.calibration
    assert (c.width, c.height) == (W, H)
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline],
                               [388.425 / 4, 388.425 / 4, (253.502 + 0.5) / 4 - 0.5,
                                (196.822 + 0.5) / 4 - 0.5, 0.239946])
    np.testing.assert_allclose(c.T_sv, GRIZZLY, atol=2e-6)

    # vo[k] = T_{k+1,k} in the camera frame; the loop-closing edge is not odometry.
    expected_vo = [np.linalg.inv(teach[k + 1]) @ teach[k] for k in range(3)]
    np.testing.assert_allclose(run0.vo, expected_vo, atol=1e-5)
    assert run1.vo is None and run2.vo is None

    np.testing.assert_allclose(run0.ground_truth(), teach, atol=1e-5)
    gt1 = run1.ground_truth()
    np.testing.assert_allclose(gt1[:2], repeat[:2], atol=1e-5)
    assert np.all(np.isnan(gt1[2]))
    np.testing.assert_allclose(run2.ground_truth()[0], repeat2, atol=1e-5)

    np.testing.assert_allclose(run1.timestamps, 1.5e9 + np.array([0.0, 0.25, 0.5]), atol=1e-6)
    assert run1.metadata["timestamps"] == "images"
    np.testing.assert_array_equal(run0.timestamps, [0, 1, 2, 3])
    assert run2.left_paths[0].name == "000005.png"
    assert run1.stereo(2)[0].shape == (H, W, 3)


def test_explicit_calibration_t_sv_and_run_subset(tmp_path):
    rng = np.random.default_rng(1)
    T_sv = _rigid(rng, 1.0, 1.0)
    teach, repeat, _ = _write_utias(tmp_path / "data", rng, T_sv)
    ds = load_dataset(tmp_path / "data", format="utias", calibration="inthedark", T_sv=T_sv,
                      runs=[1])
    assert ds.names == ["run_000001"]
    c = ds[0].calibration
    np.testing.assert_allclose([c.fu, c.baseline], [387.777 / 4, 0.239965])
    np.testing.assert_allclose(c.T_sv, T_sv, atol=1e-12)
    np.testing.assert_allclose(ds[0].ground_truth()[:2], repeat[:2], atol=1e-6)


def test_utias_errors(tmp_path):
    rng = np.random.default_rng(2)
    root = tmp_path / "data"
    _write_utias(root, rng, GRIZZLY)
    with pytest.raises(DataError, match="calibration='multiseason' or 'inthedark'"):
        load_dataset(root)
    with pytest.raises(DataError, match="'summer' is unknown"):
        load_dataset(root, calibration="summer")
    with pytest.raises(DataError, match="run_000007 not found"):
        load_dataset(root, calibration="inthedark", runs=[7])

    (root / "run_000001" / "images" / "right" / "000001.png").unlink()
    with pytest.raises(DataError, match=r"run_000001/images/right/000001\.png.*not found"):
        load_dataset(root, calibration="inthedark")
    _images(root / "run_000003", [0], rng, size=(100, 90))
    with pytest.raises(DataError, match=r"run_000003.*100x90.*512x384"):
        load_dataset(root, calibration="inthedark", runs=[0, 3])

    temporal = root / "run_000000" / "transforms_temporal.txt"
    lines = temporal.read_text().splitlines()
    temporal.write_text("\n".join(lines[:1] + lines[2:]) + "\n")
    with pytest.raises(DataError, match=r"transforms_temporal\.txt.*\(0, 1\) to \(0, 2\)"):
        load_dataset(root, calibration="inthedark", runs=[0])
    temporal.write_text(lines[0][: lines[0].rindex(",")] + "\n")
    with pytest.raises(DataError, match=r"transforms_temporal\.txt: line 1 has 15"):
        load_dataset(root, calibration="inthedark", runs=[0])


def test_damaged_text_files_are_data_errors_naming_the_file(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "data"
    _write_utias(root, rng, GRIZZLY)
    for path in (root / "run_000000" / "transforms_temporal.txt", root / "run_000001" / "transforms_spatial.txt",
                 root / "run_000001" / "timestamps_images.txt"):
        assert_damaged_text_names_the_file(
            path, lambda: load_dataset(root, calibration="inthedark").experiences[1].ground_truth())
    stamps = root / "run_000001" / "timestamps_images.txt"
    stamps.write_text("inf,1500000000000000000\n")
    with pytest.raises(DataError, match=rf"{stamps}: line 1 is not `pose_id, timestamp_ns`"):
        load_dataset(root, calibration="inthedark")
