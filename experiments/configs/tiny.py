"""A tiny configuration for tests and smoke runs: width 1/16 at 32x64, a few steps.

Run:
  python -m experiments.train --config=experiments/configs/tiny.py --workdir=DIR
"""

from experiments.configs import paper


def get_config(arg=None):
    if arg:
        raise ValueError(f"tiny config takes no option, got {arg!r}")
    config = paper.get_config()
    config.data_dir = "/tmp/selfsup_jax/tiny_world"  # small synthetic world
    config.pairs_dir = "/tmp/selfsup_jax/tiny_pairs"  # its pair manifests

    config.model.width = 1 / 16  # 4-8-16-32-32 encoder channels; 60-channel descriptors
    config.model.image_height = 32  # two keypoint cells
    config.model.image_width = 64  # four keypoint cells
    config.model.match_chunk_size = 256  # several scan steps even at this size

    config.train.batch_size = 2  # one pair per host device in the two-device tests
    config.train.num_steps = 2  # optimiser steps
    config.train.log_every = 1  # steps between metric log lines
    config.train.eval_every = 2  # steps between validation runs
    config.train.checkpoint_every = 1  # steps between checkpoints
    config.train.num_val_pairs = 4  # validation pairs per evaluation
    config.train.num_target_pairs = 2  # training pairs whose target is monitored
    config.train.ransac_hypotheses = 32  # few minimal sets: 8 keypoints per image
    config.train.ransac_chunk_size = 32  # hypotheses scored at once
    return config
