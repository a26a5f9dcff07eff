"""What the benchmarks share: the training configs at a size they can be timed at."""

import importlib

# Benchmark size (height, width) of a config that takes its image size from the data (tiny.py): the
# 32x64 at which the figures in BUILD_NOTES were measured.
FROM_DATA_SIZE = (32, 64)


def benchmark_config(name: str):
    """experiments/configs/<name>.py, with FROM_DATA_SIZE where the config leaves the image size unset."""
    config = importlib.import_module(f"experiments.configs.{name}").get_config()
    if not config.model.image_height or not config.model.image_width:
        config.model.image_height, config.model.image_width = FROM_DATA_SIZE
    return config
