"""KITTI odometry benchmark (docs/CONVENTIONS.md §4): every sequence is one experience.

Layout:
  ROOT/sequences/XX/image_2/000000.png, image_3/...   rectified colour pair (left, right)
  ROOT/sequences/XX/image_0/000000.png, image_1/...   rectified grey pair (left, right)
  ROOT/sequences/XX/calib.txt                          `P0: 12 numbers` ... `P3: ...` (3x4 row-major)
  ROOT/sequences/XX/times.txt                          one timestamp (s) per frame
  ROOT/poses/XX.txt                                    optional ground truth (sequences 00-10)
`ROOT` may also be one sequence folder; its poses are then looked up in `../../poses/XX.txt`.

Calibration: P_i = K [I | t_i] in the rectified frame of camera 0, so t_i = K^-1 P_i[:, 3] and the centre
of camera i lies at -t_i in camera-0 coordinates; baseline = t_left.x - t_right.x.

Ground truth: poses/XX.txt holds T_world_cam0 (world = camera 0 at frame 0). With the colour pair the
left camera is camera 2, about 6 cm left of camera 0, so this reader returns
T_world_cam2 = T_world_cam0 @ T_cam0_cam2 with T_cam0_cam2 = [I | -t_2] (the world stays camera 0 of
frame 0). T_sv places camera 0 1.65 m above the ground point below it, looking along the vehicle's x.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterable

import numpy as np

from selfsup_jax.data.calibration import CalibrationError, StereoCalibration, default_T_sv
from selfsup_jax.data.experience import DataError, Dataset, Experience, image_size, read_text_file
from selfsup_jax.data.folder import read_poses_txt

CAMERA_HEIGHT = 1.65  # metres, camera 0 above the road (KITTI set-up)
# (left image folder, right image folder, left projection, right projection)
CAMERAS = {"colour": ("image_2", "image_3", "P2", "P3"), "grey": ("image_0", "image_1", "P0", "P1")}
_ALIASES = {"color": "colour", "gray": "grey"}


def is_sequence(path: pathlib.Path) -> bool:
    path = pathlib.Path(path)
    return (path / "calib.txt").is_file() and any((path / c[0]).is_dir() for c in CAMERAS.values())


def is_kitti(path: pathlib.Path) -> bool:
    path = pathlib.Path(path)
    sequences = path / "sequences"
    return is_sequence(path) or (sequences.is_dir() and any(is_sequence(p) for p in sequences.iterdir()))


def read_calib_txt(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """`NAME: v1 ... vk` lines -> {NAME: (k,) float64}."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    entries = {}
    for line_no, line in enumerate(read_text_file(path).splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        try:
            if not sep:
                raise ValueError
            entries[key.strip()] = np.array([float(v) for v in values.split()])
        except ValueError:
            raise DataError(f"{path}: line {line_no} is not `NAME: numbers`") from None
    return entries


def stereo_from_projections(P_left: np.ndarray, P_right: np.ndarray, width: int, height: int,
                            T_sv: np.ndarray | None = None, source: str = "<calibration>"
                            ) -> tuple[StereoCalibration, np.ndarray]:
    """Rectified stereo calibration from two 3x4 projection matrices K [I | t].

    Returns the calibration and t_left (3,), the translation from the reference camera to the left one.
    """
    P_left, P_right = (np.asarray(P, np.float64).reshape(3, 4) for P in (P_left, P_right))
    K = P_left[:, :3]
    if not np.allclose(P_right[:, :3], K, rtol=1e-6, atol=1e-6):
        raise CalibrationError(f"{source}: the two projection matrices have different intrinsics "
                               f"(images not rectified?)")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise CalibrationError(f"{source}: projection matrix is not of the form K [I | t]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"{source}: field 'fu'/'fv' (P[0,0], P[1,1]) must be positive")
    K_inv = np.linalg.inv(K)
    t_left, t_right = K_inv @ P_left[:, 3], K_inv @ P_right[:, 3]
    baseline = t_left[0] - t_right[0]
    if baseline <= 0:
        raise CalibrationError(f"{source}: field 'baseline' is {baseline:.6g} m; the right camera must "
                               f"lie to the right (+x) of the left one")
    if T_sv is None:
        T_sv = np.eye(4)
    T_cl_c0 = np.eye(4)
    T_cl_c0[:3, 3] = t_left
    calib = StereoCalibration(fu=K[0, 0], fv=K[1, 1], cu=K[0, 2], cv=K[1, 2], baseline=baseline,
                              width=width, height=height, T_sv=T_cl_c0 @ T_sv, source=source)
    return calib, t_left


def _read_times(path: pathlib.Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        times = np.array([float(x) for x in read_text_file(path).split()], dtype=np.float64)
    except ValueError as e:
        raise DataError(f"{path}: cannot parse timestamps ({e})") from None
    if times.size == 0:
        raise DataError(f"{path}: no timestamps (the sequence is empty)")
    return times


def _image_paths(folder: pathlib.Path, n: int, times_file: pathlib.Path) -> list[pathlib.Path]:
    if not folder.is_dir():
        raise DataError(f"{folder}: image folder not found")
    found = {p.name for p in folder.glob("*.png")}
    if not found:
        raise DataError(f"{folder}: no images (the sequence is empty)")
    names = [f"{k:06d}.png" for k in range(n)]
    missing = [f for f in names if f not in found]
    if missing:
        raise DataError(f"{folder / missing[0]}: image file not found ({times_file} lists {n} frames)")
    return [folder / f for f in names]


def read_sequence(path: str | pathlib.Path, camera: str = "auto",
                  poses_file: str | pathlib.Path | None = None) -> Experience:
    """Reads one KITTI odometry sequence folder; images stay on disk.

    Args:
      camera: 'colour' (image_2/image_3), 'grey' (image_0/image_1) or 'auto' (colour if present).
      poses_file: ground truth T_world_cam0 (default: ../../poses/<name>.txt if it exists).
    """
    path = pathlib.Path(path)
    if not path.is_dir():
        raise DataError(f"{path}: sequence folder not found")
    camera = _ALIASES.get(camera, camera)
    if camera == "auto":
        camera = "colour" if all((path / f).is_dir() for f in CAMERAS["colour"][:2]) else "grey"
    if camera not in CAMERAS:
        raise DataError(f"{path}: camera '{camera}' is unknown; choose 'colour', 'grey' or 'auto'")
    left_dir, right_dir, P_left, P_right = CAMERAS[camera]
    calib_file = path / "calib.txt"
    entries = read_calib_txt(calib_file)
    for key in (P_left, P_right):
        if key not in entries or entries[key].size != 12:
            raise DataError(f"{calib_file}: field '{key}' (12 numbers) not found")
    times_file = path / "times.txt"
    times = _read_times(times_file)
    left = _image_paths(path / left_dir, len(times), times_file)
    right = _image_paths(path / right_dir, len(times), times_file)
    width, height = image_size(left[0])
    try:
        calib, t_left = stereo_from_projections(
            entries[P_left], entries[P_right], width, height,
            T_sv=default_T_sv(height=CAMERA_HEIGHT), source=f"{calib_file} ({P_left}/{P_right})")
    except CalibrationError as e:
        raise DataError(str(e)) from None
    if poses_file is None:
        candidate = path.parent.parent / "poses" / f"{path.name}.txt"
        poses_file = candidate if candidate.is_file() else None
    loader = None
    if poses_file is not None:
        poses_file = pathlib.Path(poses_file)
        T_cam0_left = np.eye(4)
        T_cam0_left[:3, 3] = -t_left
        n = len(times)

        def loader() -> np.ndarray:
            poses = read_poses_txt(poses_file)
            if poses.shape[0] != n:
                raise DataError(f"{poses_file}: {poses.shape[0]} rows, expected {n} (one per frame of "
                                f"{times_file})")
            return poses @ T_cam0_left
    return Experience(
        name=path.name, calibration=calib, left_paths=left, right_paths=right, timestamps=times,
        metadata={"sequence": path.name, "camera": camera}, ground_truth_loader=loader,
    )


def read_kitti(root: str | pathlib.Path, camera: str = "auto",
               sequences: Iterable[str | int] | None = None) -> Dataset:
    """Reads KITTI odometry sequences (ROOT/sequences/XX or one sequence folder), in sequence order.

    Args:
      camera: see `read_sequence`.
      sequences: names or numbers of the sequences to read (default: all with a calib.txt).
    """
    root = pathlib.Path(root)
    if is_sequence(root):
        return Dataset((read_sequence(root, camera),), name=root.name, root=root,
                       metadata={"format": "kitti"})
    seq_dir = root / "sequences"
    if not seq_dir.is_dir():
        raise DataError(f"{root}: no 'sequences' folder and no calib.txt (not a KITTI odometry layout)")
    if sequences is None:
        folders = sorted(p for p in seq_dir.iterdir() if is_sequence(p))
    else:
        folders = [seq_dir / (f"{s:02d}" if isinstance(s, int) else str(s)) for s in sequences]
    if not folders:
        raise DataError(f"{seq_dir}: no sequence folders with calib.txt and images")
    return Dataset(tuple(read_sequence(f, camera) for f in folders), name=root.name, root=root,
                   metadata={"format": "kitti"})
