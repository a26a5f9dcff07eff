"""Trains the feature network with the EM loop.

    python -m experiments.train --config=experiments/configs/cpu.py --workdir=/tmp/train \
        --config.data_dir=/tmp/world_default --config.pairs_dir=/tmp/pairs_default

Any config key can be overridden (`--config.num_steps=500`, `--config.train.loss=supervised`). Running
again with the same workdir resumes from its latest checkpoint.
"""

import json

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.training.train import train_and_evaluate

config_flags.DEFINE_config_file("config", None, "Training config file.", lock_config=True)
flags.DEFINE_string("workdir", None, "Work directory: checkpoints, metrics.jsonl, curves, config.json.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    del argv
    with cli.user_errors():  # the project's errors (damaged data, a full disk, ...) as one line, exit status 1
        final = train_and_evaluate(flags.FLAGS.config, flags.FLAGS.workdir)
    print(json.dumps(final, indent=1))


if __name__ == "__main__":
    app.run(main)
