"""Stage 1: sample training pairs without ground truth (SeqSLAM + VO validation + experience graph).

    python -m experiments.build_pairs --config=experiments/configs/pairs.py --data=DIR --out=DIR [--overwrite]

Writes pairs_train.csv, pairs_val.csv, correspondences.npz, report.json and PNG figures to OUT.
"""

import json

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.place_recognition.pipeline import build_pairs

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/pairs.py", "Stage-1 configuration.",
                                          lock_config=True)
_DATA = flags.DEFINE_string("data", None, "Dataset folder (any format `load_dataset` reads).", required=True)
_OUT = flags.DEFINE_string("out", None, "Output folder (must not exist unless --overwrite).", required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing output folder.")


def main(argv):
    del argv
    with cli.user_errors():  # the project's errors (damaged data, a full disk, ...) as one line, exit status 1
        report = build_pairs(_CONFIG.value, _DATA.value, _OUT.value, overwrite=_OVERWRITE.value)
    summary = {"out": _OUT.value, "sampling": report["sampling"], "edges": report["edges"]}
    evaluation = report["ground_truth_evaluation"]
    if isinstance(evaluation, dict):
        summary["accuracy"] = {k: evaluation[k] for k in ("raw_seqslam", "vo_validated",
                                                            "indirect_darkest_to_first", "train_pairs")
                               if k in evaluation}
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    app.run(main)
