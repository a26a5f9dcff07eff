"""Frame-to-frame stereo VO of one drive with the learned features, next to stage 1's classical VO
(`evaluation.learned_vo`).

    python -m experiments.learned_vo --workdir=runs/X/train --data=runs/X/world \
        --stage1=runs/X/pairs --cache_dir=runs/X/cache [--experience=exp11_2200] [--max_frames=0]

Each frame k + 1 is localized against frame k through the teach & repeat pipeline of the evaluation
(dense matching of the learned features, RANSAC, the evaluation config's `localization` settings):
with the tracked settings (window and bound of `tracking`) around the previous step's motion
(constant velocity), and before a first success or after a failed step also with the keyframe prior
(no motion) and straight drives of 0.5, 1 or 2 m ahead. A step whose RANSAC fails repeats the
previous motion, as stage 1's VO does. Both VOs are scored against ground truth with
`odometry_drift` (segment translation drift %, rotation drift °/m; stage 1's goals 2 % and 0.05 °/m)
and the per-step errors; ground truth only scores, it never enters a pose.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np
from absl import app, flags

from experiments.configs import evaluate as evaluate_config
from selfsup_jax import cli
from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.evaluation.learned_vo import learned_odometry
from selfsup_jax.evaluation.methods import LearnedMethod, learned_model_config
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.localization.localize import LocalizationSettings
from selfsup_jax.localization.tracking import TrackingSettings
from selfsup_jax.odometry.evaluation import odometry_drift, per_frame_errors
from selfsup_jax.training.checkpoints import load_trained
from selfsup_jax.training.data import read_odometry

_WORKDIR = flags.DEFINE_string("workdir", None, "Training work directory (its best checkpoint).", required=True)
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_STAGE1 = flags.DEFINE_string("stage1", "", "Stage-1 folder (correspondences.npz): its VO is the comparison.")
_CACHE = flags.DEFINE_string("cache_dir", "", "Cache root of the disparities (its 'disparity' folder).")
_EXPERIENCE = flags.DEFINE_string("experience", "exp11_2200", "The drive.")
_MAX_FRAMES = flags.DEFINE_integer("max_frames", 0, "Use the first this many frames (0 = all).")
_CHECKPOINT = flags.DEFINE_enum("checkpoint", "best", ["best", "latest"], "Checkpoint of the work directory.")


def _row(name: str, vo: np.ndarray, T_world_cam: np.ndarray, failures: int | None) -> str:
    drift, steps = odometry_drift(vo, T_world_cam), per_frame_errors(vo, T_world_cam)
    return (f"| {name} | {drift['segment_translation_drift_pct']:.2f} | {drift['segment_rotation_drift_deg_per_m']:.4f} "
            f"| {drift['end_translation_drift_pct']:.2f} | {np.median(steps['rotation_deg']):.3f} "
            f"| {np.percentile(steps['rotation_deg'], 90):.3f} | {'–' if failures is None else failures} |")


def main(argv):
    del argv
    with cli.user_errors():  # damaged or missing data as one line naming the file, exit status 1
        _run()


def _run():
    dataset = load_dataset(_DATA.value)
    if _EXPERIENCE.value not in dataset.names:
        raise SystemExit(f"error: --experience={_EXPERIENCE.value}: not in {_DATA.value} "
                         f"(its experiences: {', '.join(dataset.names)})")
    experience = dataset[_EXPERIENCE.value]
    if not experience.has_ground_truth:
        raise SystemExit(f"experience '{experience.name}' has no ground truth to score the VO against")
    n = len(experience) if _MAX_FRAMES.value <= 0 else min(_MAX_FRAMES.value, len(experience))
    trained = load_trained(_WORKDIR.value, _CHECKPOINT.value)
    config = evaluate_config.get_config()
    settings = LocalizationSettings.from_config(config.localization)
    tracking = TrackingSettings.from_config(config.tracking)
    method = LearnedMethod(trained.params, learned_model_config(config, trained.config.model), settings,
                           batch_size=int(config.batch_size))
    cache = DisparityCache(pathlib.Path(_CACHE.value) / "disparity" if _CACHE.value else None)
    images, disparities = [], []
    for k in range(n):
        left, right = experience.stereo(k)
        images.append(left)
        disparities.append(cache.get(left, right, calibration=experience.calibration))
    camera = StereoCamera.from_calibration(experience.calibration)
    start = time.perf_counter()
    vo, ok = learned_odometry(method, images, disparities, camera, tracking, T_sv=experience.calibration.T_sv)
    seconds = time.perf_counter() - start
    T_world_cam = experience.ground_truth()[:n]
    print(f"{experience.name}: {n} frames, learned VO {seconds:.1f} s ({(n - 1) / seconds:.1f} steps/s)")
    print("| VO | segment drift % | °/m | end drift % | median step rotation error (°) | p90 | failed steps |")
    print("|---|---|---|---|---|---|---|")
    print(_row("learned (dense, constant-velocity prior)", vo, T_world_cam, int((~ok).sum())))
    if _STAGE1.value:
        stage1 = read_odometry(pathlib.Path(_STAGE1.value) / "correspondences.npz").get(experience.name)
        if stage1 is not None and len(stage1) >= n - 1:
            print(_row("stage 1 (classical + direct)", stage1[: n - 1], T_world_cam, None))


if __name__ == "__main__":
    app.run(main)
