"""UTIAS multi-experience VT&R datasets, In-the-Dark and Multiseason (docs/CONVENTIONS.md §4).

Layout (as distributed at asrl.utias.utoronto.ca/datasets/2020-vtr-dataset):
  ROOT/run_000000/images/left/000000.png, images/right/000000.png, ...   teach run
  ROOT/run_000000/transforms_temporal.txt    teach pose -> next teach pose
  ROOT/run_00000k/images/{left,right}/...    repeat runs
  ROOT/run_00000k/transforms_spatial.txt     repeat pose -> the teach pose it was localised against
  ROOT/run_00000k/timestamps_images.txt      optional; rows `pose_id, timestamp_ns`

Transform files are comma-separated with 16 columns, `run_id, pose_id, next_run_id, next_pose_id`
and a row-major 3x4 `[C | r]` giving `T_next,this`. They are expressed in the robot's vehicle frame
(as in the dataset's tools and the supervised predecessor); this reader converts them into the left
camera frame, `T_cam'_cam = T_sv T_v'_v T_sv^-1`, with `T_sv` (default: the Grizzly's, `GRIZZLY_T_SV`).

What becomes what:
  - every run is one `Experience` named `run_XXXXXX`, in run order (the runs are chronological);
  - the teach run's consecutive temporal transforms are its `vo` (they are the VT&R system's own
    visual odometry); a repeat run has `vo` only if it has its own transforms_temporal.txt;
  - the spatial transforms are ground-truth relations and are exposed only through
    `Experience.ground_truth()` (evaluation): world = camera frame of the first teach frame, teach
    poses integrate the teach chain, a repeat frame's pose is `T_world_teach @ T_teach,repeat`. Absolute
    poses therefore drift with the teach chain while repeat-to-teach relations are exact; frames with no
    spatial transform are all-NaN. `read_transforms` gives the raw relations to evaluation code;
  - timestamps come from timestamps_images.txt when present, else the pose ids stand in for them
    (metadata `timestamps: 'pose_id'`);
  - the calibration is not in the files: `calibration='multiseason'|'inthedark'` (or a
    `StereoCalibration`); when omitted, a root folder name containing exactly one of those words picks it.
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Iterable

import numpy as np

from selfsup_jax.data import transforms
from selfsup_jax.data.calibration import StereoCalibration
from selfsup_jax.data.experience import DataError, Dataset, Experience, image_size, read_text_file

TEACH_RUN = 0
WIDTH, HEIGHT = 512, 384

# Vehicle -> left camera of the Grizzly robot, from the predecessor (utiasASRL/deep_learned_visual_features),
# printed there to six digits; projected back onto SE(3).
GRIZZLY_T_SV = transforms.nearest_rigid(np.array([
    [0.000796327, -1.0, 0.0, 0.119873],
    [-0.330472, -0.000263164, -0.943816, 1.49473],
    [0.943815, 0.000751586, -0.330472, 0.354804],
    [0.0, 0.0, 0.0, 1.0],
]))

# Rectified intrinsics (f, cu, cv in pixels at 512x384, baseline in metres) of the two datasets.
CAMERAS = {
    "multiseason": dict(f=388.425, cu=253.502, cv=196.822, baseline=0.239946),
    "inthedark": dict(f=387.777, cu=257.446, cv=197.718, baseline=0.239965),
}

_RUN_RE = re.compile(r"run_(\d{6})$")


def utias_calibration(name: str, T_sv: np.ndarray = GRIZZLY_T_SV) -> StereoCalibration:
    """The 512x384 calibration of 'multiseason' or 'inthedark'."""
    if name not in CAMERAS:
        raise DataError(f"UTIAS calibration '{name}' is unknown; choose one of {sorted(CAMERAS)}")
    c = CAMERAS[name]
    return StereoCalibration(fu=c["f"], fv=c["f"], cu=c["cu"], cv=c["cv"], baseline=c["baseline"],
                             width=WIDTH, height=HEIGHT, T_sv=T_sv, source=f"UTIAS {name}")


def is_utias(path: pathlib.Path) -> bool:
    teach = pathlib.Path(path) / f"run_{TEACH_RUN:06d}"
    return (teach / "transforms_temporal.txt").is_file() or (teach / "images" / "left").is_dir()


def read_transforms(path: str | pathlib.Path,
                    T_sv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reads a transforms_temporal.txt / transforms_spatial.txt file.

    Returns:
      ids: (M, 4) int64, columns run_id, pose_id, next_run_id, next_pose_id.
      T_next_this: (M, 4, 4) float64; in the vehicle frame as stored, or in the camera frame when
        `T_sv` (vehicle -> camera) is given.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    rows = []
    for line_no, line in enumerate(read_text_file(path).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 16:
            raise DataError(f"{path}: line {line_no} has {len(fields)} comma-separated columns, "
                            f"expected 16 (run_id, pose_id, next_run_id, next_pose_id, 3x4 [C|r])")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise DataError(f"{path}: line {line_no} has a non-numeric column") from None
        if not all(np.isfinite(values)) or any(v != int(v) for v in values[:4]):
            raise DataError(f"{path}: line {line_no} has non-finite values or non-integer ids")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: no transforms")
    table = np.asarray(rows)
    ids = table[:, :4].astype(np.int64)
    T = transforms.from_rows(table[:, 4:])
    C = T[:, :3, :3]
    off = np.abs(C @ np.swapaxes(C, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if np.any(off > 1e-3):
        raise DataError(f"{path}: line {int(np.argmax(off > 1e-3)) + 1} has a rotation block that is "
                        f"not orthonormal")
    if T_sv is not None:
        T_sv = np.asarray(T_sv, dtype=np.float64)
        T = T_sv @ T @ transforms.invert(T_sv)
    return ids, T


class _PoseGraph:
    """Camera-frame world poses of the vertices, built from the transform files on first use."""

    def __init__(self, root: pathlib.Path, T_sv: np.ndarray):
        self.root, self.T_sv = root, T_sv
        self._edges: dict[tuple[int, int], tuple[tuple[int, int], np.ndarray]] = {}
        self._loaded_runs: set[int] = set()
        self._world: dict[tuple[int, int], np.ndarray] | None = None

    def _load_run(self, run: int) -> None:
        if run in self._loaded_runs:
            return
        self._loaded_runs.add(run)
        spatial = self.root / f"run_{run:06d}" / "transforms_spatial.txt"
        if run != TEACH_RUN and spatial.is_file():
            ids, T = read_transforms(spatial, self.T_sv)
            for (r, p, nr, np_), T_next_this in zip(ids, T):
                self._edges[(int(r), int(p))] = ((int(nr), int(np_)), T_next_this)

    def _teach_world(self) -> dict[tuple[int, int], np.ndarray]:
        if self._world is None:
            path = self.root / f"run_{TEACH_RUN:06d}" / "transforms_temporal.txt"
            ids, T = read_transforms(path, self.T_sv)
            order = np.argsort(ids[:, 1], kind="stable")
            world = {(TEACH_RUN, int(ids[order[0], 1])): np.eye(4)}
            for i in order:
                this, nxt = (int(ids[i, 0]), int(ids[i, 1])), (int(ids[i, 2]), int(ids[i, 3]))
                # A loop-closing edge (last pose -> first) reaches an already placed vertex: skipped.
                if this in world and nxt not in world:
                    world[nxt] = world[this] @ transforms.invert(T[i])
            self._world = world
        return self._world

    def world_poses(self, run: int, pose_ids: Iterable[int]) -> np.ndarray:
        """(N, 4, 4) T_world_cam; all-NaN where the vertex has no path to the teach run."""
        world = self._teach_world()
        out = []
        for pose in pose_ids:
            vertex, T_vertex_this = (run, int(pose)), np.eye(4)
            seen = set()
            while vertex not in world:
                self._load_run(vertex[0])
                if vertex not in self._edges or vertex in seen:
                    break
                seen.add(vertex)
                vertex, T_next_vertex = self._edges[vertex]
                T_vertex_this = T_next_vertex @ T_vertex_this
            out.append(world[vertex] @ T_vertex_this if vertex in world else np.full((4, 4), np.nan))
        return np.stack(out)


def _calibration_for(root: pathlib.Path, calibration, T_sv) -> tuple[StereoCalibration, str]:
    if isinstance(calibration, StereoCalibration):
        return calibration, "custom"
    if calibration is None:
        words = re.sub(r"[^a-z]", "", root.resolve().name.lower())
        found = [name for name in CAMERAS if name in words]
        if len(found) != 1:
            raise DataError(f"{root}: UTIAS data needs calibration='multiseason' or 'inthedark' "
                            f"(the camera calibration is not in the files)")
        calibration = found[0]
    return utias_calibration(str(calibration), T_sv), str(calibration)


def _frames(run_dir: pathlib.Path) -> list[int]:
    left, right = run_dir / "images" / "left", run_dir / "images" / "right"
    if not left.is_dir():
        raise DataError(f"{left}: image folder not found")
    stems = sorted(p.stem for p in left.glob("*.png"))
    if not stems:
        raise DataError(f"{left}: no images (run '{run_dir.name}' is empty)")
    bad = [s for s in stems if not s.isdigit()]
    if bad:
        raise DataError(f"{left / (bad[0] + '.png')}: image name is not a pose id")
    right_names = {p.name for p in right.glob("*.png")} if right.is_dir() else set()
    missing = [s for s in stems if f"{s}.png" not in right_names]
    if missing:
        raise DataError(f"{right / (missing[0] + '.png')}: image file not found "
                        f"(the left image exists)")
    return sorted(int(s) for s in stems)


def _timestamps(run_dir: pathlib.Path, pose_ids: list[int]) -> tuple[np.ndarray, str]:
    path = run_dir / "timestamps_images.txt"
    if not path.is_file():
        return np.asarray(pose_ids, dtype=np.float64), "pose_id"
    stamps = {}
    for line_no, line in enumerate(read_text_file(path).splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        try:
            stamps[int(float(fields[0]))] = float(fields[1]) * 1e-9
        except (ValueError, IndexError, OverflowError):  # OverflowError: a pose id of 'inf'
            raise DataError(f"{path}: line {line_no} is not `pose_id, timestamp_ns`") from None
    missing = [p for p in pose_ids if p not in stamps]
    if missing:
        raise DataError(f"{path}: no timestamp for pose {missing[0]}")
    return np.asarray([stamps[p] for p in pose_ids]), "images"


def _vo(run_dir: pathlib.Path, run: int, pose_ids: list[int], T_sv: np.ndarray) -> np.ndarray | None:
    path = run_dir / "transforms_temporal.txt"
    if not path.is_file():
        if run == TEACH_RUN:
            raise DataError(f"{path}: file not found (the teach run needs its temporal transforms)")
        return None
    ids, T = read_transforms(path, T_sv)
    edges = {(int(i[0]), int(i[1]), int(i[2]), int(i[3])): t for i, t in zip(ids, T)}
    vo = []
    for this, nxt in zip(pose_ids[:-1], pose_ids[1:]):
        key = (run, this, run, nxt)
        if key not in edges:
            raise DataError(f"{path}: no transform from pose ({run}, {this}) to ({run}, {nxt}), "
                            f"which are consecutive frames")
        vo.append(edges[key])
    return np.stack(vo) if vo else np.zeros((0, 4, 4))


def read_utias(root: str | pathlib.Path, calibration: str | StereoCalibration | None = None,
               runs: Iterable[int] | None = None, T_sv: np.ndarray | None = None) -> Dataset:
    """Reads a UTIAS multi-experience dataset (see the module docstring); images stay on disk.

    Args:
      calibration: 'multiseason', 'inthedark' or a StereoCalibration (its T_sv is used).
      runs: run ids to read (default: every run_XXXXXX folder), returned in run order.
      T_sv: (4, 4) vehicle -> left camera; default GRIZZLY_T_SV.
    """
    root = pathlib.Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: dataset folder not found")
    if T_sv is None:
        T_sv = calibration.T_sv if isinstance(calibration, StereoCalibration) else GRIZZLY_T_SV
    T_sv = np.asarray(T_sv, dtype=np.float64)
    calib, camera = _calibration_for(root, calibration, T_sv)
    available = {int(m.group(1)): p for p in root.iterdir()
                 if p.is_dir() and (m := _RUN_RE.match(p.name))}
    if TEACH_RUN not in available:
        raise DataError(f"{root}: teach run folder run_{TEACH_RUN:06d} not found")
    wanted = sorted(available) if runs is None else sorted({int(r) for r in runs})
    for r in wanted:
        if r not in available:
            raise DataError(f"{root}: run_{r:06d} not found (runs: {sorted(available)})")
    graph = _PoseGraph(root, T_sv)
    experiences = []
    for run in wanted:
        run_dir = available[run]
        pose_ids = _frames(run_dir)
        first = run_dir / "images" / "left" / f"{pose_ids[0]:06d}.png"
        width, height = image_size(first)
        run_calib = calib
        if (width, height) != (calib.width, calib.height):
            # Resized copies of the data keep the aspect ratio; anything else is a different camera.
            if width * calib.height != height * calib.width:
                raise DataError(f"{first}: image is {width}x{height}, the {camera} calibration is "
                                f"for {calib.width}x{calib.height}")
            run_calib = calib.scaled(width / calib.width)
        times, time_source = _timestamps(run_dir, pose_ids)
        names = [f"{p:06d}.png" for p in pose_ids]
        experiences.append(Experience(
            name=run_dir.name,
            calibration=run_calib,
            left_paths=[run_dir / "images" / "left" / n for n in names],
            right_paths=[run_dir / "images" / "right" / n for n in names],
            timestamps=times,
            vo=_vo(run_dir, run, pose_ids, T_sv),
            metadata={"run_id": run, "role": "teach" if run == TEACH_RUN else "repeat",
                      "camera": camera, "timestamps": time_source},
            ground_truth_loader=lambda run=run, ids=tuple(pose_ids): graph.world_poses(run, ids),
        ))
    return Dataset(tuple(experiences), name=root.name, root=root,
                   metadata={"format": "utias", "camera": camera})
