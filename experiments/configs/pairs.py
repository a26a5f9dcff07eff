"""Stage 1: training pairs from SeqSLAM + VO validation + the experience graph.

    python -m experiments.build_pairs --config=experiments/configs/pairs.py --data=/tmp/world_default \
        --out=/tmp/pairs_default
    python -m experiments.build_pairs --config=experiments/configs/pairs.py:tiny --data=/tmp/world_tiny \
        --out=/tmp/pairs_tiny

`:tiny` keeps every stage but samples few pairs and uses fewer keypoints and RANSAC hypotheses (tests).
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    # Root of the disparity and VO caches ('' = $SELFSUP_JAX_CACHE or ~/.cache/selfsup_jax).
    config.cache_dir = ""
    # Print progress lines for long steps.
    config.progress = True

    # Stereo VO, run for experiences that have no odometry (or for all with recompute=True).
    config.vo = ml_collections.ConfigDict()
    config.vo.recompute = False
    config.vo.workers = 2  # experiences whose VO runs at once (one process per core); the results do not depend on it
    config.vo.detector = "orb"  # 'orb' or 'sift'
    config.vo.max_features = 1000  # keypoints per frame
    config.vo.ratio = 0.8  # descriptor ratio test
    config.vo.threshold_space = "stereo"  # RANSAC inliers in (u, v, d) pixels, or 'metric' (metres)
    config.vo.threshold = 2.0  # RANSAC inlier threshold in that space
    config.vo.num_hypotheses = 256
    config.vo.min_inliers = 12  # fewer → constant-velocity fallback
    config.vo.refine_iterations = 5  # Gauss–Newton steps on the stereo reprojection error
    config.vo.direct = True  # then direct photometric refinement (odometry.direct; key at night)

    # SeqSLAM (OpenSeqSLAM defaults).
    config.seqslam = ml_collections.ConfigDict()
    config.seqslam.size = (64, 32)  # (width, height) of the preprocessed images
    config.seqslam.patch_size = 8
    config.seqslam.ds = 10  # sequence length
    config.seqslam.contrast_window = 10
    config.seqslam.velocities = (0.8, 0.9, 1.0, 1.1, 1.2)
    config.seqslam.rwindow = 10
    # Candidates need a uniqueness ratio below this (1.0 drops only those no better than the best
    # match elsewhere, e.g. on featureless images; lower values drop ambiguous ones too).
    config.seqslam.max_ratio = 1.0

    # VO validation of the SeqSLAM candidates (paper §III-A.1).
    config.validation = ml_collections.ConfigDict()
    config.validation.k = 3  # previous experiences each experience is matched with
    config.validation.threshold = 2.0  # e: VO distance (translation norm, metres) to accept a candidate
    config.validation.search_radius = 20  # replacement window r_m ± (radius + rate · frames since m)
    config.validation.search_rate = 2.0
    # Re-anchor after this many consecutive rejections whose candidates VO-validate each other
    # (an extension of the paper's rule; 0 = the paper's rule exactly).
    config.validation.reanchor_window = 20

    # Data-quality gate (selfsup_jax.place_recognition.quality), before the matching. A frame is usable
    # when both its images have texture: the textured share (pixels whose brightness gradient is at
    # least min_gradient grey levels, on the luma image reduced to block_size x block_size block means)
    # is at least min_textured_share. An experience is left out when fewer than min_usable_frame_share
    # of its frames are usable (a capped lens, a blind or saturated camera) or when its VO fell back on
    # its constant-velocity guess on more than max_vo_fallback_share of its steps; unusable frames of the
    # kept experiences are in no pair. Warned about on stderr and recorded in report.json ("quality").
    # The default world's lowest frame (22:00, dark but headlit) has a textured share of 0.20.
    config.quality = ml_collections.ConfigDict()
    config.quality.enabled = True
    config.quality.block_size = 4  # pixels; block means divide pixel noise by this
    config.quality.min_gradient = 8.0  # grey levels (0-255) per block, central differences
    config.quality.min_textured_share = 0.05  # per frame (the smaller of its left and right images)
    config.quality.min_usable_frame_share = 0.5  # per experience
    # Per experience (stereo VO only; odometry that comes with the dataset is trusted). The default
    # world falls back on at most 1.3 % of its steps (22:00); the tiny world's 22:00 drive on 66 %
    # (its VO is poor, yet its pairs keep the tiny pipeline's night path exercised), hence 0.8.
    config.quality.max_vo_fallback_share = 0.8

    # Pair sampling.
    config.sampling = ml_collections.ConfigDict()
    config.sampling.num_train = 10_000
    config.sampling.num_val = 1_000
    config.sampling.skip_frames = 5  # frames at each end of an experience never used as sources
    config.sampling.num_blocks = 20  # route blocks; val_fraction of them are held out for validation
    config.sampling.val_fraction = 0.1

    # Ground truth is read only by the report's evaluation, never by the matching.
    config.evaluate_with_ground_truth = True
    config.eval_thresholds = (1.0, 3.0, 5.0)  # metres
    config.plots = True

    if arg == "tiny":
        config.vo.max_features = 400
        config.vo.num_hypotheses = 128
        config.vo.workers = 1  # starting worker processes would take longer than the tiny drives' VO
        config.sampling.num_train = 200
        config.sampling.num_val = 40
        config.sampling.skip_frames = 2
        config.sampling.num_blocks = 10
        config.sampling.val_fraction = 0.2
    elif arg:
        raise ValueError(f"unknown variant {arg!r} (known: tiny)")
    return config
