"""The project's own dataset format (docs/CONVENTIONS.md §4): reader and atomic writer.

Layout:
  ROOT/dataset.json          {"format": "selfsup_jax.folder", "version": 1, "name", "metadata",
                              "experiences": [{"name", "path", "metadata"}, ...]}  (temporal order)
  ROOT/<exp>/calib.json      StereoCalibration.to_dict()
  ROOT/<exp>/left/000000.png, right/000000.png, ...
  ROOT/<exp>/times.txt       one timestamp (s) per frame
  ROOT/<exp>/vo.txt          optional, N-1 lines: T_{k+1,k} as a 3x4 row-major matrix
  ROOT/<exp>/poses_gt.txt    optional, N lines: T_world_cam as a 3x4 row-major matrix (KITTI style);
                             a line of twelve `nan` marks a frame whose pose is unknown

The line-based files (times.txt, vo.txt, poses_gt.txt) must end with a newline: a file cut short
ends mid-line, and its last number would otherwise be read shortened. Every problem with a file is a
`DataError` naming it.
"""

from __future__ import annotations

import contextlib
import io
import json
import pathlib
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from selfsup_jax.atomic import (atomic_write_text, refuse_existing, staged_folder,  # noqa: F401 (re-exported)
                                 write_text)
from selfsup_jax.data.calibration import CalibrationError, StereoCalibration
from selfsup_jax.data.experience import DataError, Dataset, Experience, read_text_file, write_image

FORMAT_NAME = "selfsup_jax.folder"
FORMAT_VERSION = 1


def read_poses_txt(path: str | pathlib.Path, delimiter: str | None = None,
                   allow_unknown: bool = False, complete_lines: bool = False) -> np.ndarray:
    """Reads one 3x4 row-major matrix per line into (N, 4, 4) float64.

    With `allow_unknown`, a line of twelve NaNs stands for a frame whose pose is unknown and gives an
    all-NaN matrix; any other non-finite value is an error. With `complete_lines`, a file whose last
    line has no newline is refused as truncated (`read_text_file`).
    """
    path = pathlib.Path(path)
    text = read_text_file(path, complete_lines=complete_lines)
    if not text.strip():
        return np.zeros((0, 4, 4))
    try:
        rows = np.loadtxt(io.StringIO(text), delimiter=delimiter, ndmin=2, dtype=np.float64)
    except (OSError, ValueError, TypeError) as e:
        raise DataError(f"{path}: cannot read 3x4 pose rows ({e})") from None
    if rows.shape[1] != 12:
        raise DataError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    unknown = np.all(np.isnan(rows), axis=1) if allow_unknown else np.zeros(len(rows), bool)
    bad = ~np.all(np.isfinite(rows), axis=1) & ~unknown
    if np.any(bad):
        raise DataError(f"{path}: line {int(np.argmax(bad)) + 1} contains non-finite values")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[unknown] = np.nan
    return poses


def format_poses_txt(poses: np.ndarray) -> str:
    poses = np.asarray(poses, dtype=np.float64)
    return "".join(" ".join(f"{x:.9g}" for x in T[:3, :].ravel()) + "\n" for T in poses)


def _read_json(path: pathlib.Path) -> Any:
    text = read_text_file(path)
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as e:  # ValueError: also an integer of over 4300 digits
        raise DataError(f"{path}: not valid JSON ({e})") from None


def read_experience(path: str | pathlib.Path, name: str | None = None,
                    metadata: Mapping[str, Any] | None = None) -> Experience:
    """Reads one experience folder; images stay on disk."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise DataError(f"{path}: experience folder not found")
    name = name or path.name
    try:
        calibration = StereoCalibration.load(path / "calib.json")
    except CalibrationError as e:
        raise DataError(str(e)) from None
    times_file = path / "times.txt"
    text = read_text_file(times_file, complete_lines=True)
    try:
        times = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError as e:
        raise DataError(f"{times_file}: cannot parse timestamps ({e})") from None
    if times.size == 0:
        raise DataError(f"{path}: experience '{name}' is empty (no timestamps in {times_file})")
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) < 0):
        bad = np.flatnonzero(~np.isfinite(times))
        where = int(bad[0]) if bad.size else int(np.argmax(np.diff(times) < 0)) + 1
        raise DataError(f"{times_file}: 'timestamps' must be finite and non-decreasing (value {where + 1}: "
                        f"{times[where]})")
    n = times.shape[0]
    names = [f"{k:06d}.png" for k in range(n)]
    for side in ("left", "right"):
        folder = path / side
        found = {p.name for p in folder.glob("*.png")} if folder.is_dir() else set()
        if not found:
            raise DataError(f"{folder}: no images (experience '{name}' is empty)")
        missing = [f for f in names if f not in found]
        if missing or len(found) != n:
            detail = f"missing {folder / missing[0]}" if missing else f"{len(found) - n} extra images"
            raise DataError(f"{folder}: {len(found)} images but {times_file} lists {n} frames ({detail})")
    left = [path / "left" / f for f in names]
    right = [path / "right" / f for f in names]
    vo = None
    if (path / "vo.txt").is_file():
        vo = read_poses_txt(path / "vo.txt", complete_lines=True)
        if vo.shape[0] != n - 1:
            raise DataError(f"{path / 'vo.txt'}: {vo.shape[0]} rows, expected {n - 1}")
    gt_file = path / "poses_gt.txt"

    def loader() -> np.ndarray:
        poses = read_poses_txt(gt_file, allow_unknown=True, complete_lines=True)
        if poses.shape[0] != n:
            raise DataError(f"{gt_file}: {poses.shape[0]} rows, expected {n} (one per frame)")
        return poses

    return Experience(
        name=name, calibration=calibration, left_paths=left, right_paths=right,
        timestamps=times, vo=vo, metadata=metadata or {},
        ground_truth_loader=loader if gt_file.is_file() else None,
    )


def read_folder(root: str | pathlib.Path) -> Dataset:
    """Reads a dataset in the folder format."""
    root = pathlib.Path(root)
    index_file = root / "dataset.json"
    index = _read_json(index_file)
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME:
        raise DataError(f"{index_file}: field 'format' must be '{FORMAT_NAME}'")
    entries = index.get("experiences")
    if not isinstance(entries, list) or not entries:
        raise DataError(f"{index_file}: field 'experiences' must be a non-empty list")
    experiences = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str) or not entry["name"]:
            raise DataError(f"{index_file}: experiences[{i}] needs a 'name' (a non-empty string)")
        if not isinstance(entry.get("path", ""), str) or not isinstance(entry.get("metadata", {}), dict):
            raise DataError(f"{index_file}: experiences[{i}]: 'path' must be a string and 'metadata' an object")
        folder = root / entry.get("path", entry["name"])
        if not folder.is_dir():
            raise DataError(
                f"{index_file}: experiences[{i}] ('{entry['name']}') names missing folder {folder}"
            )
        experiences.append(read_experience(folder, entry["name"], entry.get("metadata", {})))
    if not isinstance(index.get("metadata", {}), dict):
        raise DataError(f"{index_file}: field 'metadata' must be an object")
    return Dataset(tuple(experiences), name=str(index.get("name", root.name)), root=root,
                   metadata=index.get("metadata", {}))


class ExperienceWriter:
    """Streams the frames of one experience to disk; created by `DatasetWriter.experience`."""

    def __init__(self, folder: pathlib.Path, name: str, calibration: StereoCalibration):
        self.folder, self.name, self.calibration = folder, name, calibration
        (folder / "left").mkdir(parents=True)
        (folder / "right").mkdir()
        self._times: list[float] = []
        self._poses: list[np.ndarray | None] = []
        self._vo: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._times)

    def add_frame(self, left: np.ndarray, right: np.ndarray, timestamp: float,
                  T_world_cam: np.ndarray | None = None) -> None:
        """Appends one rectified stereo frame ((H, W, 3) uint8 each) and, optionally, its true pose."""
        expected = (self.calibration.height, self.calibration.width, 3)
        for side, image in (("left", left), ("right", right)):
            if np.shape(image) != expected:
                raise DataError(
                    f"experience '{self.name}' frame {len(self)}: {side} image has shape "
                    f"{np.shape(image)}, the calibration needs {expected}"
                )
        k = len(self)
        where = f"experience '{self.name}' frame {k}"
        timestamp = float(timestamp)
        if not np.isfinite(timestamp) or (self._times and timestamp < self._times[-1]):
            raise DataError(f"{where}: timestamp {timestamp} must be finite and non-decreasing")
        if T_world_cam is not None:
            T_world_cam = np.asarray(T_world_cam, np.float64)
            if T_world_cam.shape != (4, 4):
                raise DataError(f"{where}: T_world_cam has shape {T_world_cam.shape}, expected (4, 4)")
            if not (np.all(np.isfinite(T_world_cam)) or np.all(np.isnan(T_world_cam))):
                raise DataError(f"{where}: T_world_cam must be finite (or all NaN for an unknown pose)")
        write_image(self.folder / "left" / f"{k:06d}.png", left)
        write_image(self.folder / "right" / f"{k:06d}.png", right)
        self._times.append(timestamp)
        self._poses.append(T_world_cam)

    def set_vo(self, vo: np.ndarray) -> None:
        """(N-1, 4, 4) odometry, vo[k] = T_{k+1,k}; checked against the frame count on close."""
        self._vo = np.asarray(vo, dtype=np.float64)

    def _close(self) -> None:
        n = len(self)
        if n == 0:
            raise DataError(f"experience '{self.name}': no frames were written")
        write_text(self.folder / "calib.json", json.dumps(self.calibration.to_dict(), indent=1))
        write_text(self.folder / "times.txt", "".join(f"{t:.9f}\n" for t in self._times))
        has_pose = [p is not None for p in self._poses]
        if all(has_pose):
            write_text(self.folder / "poses_gt.txt", format_poses_txt(np.stack(self._poses)))
        elif any(has_pose):
            raise DataError(f"experience '{self.name}': ground truth given for some frames only")
        if self._vo is not None:
            if self._vo.shape != (n - 1, 4, 4) or not np.all(np.isfinite(self._vo)):
                raise DataError(f"experience '{self.name}': vo must be finite with shape "
                                f"({n - 1}, 4, 4), got {self._vo.shape}")
            write_text(self.folder / "vo.txt", format_poses_txt(self._vo))


class DatasetWriter:
    """Writes a folder-format dataset atomically.

    Everything goes to a hidden temporary folder next to `root`, renamed into place only when the
    `with` block finishes without error; an error leaves no trace. An existing `root` is refused
    unless `overwrite=True`.

        with DatasetWriter(out, name="world") as writer:
            with writer.experience("exp_000", calibration, {"hour": 6.0}) as ew:
                ew.add_frame(left, right, t, T_world_cam)
    """

    def __init__(self, root: str | pathlib.Path, name: str | None = None,
                 metadata: Mapping[str, Any] | None = None, overwrite: bool = False):
        self.root = pathlib.Path(root)
        self.name = name or self.root.name
        self.metadata = dict(metadata or {})
        self.overwrite = overwrite
        self._entries: list[dict[str, Any]] = []
        self._tmp: pathlib.Path | None = None
        self._stage = contextlib.ExitStack()

    def __enter__(self) -> "DatasetWriter":
        self._tmp = self._stage.enter_context(
            staged_folder(self.root, self.overwrite, hint="pass overwrite=True to replace it"))
        return self

    @contextlib.contextmanager
    def experience(self, name: str, calibration: StereoCalibration,
                   metadata: Mapping[str, Any] | None = None) -> Iterator[ExperienceWriter]:
        if self._tmp is None:
            raise RuntimeError("DatasetWriter.experience() must be used inside `with DatasetWriter(...)`")
        if not name or name != pathlib.Path(name).name or name.startswith("."):
            raise DataError(f"dataset '{self.name}': experience name {name!r} is not a plain folder name")
        if any(e["name"] == name for e in self._entries):
            raise DataError(f"dataset '{self.name}': experience '{name}' written twice")
        writer = ExperienceWriter(self._tmp / name, name, calibration)
        yield writer
        writer._close()
        self._entries.append({"name": name, "path": name, "metadata": dict(metadata or {})})

    def __exit__(self, exc_type, exc, tb) -> bool | None:
        assert self._tmp is not None
        tmp, self._tmp = self._tmp, None
        if exc_type is not None:  # the staged folder is removed, nothing is moved into place
            return self._stage.__exit__(exc_type, exc, tb)
        with self._stage:  # moves the folder into place unless the index cannot be written
            if not self._entries:
                raise DataError(f"dataset '{self.name}': no experiences were written")
            index = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": self.name,
                     "metadata": self.metadata, "experiences": self._entries}
            atomic_write_text(tmp / "dataset.json", json.dumps(index, indent=1))
        return None


def write_dataset(dataset: Dataset, root: str | pathlib.Path, overwrite: bool = False,
                  include_ground_truth: bool = True) -> pathlib.Path:
    """Copies any `Dataset` (rectified frames, odometry, optional ground truth) into the folder format."""
    with DatasetWriter(root, dataset.name, dataset.metadata, overwrite=overwrite) as writer:
        for experience in dataset:
            poses = (experience.ground_truth()
                     if include_ground_truth and experience.has_ground_truth else None)
            with writer.experience(experience.name, experience.calibration,
                                   experience.metadata) as ew:
                for k in range(len(experience)):
                    left, right = experience.stereo(k)
                    ew.add_frame(left, right, experience.timestamps[k],
                                 None if poses is None else poses[k])
                if experience.vo is not None:
                    ew.set_vo(experience.vo)
    return pathlib.Path(root)
