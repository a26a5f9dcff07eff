"""Where the pose's inliers disagree with the true pose, by depth (analysis only).

    python -m experiments.inlier_residuals --workdir=runs/default/train --data=runs/default/world \
        --stage1=runs/default/pairs --cache_dir=runs/default/cache --pair=exp05_1200:exp11_2200 \
        [--method=learned] [--config.frame_stride=3] [--config.learned_cell_divisor=2] [--config.seed=0]

Runs the main job's tracked localization (`tracking.window=9`, 3 refit frames at 3 px, every third
repeat frame; any `--config.*` of experiments/configs/evaluate.py overrides it) on one teach:repeat
pair and takes each successful frame's RANSAC inliers, the correspondences its window refit starts
from. Under the frame's true pose it prints, by the live point's depth, the mean (du, dv, dd) residual
of those inliers in pixels (the live point's true projection minus its matched map point: a feature
that the light puts δ px to the right in the live image reads +δ), and each depth bin's linearised
share of the pose error: one Gauss-Newton step from the true pose on the inliers' (u, v, d) residuals,
split by correspondence, in degrees about the camera's y axis (the vehicle's heading error is minus
it) and the twist's translation part along the camera's x (cm; the camera centre moves by that plus
the rotation part × the true translation, a few millimetres for a fraction of a degree). Those shares add up to the error of a fit of the frame's
own inliers; the refit's actual error over the window is printed next to them. Reads ground-truth poses:
it measures, it never feeds training or matching.
"""

from __future__ import annotations

import numpy as np
from absl import app, flags
from ml_collections import config_flags

from selfsup_jax.data import load_dataset
from selfsup_jax.evaluation import runner
from selfsup_jax.evaluation.inlier_residuals import depth_table, frame_residuals
from selfsup_jax.geometry import StereoCamera
from selfsup_jax.training import checkpoints

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/evaluate.py", "Evaluation config.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Training work directory (for method 'learned').")
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_STAGE1 = flags.DEFINE_string("stage1", None, "Stage-1 output (its VO carries the track).", required=True)
_CACHE = flags.DEFINE_string("cache_dir", "", "Cache root.")
_PAIR = flags.DEFINE_string("pair", None, "teach:repeat experience names.", required=True)
_METHOD = flags.DEFINE_string("method", "learned", "Method of experiments/configs/evaluate.py's list.")


def main(argv):
    del argv
    config = _CONFIG.value
    teach_name, repeat_name = _PAIR.value.split(":")
    with config.unlocked():
        config.pairs = (_PAIR.value,)
        config.methods = (_METHOD.value,)
        config.associations = ("ground_truth",)
        config.export = False
        config.plots = False
    if config.tracking.window == 0:  # the main job's tracking, unless set
        with config.unlocked():
            config.tracking.window, config.tracking.refit_frames, config.tracking.refit_threshold_px = 9, 3, 3.0
            config.frame_stride = 3 if config.frame_stride == 1 else config.frame_stride
    if _METHOD.value.startswith("learned") and not _WORKDIR.value:
        raise app.UsageError(f"--method={_METHOD.value} needs --workdir (a training work directory)")
    dataset = load_dataset(_DATA.value)
    learned = None
    if _METHOD.value.startswith("learned"):
        trained = checkpoints.load_learned(_WORKDIR.value, config.checkpoint,
                                           averaged=bool(config.get("averaged_weights", True)))
        learned = {"learned": (trained.params, trained.config.model)}
    tracks = {}
    _, frames = runner.run_evaluation(config, dataset, learned, stage1_dir=_STAGE1.value,
                                      cache_root=_CACHE.value or None,
                                      observe=lambda a, key, name, track: tracks.setdefault((key, name), track))
    key = f"{teach_name}_{repeat_name}"
    if (key, _METHOD.value) not in tracks:
        raise SystemExit(f"{_PAIR.value}: no tracked localization of '{_METHOD.value}' (the stage-1 output "
                         f"{_STAGE1.value} needs the VO of both drives, and --config.tracking.window > 0)")
    track = tracks[(key, _METHOD.value)]
    teach, repeat = dataset[teach_name], dataset[repeat_name]
    T_world_map, T_world_live = teach.ground_truth(), repeat.ground_truth()
    live_frames, teach_frames = frames[f"ground_truth/{key}/frames"], frames[f"ground_truth/{key}/teach_frames"]
    camera = StereoCamera.from_calibration(teach.calibration)
    per_frame, refit_yaw = [], []
    for i, support in enumerate(track.supports):
        if support is None:
            continue
        T_true = np.linalg.inv(T_world_map[teach_frames[i]]) @ T_world_live[live_frames[i]]
        keep = np.asarray(support.valid) & (np.asarray(support.weights) > 0)
        per_frame.append(frame_residuals(np.asarray(support.live_points)[keep], np.asarray(support.map_points)[keep],
                                         T_true, camera))
        error = track.T_map_live[i] @ np.linalg.inv(T_true)
        refit_yaw.append(np.arctan2(error[0, 2], error[2, 2]))
    own = np.degrees([f.share[:, 4].sum() for f in per_frame])
    print(f"\n{_PAIR.value}, {_METHOD.value}: {len(per_frame)} successful frames of {len(track.supports)}; "
          f"rotation about the camera's y axis against the truth: the tracked estimates' mean "
          f"{np.degrees(np.mean(refit_yaw)):+.3f}°, a fit of each frame's own inliers {own.mean():+.3f}° "
          f"(std {own.std():.3f}°)\n")
    print("| live depth (m) | inliers | du (px) | dv (px) | dd (px) | share of the y rotation (°) | of the x translation (cm) |")
    print("|---|---|---|---|---|---|---|")
    for row in depth_table(per_frame):
        lo, hi = row["depth"]
        du, dv, dd = row["mean_residual_px"]
        print(f"| {lo:g}–{hi:g} | {row['inliers']} ({100 * row['share_of_inliers']:.0f} %) | {du:+.3f} | {dv:+.3f} | "
              f"{dd:+.3f} | {row['yaw_share_deg']:+.3f} | {row['x_share_cm']:+.2f} |")


if __name__ == "__main__":
    app.run(main)
