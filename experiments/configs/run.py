"""The main job: world → stage-1 pairs → training → teach & repeat evaluation.

    python -m experiments.run --workdir=/tmp/run                                  # default world, CPU training
    python -m experiments.run --workdir=/tmp/run_smoke --config=experiments/configs/run.py:smoke
    python -m experiments.run --workdir=/tmp/run --config.ablations=True          # + supervised / GT-pair runs

Each section is the full config of its stage (override e.g. `--config.train.num_steps=500`).
`:smoke` runs every stage on the tiny world with a few training steps (tests).
"""

import ml_collections

from experiments.configs import cpu as cpu_config
from experiments.configs import evaluate as evaluate_config
from experiments.configs import pairs as pairs_config
from experiments.configs import tiny as tiny_config
from experiments.configs import world as world_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    if arg not in (None, "", "smoke"):
        raise ValueError(f"unknown run config variant {arg!r} (known: smoke)")
    smoke = arg == "smoke"
    c = ml_collections.ConfigDict()
    # A dataset in the folder format (README, "Your own data") in place of the generated world: no world
    # stage; stage 1, training and evaluation on it ('' = the generated world below).
    c.data_dir = ""
    c.world = world_config.get_config("tiny" if smoke else None)
    c.pairs = pairs_config.get_config("tiny" if smoke else None)
    c.pairs.plots = not smoke
    c.train = tiny_config.get_config() if smoke else cpu_config.get_config()
    if smoke:
        c.train.train.checkpoint_every = c.train.train.eval_every  # one checkpoint (and export) at the end
    # The network's input is the world's image size.
    c.train.model.image_height = c.world.camera.height
    c.train.model.image_width = c.world.camera.width
    c.evaluate = evaluate_config.get_config("tiny" if smoke else None)
    # Teach & repeat tracking along both drives' stage-1 VO, which the job always has: each repeat frame is
    # searched around the last accepted localization of the previous 9 repeat frames, carried along the
    # VO. Night Δy RMSE 0.237 / 0.079 / 0.122 -> 0.062 / 0.044 / 0.047 m on the same network and frames
    # (BUILD_NOTES, "Tracking"); --config.evaluate.tracking.window=0 turns it off.
    c.evaluate.tracking.window = 4 if smoke else 9
    # Each success is refit in (u, v, d) with its own RANSAC inliers and those of the last 3 accepted
    # frames, carried along the same VO: on the network of runs/s25, night Δy RMSE 0.084 / 0.047 / 0.063
    # -> 0.033 / 0.019 / 0.032 m and Δθ 0.97 / 0.63 / 0.82 -> 0.42 / 0.32 / 0.58°, day Δy 0.023 / 0.020 /
    # 0.027 -> 0.011 / 0.009 / 0.009 m (BUILD_NOTES, "Sliding-window refit").
    c.evaluate.tracking.refit_frames = 2 if smoke else 3
    c.evaluate.tracking.refit_threshold_px = 3.0
    # Extra training runs for the ablations, added to the table: the supervised loss with ground-truth
    # pose (upper reference) and self-supervised training on pairs chosen by ground truth.
    c.ablations = False
    c.ablation_gt_pairs = ml_collections.ConfigDict()
    c.ablation_gt_pairs.num_train = c.pairs.sampling.num_train
    c.ablation_gt_pairs.num_val = c.pairs.sampling.num_val
    c.ablation_gt_pairs.max_distance = 3.0   # metres between paired camera centres
    c.ablation_gt_pairs.seed = 0
    if not smoke:
        # The CPU config's 800 steps. 1050 (the time stage 1 freed) raised the validation and night inliers
        # by a fifth but made every day pair less precise (Δy 0.037 / 0.019 / 0.035 -> 0.054 / 0.023 /
        # 0.042 m, same run and data; BUILD_NOTES, "Night"), so the job is shorter instead.
        # Every third repeat frame (100 per pair) keeps the whole job within about 30 minutes on 2 cores.
        # Every frame (--config.evaluate.frame_stride=1 --config.evaluate.tracking.refit_frames=8, the
        # same 9-frame window) doubles the evaluation's time and gave the same night figures within
        # their noise on runs/s27's network (BUILD_NOTES, "Night: where the learned matches' bias sits").
        c.evaluate.frame_stride = 3
        # The classical methods at the learned keypoint budget too, when that budget is the smaller one
        # (one keypoint per evaluation cell: 2048 at 128x256 with 4x4 cells, above the classical 500, so
        # not by default).
        cell = c.train.model.cell_size // c.evaluate.learned_cell_divisor
        cells = (c.world.camera.height // cell) * (c.world.camera.width // cell)
        # learned_sparse (mutual nearest neighbours, 0.12-0.25 m by day: BUILD_NOTES) is left out to keep
        # the job within 45 minutes with 16384 RANSAC hypotheses; --config.evaluate.methods adds it back.
        c.evaluate.methods = ("learned", "orb", "sift", "akaze")
        if cells < c.evaluate.classical.max_keypoints:
            c.evaluate.methods += (f"orb:{cells}", f"sift:{cells}")
    return c
