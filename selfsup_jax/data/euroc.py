"""EuRoC MAV raw stereo (docs/CONVENTIONS.md §4), undistorted and rectified with OpenCV.

Layout of one sequence (ASL format):
  SEQ/mav0/cam0/data.csv       `#timestamp [ns],filename`, one row per image
  SEQ/mav0/cam0/data/<ns>.png  raw (distorted, unrectified) grey images; cam0 is the left camera
  SEQ/mav0/cam0/sensor.yaml    pinhole intrinsics, radial-tangential distortion, T_BS (body -> ...
  SEQ/mav0/cam1/...            ... sensor: maps sensor-frame points into the body frame)
  SEQ/mav0/state_groundtruth_estimate0/data.csv   optional: t [ns], p_RS_R (3), q_RS (w, x, y, z), ...
The reader accepts SEQ, SEQ/mav0, a folder holding cam0/ and cam1/ directly, or a folder of sequences
(one experience each, in the order of their first timestamp).

Rectification: `cv2.stereoRectify` with CALIB_ZERO_DISPARITY and `alpha` (default 0: only valid
pixels), output size configurable; the rectified calibration takes fu, fv, cu, cv from P1 and the
baseline from P2 (P2[0, 3] = -fu b). Each `Experience` keeps the raw files and a `transform` that
remaps every raw pair (`StereoRectifier`). The body (IMU) frame plays the vehicle frame: T_sv maps body
points into the rectified left camera (its axes do not follow x forward, y left, z up).

Ground truth (evaluation only), when present: T_world_cam = T_RB(t) T_B,rect-left with the body pose
interpolated at each image time (linear position, slerp rotation); frames outside the ground-truth
time span or in a gap longer than `MAX_GT_GAP_S` are all-NaN.

sensor.yaml is read by `read_simple_yaml`, a parser for the subset of YAML these files use (nested
maps by indentation, scalars, inline lists spanning lines, comments), so PyYAML is not needed.
"""

from __future__ import annotations

import dataclasses
import io
import pathlib
from typing import Any

import cv2
import numpy as np

from selfsup_jax.data import transforms
from selfsup_jax.data.calibration import CalibrationError, StereoCalibration
from selfsup_jax.data.experience import DataError, Dataset, Experience, read_text_file

MAX_GT_GAP_S = 0.1


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if ch in "\"'":
            quote = None if quote == ch else (ch if quote is None else quote)
        elif ch == "#" and quote is None:
            return line[:i]
    return line


def _scalar(text: str) -> Any:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        return text[1:-1]
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "null": None, "~": None}.get(text.lower(), text)


def read_simple_yaml(path: str | pathlib.Path) -> dict[str, Any]:
    """Parses the YAML subset of EuRoC/Kalibr files: `key: scalar`, `key: [a, b, ...]` (may span
    lines), `key:` followed by an indented map, `# comments`, `%YAML` directives, `!!tags`."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    lines = read_text_file(path).splitlines()
    root: dict[str, Any] = {}
    stack: list[tuple[int, dict[str, Any]]] = [(-1, root)]
    i = 0
    while i < len(lines):
        line_no, raw = i + 1, _strip_comment(lines[i]).rstrip()
        i += 1
        content = raw.strip()
        if not content or content.startswith("%") or content == "---":
            continue
        if content.startswith("- "):
            raise DataError(f"{path}: line {line_no}: block lists are not supported")
        key, sep, value = content.partition(":")
        if not sep or not key.strip():
            raise DataError(f"{path}: line {line_no} is not `key: value`")
        key, value = key.strip(), value.strip()
        indent = len(raw) - len(raw.lstrip())
        while indent <= stack[-1][0]:
            stack.pop()
        parent = stack[-1][1]
        if value.startswith("!!"):
            value = value.partition(" ")[2].strip()
        if not value:
            parent[key] = {}
            stack.append((indent, parent[key]))
        elif value.startswith("["):
            while value.count("[") > value.count("]"):
                if i >= len(lines):
                    raise DataError(f"{path}: line {line_no}: list '{key}' is not closed")
                value += " " + _strip_comment(lines[i]).strip()
                i += 1
            inner = value.strip()[1:-1]
            parent[key] = [_scalar(v) for v in inner.split(",") if v.strip()]
        else:
            parent[key] = _scalar(value)
    return root


@dataclasses.dataclass(frozen=True)
class Camera:
    """One raw pinhole camera from a sensor.yaml.

    K: (3, 3) intrinsics; D: (4,) or (5,) OpenCV radial-tangential coefficients (k1, k2, p1, p2[, k3]);
    size: (width, height); T_BS: (4, 4) sensor -> body.
    """

    K: np.ndarray
    D: np.ndarray
    size: tuple[int, int]
    T_BS: np.ndarray
    source: str


def read_camera(path: str | pathlib.Path) -> Camera:
    """Reads and checks a EuRoC cam*/sensor.yaml."""
    path = pathlib.Path(path)
    values = read_simple_yaml(path)

    def field(name: str) -> Any:
        if name not in values:
            raise DataError(f"{path}: field '{name}' not found")
        return values[name]

    def numbers(name: str, counts: tuple[int, ...]) -> np.ndarray:
        raw = field(name)
        if isinstance(raw, dict):
            raw = raw.get("data")
        try:
            array = np.asarray(raw, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise DataError(f"{path}: field '{name}' must be a list of numbers") from None
        if array.size not in counts or not np.all(np.isfinite(array)):
            raise DataError(f"{path}: field '{name}' needs {' or '.join(map(str, counts))} finite "
                            f"numbers, got {array.size}")
        return array

    model = field("camera_model")
    if model != "pinhole":
        raise DataError(f"{path}: field 'camera_model' is '{model}', only 'pinhole' is supported")
    distortion = field("distortion_model")
    if distortion not in ("radial-tangential", "radtan", "plumb_bob"):
        raise DataError(f"{path}: field 'distortion_model' is '{distortion}', only "
                        f"'radial-tangential' is supported")
    fu, fv, cu, cv = numbers("intrinsics", (4,))
    width, height = (int(v) for v in numbers("resolution", (2,)))
    if fu <= 0 or fv <= 0:
        raise DataError(f"{path}: field 'intrinsics' has a non-positive focal length ({fu}, {fv})")
    if width <= 0 or height <= 0 or not (0 <= cu < width and 0 <= cv < height):
        raise DataError(f"{path}: field 'intrinsics' puts the principal point ({cu}, {cv}) outside "
                        f"the {width}x{height} image ('resolution')")
    T_BS = numbers("T_BS", (16,)).reshape(4, 4)
    C = T_BS[:3, :3]
    if not np.allclose(C @ C.T, np.eye(3), atol=1e-5) or np.linalg.det(C) < 0 or \
            not np.allclose(T_BS[3], [0, 0, 0, 1]):
        raise DataError(f"{path}: field 'T_BS' is not a rigid transform")
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return Camera(K=K, D=numbers("distortion_coefficients", (4, 5)), size=(width, height),
                  T_BS=transforms.nearest_rigid(T_BS), source=str(path))


class StereoRectifier:
    """Undistorts and rectifies raw (left, right) pairs; the remap tables are built on first use.

    Attributes:
      calibration: the rectified StereoCalibration.
      R_left, R_right: (3, 3) raw camera -> rectified camera rotations (cv2.stereoRectify R1, R2).
      P_left, P_right: (3, 4) rectified projections (P1, P2).
    """

    def __init__(self, left: Camera, right: Camera, output_size: tuple[int, int] | None = None,
                 alpha: float = 0.0):
        if left.size != right.size:
            raise DataError(f"{right.source}: resolution {right.size} differs from {left.source} "
                            f"({left.size})")
        self.left, self.right = left, right
        self.output_size = tuple(int(v) for v in (output_size or left.size))
        # Maps points of the left camera into the right camera's frame.
        T_rl = transforms.invert(right.T_BS) @ left.T_BS
        self.R_left, self.R_right, self.P_left, self.P_right, _, _, _ = cv2.stereoRectify(
            left.K, left.D, right.K, right.D, left.size, T_rl[:3, :3], T_rl[:3, 3:].copy(),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=self.output_size)
        if abs(self.P_right[1, 3]) > 1e-6 * abs(self.P_right[0, 3]) + 1e-9:
            raise DataError(f"{right.source}: the cameras are stacked vertically; only side-by-side "
                            f"stereo is supported")
        baseline = -self.P_right[0, 3] / self.P_right[0, 0]
        if baseline <= 0:
            raise DataError(f"{right.source}: cam1 lies left of cam0 (baseline {baseline:.4g} m); "
                            f"cam0 must be the left camera")
        # Body points -> rectified left camera.
        T_rect_left = np.eye(4)
        T_rect_left[:3, :3] = self.R_left
        T_sv = T_rect_left @ transforms.invert(left.T_BS)
        try:
            self.calibration = StereoCalibration(
                fu=self.P_left[0, 0], fv=self.P_left[1, 1], cu=self.P_left[0, 2], cv=self.P_left[1, 2],
                baseline=baseline, width=self.output_size[0], height=self.output_size[1],
                T_sv=T_sv, source=f"rectified {left.source} + {right.source}")
        except CalibrationError as e:
            raise DataError(str(e)) from None
        self._maps: tuple | None = None

    @property
    def T_body_cam(self) -> np.ndarray:
        """(4, 4) rectified left camera -> body."""
        return transforms.invert(self.calibration.T_sv)

    def _tables(self) -> tuple:
        if self._maps is None:
            self._maps = tuple(
                cv2.initUndistortRectifyMap(cam.K, cam.D, R, P, self.output_size, cv2.CV_16SC2)
                for cam, R, P in ((self.left, self.R_left, self.P_left),
                                  (self.right, self.R_right, self.P_right)))
        return self._maps

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw (H, W, 3) uint8 pair -> rectified (h, w, 3) uint8 pair at `output_size`."""
        for image, cam in ((left, self.left), (right, self.right)):
            if (image.shape[1], image.shape[0]) != cam.size:
                raise DataError(f"raw image is {image.shape[1]}x{image.shape[0]}, {cam.source} "
                                f"says {cam.size[0]}x{cam.size[1]}")
        (map_l1, map_l2), (map_r1, map_r2) = self._tables()
        return (cv2.remap(left, map_l1, map_l2, cv2.INTER_LINEAR),
                cv2.remap(right, map_r1, map_r2, cv2.INTER_LINEAR))


def _camera_root(path: pathlib.Path) -> pathlib.Path | None:
    for candidate in (path / "mav0", path):
        if all((candidate / cam / "sensor.yaml").is_file() for cam in ("cam0", "cam1")):
            return candidate
    return None


def is_euroc(path: pathlib.Path) -> bool:
    path = pathlib.Path(path)
    if _camera_root(path) is not None:
        return True
    return path.is_dir() and any(p.is_dir() and _camera_root(p) is not None for p in path.iterdir())


def _image_list(cam_dir: pathlib.Path) -> dict[int, pathlib.Path]:
    """{timestamp_ns: image path} from data.csv (or the file names when it is absent)."""
    data = cam_dir / "data"
    if not data.is_dir():
        raise DataError(f"{data}: image folder not found")
    present = {p.name for p in data.glob("*.png")}
    csv = cam_dir / "data.csv"
    if not csv.is_file():
        return {int(name[:-4]): data / name for name in present if name[:-4].isdigit()}
    frames = {}
    for line_no, line in enumerate(read_text_file(csv).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        try:
            stamp, name = int(fields[0]), fields[1]
        except (ValueError, IndexError):
            raise DataError(f"{csv}: line {line_no} is not `timestamp_ns,filename`") from None
        if name not in present:
            raise DataError(f"{data / name}: image file not found (listed in {csv} line {line_no})")
        frames[stamp] = data / name
    return frames


def _ground_truth_loader(mav: pathlib.Path, stamps_ns: np.ndarray, T_body_cam: np.ndarray):
    path = mav / "state_groundtruth_estimate0" / "data.csv"
    if not path.is_file():
        return None

    def load() -> np.ndarray:
        text = read_text_file(path)
        try:
            table = np.loadtxt(io.StringIO(text, newline=None), delimiter=",", comments="#", ndmin=2,
                               dtype=np.float64)
        except ValueError as e:
            raise DataError(f"{path}: cannot parse ground truth ({e})") from None
        if table.shape[1] < 8 or len(table) < 2:
            raise DataError(f"{path}: expected rows `t_ns, px, py, pz, qw, qx, qy, qz, ...`")
        # Nanosecond stamps near 1.4e18 lose precision in float64; work relative to the first one.
        gt_t = (table[:, 0] - table[0, 0]) * 1e-9
        t = (stamps_ns.astype(np.float64) - table[0, 0]) * 1e-9
        j = np.clip(np.searchsorted(gt_t, t, side="right"), 1, len(gt_t) - 1)
        t0, t1 = gt_t[j - 1], gt_t[j]
        frac = np.clip((t - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
        p = table[j - 1, 1:4] * (1 - frac[:, None]) + table[j, 1:4] * frac[:, None]
        q = transforms.slerp(table[j - 1, 4:8], table[j, 4:8], frac)
        T_world_body = np.tile(np.eye(4), (len(t), 1, 1))
        T_world_body[:, :3, :3] = transforms.quaternion_to_rotation(q)
        T_world_body[:, :3, 3] = p
        poses = T_world_body @ T_body_cam
        unknown = (t < gt_t[0]) | (t > gt_t[-1]) | (t1 - t0 > MAX_GT_GAP_S)
        poses[unknown] = np.nan
        return poses

    return load


def read_sequence(path: str | pathlib.Path, output_size: tuple[int, int] | None = None,
                  alpha: float = 0.0) -> Experience:
    """Reads one EuRoC sequence as a rectified experience; images stay on disk.

    Args:
      output_size: (width, height) of the rectified images (default: the raw size).
      alpha: cv2.stereoRectify free scaling, 0 keeps only valid pixels, 1 keeps every raw pixel.
    """
    path = pathlib.Path(path)
    mav = _camera_root(path)
    if mav is None:
        raise DataError(f"{path}: no cam0/sensor.yaml and cam1/sensor.yaml (not a EuRoC sequence)")
    rectifier = StereoRectifier(read_camera(mav / "cam0" / "sensor.yaml"),
                                read_camera(mav / "cam1" / "sensor.yaml"), output_size, alpha)
    left, right = _image_list(mav / "cam0"), _image_list(mav / "cam1")
    stamps = sorted(set(left) & set(right))
    if not stamps:
        raise DataError(f"{mav}: no image timestamp common to cam0 and cam1 (the sequence is empty)")
    stamps_ns = np.asarray(stamps, dtype=np.int64)
    name = mav.parent.name if mav.name == "mav0" else mav.name
    return Experience(
        name=name,
        calibration=rectifier.calibration,
        left_paths=[left[s] for s in stamps],
        right_paths=[right[s] for s in stamps],
        timestamps=stamps_ns.astype(np.float64) * 1e-9,
        metadata={"sequence": name, "unpaired_images": len(left) + len(right) - 2 * len(stamps)},
        ground_truth_loader=_ground_truth_loader(mav, stamps_ns, rectifier.T_body_cam),
        transform=rectifier,
    )


def read_euroc(root: str | pathlib.Path, output_size: tuple[int, int] | None = None,
               alpha: float = 0.0) -> Dataset:
    """Reads one EuRoC sequence, or every sequence folder under `root` (ordered by first timestamp)."""
    root = pathlib.Path(root)
    if _camera_root(root) is not None:
        experiences = [read_sequence(root, output_size, alpha)]
    else:
        folders = sorted(p for p in root.iterdir() if p.is_dir() and _camera_root(p) is not None) \
            if root.is_dir() else []
        if not folders:
            raise DataError(f"{root}: no EuRoC sequence (cam0/ and cam1/ with sensor.yaml) found")
        experiences = sorted((read_sequence(p, output_size, alpha) for p in folders),
                             key=lambda e: e.timestamps[0])
    return Dataset(tuple(experiences), name=root.name, root=root, metadata={"format": "euroc"})
