"""Converts KITTI, EuRoC or UTIAS data into the project's folder format (`selfsup_jax.data.convert`).

    python -m experiments.convert --config=experiments/configs/convert.py --out=DIR \
        --config.source=kitti|euroc|utias|folder --config.input=DIR [--config.scale=0.5] \
        [--config.crop="(top,bottom,left,right)"] [--config.size="(width,height)"] [--overwrite]

The folder is written atomically (nothing is left behind on an error); the last line printed is a JSON
summary (path, experiences, frames, image size). See experiments/configs/convert.py for every key.
"""

import json

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.data.convert import convert

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/convert.py", "Conversion config.",
                                          lock_config=True)
_OUT = flags.DEFINE_string("out", None, "Dataset folder to create (must not exist unless --overwrite).",
                           required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing dataset folder.")


def main(argv):
    del argv
    with cli.user_errors():  # the project's errors (bad input, a full disk, ...) as one line, exit status 1
        summary = convert(_CONFIG.value, _OUT.value, overwrite=_OVERWRITE.value)
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
