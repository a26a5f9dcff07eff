"""EuRoC reader: sensor.yaml parsing, rectification (real micro sequence and written files), ground truth."""

import cv2
import numpy as np
import pytest

from selfsup_jax.data import load_dataset, write_image
from selfsup_jax.data.euroc import read_camera, read_simple_yaml
from selfsup_jax.data.experience import DataError
from training_data import assert_damaged_text_names_the_file

W, H = 64, 48
SENSOR = """# General sensor definitions.
sensor_type: camera
comment: synthetic {name} # trailing comment
T_BS:
  cols: 4
  rows: 4
  data: [{T}]
rate_hz: 20
resolution: [{w}, {h}]
camera_model: {model}
intrinsics: [{fu}, {fu}, {cu}, {cv}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [0.0, 0.0,
                          0.0, 0.0]
"""


def _sensor(name, T_BS, model="pinhole", fu=50.0, cu=31.5, cv=23.5):
    T = ",\n         ".join(", ".join(repr(float(x)) for x in row) for row in T_BS)
    return SENSOR.format(name=name, T=T, w=W, h=H, model=model, fu=fu, cu=cu, cv=cv)


def _rot_z(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _write_euroc(seq, rng, stamps, baseline=0.1, gt=None):
    """Distortion-free cameras with equal intrinsics, cam1 `baseline` m along cam0's +x."""
    mav = seq / "mav0"
    T_BS0 = np.eye(4)
    T_BS0[:3, :3] = _rot_z(0.3)
    T_BS0[:3, 3] = [0.1, -0.2, 0.05]
    T_BS1 = T_BS0.copy()
    T_BS1[:3, 3] += T_BS0[:3, :3] @ [baseline, 0.0, 0.0]
    images = {}
    for cam, T_BS in (("cam0", T_BS0), ("cam1", T_BS1)):
        (mav / cam / "data").mkdir(parents=True)
        (mav / cam / "sensor.yaml").write_text(_sensor(cam, T_BS))
        rows = ["#timestamp [ns],filename"]
        for s in stamps:
            image = rng.integers(0, 256, (H, W), dtype=np.uint8)
            image = cv2.GaussianBlur(image, (5, 5), 1.0)
            images[cam, s] = image
            write_image(mav / cam / "data" / f"{s}.png", np.repeat(image[:, :, None], 3, axis=2))
            rows.append(f"{s},{s}.png")
        (mav / cam / "data.csv").write_text("\n".join(rows) + "\n")
    if gt is not None:
        (mav / "state_groundtruth_estimate0").mkdir()
        (mav / "state_groundtruth_estimate0" / "data.csv").write_text(
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
            "q_RS_z [], v_x, v_y, v_z, bw_x, bw_y, bw_z, ba_x, ba_y, ba_z\n"
            + "".join(",".join([str(t)] + [repr(float(v)) for v in row] + ["0"] * 9) + "\n"
                      for t, row in gt))
    return T_BS0, images


def test_simple_yaml_parser(tmp_path):
    path = tmp_path / "sensor.yaml"
    path.write_text("%YAML:1.0\n" + _sensor("cam0", np.eye(4)) + "nested:\n  a: 1\n  b:\n    c: x\nd: 2.5\n")
    values = read_simple_yaml(path)
    assert values["comment"] == "synthetic cam0"
    assert values["T_BS"]["rows"] == 4 and values["T_BS"]["data"] == list(np.eye(4).ravel())
    assert values["resolution"] == [W, H] and values["distortion_coefficients"] == [0.0] * 4
    assert values["nested"] == {"a": 1, "b": {"c": "x"}} and values["d"] == 2.5


def test_synthetic_sequence_rectifies_to_identity(tmp_path):
    rng = np.random.default_rng(0)
    stamps = [1403715273262142976 + 50_000_000 * k for k in range(3)]
    T_BS0, images = _write_euroc(tmp_path / "SEQ", rng, stamps, baseline=0.1)
    experience = load_dataset(tmp_path / "SEQ")[0]
    assert experience.name == "SEQ" and len(experience) == 3
    np.testing.assert_allclose(np.diff(experience.timestamps), 0.05, atol=1e-6)
    c = experience.calibration
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv], [50.0, 50.0, 31.5, 23.5], atol=1e-6)
    np.testing.assert_allclose(c.baseline, 0.1, atol=1e-9)
    # Vehicle = body: T_sv maps body points into the (unrotated) left camera.
    np.testing.assert_allclose(c.T_sv, np.linalg.inv(T_BS0), atol=1e-9)
    left, right = experience.stereo(1)
    assert left.shape == (H, W, 3)
    interior = (slice(2, -2), slice(2, -2))
    for image, cam in ((left, "cam0"), (right, "cam1")):
        diff = np.abs(image[..., 0].astype(int) - images[cam, stamps[1]].astype(int))[interior]
        assert diff.max() <= 1

    smaller = load_dataset(tmp_path / "SEQ" / "mav0", output_size=(32, 24))[0]
    assert smaller.calibration.image_shape == (24, 32) and smaller.stereo(0)[0].shape == (24, 32, 3)
    assert smaller.calibration.fu < c.fu


def test_ground_truth_interpolation(tmp_path):
    rng = np.random.default_rng(1)
    t0 = 1_000_000_000_000
    stamps = [t0 + 5_000_000, t0 + 10_000_000, t0 + 30_000_000]  # last one is after the gt ends
    angles = [0.0, 0.2]
    gt = [(t0, [0.0, 0.0, 0.0, np.cos(angles[0] / 2), 0, 0, np.sin(angles[0] / 2)]),
          (t0 + 20_000_000, [2.0, -1.0, 0.5, np.cos(angles[1] / 2), 0, 0, np.sin(angles[1] / 2)])]
    T_BS0, _ = _write_euroc(tmp_path / "SEQ", rng, stamps, gt=gt)
    poses = load_dataset(tmp_path / "SEQ")[0].ground_truth()
    for k, frac in ((0, 0.25), (1, 0.5)):
        T_world_body = np.eye(4)
        T_world_body[:3, :3] = _rot_z(frac * angles[1])
        T_world_body[:3, 3] = frac * np.array([2.0, -1.0, 0.5])
        np.testing.assert_allclose(poses[k], T_world_body @ T_BS0, atol=1e-9)
    assert np.all(np.isnan(poses[2]))


def test_folder_of_sequences_in_time_order(tmp_path):
    rng = np.random.default_rng(2)
    _write_euroc(tmp_path / "a_late", rng, [2_000_000_000])
    _write_euroc(tmp_path / "b_early", rng, [1_000_000_000])
    assert load_dataset(tmp_path).names == ["b_early", "a_late"]


def test_euroc_errors(tmp_path):
    rng = np.random.default_rng(3)
    _write_euroc(tmp_path / "SEQ", rng, [1, 2])
    cam0 = tmp_path / "SEQ" / "mav0" / "cam0"
    yaml_text = (cam0 / "sensor.yaml").read_text()
    (cam0 / "sensor.yaml").write_text(yaml_text.replace("intrinsics:", "intrinsic:"))
    with pytest.raises(DataError, match=r"cam0/sensor\.yaml: field 'intrinsics' not found"):
        load_dataset(tmp_path / "SEQ")
    (cam0 / "sensor.yaml").write_text(yaml_text.replace("camera_model: pinhole", "camera_model: omni"))
    with pytest.raises(DataError, match=r"sensor\.yaml: field 'camera_model' is 'omni'"):
        read_camera(cam0 / "sensor.yaml")
    (cam0 / "sensor.yaml").write_text(yaml_text.replace("[50.0, 50.0, 31.5", "[50.0, 50.0, 99.0"))
    with pytest.raises(DataError, match=r"'intrinsics'.*outside"):
        load_dataset(tmp_path / "SEQ")
    (cam0 / "sensor.yaml").write_text(yaml_text.replace("data: [0.955", "data: [1.955"))
    with pytest.raises(DataError, match=r"'T_BS' is not a rigid transform"):
        load_dataset(tmp_path / "SEQ")
    (cam0 / "sensor.yaml").write_text(yaml_text)
    (cam0 / "data" / "2.png").unlink()
    with pytest.raises(DataError, match=r"cam0/data/2\.png: image file not found.*data\.csv line 3"):
        load_dataset(tmp_path / "SEQ")
    write_image(cam0 / "data" / "2.png", np.zeros((H + 1, W, 3), np.uint8))
    experience = load_dataset(tmp_path / "SEQ")[0]
    with pytest.raises(DataError, match=r"cam1/data/2\.png: size 64x48 differs from the left image "
                                        r".*cam0/data/2\.png \(64x49\)"):
        experience.stereo(1)
    write_image(cam0.parent / "cam1" / "data" / "2.png", np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(DataError, match=r"cam0/data/2\.png: raw image is 64x49, .*sensor\.yaml says 64x48"):
        experience.stereo(1)


def _vertical_disparity(left, right):
    """Median |v_l - v_r| of cross-checked ORB matches (pixels) and the match count."""
    orb = cv2.ORB_create(nfeatures=2000)
    kp_l, des_l = orb.detectAndCompute(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), None)
    kp_r, des_r = orb.detectAndCompute(cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des_l, des_r)
    dv = [abs(kp_l[m.queryIdx].pt[1] - kp_r[m.trainIdx].pt[1]) for m in matches]
    return float(np.median(dv)), len(matches)


def test_real_micro_sequence_is_rectified(shared_data):
    from selfsup_jax.data.experience import read_image

    root = shared_data / "euroc_v101_micro"
    experience = load_dataset(root)[0]
    assert len(experience) == 20 and np.all(np.diff(experience.timestamps) > 0)
    c = experience.calibration
    # Baseline = distance between the two camera centres given by the T_BS of the sensor.yaml files.
    T0 = np.reshape(read_simple_yaml(root / "cam0" / "sensor.yaml")["T_BS"]["data"], (4, 4))
    T1 = np.reshape(read_simple_yaml(root / "cam1" / "sensor.yaml")["T_BS"]["data"], (4, 4))
    np.testing.assert_allclose(c.baseline, np.linalg.norm(T1[:3, 3] - T0[:3, 3]), rtol=1e-6)
    for k in (0, 19):
        raw_dv, _ = _vertical_disparity(read_image(experience.left_paths[k]),
                                        read_image(experience.right_paths[k]))
        rect_dv, n = _vertical_disparity(*experience.stereo(k))
        assert n > 300
        assert rect_dv < 0.5
        assert raw_dv > 2.0  # the check can fail: raw pairs are far from row-aligned


def test_damaged_text_files_are_data_errors_naming_the_file(tmp_path):
    rng = np.random.default_rng(5)
    t0 = 1_000_000_000_000
    gt = [(t0, [0.0, 0.0, 0.0, 1.0, 0, 0, 0]), (t0 + 20_000_000, [1.0, 0.0, 0.0, 1.0, 0, 0, 0])]
    _write_euroc(tmp_path / "SEQ", rng, [t0 + 5_000_000, t0 + 10_000_000], gt=gt)
    mav = tmp_path / "SEQ" / "mav0"
    for path in (mav / "cam0" / "sensor.yaml", mav / "cam1" / "data.csv"):
        assert_damaged_text_names_the_file(path, lambda: load_dataset(tmp_path / "SEQ"))
    truth = mav / "state_groundtruth_estimate0" / "data.csv"
    experience = load_dataset(tmp_path / "SEQ")[0]
    good = truth.read_bytes()
    truth.write_bytes(good.replace(b",", b"\xff,", 1))
    with pytest.raises(DataError, match=rf"{truth}: not UTF-8 text"):
        experience.ground_truth()
    truth.write_bytes(good.replace(b"\r\n", b"\n").replace(b"\n", b"\r\n"))  # Windows line ends: still read
    truth_crlf = experience.ground_truth()
    truth.write_bytes(good)
    np.testing.assert_array_equal(truth_crlf, experience.ground_truth())
