"""Synthetic data for the training tests: a textured fronto-parallel plane seen by a sliding stereo camera.

A camera translating along its x axis in front of a plane parallel to the image sees the plane's
texture shifted by whole pixels, so every image, disparity and relative pose here is exact:
  plane depth z = fu b / d (d = disparity in pixels),
  a camera at x = o z / fu shows canvas columns u + o, and T_ts between cameras at o_s and o_t is a
  translation by (o_s − o_t) z / fu along x.
"""

from __future__ import annotations

import functools
import pathlib

import cv2
import numpy as np
import pytest

from selfsup_jax.data import DataError, DatasetWriter, StereoCalibration
from selfsup_jax.data.pairs import Pairs, write_pairs
from selfsup_jax.training.data import intrinsics_of, make_batch
from selfsup_jax.training.step import Batch


def texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(height, width, 3) uint8 multi-scale noise, detailed enough for SGBM and for keypoints."""
    out = np.zeros((height, width, 3), np.float32)
    for sigma, amplitude in ((0.7, 0.6), (2.0, 1.0), (6.0, 1.0)):
        noise = rng.normal(size=(height, width, 3)).astype(np.float32)
        out += amplitude * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    out = (out - out.mean()) / (out.std() + 1e-6)
    return np.clip(128 + 45 * out, 0, 255).astype(np.uint8)


def calibration(height: int, width: int) -> StereoCalibration:
    return StereoCalibration(fu=0.8 * width, fv=0.8 * width, cu=(width - 1) / 2, cv=(height - 1) / 2,
                             baseline=0.24, width=width, height=height)


def view(canvas: np.ndarray, offset: int, width: int) -> np.ndarray:
    return np.ascontiguousarray(canvas[:, offset:offset + width])


def translation(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


def plane_batch(rng: np.random.Generator, batch: int, height: int, width: int, disparity: float = 8.0,
                shifts=(3, -5, 7, -2), with_ground_truth: bool = False) -> Batch:
    """Host `Batch` of B pairs with exact constant disparity (a stripe on the left is invalid)."""
    calib = calibration(height, width)
    depth = calib.fu * calib.baseline / disparity
    out = {k: [] for k in ("source_image", "target_image", "source_disparity", "target_disparity", "T_ts_gt")}
    for i in range(batch):
        shift = shifts[i % len(shifts)]
        canvas = texture(rng, height, width + 2 * abs(shift) + 2)
        o_src = abs(shift) + 1
        o_trg = o_src + shift
        disp = np.full((height, width), disparity, np.float32)
        disp[:, :4] = np.nan
        out["source_image"].append(view(canvas, o_src, width))
        out["target_image"].append(view(canvas, o_trg, width))
        out["source_disparity"].append(disp)
        out["target_disparity"].append(disp.copy())
        out["T_ts_gt"].append(translation((o_src - o_trg) * depth / calib.fu))
    arrays = {k: np.stack(v) for k, v in out.items()}
    if not with_ground_truth:
        del arrays["T_ts_gt"]
    return make_batch(**arrays, intrinsics=np.tile(intrinsics_of(calib), (batch, 1)))


def write_plane_dataset(root: pathlib.Path, num_experiences: int = 2, num_frames: int = 6,
                        height: int = 64, width: int = 128, disparity: int = 8, frame_step: int = 3,
                        seed: int = 0, with_ground_truth: bool = True) -> StereoCalibration:
    """A folder-format dataset: each experience slides over the same canvas, offset by one pixel.

    Also writes `pairs_train.csv` and `pairs_val.csv` (frame k of one experience with frame k of
    another) into root.
    """
    rng = np.random.default_rng(seed)
    calib = calibration(height, width)
    depth = calib.fu * calib.baseline / disparity
    canvas = texture(rng, height, width + disparity + frame_step * num_frames + num_experiences + 2)
    with DatasetWriter(root, name="plane") as writer:
        for e in range(num_experiences):
            with writer.experience(f"exp_{e:02d}", calib, {"index": e}) as ew:
                for k in range(num_frames):
                    o = k * frame_step + e
                    left = view(canvas, o, width)
                    right = view(canvas, o + disparity, width)
                    ew.add_frame(left, right, float(k), translation(o * depth / calib.fu)
                                 if with_ground_truth else None)
    rows = [(f"exp_{a:02d}", k, f"exp_{b:02d}", k, 0.0, 1)
            for a in range(num_experiences) for b in range(num_experiences) if a != b
            for k in range(num_frames)]
    write_pairs(root / "pairs_train.csv", Pairs.from_rows(rows))
    write_pairs(root / "pairs_val.csv", Pairs.from_rows(rows[: max(2, len(rows) // 3)]))
    return calib


def tiny_config(**train_overrides):
    """experiments/configs/tiny.py with a learning rate that moves the tiny net within a few steps, at
    the 32x64 size of most plane datasets here (tiny.py itself takes the size from the data)."""
    from experiments.configs import tiny

    config = tiny.get_config()
    config.model.image_height, config.model.image_width = 32, 64
    config.train.lr = 3e-3
    for key, value in train_overrides.items():
        config.train[key] = value
    return config


@functools.lru_cache(maxsize=None)
def compiled_step(num_devices: int):
    """(train_step, initial host state) of the tiny config on `num_devices`, compiled once per session."""
    import jax

    from selfsup_jax.training import losses, parallel, step
    from selfsup_jax.training.state import create_state

    config = tiny_config()
    state, model, tx = create_state(config, jax.random.key(0))
    mesh = parallel.make_mesh(num_devices)
    fn = step.make_train_step(model, tx, losses.settings_from_config(config), mesh)
    return fn, mesh, jax.device_get(state)


def assert_damaged_text_names_the_file(path: pathlib.Path, load) -> None:
    """Each way a text file can be damaged (a byte that is not UTF-8, a NUL byte, a cut inside a character)
    makes `load()` raise a DataError that names `path` and the damage; the file is restored after."""
    good = path.read_bytes()
    for damaged, why in ((good[:5] + b"\xff" + good[5:], "not UTF-8 text"),
                         (good[:5] + b"\x00" + good[5:], "contains NUL bytes"),
                         (good + "é".encode()[:1], "not UTF-8 text")):  # cut inside a character
        path.write_bytes(damaged)
        with pytest.raises(DataError, match=rf"{path}: {why}"):
            load()
    path.write_bytes(good)
