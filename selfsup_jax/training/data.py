"""Training batches from a dataset and a pair manifest: images, cached disparity, deterministic order.

The order is a function of the step only: sample position p = step · B + j lies in epoch
e = p // P (P pairs), which visits the pairs in the permutation drawn from (seed, e). A resumed run
therefore sees exactly the batches an uninterrupted one would.

Disparity comes from `DisparityCache` (computed once per frame, then read from disk). NaN (invalid)
is replaced by 0 plus a validity mask here, before anything reaches the device.
"""

from __future__ import annotations

import json
import pathlib
import queue
import threading
import zlib
from collections.abc import Sequence

import numpy as np

from selfsup_jax import geometry
from selfsup_jax.data import DataError, Dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import Pairs
from selfsup_jax.data.transforms import invert
from selfsup_jax.odometry.trajectory import chain_odometry
from selfsup_jax.training import relight as relight_lib
from selfsup_jax.training.curriculum import Curriculum
from selfsup_jax.training.step import Batch

_INTRINSICS = geometry.StereoCamera._fields


def train_indices(step: int, batch_size: int, num_pairs: int, seed: int) -> np.ndarray:
    """(B,) int64 manifest rows of the batch taken at `step` (0-based: the state's step before it)."""
    positions = step * batch_size + np.arange(batch_size)
    epochs, offsets = np.divmod(positions, num_pairs)
    out = np.empty(batch_size, np.int64)
    for epoch in np.unique(epochs):
        order = np.random.default_rng([seed, int(epoch)]).permutation(num_pairs)
        sel = epochs == epoch
        out[sel] = order[offsets[sel]]
    return out


Row = tuple[str, int, str, int]  # (source experience, source frame, target experience, target frame)


def manifest_rows(pairs: Pairs, index: Sequence[int]) -> list[Row]:
    """The given manifest rows as (source experience, source frame, target experience, target frame)."""
    return [(str(pairs.source_experience[i]), int(pairs.source_frame[i]),
             str(pairs.target_experience[i]), int(pairs.target_frame[i])) for i in index]


# Draws per temporal pair before giving up on finding one without a left-out frame.
_MAX_TEMPORAL_DRAWS = 1000


def temporal_rows(rng: np.random.Generator, dataset: Dataset, count: int, max_gap: int,
                  excluded: dict[str, set[int] | None] | None = None) -> list[Row]:
    """Pairs of frames of one drive at most `max_gap` frames apart, either order.

    Neighbouring frames of a traversal see the same place by construction, so these pairs need no
    pose at all (the self-supervised analogue of the temporal edges of the experience graph).

    Args:
      excluded: optional {experience: frames left out (a set), or None for the whole experience}, what
        stage 1's data-quality gate left out (`read_exclusions`); a pair never touches them. A draw that
        hits a left-out frame is drawn again, so without exclusions the pairs are those of the first draws.
    """
    excluded = excluded or {}
    rows = []
    lengths = np.array([len(e) for e in dataset])
    usable = np.flatnonzero((lengths > 1) & np.array([excluded.get(e.name, set()) is not None for e in dataset]))
    if count and not usable.size:
        raise DataError(f"dataset '{dataset.name}': temporal pairs need an experience with two frames")
    for _ in range(count):
        for _ in range(_MAX_TEMPORAL_DRAWS):
            e = int(usable[rng.integers(usable.size)])
            gap = int(rng.integers(1, min(max_gap, lengths[e] - 1) + 1))
            k = int(rng.integers(lengths[e] - gap))
            a, b = (k, k + gap) if rng.random() < 0.5 else (k + gap, k)
            left_out = excluded.get(dataset[e].name) or set()
            if a not in left_out and b not in left_out:
                break
        else:
            raise DataError(f"dataset '{dataset.name}': no temporal pair without a frame that stage 1 left out "
                            f"in {_MAX_TEMPORAL_DRAWS} draws")
        rows.append((dataset[e].name, a, dataset[e].name, b))
    return rows


def read_exclusions(path: str | pathlib.Path) -> dict[str, set[int] | None]:
    """What stage 1's data-quality gate left out, from its report.json ('quality'): {experience: set of
    frames, or None for a whole experience}. A missing file or a report without the gate's record is
    no exclusion (manifests made by other means)."""
    path = pathlib.Path(path)
    if not path.is_file():
        return {}
    try:
        quality = json.loads(path.read_text()).get("quality") or {}
        out: dict[str, set[int] | None] = {
            str(name): {int(r["frame"]) for r in frames} for name, frames in quality.get("left_out_frames", {}).items()}
        out.update({str(name): None for name in quality.get("left_out_experiences", [])})
    except (ValueError, AttributeError, KeyError, TypeError) as e:
        raise DataError(f"{path}: cannot read the data-quality record 'quality' ({type(e).__name__}: {e})") from None
    return out


def training_rows(step: int, batch_size: int, pairs: Pairs, dataset: Dataset, seed: int,
                  temporal_fraction: float = 0.0, temporal_max_gap: int = 3,
                  excluded: dict[str, set[int] | None] | None = None,
                  curriculum: Curriculum | None = None) -> list[Row]:
    """The B pairs of the batch taken at `step`: manifest rows in `train_indices` order (with a
    `curriculum`: over its easiest `admitted(step)` rows), each slot replaced with probability
    `temporal_fraction` by a `temporal_rows` pair (never touching what `excluded` names); a function
    of the step."""
    if curriculum is None:
        index = train_indices(step, batch_size, len(pairs), seed)
    else:
        index = curriculum.order[train_indices(step, batch_size, curriculum.admitted(step), seed)]
    rows = manifest_rows(pairs, index)
    if temporal_fraction > 0:
        rng = np.random.default_rng([seed, step, 1])
        slots = np.flatnonzero(rng.random(batch_size) < temporal_fraction)
        for j, row in zip(slots, temporal_rows(rng, dataset, len(slots), temporal_max_gap, excluded)):
            rows[j] = row
    return rows


def relative_ground_truth(dataset: Dataset, rows: Sequence[Row]) -> np.ndarray:
    """(K, 4, 4) float64 T_ts = T_world_t⁻¹ T_world_s of the given pairs.

    Reads ground truth: for validation monitoring and the supervised ablation only.
    """
    poses = {}

    def pose(name: str, frame: int) -> np.ndarray:
        if name not in poses:
            poses[name] = dataset[name].ground_truth()
        return poses[name][frame]

    return np.stack([invert(pose(trg, kt)) @ pose(src, ks) for src, ks, trg, kt in rows])


def read_odometry(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """{experience name: (N−1, 4, 4) VO, vo[k] = T_{k+1,k}} from a stage-1 correspondences.npz."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: missing; the stage-1 VO (the prior of temporal pairs with "
                        f"train.temporal_target='vo', the evaluation's consistency check) comes from the "
                        f"stage-1 output (build_pairs)")
    try:
        with np.load(path, allow_pickle=False) as f:
            names = [str(n) for n in f["names"]]
            odometry = {name: np.asarray(f[f"vo_{i}"], np.float64) for i, name in enumerate(names)}
    except (KeyError, ValueError, OSError, EOFError, TypeError, NotImplementedError) as e:
        raise DataError(f"{path}: cannot read the stage-1 VO ({type(e).__name__}: {e})") from None
    for name, vo in odometry.items():
        if vo.ndim != 3 or vo.shape[1:] != (4, 4) or not np.all(np.isfinite(vo)):
            raise DataError(f"{path}: field 'vo' of experience '{name}' must be finite (N-1, 4, 4), got {vo.shape}")
    return odometry


def read_drive_poses(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """{experience name: (N, 4, 4) T_{k,0}}, the stage-1 VO of a correspondences.npz chained
    (`read_odometry`, `odometry.chain_odometry`)."""
    return {name: chain_odometry(vo) for name, vo in read_odometry(path).items()}


def odometry_pose(poses: np.ndarray, source: int, target: int) -> np.ndarray:
    """(4, 4) T_ts of frames `source` → `target` of one drive, T_{t,0} · T_{s,0}⁻¹.

    One frame against itself is the identity exactly (the rigid inverse of a long chain, whose rotation
    has drifted from orthonormal by ~1e-5, would leave millimetres).

    Args:
      poses: (N, 4, 4) T_{k,0} of the drive (`odometry.chain_odometry` of its VO).
    """
    if source == target:
        return np.eye(4)
    return poses[target] @ invert(poses[source])


def make_batch(source_image: np.ndarray, target_image: np.ndarray, source_disparity: np.ndarray,
               target_disparity: np.ndarray, intrinsics: np.ndarray,
               T_ts_gt: np.ndarray | None = None, T_ts_prior: np.ndarray | None = None,
               prior_valid: np.ndarray | None = None) -> Batch:
    """Host `Batch` from images and NaN-marked disparity; NaN never leaves this function.

    Args:
      source_image, target_image: (B, H, W, 3) uint8, or float in [0, 1].
      source_disparity, target_disparity: (B, H, W) float pixels, NaN (or inf) where invalid.
      intrinsics: (B, 5) float (fu, fv, cu, cv, baseline) of each pair's camera.
      T_ts_gt: optional (B, 4, 4) ground truth (supervised ablation only).
      T_ts_prior, prior_valid: optional (B, 4, 4) prior poses and (B,) bool, which of them to use.
    """
    def image(x):
        x = np.asarray(x)
        return x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)

    def disparity(d):
        d = np.asarray(d, np.float32)
        valid = np.isfinite(d)
        return np.where(valid, d, 0).astype(np.float32), valid

    src_d, src_v = disparity(source_disparity)
    trg_d, trg_v = disparity(target_disparity)
    intrinsics = np.asarray(intrinsics, np.float32)
    return Batch(
        source_image=image(source_image), target_image=image(target_image),
        source_disparity=src_d, target_disparity=trg_d, source_valid=src_v, target_valid=trg_v,
        camera=geometry.StereoCamera(*intrinsics.T),
        T_ts_gt=None if T_ts_gt is None else np.asarray(T_ts_gt, np.float32),
        T_ts_prior=None if T_ts_prior is None else np.asarray(T_ts_prior, np.float32),
        prior_valid=None if T_ts_prior is None else np.asarray(prior_valid, bool),
    )


def intrinsics_of(calibration) -> list[float]:
    """[fu, fv, cu, cv, baseline] of a calibration."""
    return [float(getattr(calibration, n)) for n in _INTRINSICS]


def _rotation_pose(R: np.ndarray | None) -> np.ndarray:
    """(4, 4) pose (R, 0); the identity for None."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    return T


def relight_candidates(brightness: dict[str, float], min_share: float) -> set[str]:
    """Drives bright enough to be re-lit towards night: mean brightness (`data.experience.mean_brightness`,
    no pose or label) at least `min_share` of the brightest drive's (0 = every drive)."""
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"relight_candidates: min_share must be in [0, 1], got {min_share}")
    top = max(brightness.values(), default=0.0)
    return {name for name, b in brightness.items() if b >= min_share * top}


class PairLoader:
    """Loads manifest rows as host `Batch`es (NumPy arrays).

    Args:
      dataset: the dataset the manifest refers to (checked here).
      pairs: manifest.
      cache: disparity cache.
      with_ground_truth: attach T_ts_gt (the supervised ablation only).
      source: name used in error messages (the manifest file).
      odometry: optional {experience: (N−1, 4, 4) VO} (`read_odometry`); then every batch carries
        T_ts_prior, the VO pose of each pair within one drive (a temporal pair), prior_valid marking
        those pairs.
      teacher: optional `classical_teacher.ClassicalTeacher`; then a pair across two drives carries
        its classical stereo pose as T_ts_prior where the teacher accepts it (prior_valid).
      relight, relight_fraction, seed: optional `relight.NightRelight`; then one image of a pair
        within one drive that has its VO prior is re-lit towards night with probability
        `relight_fraction` (the draw and the night are functions of (seed, pair): a pair drawn again gets
        the same night; temporal pairs are drawn at random, so each night is seen about once).
      relight_cross_fraction: with `relight` and `teacher`, the same for a pair across two drives that
        the classical teacher answered for: one image re-lit with this probability (a drive not in
        `relit_drives` keeps its image). Such a pair joins a change of daylight (the sun's shading and
        shadows of two hours) with the change to night, as a day ↔ night pair does; the teacher's pose
        comes from the images as recorded.
      relight_self_fraction: share of the re-lit pairs within one drive whose other image is replaced
        by the re-lit image's own frame as recorded: the same frame by day and at night, whose pose
        is the identity exactly (no VO, no stereo depth in the target). Only the light differs, so any
        shift that the light puts into the matches is an error of the loss (`effective_row`).
      self_rotation_deg: (pitch, yaw, roll) bounds in degrees about the camera's x, y, z axes; a
        same-frame pair's target is then the frame as the rig would see it rotated by a rotation drawn
        uniformly within them (`view_rotation`, `relight.rotate_view`), whose pose (R, 0) is exact, so
        the true match of a pixel is not the pixel itself ((0, 0, 0) = the frame unrotated).
      relit_drives: optional set of drive names whose pairs may be re-lit (None = every drive): the
        re-lighting takes its image for albedo × daylight, so a drive that is already dark (a night
        drive) keeps its own pairs as they are (`relight_candidates`).
      ground_truth_teacher: every pair carries its ground-truth pose as T_ts_prior (prior_valid), in
        place of the VO / classical / E-step teachers: the ablation that shows what the self-supervised
        loss reaches with perfect targets (reads ground truth; never the default).
    """

    def __init__(self, dataset: Dataset, pairs: Pairs, cache: DisparityCache,
                 with_ground_truth: bool = False, source: str = "pairs",
                 odometry: dict[str, np.ndarray] | None = None, teacher=None, relight=None,
                 relight_fraction: float = 0.0, seed: int = 0, ground_truth_teacher: bool = False,
                 relit_drives: set[str] | None = None, relight_cross_fraction: float = 0.0,
                 relight_self_fraction: float = 0.0, self_rotation_deg=(0.0, 0.0, 0.0)):
        pairs.validate(dataset, source)
        self.dataset, self.pairs, self.cache = dataset, pairs, cache
        # T_{k,0} of every frame of each drive, chained once from the VO.
        self.drive_poses = None if odometry is None else {name: chain_odometry(vo) for name, vo in odometry.items()}
        if odometry is not None:
            for e in dataset:
                vo = odometry.get(e.name)
                if vo is not None and len(vo) != len(e) - 1:
                    raise DataError(f"{source}: the stage-1 VO of experience '{e.name}' has {len(vo)} steps, "
                                    f"the experience {len(e)} frames")
        self.with_ground_truth = with_ground_truth
        self.ground_truth_teacher = bool(ground_truth_teacher)
        self.source = source
        self.teacher = teacher
        self.relight, self.relight_fraction, self.seed = relight, float(relight_fraction), int(seed)
        self.relit_drives = None if relit_drives is None else set(relit_drives)
        self.relight_cross_fraction = float(relight_cross_fraction)
        self.relight_self_fraction = float(relight_self_fraction)
        for name in ("relight_cross_fraction", "relight_self_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{source}: {name} must be in [0, 1], got {getattr(self, name)}")
        bounds = np.asarray(self_rotation_deg, np.float64)
        if bounds.shape != (3,) or not np.all(np.isfinite(bounds)) or np.any(bounds < 0) or np.any(bounds > 30):
            raise ValueError(f"{source}: self_rotation_deg must be three bounds in [0, 30] degrees (pitch, yaw, "
                             f"roll), got {self_rotation_deg!r}")
        self.self_rotation_deg = bounds
        if relight is not None and self.relight_fraction > 0 and self.drive_poses is None:
            raise ValueError(f"{source}: re-lit temporal pairs need the stage-1 VO (odometry) for their pose")
        shapes = {dataset[str(n)].calibration.image_shape
                  for n in set(pairs.source_experience.tolist()) | set(pairs.target_experience.tolist())}
        if len(shapes) != 1:
            raise DataError(f"{source}: the pairs mix image sizes {sorted(shapes)}; training needs one size")
        self.image_shape: tuple[int, int] = shapes.pop()

    def __len__(self) -> int:
        return len(self.pairs)

    def _relight_draw(self, row: Row):
        """(side re-lit or None, the generator that draws its night): a function of (seed, row)."""
        rng = np.random.default_rng([self.seed, zlib.crc32(repr(tuple(row)).encode())])
        if self.relight is None:
            return None, rng
        if row[0] == row[2]:
            if self.relight_fraction <= 0 or self.drive_poses is None or row[0] not in self.drive_poses \
                    or not rng.random() < self.relight_fraction \
                    or (self.relit_drives is not None and row[0] not in self.relit_drives):
                return None, rng
            return ("source" if rng.random() < 0.5 else "target"), rng
        # A pair across two drives: only with the classical teacher (its pose), and only a drive that
        # may be re-lit.
        if self.teacher is None or self.relight_cross_fraction <= 0 or not rng.random() < self.relight_cross_fraction:
            return None, rng
        side = "source" if rng.random() < 0.5 else "target"
        drive = row[0] if side == "source" else row[2]
        return (None if self.relit_drives is not None and drive not in self.relit_drives else side), rng

    def relit_side(self, row: Row) -> str | None:
        """'source' or 'target' where `load_rows` re-lights that image of the pair, else None."""
        return self._relight_draw(row)[0]

    def effective_row(self, row: Row) -> Row:
        """The frames `load_rows` loads for `row`: the row itself, or for a re-lit pair within one drive
        drawn as a same-frame pair (`relight_self_fraction`), the re-lit side's frame on both sides."""
        if self.relight_self_fraction <= 0 or row[0] != row[2]:
            return tuple(row)
        side = self.relit_side(row)
        if side is None:
            return tuple(row)
        rng = np.random.default_rng([self.seed, zlib.crc32(repr(tuple(row)).encode()), 2])
        if not rng.random() < self.relight_self_fraction:
            return tuple(row)
        frame = row[1] if side == "source" else row[3]
        return (row[0], frame, row[2], frame)

    def view_rotation(self, row: Row) -> np.ndarray | None:
        """(3, 3) rotation R by which `load_rows` rotates the target view of `row`, a same-frame pair
        (`self_rotation_deg`), or None: its pose T_ts is then (R, 0). A function of (seed, row)."""
        if not np.any(self.self_rotation_deg > 0):
            return None
        effective = self.effective_row(row)
        if effective == tuple(row) or effective[1] != effective[3]:
            return None
        rng = np.random.default_rng([self.seed, zlib.crc32(repr(tuple(row)).encode()), 3])
        angles = np.radians(self.self_rotation_deg) * rng.uniform(-1.0, 1.0, 3)
        return relight_lib.rotation_matrix(angles)

    def view_pose(self, row: Row) -> np.ndarray:
        """(4, 4) pose of the target as loaded relative to the target frame as recorded: (R, 0) for a
        rotated same-frame pair (`view_rotation`), else the identity. Ground truth of what a pair loads
        is this pose times the recorded frames' relative pose (monitoring)."""
        return _rotation_pose(self.view_rotation(row))

    def ground_truth(self, rows: Sequence[Row]) -> np.ndarray:
        """(B, 4, 4) ground-truth T_ts of what `load_rows` loads for `rows` (the effective frames, a
        rotated target view included): evaluation and the ground-truth ablations only."""
        gt = relative_ground_truth(self.dataset, [self.effective_row(r) for r in rows])
        return np.stack([self.view_pose(r) @ T for r, T in zip(rows, gt)])

    def frame(self, name: str, k: int):
        """(left image, NaN-marked disparity, calibration) of one frame."""
        experience = self.dataset[name]
        left, right = experience.stereo(k)
        disparity = self.cache.get(left, right, calibration=experience.calibration)
        return left, disparity, experience.calibration

    def load(self, index: Sequence[int]) -> Batch:
        """Host batch of the given manifest rows (float32 images in [0, 1], NaN-free disparity)."""
        return self.load_rows(manifest_rows(self.pairs, index))

    def load_rows(self, rows: Sequence[Row]) -> Batch:
        """Host batch of (source experience, source frame, target experience, target frame) pairs."""
        fields = {k: [] for k in ("source_image", "target_image", "source_disparity", "target_disparity")}
        cameras, frames = [], []
        # The draws (re-lighting, the night) follow the rows as given; the frames, the effective rows.
        drawn, rows = list(rows), [self.effective_row(r) for r in rows]
        for src_name, src_frame, trg_name, trg_frame in rows:
            src = self.frame(src_name, src_frame)
            trg = self.frame(trg_name, trg_frame)
            a, b = intrinsics_of(src[2]), intrinsics_of(trg[2])
            if not np.allclose(a, b, rtol=1e-6):
                raise DataError(f"{self.source}: pair ({src_name} {src_frame}, {trg_name} {trg_frame}) joins "
                                f"experiences with different intrinsics {a} vs {b}")
            cameras.append(a)
            frames.append((src, trg))
            for side, (image, disparity, _) in (("source", src), ("target", trg)):
                fields[f"{side}_image"].append(image)
                fields[f"{side}_disparity"].append(disparity)
        prior = valid = None
        if self.drive_poses is not None or self.teacher is not None or self.ground_truth_teacher:
            prior, valid = np.tile(np.eye(4), (len(rows), 1, 1)), np.zeros(len(rows), bool)
        if self.drive_poses is not None:
            for j, (s, ks, t, kt) in enumerate(rows):
                if s == t and s in self.drive_poses:
                    prior[j], valid[j] = odometry_pose(self.drive_poses[s], ks, kt), True
        if self.teacher is not None:
            for j, (row, (src, trg), camera) in enumerate(zip(rows, frames, cameras)):
                if row[0] != row[2]:
                    answer = self.teacher.pose(tuple(row), src[0], trg[0], src[1], trg[1],
                                               geometry.StereoCamera(*np.asarray(camera, np.float32)))
                    if answer.accepted:
                        prior[j], valid[j] = answer.T_ts, True
        # Re-lit only where the pair has its VO or classical pose (the teacher saw the recorded images).
        if self.relight is not None and (self.relight_fraction > 0 or self.relight_cross_fraction > 0):
            for j, (row, camera) in enumerate(zip(drawn, cameras)):
                side, rng = self._relight_draw(row)
                if valid[j] and side is not None:
                    fields[f"{side}_image"][j] = self.relight(fields[f"{side}_image"][j],
                                                              fields[f"{side}_disparity"][j], *camera, rng=rng)
        # A same-frame pair's target seen through a rotated rig: its pose becomes (R, 0) exactly.
        for j, (row, camera) in enumerate(zip(drawn, cameras)):
            R = self.view_rotation(row)
            if R is not None:
                fields["target_image"][j], fields["target_disparity"][j] = relight_lib.rotate_view(
                    fields["target_image"][j], fields["target_disparity"][j], R, *camera)
                prior[j] = _rotation_pose(R) @ prior[j]
        if self.ground_truth_teacher:
            prior, valid = self.ground_truth(drawn), np.ones(len(rows), bool)
        return make_batch(
            **{k: np.stack(v) for k, v in fields.items()}, intrinsics=np.asarray(cameras),
            T_ts_gt=self.ground_truth(drawn) if self.with_ground_truth else None,
            T_ts_prior=prior, prior_valid=valid,
        )


class Prefetcher:
    """Loads the batches of consecutive steps in a background thread, `depth` ahead.

        prefetch = Prefetcher(lambda step: loader.load(train_indices(step, ...)), start, stop)
        batch = prefetch.get(step)   # steps must be asked for in order
    """

    def __init__(self, load_fn, start: int, stop: int, depth: int = 2):
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._next = start
        self._stop = threading.Event()

        def work():
            for step in range(start, stop):
                if self._stop.is_set():
                    return
                try:
                    item = (step, load_fn(step), None)
                except BaseException as e:  # handed to the consumer, which re-raises it
                    item = (step, None, e)
                while not self._stop.is_set():
                    try:
                        self._queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if item[2] is not None:
                    return

        self._thread = threading.Thread(target=work, daemon=True, name="batch-prefetch")
        self._thread.start()

    def get(self, step: int):
        if step != self._next:
            raise RuntimeError(f"Prefetcher: asked for step {step}, expected {self._next}")
        got, batch, error = self._queue.get()
        if error is not None:
            raise error
        assert got == step
        self._next += 1
        return batch

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
