"""Generates the procedural multi-experience stereo world as a folder-format dataset.

    python -m experiments.make_world --config=experiments/configs/world.py --out=/tmp/world_default
    python -m experiments.make_world --config=experiments/configs/world.py:tiny --out=/tmp/world_tiny

Prints progress while rendering and, last, the total time.
"""

from absl import app, flags
from ml_collections import config_flags

from selfsup_jax.world import generate_world

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/world.py", "World config.",
                                          lock_config=True)
_OUT = flags.DEFINE_string("out", None, "Dataset folder to create.", required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace an existing dataset folder.")
_WORKERS = flags.DEFINE_integer("workers", None, "Render processes (default: config.workers).")


def main(argv):
    del argv
    config = _CONFIG.value
    result = generate_world(config, _OUT.value, overwrite=_OVERWRITE.value, workers=_WORKERS.value)
    print(f"wrote {result['experiences']} experiences, {result['frames']} stereo frames to "
          f"{result['path']} in {result['seconds']:.1f} s ({result['frames_per_second']:.1f} frames/s)")


if __name__ == "__main__":
    app.run(main)
