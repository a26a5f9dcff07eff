"""KITTI odometry reader on written files and on the shared KITTI stereo pair."""

import cv2
import numpy as np
import pytest

from selfsup_jax.data import compute_disparity, load_dataset, write_image
from selfsup_jax.data import experience as experience_module
from selfsup_jax.data.experience import DataError

W, H = 40, 24
K = np.array([[30.0, 0.0, 19.5], [0.0, 31.0, 11.0], [0.0, 0.0, 1.0]])
# Translation from camera 0 to camera i (rectified), KITTI-like: cam2 is 6 cm left of cam0.
T_CAM = {0: [0.0, 0.0, 0.0], 1: [-0.54, 0.0, 0.0], 2: [0.06, -0.0003, 0.0027], 3: [-0.47, 0.002, 0.003]}


def _projection(i):
    return K @ np.hstack([np.eye(3), np.asarray(T_CAM[i])[:, None]])


def _calib_text(keys=(0, 1, 2, 3)):
    return "".join(f"P{i}: " + " ".join(f"{x:.12e}" for x in _projection(i).ravel()) + "\n"
                   for i in keys) + "Tr: " + " ".join(["0"] * 12) + "\n"


def _pose(rng):
    a = rng.uniform(-1, 1)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = rng.normal(size=3)
    return T


def _write_sequence(root, name, n, rng, colour=True, poses=True):
    seq = root / "sequences" / name
    folders = ("image_0", "image_1") + (("image_2", "image_3") if colour else ())
    for folder in folders:
        (seq / folder).mkdir(parents=True)
        for k in range(n):
            write_image(seq / folder / f"{k:06d}.png",
                        rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    (seq / "calib.txt").write_text(_calib_text())
    (seq / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(n)))
    T_world_cam0 = np.stack([_pose(rng) for _ in range(n)])
    if poses:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{name}.txt").write_text(
            "".join(" ".join(repr(float(x)) for x in T[:3].ravel()) + "\n" for T in T_world_cam0))
    return T_world_cam0


def test_reads_sequences_calibration_and_ground_truth(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    T0 = _write_sequence(tmp_path, "00", 3, rng)
    _write_sequence(tmp_path, "01", 2, rng, colour=False, poses=False)
    decoded = []
    real_imread = cv2.imread
    monkeypatch.setattr(experience_module.cv2, "imread",
                        lambda *a, **k: decoded.append(a[0]) or real_imread(*a, **k))
    ds = load_dataset(tmp_path)
    assert decoded == []  # sizes come from the PNG header, frames stay on disk
    assert ds.names == ["00", "01"]
    seq0, seq1 = ds
    assert seq0.metadata["camera"] == "colour" and seq1.metadata["camera"] == "grey"

    c = seq0.calibration
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv], [30.0, 31.0, 19.5, 11.0])
    np.testing.assert_allclose(c.baseline, 0.06 - (-0.47), atol=1e-9)
    assert (c.width, c.height) == (W, H)
    np.testing.assert_allclose(seq1.calibration.baseline, 0.54, atol=1e-9)
    np.testing.assert_allclose(seq0.timestamps, [0.0, 0.1, 0.2])
    assert seq0.left_paths[1].parent.name == "image_2" and seq1.right_paths[0].parent.name == "image_1"

    # Camera 2's centre is at -t_2 in camera-0 coordinates; its orientation is camera 0's.
    gt = seq0.ground_truth()
    centre = np.einsum("nij,j->ni", T0[:, :3, :3], -np.asarray(T_CAM[2])) + T0[:, :3, 3]
    np.testing.assert_allclose(gt[:, :3, 3], centre, atol=1e-9)
    np.testing.assert_allclose(gt[:, :3, :3], T0[:, :3, :3], atol=1e-12)
    assert not seq1.has_ground_truth

    grey = load_dataset(tmp_path / "sequences" / "00", camera="grey")[0]
    np.testing.assert_allclose(grey.ground_truth(), T0, atol=1e-12)
    assert grey.left_paths[0].parent.name == "image_0"
    np.testing.assert_allclose(grey.calibration.T_sv @ np.linalg.inv(seq0.calibration.T_sv),
                               np.linalg.inv(np.vstack([np.hstack([np.eye(3), np.c_[T_CAM[2]]]),
                                                        [0, 0, 0, 1]])), atol=1e-9)
    only = load_dataset(tmp_path, sequences=[1])
    assert only.names == ["01"]


def test_kitti_errors(tmp_path):
    rng = np.random.default_rng(1)
    _write_sequence(tmp_path, "00", 2, rng)
    seq = tmp_path / "sequences" / "00"
    (seq / "calib.txt").write_text(_calib_text(keys=(0, 1, 2)))
    with pytest.raises(DataError, match=r"calib\.txt: field 'P3'"):
        load_dataset(tmp_path)
    assert load_dataset(tmp_path, camera="grey")[0].calibration.baseline == pytest.approx(0.54)
    (seq / "calib.txt").write_text(_calib_text())
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    with pytest.raises(DataError, match=r"image_2/000002\.png: image file not found"):
        load_dataset(tmp_path)
    (seq / "times.txt").write_text("")
    with pytest.raises(DataError, match=r"times\.txt: no timestamps"):
        load_dataset(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.1\n")
    (seq / "calib.txt").write_text(_calib_text().replace("P3: ", "P3: oops "))
    with pytest.raises(DataError, match=r"calib\.txt: line 4"):
        load_dataset(tmp_path)
    swapped = _calib_text().replace("P2:", "PX:").replace("P3:", "P2:").replace("PX:", "P3:")
    (seq / "calib.txt").write_text(swapped)
    with pytest.raises(DataError, match=r"'baseline'.*right"):
        load_dataset(tmp_path)
    with pytest.raises(DataError, match="camera 'infrared' is unknown"):
        load_dataset(tmp_path, camera="infrared")


def test_shared_kitti_pair_in_odometry_layout(tmp_path, shared_data):
    src = shared_data / "kitti_stereo"
    seq = tmp_path / "sequences" / "00"
    for folder, name in (("image_0", "left.png"), ("image_1", "right.png")):
        (seq / folder).mkdir(parents=True)
        (seq / folder / "000000.png").symlink_to(src / name)
    f, cx, cy, b = 718.856, 607.1928, 185.2157, 0.573  # data README
    P0 = [[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]]
    P1 = [[f, 0, cx, -f * b], [0, f, cy, 0], [0, 0, 1, 0]]
    (seq / "calib.txt").write_text("".join(
        f"{k}: " + " ".join(f"{x:.6e}" for x in np.ravel(P)) + "\n" for k, P in (("P0", P0), ("P1", P1))))
    (seq / "times.txt").write_text("0.000000e+00\n")

    experience = load_dataset(tmp_path)[0]
    c = experience.calibration
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline], [f, f, cx, cy, b], rtol=1e-6)
    assert (c.width, c.height) == (1241, 376)
    left, right = experience.stereo(0)
    assert left.shape == (376, 1241, 3) and np.array_equal(left[..., 0], left[..., 2])

    # Cross-check SGBM against the disparity image that ships with the pair (8-bit, 0 = unknown).
    disparity = compute_disparity(left, right, calibration=c)
    reference = cv2.imread(str(src / "left_sequence" / "disparity.png"), cv2.IMREAD_UNCHANGED)
    both = np.isfinite(disparity) & (reference > 0)
    assert both.mean() > 0.5
    error = np.abs(disparity - reference.astype(np.float32))[both]
    assert np.median(error) < 1.0 and np.mean(error < 2.0) > 0.85
    depth = f * b / disparity[np.isfinite(disparity)]
    assert depth.min() >= 0.1 and depth.max() <= 400.0


def _not_text(good: bytes) -> dict[str, bytes]:
    """Damaged copies of a text file: a byte that is not UTF-8, a NUL byte, a cut inside a UTF-8 character."""
    return {"not UTF-8": good[:5] + b"\xff" + good[5:], "NUL": good[:5] + b"\x00" + good[5:],
            "cut character": good + "é".encode()[:1]}


def test_damaged_text_files_are_data_errors_naming_the_file(tmp_path):
    rng = np.random.default_rng(4)
    _write_sequence(tmp_path, "00", 2, rng)
    seq = tmp_path / "sequences" / "00"
    for path in (seq / "calib.txt", seq / "times.txt"):
        good = path.read_bytes()
        for name, damaged in _not_text(good).items():
            path.write_bytes(damaged)
            with pytest.raises(DataError, match=rf"{path}: (not UTF-8 text|contains NUL bytes)"):
                load_dataset(tmp_path)
        path.write_bytes(good)
    poses = tmp_path / "poses" / "00.txt"
    experience = load_dataset(tmp_path)[0]
    good = poses.read_bytes()
    poses.write_bytes(good[:good.index(b"\n") + 1])  # one row for two frames
    with pytest.raises(DataError, match=rf"{poses}: 1 rows, expected 2 \(one per frame of {seq / 'times.txt'}\)"):
        experience.ground_truth()
    poses.write_bytes(good[:5] + b"\xff" + good[5:])
    with pytest.raises(DataError, match=rf"{poses}: not UTF-8 text"):
        experience.ground_truth()
