"""The training loop: `train_and_evaluate(config, workdir)`.

    python -m experiments.train --config=experiments/configs/cpu.py --workdir=/tmp/train \
        --config.data_dir=/tmp/world_default --config.pairs_dir=/tmp/pairs_default

WORKDIR gets config.json, checkpoints/ (the two latest + the best by validation median inliers, see
`checkpoints.py`), metrics.jsonl and curves (loss.png, val_inliers.png, val_pose_error.png;
`curves.py`).

metrics.jsonl has one JSON object per line: training lines {"step", "split": "train", "loss", ...}
every `train.log_every` steps, validation lines {"step", "split": "val", "median_inliers", ...} at
step 0 (the untrained network) and every `train.eval_every` steps, and with a classical teacher one
line {"step": 0, "split": "teacher", ...} of how often it answers on the validation pairs and how
far its answers are from the truth (`teacher_report`, monitoring only). Wall-clock figures live only under
the key "time", so two runs of the same config produce identical lines apart from it.

Resuming: a run restarts from the latest intact checkpoint of WORKDIR (damaged ones are reported and
set aside, see `checkpoints.restore_latest`), drops metrics lines beyond that step, and continues;
the batch order and the PRNG key of every step are functions of the step, so a run killed and
restarted ends with the same parameters and metrics lines as an uninterrupted one.
Validation pose errors use ground truth when the dataset has it; they are monitoring only and never
feed the training path. They come with the identity's ("no motion") errors on the same pairs and the
share of pairs whose E-step beats it (`validation_pose_metrics`).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import sys
import time
from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np

from selfsup_jax import atomic, geometry, locking
from selfsup_jax.data import load_dataset
from selfsup_jax.data.experience import mean_brightness
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.pairs import TRAIN_FILE, VAL_FILE, read_pairs
from selfsup_jax.place_recognition.pipeline import REPORT_FILE
from selfsup_jax.localization import metrics
from selfsup_jax.progress import Progress
from selfsup_jax.training import checkpoints, classical_teacher, losses, parallel, relight
from selfsup_jax.training import curves as curves_lib
from selfsup_jax.training import curriculum as curriculum_lib
from selfsup_jax.training import data as data_lib
from selfsup_jax.training import state as state_lib
from selfsup_jax.training import step as step_lib
from selfsup_jax.training import targets as targets_lib

METRICS_FILE = "metrics.jsonl"
# What temporal pairs (neighbouring frames of one drive) train against: the E-step's pose, as every
# other pair, or the drive's stage-1 VO pose.
TEMPORAL_TARGETS = ("estep", "vo")
TIME_KEY = "time"
# Validation RANSAC keys do not depend on the step, so the curves show the network's progress alone.
_VAL_KEY_FOLD = 0x7A11D
_TARGET_KEY_FOLD = 0x7A26E


class MetricsLog:
    """Append-only JSON-lines file of metrics, truncated to a step on resume."""

    def __init__(self, path: pathlib.Path):
        self.path = path

    def read(self) -> list[dict]:
        """Every intact line (a line cut short by a kill, or otherwise damaged, is left out)."""
        return self._read()[0]

    def _read(self) -> tuple[list[dict], int]:
        if not self.path.is_file():
            return [], 0
        records, damaged = [], 0
        for line in self.path.read_bytes().split(b"\n"):
            if not line.strip():
                continue
            try:
                record = json.loads(line.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                record = None
            if isinstance(record, dict) and isinstance(record.get("step"), int):
                records.append(record)
            else:
                damaged += 1
        return records, damaged

    def truncate(self, last_step: int | None) -> None:
        """Keeps the lines with step <= last_step (none for None), rewriting the file atomically.

        Damaged lines are dropped and counted on stderr (a kill mid-write cuts the last one short).
        """
        records, damaged = self._read()
        kept = [] if last_step is None else [r for r in records if r["step"] <= last_step]
        if damaged:
            print(f"{self.path}: {damaged} damaged line(s) dropped", file=sys.stderr, flush=True)
        atomic.atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))

    def write(self, record: dict) -> None:
        """Appends one line; a failed write (a full disk) is cut off again, so the file keeps whole lines."""
        data = (json.dumps(record) + "\n").encode("utf-8")
        size = self.path.stat().st_size if self.path.exists() else 0
        try:
            with self.path.open("ab") as f:
                f.write(data)
                f.flush()
        except OSError as e:
            with contextlib.suppress(OSError):
                os.truncate(self.path, size)
            raise atomic.WriteError(self.path, e, True, kept=f"its first {size} bytes (the earlier lines) "
                                    "are kept") from e


def _share(train_cfg, name: str) -> float:
    """Config field train.<name>, a share in [0, 1] (0 when absent)."""
    value = float(train_cfg.get(name, 0.0))
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"config field 'train.{name}' must be in [0, 1], got {value}")
    return value


def _night_model(train_cfg) -> relight.NightRelight:
    """The re-lighting model of `train.relight_incidence` and `train.relight_shading` (a strength <= 1)."""
    strength = float(train_cfg.get("relight_shading", 0.0))
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"config field 'train.relight_shading' must be in [0, 1] (0 = off), got {strength}")
    return relight.NightRelight(incidence=bool(train_cfg.get("relight_incidence", False)), shading=(0.0, strength))


def _rotation_bounds(train_cfg, name: str) -> tuple[float, float, float]:
    """Config field train.<name>: (pitch, yaw, roll) bounds in [0, 30] degrees ((0, 0, 0) when absent)."""
    value = train_cfg.get(name, (0.0, 0.0, 0.0))
    try:
        bounds = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        bounds = ()
    if len(bounds) != 3 or not all(0.0 <= x <= 30.0 for x in bounds):
        raise ValueError(f"config field 'train.{name}' must be three bounds in [0, 30] degrees (pitch, yaw, roll), "
                         f"got {value!r}")
    return bounds


def _check_resumable(workdir: pathlib.Path, config: ml_collections.ConfigDict) -> None:
    """A work directory holds one model: refuse to resume it with a different network or loss."""
    path = workdir / checkpoints.CONFIG_FILE
    if not path.is_file():
        return
    old = checkpoints.read_config(workdir)
    for section in ("model",):
        if old[section].to_dict() != config[section].to_dict():
            raise ValueError(f"{path}: the work directory was trained with a different '{section}' config "
                             f"({old[section].to_dict()} vs {config[section].to_dict()}); use a new workdir")
    # The checkpoints hold a moving average of the weights or not: switching it would leave them unreadable.
    before, now = state_lib.ema_decay(old.train) > 0, state_lib.ema_decay(config.train) > 0
    if before != now:
        raise ValueError(f"{path}: the work directory was trained {'with' if before else 'without'} a moving "
                         f"average of the weights (config field 'train.ema_decay' {float(old.train.get('ema_decay', 0.0))}"
                         f" vs {float(config.train.get('ema_decay', 0.0))}); keep it {'on' if before else 'off'} to "
                         f"resume, or use a new workdir")


def with_image_size(config: ml_collections.ConfigDict, image_shape: tuple[int, int],
                    where: str) -> ml_collections.ConfigDict:
    """The config with model.image_height / image_width that are unset (0 or None) taken from the data.

    Returns a copy (the caller's config is left as it is); a size that is set is kept and checked by
    `_check_image_size`. A size from the data must suit the network (a multiple of 16, of cell_size and
    of match_stride), or the error names the file and the fields to set.
    """
    height, width = (int(v) for v in image_shape)
    m = config.model
    if m.image_height and m.image_width:
        return config
    config = config.copy_and_resolve_references()
    with config.unlocked():
        if not config.model.image_height:
            config.model.image_height = height
        if not config.model.image_width:
            config.model.image_width = width
    m = config.model
    step = int(np.lcm.reduce([16, int(m.cell_size), int(m.get("match_stride", 1))]))
    if m.image_height % step or m.image_width % step:
        raise ValueError(f"{where}: images are {width}x{height} (WxH); taken from the data as the network's "
                         f"input size, both sides must be multiples of {step} (16, model.cell_size, "
                         f"model.match_stride); resize the data or set model.image_width / model.image_height")
    return config


def _check_image_size(config: ml_collections.ConfigDict, image_shape: tuple[int, int], where: str) -> None:
    expected = (int(config.model.image_height), int(config.model.image_width))
    if tuple(image_shape) != expected:
        raise ValueError(f"{where}: images are {image_shape[1]}x{image_shape[0]} (WxH) but config fields "
                         f"model.image_width x model.image_height are {expected[1]}x{expected[0]}")


class Validator:
    """Pose estimates on a fixed subset of the validation pairs, summarised for the log."""

    def __init__(self, loader: data_lib.PairLoader, rows: np.ndarray, batch_size: int, eval_step,
                 mesh, key: jax.Array, ground_truth: np.ndarray | None, day: np.ndarray | None = None):
        self.loader, self.rows, self.batch_size = loader, rows, batch_size
        self.eval_step, self.mesh, self.key = eval_step, mesh, key
        self.ground_truth = ground_truth
        self.day = day

    def _host_batches(self):
        # The last batch is padded with its last pair (results dropped) to keep one compiled shape.
        for start in range(0, len(self.rows), self.batch_size):
            chunk = self.rows[start:start + self.batch_size]
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch_size - len(chunk))])
            yield len(chunk), self.loader.load(padded)

    def __call__(self, params) -> dict:
        inliers, success, poses = [], [], []
        for b, (count, batch) in enumerate(self._host_batches()):
            out = jax.device_get(self.eval_step(params, parallel.shard_batch(batch, self.mesh),
                                                jax.random.fold_in(self.key, b)))
            inliers.append(out["num_inliers"][:count])
            success.append(out["success"][:count])
            poses.append(out["T_ts"][:count])
        inliers, success = np.concatenate(inliers), np.concatenate(success)
        result = {
            "median_inliers": float(np.median(inliers)),
            "mean_inliers": float(np.mean(inliers)),
            "success_rate": float(np.mean(success)),
            "num_pairs": int(len(inliers)),
        }
        if self.ground_truth is not None:
            poses = np.concatenate(poses)
            result.update(validation_pose_metrics(poses, self.ground_truth, success))
            if self.day is not None and self.day.any():
                day = validation_pose_metrics(poses[self.day], self.ground_truth[self.day], success[self.day])
                result.update({f"day_{k}": v for k, v in day.items()} | {"day_num_pairs": int(self.day.sum())})
        return result


def teacher_report(teacher, loader: data_lib.PairLoader, rows: np.ndarray, T_gt: np.ndarray,
                   day: np.ndarray) -> dict:
    """Share of pairs where the classical teacher gives a pose, and how far it is from the truth
    (monitoring only: reads ground truth), over all and over day validation pairs."""
    poses, answers = [], []
    for row in data_lib.manifest_rows(loader.pairs, rows):
        (src_image, src_disparity, calibration), (trg_image, trg_disparity, _) = (
            loader.frame(row[0], row[1]), loader.frame(row[2], row[3]))
        camera = geometry.StereoCamera(*np.asarray(data_lib.intrinsics_of(calibration), np.float32))
        answer = teacher.pose(tuple(row), src_image, trg_image, src_disparity, trg_disparity, camera)
        poses.append(answer.T_ts)
        answers.append(answer.accepted)
    answers = np.asarray(answers, bool)
    translation, rotation = metrics.pose_errors(np.stack(poses), T_gt)
    out = {}
    for name, sel in (("", np.ones(len(rows), bool)), ("day_", np.asarray(day, bool))):
        ok = answers & sel
        out[f"{name}accepted_share"] = float(ok.sum() / max(sel.sum(), 1))
        out[f"{name}accepted_median_translation_error_m"] = float(np.median(translation[ok])) if ok.any() else None
        out[f"{name}accepted_median_rotation_error_deg"] = float(np.median(rotation[ok])) if ok.any() else None
        out[f"{name}accepted_share_within_0.1m"] = float(np.mean(translation[ok] < 0.1)) if ok.any() else None
    return out


def validation_pose_metrics(T_est: np.ndarray, T_gt: np.ndarray, success: np.ndarray) -> dict:
    """Validation pose errors (monitoring only: reads ground truth), next to the identity's on the same pairs.

    Args:
      T_est: (K, 4, 4) E-step poses T_ts of the validation pairs.
      T_gt: (K, 4, 4) their true T_ts.
      success: (K,) bool RANSAC success.
    Returns:
      median_translation_error_m, median_rotation_error_deg (all pairs);
      success_median_translation_error_m, success_median_rotation_error_deg (the pairs RANSAC accepted,
      None when none was); median_identity_translation_error_m (median |t_gt|),
      median_identity_rotation_error_deg (median angle of C_gt) and share_beats_identity (share of all
      pairs, failed ones counting as not beating it, whose translation error is below |t_gt|).
    """
    translation, rotation = metrics.pose_errors(T_est, T_gt)
    ok = np.asarray(success, bool)
    return {
        "median_translation_error_m": float(np.median(translation)),
        "median_rotation_error_deg": float(np.median(rotation)),
        # Over the pairs RANSAC accepted (null when none was).
        "success_median_translation_error_m": float(np.median(translation[ok])) if ok.any() else None,
        "success_median_rotation_error_deg": float(np.median(rotation[ok])) if ok.any() else None,
        **metrics.identity_comparison(T_est, T_gt, ok),
    }


def _scalars(metrics: dict) -> dict:
    return {k: float(v) for k, v in sorted(metrics.items())}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """Trains (or resumes) the network described by `config` in `workdir`.

    One run per work directory: a second run on a work directory in use is refused
    (`locking.WorkdirInUse`); the lock of a killed run blocks nothing.

    Config fields read: data_dir, pairs_dir, cache_dir, num_steps, model.*, train.* (see
    experiments/configs/cpu.py). model.image_height / image_width set to 0 take the size of the
    training images (`with_image_size`); set, they must equal it.

    Returns:
      Final metrics: step, the last training metrics (train_*), the last validation metrics (val_*),
      skipped_steps, best_step and the work directory.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with locking.WorkdirLock(workdir, "train"):
        return _train_and_evaluate(config, workdir)


class _Data(NamedTuple):
    """What the training reads: the dataset, the two pair loaders and what shapes their batches."""

    dataset: Any
    train_loader: data_lib.PairLoader
    val_loader: data_lib.PairLoader
    excluded: dict
    teacher: Any
    night: set[str]
    config: ml_collections.ConfigDict  # with the image size taken from the data where it was unset
    curriculum: Any  # `curriculum.Curriculum` over the training manifest, or None


def _open_data(config: ml_collections.ConfigDict, settings: losses.LossSettings) -> _Data:
    """The dataset, its disparity cache, the stage-1 outputs the config's levers need (VO, exclusions),
    the classical teacher and the training / validation loaders, with every config check on the way."""
    train_cfg = config.train
    dataset = load_dataset(config.data_dir)
    pairs_dir = pathlib.Path(config.pairs_dir)
    # Temporal pairs leave out what stage 1's data-quality gate left out of the manifests.
    excluded = data_lib.read_exclusions(pairs_dir / REPORT_FILE)
    cache = DisparityCache(pathlib.Path(config.cache_dir) / "disparity" if config.cache_dir else None)
    supervised = settings.loss == "supervised"
    temporal_target = str(train_cfg.get("temporal_target", "estep"))
    if temporal_target not in TEMPORAL_TARGETS:
        raise ValueError(f"config field 'train.temporal_target' must be one of {TEMPORAL_TARGETS}, "
                         f"got {temporal_target!r}")
    # Temporal pairs train against the stage-1 VO pose of their drive (no ground truth involved).
    odometry = data_lib.read_odometry(pairs_dir / "correspondences.npz") \
        if (temporal_target == "vo" and not supervised and float(train_cfg.temporal_fraction) > 0) else None
    # Cross-drive pairs may train against a classical stereo pose where it is well supported.
    # Ablation only: every pair's teacher is its ground-truth pose (the ceiling of any bootstrap).
    ground_truth_teacher = bool(train_cfg.get("ground_truth_teacher", False))
    if ground_truth_teacher and supervised:
        raise ValueError("config fields 'train.ground_truth_teacher' and train.loss='supervised' exclude each other")
    teacher = None if (supervised or ground_truth_teacher) \
        else classical_teacher.from_config(train_cfg, seed=int(train_cfg.seed))
    # Pairs within one drive with a VO pose may have one image re-lit towards night.
    relight_fraction = _share(train_cfg, "relight_fraction")
    if relight_fraction > 0 and odometry is None:
        print("warning: train.relight_fraction is ignored: re-lit pairs need the VO pose of temporal pairs "
              "(train.temporal_target='vo', temporal_fraction > 0, the self-supervised loss)", file=sys.stderr)
        relight_fraction = 0.0
    # Cross-drive pairs with a classical pose may have one image re-lit as well.
    relight_cross = _share(train_cfg, "relight_cross_fraction")
    if relight_cross > 0 and teacher is None:
        print("warning: train.relight_cross_fraction is ignored: it re-lights pairs with a classical pose "
              "(train.classical_teacher, the self-supervised loss)", file=sys.stderr)
        relight_cross = 0.0
    # Some of the re-lit temporal pairs may be one frame against itself.
    relight_self = _share(train_cfg, "relight_self_fraction")
    if relight_self > 0 and relight_fraction == 0:
        print("warning: train.relight_self_fraction is ignored: it takes its pairs from the re-lit temporal "
              "pairs (train.relight_fraction > 0)", file=sys.stderr)
        relight_self = 0.0
    # A same-frame pair's target may be seen through a rotated rig (a pose (R, 0) that is exact).
    self_rotation = _rotation_bounds(train_cfg, "relight_self_rotation_deg")
    if any(self_rotation) and relight_self == 0:
        print("warning: train.relight_self_rotation_deg is ignored: it rotates same-frame pairs "
              "(train.relight_self_fraction > 0)", file=sys.stderr)
        self_rotation = (0.0, 0.0, 0.0)
    relit = relight_fraction > 0 or relight_cross > 0
    # The re-lit night's light may fall on the surfaces the disparity shows (headlight incidence, a
    # re-shading of the day's sun); off, the night model draws as it always did.
    night_model = _night_model(train_cfg) if relit else None
    if not relit and (train_cfg.get("relight_incidence", False) or float(train_cfg.get("relight_shading", 0.0)) > 0):
        print("warning: train.relight_incidence / relight_shading are ignored: no pair is re-lit "
              "(train.relight_fraction, relight_cross_fraction)", file=sys.stderr)
    # A drive that is already dark is not re-lit again (its own pairs stay as recorded).
    min_share = _share(train_cfg, "relight_min_brightness")
    relit_drives = data_lib.relight_candidates(mean_brightness(dataset), min_share) \
        if relit and min_share > 0 else None
    if relit_drives is not None:
        print(f"re-lit drives: {len(relit_drives)} of {len(dataset)} (not re-lit: "
              f"{sorted(set(dataset.names) - relit_drives)})", flush=True)
    if supervised and str(train_cfg.get("classical_teacher", "")):
        print("warning: train.classical_teacher is ignored by the supervised loss", file=sys.stderr)
    train_loader = data_lib.PairLoader(dataset, read_pairs(pairs_dir / TRAIN_FILE), cache,
                                       with_ground_truth=supervised, source=str(pairs_dir / TRAIN_FILE),
                                       odometry=odometry, teacher=teacher,
                                       relight=night_model,
                                       relight_fraction=relight_fraction, seed=int(train_cfg.seed),
                                       ground_truth_teacher=ground_truth_teacher, relit_drives=relit_drives,
                                       relight_cross_fraction=relight_cross, relight_self_fraction=relight_self,
                                       self_rotation_deg=self_rotation)
    val_loader = data_lib.PairLoader(dataset, read_pairs(pairs_dir / VAL_FILE), cache, with_ground_truth=supervised,
                                     source=str(pairs_dir / VAL_FILE))
    # An unset model.image_height / image_width (0) is the training images' size; config.json records it.
    config = with_image_size(config, train_loader.image_shape, str(pairs_dir / TRAIN_FILE))
    _check_image_size(config, train_loader.image_shape, str(pairs_dir / TRAIN_FILE))
    _check_image_size(config, val_loader.image_shape, str(pairs_dir / VAL_FILE))
    # "Day" pairs (monitoring): neither experience is labelled night in its metadata.
    night = {e.name for e in dataset if str(e.metadata.get("label", "")).lower() == "night"}
    # Pairs of similar light first, night last (`curriculum`; image brightness only, no pose).
    ramp = int(train_cfg.get("curriculum_steps", 0))
    if ramp < 0:
        raise ValueError(f"config field 'train.curriculum_steps' must be >= 0 (0 = no curriculum), got {ramp}")
    curriculum = curriculum_lib.Curriculum.from_pairs(
        train_loader.pairs, dataset, float(train_cfg.get("curriculum_start", 0.5)), ramp) if ramp else None
    return _Data(dataset, train_loader, val_loader, excluded, teacher, night, config, curriculum)


class _Monitor:
    """Everything measured at a validation, none of which feeds the training: the E-step on the
    validation pairs (`Validator`), once the classical teacher's record on them, and which target a
    fixed sample of training pairs trains against (`targets.target_report`). Ground truth is read here
    only, when every experience involved has it."""

    def __init__(self, data: _Data, settings: losses.LossSettings, eval_step, mesh, root_key: jax.Array,
                 log: MetricsLog, batch_size: int, seed: int, temporal: tuple[float, int]):
        train_cfg = data.config.train
        dataset, val_pairs = data.dataset, data.val_loader.pairs
        self.data, self.settings, self.eval_step, self.mesh, self.log = data, settings, eval_step, mesh, log
        self.batch_size = batch_size
        val_rows = np.arange(len(val_pairs))[: int(train_cfg.num_val_pairs) or None]
        names = set(val_pairs.source_experience[val_rows].tolist()) | set(val_pairs.target_experience[val_rows].tolist())
        with_gt = all(dataset[n].has_ground_truth for n in names)
        val_manifest_rows = data_lib.manifest_rows(val_pairs, val_rows)
        self.val_rows = val_rows
        self.day = np.array([s not in data.night and t not in data.night for s, _, t, _ in val_manifest_rows])
        self.validator = Validator(data.val_loader, val_rows, batch_size, eval_step, mesh,
                                   jax.random.fold_in(root_key, _VAL_KEY_FOLD),
                                   data_lib.relative_ground_truth(dataset, val_manifest_rows) if with_gt else None,
                                   self.day if with_gt else None)
        self.with_gt = with_gt
        # Which target a fixed sample of training pairs (the first steps' batches) trains against, and
        # how often each kind is right.
        num_target = int(train_cfg.get("num_target_pairs", 0)) if settings.loss != "supervised" else 0
        self.target_rows = [r for s in range(1, -(-num_target // batch_size) + 1)
                            for r in data_lib.training_rows(s, batch_size, data.train_loader.pairs, dataset, seed,
                                                            *temporal, data.excluded, data.curriculum)]
        target_names = {n for r in self.target_rows for n in (r[0], r[2])}
        self.with_target_gt = bool(self.target_rows) and all(dataset[n].has_ground_truth for n in target_names)
        # What each monitored pair loads (a same-frame re-lit pair is one frame against itself, its
        # target view perhaps rotated).
        self.target_gt = data.train_loader.ground_truth(self.target_rows) if self.with_target_gt else None
        self.target_night = np.array([r[0] in data.night or r[2] in data.night for r in self.target_rows], bool)
        self.target_key = jax.random.fold_in(root_key, _TARGET_KEY_FOLD)

    def teacher_record(self) -> None:
        """How often the classical teacher is right on the validation pairs (logged once, at step 0)."""
        if self.data.teacher is None or not self.with_gt:
            return
        report = teacher_report(self.data.teacher, self.data.val_loader, self.val_rows, self.validator.ground_truth,
                                self.day)
        self.log.write({"step": 0, "split": "teacher", **report})
        print(f"classical teacher on the validation pairs: {report}", flush=True)

    def __call__(self, step: int, params) -> dict:
        """Validates `params` at `step`, logs it (and the training targets' record); the validation metrics."""
        t = time.perf_counter()
        result = self.validator(params)
        self.log.write({"step": step, "split": "val", **result,
                        TIME_KEY: {"wall": time.time(), "seconds": time.perf_counter() - t}})
        if self.with_target_gt:
            t = time.perf_counter()
            mesh = self.mesh
            # The validation step (no priors in its batch: one compiled shape for both).
            estimate = lambda batch: jax.device_get(self.eval_step(
                params, parallel.shard_batch(batch.replace(T_ts_prior=None, prior_valid=None), mesh),
                self.target_key))
            report = targets_lib.target_report(self.data.train_loader, self.target_rows, estimate, self.target_gt,
                                               self.target_night, self.batch_size, self.settings.min_inlier_ratio)
            self.log.write({"step": step, "split": "targets", **report,
                            TIME_KEY: {"wall": time.time(), "seconds": time.perf_counter() - t}})
        return result


def _final_metrics(workdir: pathlib.Path, log: MetricsLog, state, manager, loss_space: str) -> dict:
    """The run's summary, from the metrics log (so that a run resumed at its last step reports the
    same), with the curves written next to it."""
    records = log.read()
    curves = curves_lib.write_curves(workdir, records, loss_space)
    final = {"step": int(state.step), "skipped_steps": int(state.skipped_steps),
             "best_step": manager.best_step(), "workdir": str(workdir),
             "curves": [str(p) for p in curves]}
    for split in ("train", "val"):
        last = next((r for r in reversed(records) if r.get("split") == split), {})
        final.update({f"{split}_{k}": v for k, v in last.items() if k not in ("step", "split", TIME_KEY)})
    return final


def _train_and_evaluate(config: ml_collections.ConfigDict, workdir: pathlib.Path) -> dict:
    """`train_and_evaluate` in a locked work directory: data, state (resumed), monitor, the step loop."""
    if not config.data_dir or not config.pairs_dir:
        raise ValueError("config fields 'data_dir' and 'pairs_dir' must name the dataset and the folder with "
                         f"{TRAIN_FILE} / {VAL_FILE} (e.g. --config.data_dir=... --config.pairs_dir=...)")
    num_steps = int(config.num_steps)
    settings = losses.settings_from_config(config)
    mesh = parallel.make_mesh(int(config.train.num_devices))
    parallel.check_batch_size(int(config.train.batch_size), mesh)
    data = _open_data(config, settings)
    config, train_cfg, dataset, train_loader = data.config, data.config.train, data.dataset, data.train_loader

    _check_resumable(workdir, config)
    checkpoints.write_config(workdir, config)
    seed = int(train_cfg.seed)
    root_key = jax.random.key(seed)
    state, model, tx = state_lib.create_state(config, jax.random.fold_in(root_key, 0))
    state = parallel.replicate(state, mesh)
    start, state = checkpoints.restore_latest(workdir, state)
    manager = checkpoints.checkpoint_manager(workdir)
    if start is not None:
        # The resumed step's extractor, written again if a kill or damage left it missing.
        checkpoints.finish(pathlib.Path(manager.directory) / str(start), state.inference_params, config.model)
        print(f"resuming {workdir} from step {start}", flush=True)
    log = MetricsLog(workdir / METRICS_FILE)
    log.truncate(start)
    start = start or 0

    batch_size = int(train_cfg.batch_size)
    temporal = float(train_cfg.temporal_fraction), int(train_cfg.temporal_max_gap)
    train_step = step_lib.make_train_step(model, tx, settings, mesh, state_lib.ema_decay(train_cfg))
    monitor = _Monitor(data, settings, step_lib.make_eval_step(model, settings, mesh), mesh, root_key, log,
                       batch_size, seed, temporal)
    last_val: dict = {}
    if start == 0:
        monitor.teacher_record()
        last_val = monitor(0, state.inference_params)
        print(f"step 0 validation (untrained): {last_val}", flush=True)

    t0 = time.time()
    eval_every, log_every = int(train_cfg.eval_every), int(train_cfg.log_every)
    ckpt_every = int(train_cfg.checkpoint_every)
    prefetch = data_lib.Prefetcher(
        lambda s: train_loader.load_rows(data_lib.training_rows(s, batch_size, train_loader.pairs, dataset, seed,
                                                                *temporal, data.excluded, data.curriculum)),
        start, num_steps)
    progress = Progress("train", total=num_steps - start, unit="steps", interval=10.0)
    last_train: dict = {}
    try:
        for step in range(start + 1, num_steps + 1):
            batch = parallel.shard_batch(prefetch.get(step - 1), mesh)
            state, metrics = train_step(state, batch, jax.random.fold_in(root_key, step))
            if step % log_every == 0 or step == num_steps:
                last_train = _scalars(jax.device_get(metrics))
                # The share of the manifest (easiest light first) this step's batch was drawn from.
                schedule = {"curriculum_share": data.curriculum.share(step - 1)} if data.curriculum else {}
                log.write({"step": step, "split": "train", **last_train, **schedule,
                           TIME_KEY: {"wall": time.time(), "elapsed": time.time() - t0}})
            validated = step % eval_every == 0 or step == num_steps
            if validated:
                last_val = monitor(step, state.inference_params)
            if validated or step % ckpt_every == 0:
                checkpoints.save(manager, step, state,
                                 {checkpoints.BEST_METRIC: last_val["median_inliers"]} if validated else None)
                # The jax.export feature extractor of these parameters, inside the checkpoint's folder,
                # then the checksums that mark the checkpoint complete.
                checkpoints.finish(pathlib.Path(manager.directory) / str(step), state.inference_params, config.model)
            progress.update(extra=(f"loss {last_train.get('loss', float('nan')):.4g} "
                                   f"inliers {last_train.get('num_inliers', float('nan')):.1f} "
                                   f"val median inliers {last_val.get('median_inliers', float('nan')):.1f}"))
    finally:
        prefetch.close()
        manager.wait_until_finished()
    progress.close()
    final = _final_metrics(workdir, log, state, manager, settings.loss_space)
    manager.close()
    return final
