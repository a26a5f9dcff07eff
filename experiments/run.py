"""The main job: make the world, build stage-1 pairs, train, evaluate (Table I), write the report.

    python -m experiments.run --workdir=DIR [--config=experiments/configs/run.py[:smoke]] \
        [--config.ablations=True]

Outputs go to WORKDIR/{world,pairs,train,eval} (and WORKDIR/ablations/* with ablations); a re-run
reuses the stages that finished (see `selfsup_jax.pipeline`).
"""

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.pipeline import run_main_job

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/run.py", "Main job config.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Work directory of the job.", required=True)


def main(argv):
    del argv
    with cli.user_errors():  # the project's errors (damaged data, a full disk, ...) as one line, exit status 1
        run_main_job(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
