"""The converter into the folder format (`selfsup_jax.data.convert`, `experiments.convert`): geometry and
calibration against hand computations, the real KITTI and EuRoC samples, errors, and a converted sample
through stage 1 and two training steps."""

import dataclasses
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from experiments.configs import convert as convert_config
from selfsup_jax.data import (Dataset, StereoCalibration, compute_disparity, load_dataset, read_image,
                              write_image)
from selfsup_jax.data.convert import convert, convert_dataset, plan_geometry
from selfsup_jax.data.experience import DataError

KITTI_F, KITTI_CU, KITTI_CV, KITTI_B = 718.856, 607.1928, 185.2157, 0.573  # shared data README


# ---------------------------------------------------------------------------------------------------
# Geometry and calibration


def test_geometry_and_calibration_match_a_hand_computation():
    calib = StereoCalibration(fu=500.0, fv=510.0, cu=320.3, cv=240.7, baseline=0.3, width=640, height=481)
    g = plan_geometry((640, 481), scale=0.5, crop=(3, 2, 5, 1), size=(304, 224))
    # Resized to floor(0.5 * 640 + 0.5) = 320 by floor(0.5 * 481 + 0.5) = 241; the crop leaves 314x236;
    # the centre crop to 304x224 removes 10 columns (5 left) and 12 rows (6 top).
    assert g.resized_size == (320, 241) and (g.left, g.top) == (5 + 5, 3 + 6) and g.output_size == (304, 224)
    c = g.calibration(calib)
    sx, sy = 320 / 640, 241 / 481
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline],
                               [500 * sx, 510 * sy, sx * 320.8 - 0.5 - 10, sy * 241.2 - 0.5 - 9, 0.3], rtol=1e-12)
    assert (c.width, c.height) == (304, 224)
    np.testing.assert_array_equal(c.T_sv, calib.T_sv)

    # Images: a ramp holding each source pixel's own (u, v) shows, at every output pixel, the source point
    # it came from; that point and the output pixel must give the same ray under the two calibrations.
    v, u = np.mgrid[0:481, 0:640].astype(np.float32)
    out = g.apply(np.dstack([u, v]))
    assert out.shape == (224, 304, 2)
    vo, uo = np.mgrid[0:224, 0:304]
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(((out[..., 0] - calib.cu) / calib.fu)[inner], ((uo - c.cu) / c.fu)[inner], atol=1e-5)
    np.testing.assert_allclose(((out[..., 1] - calib.cv) / calib.fv)[inner], ((vo - c.cv) / c.fv)[inner], atol=1e-5)


def test_identity_geometry_keeps_images_and_calibration():
    calib = StereoCalibration(fu=100.0, fv=100.0, cu=31.5, cv=15.5, baseline=0.2, width=64, height=32)
    g = plan_geometry((64, 32))
    assert g.is_identity and g.calibration(calib).to_dict() == calib.to_dict()
    image = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(g.apply(image), image)


@pytest.mark.parametrize("kwargs, field", [
    (dict(crop=(0, 0, 400, 400)), "'crop'"),
    (dict(crop=(-1, 0, 0, 0)), "'crop'"),
    (dict(crop=(0, 0, 0)), "'crop'"),
    (dict(size=(800, 480)), "'size'"),
    (dict(size=(64, 0)), "'size'"),
    (dict(scale=0.0), "'scale'"),
    (dict(scale=float("nan")), "'scale'"),
    (dict(scale=0.5), "not a multiple of 16"),  # 376x240
    (dict(crop=(1, 0, 0, 0)), "not a multiple of 16"),  # 752x479
    (dict(size_multiple=0), "'size_multiple'"),
])
def test_bad_geometry_names_the_field(kwargs, field):
    with pytest.raises(DataError, match=field):
        plan_geometry((752, 480), where="experience 'x'", **kwargs)


def test_a_crop_that_removes_the_principal_point_is_an_error(tmp_path):
    calib = StereoCalibration(fu=100.0, fv=100.0, cu=10.0, cv=15.5, baseline=0.2, width=64, height=32)
    with pytest.raises(DataError, match="'cu'.*principal point"):
        plan_geometry((64, 32), crop=(0, 0, 32, 0), size_multiple=16).calibration(calib)


# ---------------------------------------------------------------------------------------------------
# Real samples


def _kitti_sequence(root, src, frames=1):
    """The shared KITTI pair as sequence 00 (grey cameras 0/1) of a KITTI odometry layout."""
    seq = root / "sequences" / "00"
    for folder, name in (("image_0", "left.png"), ("image_1", "right.png")):
        (seq / folder).mkdir(parents=True)
        for k in range(frames):
            (seq / folder / f"{k:06d}.png").symlink_to(src / name)
    f, cx, cy, b = KITTI_F, KITTI_CU, KITTI_CV, KITTI_B
    P0 = [[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]]
    P1 = [[f, 0, cx, -f * b], [0, f, cy, 0], [0, 0, 1, 0]]
    (seq / "calib.txt").write_text("".join(
        f"{k}: " + " ".join(f"{x:.6e}" for x in np.ravel(P)) + "\n" for k, P in (("P0", P0), ("P1", P1))))
    (seq / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(frames)))
    return seq


def test_kitti_sample_through_the_command(tmp_path, shared_data):
    src = shared_data / "kitti_stereo"
    _kitti_sequence(tmp_path / "kitti", src)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "experiments.convert", "--config=experiments/configs/convert.py", f"--out={out}",
           "--config.source=kitti", f"--config.input={tmp_path / 'kitti'}", "--config.kitti.sequences=('00',)",
           "--config.scale=0.5", "--config.size=(608,176)", "--config.progress=False"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["size"] == [[608, 176]]

    dataset = load_dataset(out)
    assert dataset.metadata["converted_from"]["source"] == "kitti" and len(dataset) == 1
    experience = dataset[0]
    c = experience.calibration
    # 1241x376 * 0.5 -> 621x188 (floor(620.5 + 0.5)); centre crop to 608x176: 6 columns and 6 rows off the
    # left and top.
    sx, sy = 621 / 1241, 188 / 376
    np.testing.assert_allclose(
        [c.fu, c.fv, c.cu, c.cv, c.baseline],
        [KITTI_F * sx, KITTI_F * sy, sx * (KITTI_CU + 0.5) - 0.5 - 6, sy * (KITTI_CV + 0.5) - 0.5 - 6, KITTI_B],
        rtol=1e-6)
    left, right = experience.stereo(0)
    assert left.shape == right.shape == (176, 608, 3)
    expected = cv2.resize(read_image(src / "left.png"), (621, 188), interpolation=cv2.INTER_AREA)[6:182, 6:614]
    assert np.abs(left.astype(int) - expected).max() <= 1

    # The converted pair against the disparity image that ships with the original: SGBM on the converted
    # pair must find the reference disparity, scaled by sx, at the source pixel of each output pixel.
    disparity = compute_disparity(left, right, calibration=c)
    reference = cv2.imread(str(src / "left_sequence" / "disparity.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    vo, uo = np.mgrid[0:176, 0:608]
    us = np.rint((uo + 6 + 0.5) / sx - 0.5).astype(int).clip(0, 1240)
    vs = np.rint((vo + 6 + 0.5) / sy - 0.5).astype(int).clip(0, 375)
    expected_disparity = reference[vs, us] * sx
    both = np.isfinite(disparity) & (reference[vs, us] > 0)
    assert both.mean() > 0.4
    error = np.abs(disparity - expected_disparity)[both]
    assert np.median(error) < 0.75 and np.mean(error < 1.5) > 0.8
    # ... which a calibration shifted the wrong way would not: the same check one column off is worse.
    shifted = np.abs(disparity[:, 1:] - expected_disparity[:, :-1])[both[:, 1:]]
    assert np.median(shifted) > np.median(error)


def _config(**values):
    config = convert_config.get_config()
    config.progress = False
    for key, value in values.items():
        node = config
        *parents, leaf = key.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return config


def test_euroc_sample_is_rectified_scaled_and_cropped(tmp_path, shared_data):
    from test_data_euroc import _vertical_disparity

    root = shared_data / "euroc_v101_micro"
    rectified = load_dataset(root, format="euroc")[0].calibration  # the reader's calibration at 752x480
    summary = convert(_config(source="euroc", input=str(root), scale=0.5, size=(368, 240)), tmp_path / "out")
    assert summary["frames"] == 20 and summary["size"] == [[368, 240]]
    experience = load_dataset(tmp_path / "out")[0]
    assert len(experience) == 20 and experience.transform is None
    c = experience.calibration
    # 752x480 * 0.5 = 376x240, centre crop to 368x240: 4 columns off the left.
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline],
                               [rectified.fu / 2, rectified.fv / 2, (rectified.cu + 0.5) / 2 - 0.5 - 4,
                                (rectified.cv + 0.5) / 2 - 0.5, rectified.baseline], rtol=1e-9)
    np.testing.assert_allclose(c.T_sv, rectified.T_sv, atol=1e-12)
    np.testing.assert_allclose(experience.timestamps, load_dataset(root, format="euroc")[0].timestamps)
    left, right = experience.stereo(0)
    assert left.shape == (240, 368, 3)
    dv, n = _vertical_disparity(left, right)  # still row-aligned after the resize
    assert n > 150 and dv < 0.5


def test_input_errors_name_the_folder_or_field(tmp_path, shared_data):
    euroc_root = shared_data / "euroc_v101_micro"
    with pytest.raises(DataError, match="not a KITTI odometry layout"):
        convert(_config(source="kitti", input=str(euroc_root)), tmp_path / "a")
    with pytest.raises(DataError, match=r"missing.*input folder not found \(field 'input'\)"):
        convert(_config(source="euroc", input=str(tmp_path / "missing")), tmp_path / "a")
    with pytest.raises(DataError, match="field 'source'"):
        convert(_config(source="tum", input=str(euroc_root)), tmp_path / "a")
    with pytest.raises(DataError, match="nope.*field 'euroc.sequences'"):
        convert(_config(source="euroc", input=str(euroc_root), **{"euroc.sequences": ("nope",)}), tmp_path / "a")
    with pytest.raises(DataError, match="field 'utias.calibration'"):
        (tmp_path / "runs" / "run_000000" / "images" / "left").mkdir(parents=True)
        convert(_config(source="utias", input=str(tmp_path / "runs")), tmp_path / "a")
    with pytest.raises(DataError, match="cam0.*not a multiple of 16"):
        convert(_config(source="euroc", input=str(euroc_root), scale=0.5), tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_a_bad_frame_leaves_nothing_behind(tmp_path, shared_data):
    seq = _kitti_sequence(tmp_path / "kitti", shared_data / "kitti_stereo", frames=3)
    (seq / "image_1" / "000002.png").unlink()
    (seq / "image_1" / "000002.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="000002.png"):
        convert(_config(source="kitti", input=str(tmp_path / "kitti"), scale=0.25, size=(304, 80)), tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kitti"]


def test_frame_step_composes_the_odometry(tmp_path):
    rng = np.random.default_rng(1)
    calib = StereoCalibration(fu=40.0, fv=40.0, cu=15.5, cv=15.5, baseline=0.2, width=32, height=32)
    from selfsup_jax.data import DatasetWriter
    vo = np.tile(np.eye(4), (5, 1, 1))
    vo[:, 2, 3] = -np.arange(1.0, 6.0)  # frame k -> k+1 moves k+1 metres forward
    with DatasetWriter(tmp_path / "src") as writer:
        with writer.experience("run", calib) as ew:
            for k in range(6):
                ew.add_frame(*rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8), timestamp=k)
            ew.set_vo(vo)
    convert(_config(source="folder", input=str(tmp_path / "src"), frame_step=2), tmp_path / "out")
    e = load_dataset(tmp_path / "out")[0]
    np.testing.assert_array_equal(e.timestamps, [0, 2, 4])
    np.testing.assert_allclose(e.vo[:, 2, 3], [-(1 + 2), -(3 + 4)])
    np.testing.assert_array_equal(e.left(1), load_dataset(tmp_path / "src")[0].left(2))


def test_utias_runs_with_an_explicit_calibration_key(tmp_path):
    from test_data_utias import GRIZZLY, _write_utias

    teach, repeat, _ = _write_utias(tmp_path / "data", np.random.default_rng(0), GRIZZLY)
    # The folder name says nothing about the camera: the key does.
    convert(_config(source="utias", input=str(tmp_path / "data"), size=(112, 80),
                    **{"utias.calibration": "inthedark", "utias.runs": (0, 1)}), tmp_path / "out")
    ds = load_dataset(tmp_path / "out")
    assert ds.names == ["run_000000", "run_000001"] and ds[0].metadata["camera"] == "inthedark"
    c = ds[1].calibration
    # In-the-Dark at 512x384 (f 387.777, cu 257.446, cv 197.718), a quarter of it on disk (128x96), then
    # centre-cropped to 112x80: 8 pixels off the left and the top.
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline],
                               [387.777 / 4, 387.777 / 4, (257.446 + 0.5) / 4 - 0.5 - 8,
                                (197.718 + 0.5) / 4 - 0.5 - 8, 0.239965], rtol=1e-9)
    np.testing.assert_allclose(ds[0].vo, [np.linalg.inv(teach[k + 1]) @ teach[k] for k in range(3)], atol=1e-5)
    gt = ds[1].ground_truth()
    np.testing.assert_allclose(gt[:2], repeat[:2], atol=1e-5)
    assert np.all(np.isnan(gt[2]))  # a pose the source does not know stays unknown
    assert ds[1].left(0).shape == (80, 112, 3)
    # Without the key, the old folder-name rule is the fallback.
    (tmp_path / "data").rename(tmp_path / "inthedark_copy")
    summary = convert(_config(source="utias", input=str(tmp_path / "inthedark_copy"), **{"utias.runs": (0,)}),
                      tmp_path / "out2")
    assert summary["experiences"] == 1
    assert load_dataset(tmp_path / "out2").metadata["camera"] == "inthedark"


# ---------------------------------------------------------------------------------------------------
# A converted sample through stage 1 and training


def test_converted_euroc_sample_builds_pairs_and_trains(tmp_path, shared_data, monkeypatch):
    from experiments.configs import pairs as pairs_config
    from experiments.configs import tiny as tiny_config
    from selfsup_jax.data.experience import Experience
    from selfsup_jax.place_recognition.pipeline import build_pairs
    from selfsup_jax.training.train import train_and_evaluate

    # The 20 frames as two drives of 10. The camera is static over them (shared data README), so each
    # drive carries identity odometry: stage 1 uses it (vo.txt) instead of running stereo VO.
    e = load_dataset(shared_data / "euroc_v101_micro", format="euroc")[0]
    halves = [dataclasses.replace(e, name=f"drive_{i}", left_paths=e.left_paths[s], right_paths=e.right_paths[s],
                                  timestamps=e.timestamps[s], ground_truth_loader=None, vo=np.tile(np.eye(4), (9, 1, 1)))
              for i, s in enumerate((slice(0, 10), slice(10, 20)))]
    data = tmp_path / "data"
    convert_dataset(Dataset(tuple(halves), name="euroc_two_drives"), data, scale=0.25, size=(128, 64))
    converted = load_dataset(data)
    assert converted.names == ["drive_0", "drive_1"] and converted[1].vo.shape == (9, 4, 4)
    assert converted[0].calibration.image_shape == (64, 128)
    # Ground truth must not be needed on the way.
    monkeypatch.setattr(Experience, "ground_truth", lambda self: pytest.fail("ground truth read"))

    pairs = pairs_config.get_config("tiny")
    pairs.cache_dir = str(tmp_path / "cache")
    pairs.progress = pairs.plots = False
    pairs.seqslam.ds = 4
    pairs.validation.k = 1
    pairs.sampling.num_train, pairs.sampling.num_val = 8, 4
    pairs.sampling.num_blocks, pairs.sampling.skip_frames = 4, 1
    pairs.sampling.val_fraction = 0.25
    report = build_pairs(pairs, data, tmp_path / "pairs")
    assert report["sampling"]["train"]["sampled"] > 0 and report["sampling"]["val"]["sampled"] > 0, report["sampling"]

    config = tiny_config.get_config()
    config.data_dir, config.pairs_dir, config.cache_dir = str(data), str(tmp_path / "pairs"), str(tmp_path / "cache")
    config.model.image_height, config.model.image_width = 64, 128  # the converted size
    config.train.num_target_pairs = 0
    config.train.checkpoint_every = 2  # one checkpoint and one exported extractor, at the end
    final = train_and_evaluate(config, tmp_path / "train")
    assert final["step"] == 2
    assert (tmp_path / "train" / "checkpoints" / "2" / "extractor.json").is_file()


# ---------------------------------------------------------------------------------------------------
# The example calibration of the README


def test_example_calibration_loads_and_is_the_converted_kitti_camera():
    import pathlib

    from selfsup_jax.data import default_T_sv

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "calib.json"
    c = StereoCalibration.load(path)
    # The KITTI grey camera (README of the shared data) at scale 0.5 (621x188), centre-cropped to 608x176.
    sx = 621 / 1241
    np.testing.assert_allclose([c.fu, c.fv, c.cu, c.cv, c.baseline],
                               [KITTI_F * sx, KITTI_F / 2, sx * (KITTI_CU + 0.5) - 0.5 - 6,
                                (KITTI_CV + 0.5) / 2 - 0.5 - 6, KITTI_B], atol=1e-4)
    assert (c.width, c.height) == (608, 176) and c.width % 16 == 0 and c.height % 16 == 0
    np.testing.assert_allclose(c.T_sv, default_T_sv(height=1.65), atol=1e-6)
    # T_sv maps vehicle points into the camera: the vehicle's forward axis is the camera's optical axis,
    # and the camera centre sits 1.65 m above the vehicle origin.
    np.testing.assert_allclose(c.T_sv[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=1e-9)
    centre_in_vehicle = -c.T_sv[:3, :3].T @ c.T_sv[:3, 3]
    np.testing.assert_allclose(centre_in_vehicle, [0, 0, 1.65], atol=1e-9)
