"""Teach & repeat evaluation across lighting change (the paper's Table I).

    python -m experiments.evaluate --config=experiments/configs/evaluate.py --workdir=DIR --data=DIR \
        [--out=DIR] [--overwrite] [--config.stage1.dir=PAIRS_DIR] [--config.train_pairs=PAIRS_DIR/pairs_train.csv]

WORKDIR is a training work directory (config.json, checkpoints/); OUT defaults to WORKDIR/eval.
Prints the table and writes report.md, report.json, frames.npz and PNG plots to OUT.
"""

import pathlib

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.evaluation.runner import evaluate

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/evaluate.py", "Evaluation config.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Training work directory (needed for method 'learned').")
_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth.", required=True)
_OUT = flags.DEFINE_string("out", None, "Output folder (default WORKDIR/eval).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing output folder.")


def main(argv):
    del argv
    out = _OUT.value or (str(pathlib.Path(_WORKDIR.value) / "eval") if _WORKDIR.value else None)
    if out is None:
        raise app.UsageError("--out is required without --workdir")
    with cli.user_errors():  # the project's errors (damaged data, a full disk, ...) as one line, exit status 1
        evaluate(_CONFIG.value, _WORKDIR.value, _DATA.value, out, overwrite=_OVERWRITE.value)


if __name__ == "__main__":
    app.run(main)
