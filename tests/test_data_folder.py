"""Folder format: write -> read round trip, atomic writes, overwrite policy, lazy image loading."""

import cv2
import numpy as np
import pytest

from selfsup_jax.data import (DatasetWriter, StereoCalibration, default_T_sv, load_dataset,
                              write_dataset)
from selfsup_jax.data import experience as experience_module
from selfsup_jax.data.experience import DataError

W, H = 24, 16


def _rigid(rng, scale=1.0):
    """Random rigid transform via QR (independent of the code under test)."""
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Q, rng.normal(scale=scale, size=3)
    return T


def _calib():
    return StereoCalibration(fu=20.0, fv=21.0, cu=11.5, cv=7.25, baseline=0.3, width=W, height=H,
                             T_sv=default_T_sv(height=1.2, pitch_down_deg=5.0))


def _write_sample(root, rng, overwrite=False):
    """Two experiences (3 frames with vo and gt incl. one unknown pose; 1 frame, no vo/gt)."""
    images = rng.integers(0, 256, size=(4, 2, H, W, 3), dtype=np.uint8)
    poses = np.stack([_rigid(rng) for _ in range(3)])
    poses[1] = np.nan
    vo = np.stack([_rigid(rng, 0.1) for _ in range(2)])
    times = np.array([0.5, 0.6, 0.75])
    with DatasetWriter(root, name="sample", metadata={"route": "loop", "n": 2},
                       overwrite=overwrite) as writer:
        with writer.experience("day", _calib(), {"hour": 12.5, "condition": "sun"}) as ew:
            for k in range(3):
                ew.add_frame(images[k, 0], images[k, 1], times[k], poses[k])
            ew.set_vo(vo)
        with writer.experience("night", _calib(), {"hour": 23.0}) as ew:
            ew.add_frame(images[3, 0], images[3, 1], 100.0)
    return images, poses, vo, times


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    images, poses, vo, times = _write_sample(tmp_path / "ds", rng)
    ds = load_dataset(tmp_path / "ds")
    assert ds.names == ["day", "night"] and ds.name == "sample"
    assert ds.metadata == {"route": "loop", "n": 2}
    day, night = ds
    assert day.metadata == {"hour": 12.5, "condition": "sun"} and night.metadata == {"hour": 23.0}
    for name in ("fu", "fv", "cu", "cv", "baseline", "width", "height"):
        assert getattr(day.calibration, name) == getattr(_calib(), name)
    np.testing.assert_allclose(day.calibration.T_sv, _calib().T_sv, atol=1e-12)
    np.testing.assert_allclose(day.timestamps, times, atol=1e-9)
    np.testing.assert_allclose(day.vo, vo, rtol=1e-8, atol=1e-8)
    gt = day.ground_truth()
    assert np.all(np.isnan(gt[1]))
    np.testing.assert_allclose(gt[[0, 2]], poses[[0, 2]], rtol=1e-8, atol=1e-8)
    for k in range(3):
        left, right = day.stereo(k)
        np.testing.assert_array_equal(left, images[k, 0])
        np.testing.assert_array_equal(right, images[k, 1])
        np.testing.assert_array_equal(day.left(k), images[k, 0])
    assert night.vo is None and not night.has_ground_truth
    np.testing.assert_array_equal(night.right(0), images[3, 1])

    # A second copy through write_dataset reads back identically.
    copy = load_dataset(write_dataset(ds, tmp_path / "copy"))
    np.testing.assert_array_equal(copy["day"].stereo(2)[1], images[2, 1])
    np.testing.assert_allclose(copy["day"].vo, vo, rtol=1e-8, atol=1e-8)
    assert np.all(np.isnan(copy["day"].ground_truth()[1]))


def test_single_frame_experience_with_empty_vo(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    with DatasetWriter(tmp_path / "one") as writer:
        with writer.experience("only", _calib()) as ew:
            ew.add_frame(image, image, 0.0)
            ew.set_vo(np.zeros((0, 4, 4)))
    experience = load_dataset(tmp_path / "one")[0]
    assert len(experience) == 1 and experience.vo.shape == (0, 4, 4)


def test_overwrite_refused_then_allowed(tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "ds"
    first, *_ = _write_sample(root, rng)
    with pytest.raises(FileExistsError, match="overwrite"):
        _write_sample(root, rng)
    np.testing.assert_array_equal(load_dataset(root)["day"].left(0), first[0, 0])
    second, *_ = _write_sample(root, rng, overwrite=True)
    assert not np.array_equal(first[0, 0], second[0, 0])
    np.testing.assert_array_equal(load_dataset(root)["day"].left(0), second[0, 0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_exception_inside_writer_leaves_nothing(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(tmp_path / "ds") as writer:
            with writer.experience("a", _calib()) as ew:
                ew.add_frame(image, image, 0.0)
            with writer.experience("b", _calib()) as ew:
                ew.add_frame(image, image, 0.0)
                raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    # An error raised by the writer itself (bad vo shape on close) is just as clean.
    with pytest.raises(DataError, match="vo"):
        with DatasetWriter(tmp_path / "ds") as writer:
            with writer.experience("a", _calib()) as ew:
                ew.add_frame(image, image, 0.0)
                ew.set_vo(np.zeros((3, 4, 4)))
    assert list(tmp_path.iterdir()) == []


def test_writer_rejects_bad_frames(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(DataError, match="left image has shape"):
        with DatasetWriter(tmp_path / "ds") as writer:
            with writer.experience("a", _calib()) as ew:
                ew.add_frame(image[:-1], image, 0.0)
    with pytest.raises(DataError, match="timestamp"):
        with DatasetWriter(tmp_path / "ds") as writer:
            with writer.experience("a", _calib()) as ew:
                ew.add_frame(image, image, 1.0)
                ew.add_frame(image, image, 0.5)
    with pytest.raises(DataError, match="plain folder name"):
        with DatasetWriter(tmp_path / "ds") as writer:
            with writer.experience("../escape", _calib()):
                pass
    assert list(tmp_path.iterdir()) == []


def test_loading_decodes_no_image_and_keeps_paths_only(tmp_path, monkeypatch):
    n = 2000
    image = np.zeros((4, 4, 3), np.uint8)
    calib = StereoCalibration(fu=4.0, fv=4.0, cu=1.5, cv=1.5, baseline=0.1, width=4, height=4)
    with DatasetWriter(tmp_path / "big") as writer:
        with writer.experience("long", calib) as ew:
            for k in range(n):
                ew.add_frame(image, image, 0.1 * k)
    decoded = []
    real_imread = cv2.imread
    monkeypatch.setattr(experience_module.cv2, "imread",
                        lambda *a, **k: decoded.append(a[0]) or real_imread(*a, **k))
    experience = load_dataset(tmp_path / "big")[0]
    assert len(experience) == n and decoded == []
    arrays = [v for v in vars(experience).values() if isinstance(v, np.ndarray)]
    assert sum(a.nbytes for a in arrays) <= 8 * n  # the timestamps, nothing image-sized
    experience.stereo(n - 1)
    assert [p.endswith("001999.png") for p in decoded] == [True, True]
