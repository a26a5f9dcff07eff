"""In-memory description of stereo traversals: `Experience` and `Dataset`.

Images are never held in memory: an experience stores file paths and reads a frame when asked.
Ground-truth poses are reachable only through `Experience.ground_truth()`, which is for evaluation;
training and matching code must not call it (tests patch it to raise while running those paths).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import cv2
import numpy as np

from selfsup_jax.atomic import WriteError
from selfsup_jax.data import textfile
from selfsup_jax.data.calibration import StereoCalibration


class DataError(ValueError):
    """A data file or field is missing, corrupt or inconsistent."""


def read_text_file(path: str | pathlib.Path, complete_lines: bool = False) -> str:
    """The UTF-8 text of a data file; DataError naming it when it is missing, unreadable or not text
    (`textfile.read_text`; with `complete_lines` a non-empty file must end with a newline)."""
    return textfile.read_text(path, DataError, complete_lines)


def read_image(path: str | pathlib.Path) -> np.ndarray:
    """Reads an image file as (H, W, 3) uint8 RGB; grey files are replicated to three channels."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise DataError(f"{path}: cannot decode image (corrupt or unsupported format)")
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8:
        raise DataError(f"{path}: expected 8-bit pixels, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image[:, :, ::-1])


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_size(path: str | pathlib.Path) -> tuple[int, int]:
    """(width, height) of an image file; PNG sizes come from the header without decoding pixels."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file not found")
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
        width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if width > 0 and height > 0:
            return width, height
        raise DataError(f"{path}: PNG header gives an empty image ({width}x{height})")
    image = read_image(path)
    return image.shape[1], image.shape[0]


def _file_state(path: pathlib.Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def write_image(path: str | pathlib.Path, image: np.ndarray) -> None:
    """Writes an (H, W, 3) uint8 RGB image (PNG by extension).

    When OpenCV fails (a full disk), the partial file it may have left is removed and `WriteError`
    names the file.
    """
    path = pathlib.Path(path)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise DataError(f"{path}: expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    before = _file_state(path)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1])):
        after = _file_state(path)
        if after is not None and after != before:  # OpenCV started the file; a file it never touched stays
            with contextlib.suppress(OSError):
                path.unlink()
        raise WriteError(path, OSError(None, "OpenCV could not write the image (full disk or no such "
                                             "folder?)"), before is not None and after == before)


# (left, right) -> (left, right); used by readers that must rectify raw images (EuRoC).
StereoTransform = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True, eq=False)
class Experience:
    """One traversal of the route: an ordered sequence of rectified stereo frames.

    Attributes:
      name: identifier, unique within a dataset.
      calibration: rectified stereo calibration of every frame.
      left_paths, right_paths: image file of each frame, length N.
      timestamps: (N,) float64 seconds, non-decreasing.
      vo: optional (N-1, 4, 4) float64 odometry, vo[k] = T_{k+1,k} in the camera frame.
      metadata: free information (time of day, condition, ...).
      ground_truth_loader: returns (N, 4, 4) T_world_cam; evaluation only.
      transform: optional function applied to every raw (left, right) pair (e.g. rectification).
    """

    name: str
    calibration: StereoCalibration
    left_paths: tuple[pathlib.Path, ...]
    right_paths: tuple[pathlib.Path, ...]
    timestamps: np.ndarray
    vo: np.ndarray | None = None
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    ground_truth_loader: Callable[[], np.ndarray] | None = None
    transform: StereoTransform | None = None

    def __post_init__(self):
        object.__setattr__(self, "left_paths", tuple(pathlib.Path(p) for p in self.left_paths))
        object.__setattr__(self, "right_paths", tuple(pathlib.Path(p) for p in self.right_paths))
        n = len(self.left_paths)
        where = f"experience '{self.name}'"
        if n == 0:
            raise DataError(f"{where}: has no frames")
        if len(self.right_paths) != n:
            raise DataError(f"{where}: {n} left images but {len(self.right_paths)} right images")
        times = np.asarray(self.timestamps, dtype=np.float64)
        if times.shape != (n,):
            raise DataError(f"{where}: field 'timestamps' has shape {times.shape}, expected ({n},)")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
            raise DataError(f"{where}: field 'timestamps' must be finite and non-decreasing")
        object.__setattr__(self, "timestamps", times)
        if self.vo is not None:
            vo = np.asarray(self.vo, dtype=np.float64)
            if vo.shape != (n - 1, 4, 4) or not np.all(np.isfinite(vo)):
                raise DataError(
                    f"{where}: field 'vo' must be finite with shape ({n - 1}, 4, 4), got {vo.shape}"
                )
            object.__setattr__(self, "vo", vo)
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return len(self.left_paths)

    def _check_index(self, k: int) -> int:
        k = int(k)
        if not 0 <= k < len(self):
            raise IndexError(f"experience '{self.name}': frame {k} out of range [0, {len(self)})")
        return k

    def stereo(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) images of frame k, each (H, W, 3) uint8."""
        k = self._check_index(k)
        left = read_image(self.left_paths[k])
        right = read_image(self.right_paths[k])
        if left.shape != right.shape:
            raise DataError(
                f"{self.right_paths[k]}: size {right.shape[1]}x{right.shape[0]} differs from the "
                f"left image {self.left_paths[k]} ({left.shape[1]}x{left.shape[0]})"
            )
        if self.transform is not None:
            try:
                left, right = self.transform(left, right)
            except DataError as e:
                raise DataError(f"{self.left_paths[k]}: {e}") from None
        expected = self.calibration.image_shape
        if left.shape[:2] != expected:
            raise DataError(
                f"{self.left_paths[k]}: image is {left.shape[1]}x{left.shape[0]} but the calibration "
                f"says {expected[1]}x{expected[0]}"
            )
        return left, right

    def left(self, k: int) -> np.ndarray:
        """Rectified left image of frame k, (H, W, 3) uint8."""
        if self.transform is not None:
            return self.stereo(k)[0]
        k = self._check_index(k)
        image = read_image(self.left_paths[k])
        expected = self.calibration.image_shape
        if image.shape[:2] != expected:
            raise DataError(
                f"{self.left_paths[k]}: image is {image.shape[1]}x{image.shape[0]} but the calibration "
                f"says {expected[1]}x{expected[0]}"
            )
        return image

    def right(self, k: int) -> np.ndarray:
        """Rectified right image of frame k, (H, W, 3) uint8."""
        return self.stereo(k)[1]

    @property
    def has_ground_truth(self) -> bool:
        return self.ground_truth_loader is not None

    def ground_truth(self) -> np.ndarray:
        """(N, 4, 4) float64 T_world_cam of every frame. For evaluation and reports only.

        A frame whose pose the source does not know is an all-NaN matrix.
        """
        if self.ground_truth_loader is None:
            raise DataError(f"experience '{self.name}': has no ground-truth poses")
        poses = np.asarray(self.ground_truth_loader(), dtype=np.float64)
        if poses.shape != (len(self), 4, 4):
            raise DataError(
                f"experience '{self.name}': ground truth has shape {poses.shape}, "
                f"expected ({len(self)}, 4, 4)"
            )
        return poses


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Temporally ordered experiences of one route."""

    experiences: tuple[Experience, ...]
    name: str = "dataset"
    root: pathlib.Path | None = None
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        experiences = tuple(self.experiences)
        if not experiences:
            raise DataError(f"dataset '{self.name}': has no experiences")
        names = [e.name for e in experiences]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise DataError(f"dataset '{self.name}': duplicate experience names {duplicates}")
        object.__setattr__(self, "experiences", experiences)
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return len(self.experiences)

    def __iter__(self) -> Iterator[Experience]:
        return iter(self.experiences)

    def __getitem__(self, key: int | str) -> Experience:
        if isinstance(key, str):
            for experience in self.experiences:
                if experience.name == key:
                    return experience
            raise KeyError(f"dataset '{self.name}': no experience named '{key}'")
        return self.experiences[key]

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.experiences]

    def index(self, name: str) -> int:
        return self.names.index(name)


def mean_brightness(dataset: Dataset, samples: int = 8) -> dict[str, float]:
    """{experience name: mean intensity of `samples` evenly spaced left images} (no pose, no label)."""
    out = {}
    for e in dataset:
        frames = np.unique(np.linspace(0, len(e) - 1, min(samples, len(e))).round().astype(int))
        out[e.name] = float(np.mean([e.left(int(k)).mean() for k in frames]))
    return out
