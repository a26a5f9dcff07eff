"""A tiny configuration for tests and smoke runs: width 1/16, the data's image size, a few steps.

Run on the tiny world and its pairs (`world.py:tiny`, 128x64 images; `pairs.py:tiny`):
  python -m experiments.make_world --config=experiments/configs/world.py:tiny --out=/tmp/selfsup_jax/tiny_world
  python -m experiments.build_pairs --config=experiments/configs/pairs.py:tiny \
      --data=/tmp/selfsup_jax/tiny_world --out=/tmp/selfsup_jax/tiny_pairs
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
    # 0 = the training images' size (128x64 on the tiny world: 4x8 keypoint cells of 16 px); set
    # both to train at a fixed size, which the data must then have.
    config.model.image_height = 0
    config.model.image_width = 0
    config.model.match_chunk_size = 256  # several scan steps even at this size

    config.train.batch_size = 2  # one pair per host device in the two-device tests
    config.train.num_steps = 2  # optimiser steps
    config.train.log_every = 1  # steps between metric log lines
    config.train.eval_every = 2  # steps between validation runs
    config.train.checkpoint_every = 1  # steps between checkpoints
    config.train.num_val_pairs = 4  # validation pairs per evaluation
    config.train.num_target_pairs = 2  # training pairs whose target is monitored
    config.train.ransac_hypotheses = 32  # few minimal sets: 32 keypoints per tiny-world image
    config.train.ransac_chunk_size = 32  # hypotheses scored at once
    return config
