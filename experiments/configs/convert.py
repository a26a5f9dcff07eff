"""Converts KITTI, EuRoC or UTIAS data (or a folder-format dataset) into the folder format, resized and
cropped to a network input size (both sides a multiple of 16), with the calibration to match.

    python -m experiments.convert --config=experiments/configs/convert.py --out=/tmp/kitti_00 \
        --config.source=kitti --config.input=/data/kitti/dataset --config.kitti.sequences="('00','05')" \
        --config.scale=0.5 --config.size="(608,176)"
    python -m experiments.convert --config=experiments/configs/convert.py --out=/tmp/euroc_v1 \
        --config.source=euroc --config.input=/data/euroc --config.euroc.sequences="('V1_01_easy','V1_02_medium')" \
        --config.size="(736,480)"
    python -m experiments.convert --config=experiments/configs/convert.py --out=/tmp/inthedark \
        --config.source=utias --config.input=/data/inthedark --config.utias.calibration=inthedark

Each image is resized by `scale`, then `crop` pixels are removed, then what is left is centre-cropped to
`size` (when set). fu, fv, cu, cv follow the resize, cu and cv the crop; the baseline stays.
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    if arg:
        raise ValueError(f"convert config takes no option, got {arg!r}")
    c = ml_collections.ConfigDict()
    c.source = ""                 # reader: 'kitti', 'euroc', 'utias' or 'folder' (always named, never guessed)
    c.input = ""                  # source dataset folder
    c.name = ""                   # dataset name written to dataset.json ('' = the output folder's name)
    c.scale = 1.0                 # resize factor applied first (0.5 halves both sides)
    c.crop = (0, 0, 0, 0)         # (top, bottom, left, right) pixels removed after the resize
    c.size = (0, 0)               # (width, height) centre-cropped from what is left ((0, 0) = keep it all)
    c.size_multiple = 16          # both output sides must be a multiple of this (the U-Net needs 16)
    c.frame_step = 1              # keep every n-th frame (odometry is composed over the skipped ones)
    c.max_frames = 0              # at most this many frames per experience (0 = all)
    c.ground_truth = True         # copy the source's ground-truth poses (evaluation only) when it has them
    c.progress = True             # print a progress line while writing

    c.kitti = ml_collections.ConfigDict()
    c.kitti.camera = "auto"       # 'colour' (image_2/3), 'grey' (image_0/1) or 'auto' (colour if present)
    c.kitti.sequences = ()        # sequences to convert, one experience each, e.g. ('00', '05'); () = all

    c.euroc = ml_collections.ConfigDict()
    # Sequence folders under `input`, one experience each (ordered by first timestamp), e.g.
    # ('V1_01_easy', 'V1_02_medium'); () = `input` itself or every sequence folder in it.
    c.euroc.sequences = ()
    c.euroc.alpha = 0.0           # stereoRectify free scaling: 0 = only valid pixels, 1 = every raw pixel

    c.utias = ml_collections.ConfigDict()
    # Camera of the data (not stored in its files): 'multiseason' or 'inthedark'
    # ('' = taken from the input folder's name when it contains exactly one of the two).
    c.utias.calibration = ""
    c.utias.runs = ()             # run ids to convert, e.g. (0, 3, 7); () = every run_XXXXXX folder
    return c
