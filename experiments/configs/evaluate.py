"""Teach & repeat evaluation (the paper's Table I): learned features vs ORB / SIFT / AKAZE (and SuperPoint).

    python -m experiments.evaluate --config=experiments/configs/evaluate.py --workdir=/tmp/train \
        --data=/tmp/world_default [--out=/tmp/train/eval] [--config.stage1.dir=/tmp/pairs_default]

`:tiny` evaluates two pairs on a few frames with few RANSAC hypotheses (tests, the :smoke main job).
"""

import ml_collections

from experiments.configs import pairs as pairs_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    # () = Table I's six teach-repeat hours mapped to the nearest experiences; or a tuple of
    # 'teach:repeat' entries (experience names or indices), e.g. ('exp05_1200:exp12_2200',).
    c.pairs = ()
    c.num_pairs = 6                       # keep the first N pairs (0 = all)
    # 'orb:128' = ORB with a 128-keypoint budget; 'learned_sparse' = the learned rows with sparse matching
    c.methods = ("learned", "learned_sparse", "orb", "sift", "akaze")
    c.associations = ("ground_truth", "stage1")      # keyframe association(s) to report
    c.checkpoint = "best"                 # 'best' or 'latest' checkpoint of the workdir
    c.averaged_weights = True             # its moving average of the weights where it has one (train.ema_decay)
    # Learned keypoints in cells of model.cell_size / this: divisor² times the keypoints of the training,
    # from the same network. 2 on the CPU config (cells of 4 px, 2048 keypoints): 12:00->22:00 Δθ RMSE
    # 0.411 -> 0.327° on the main job's network, 0.408 -> 0.299 and 0.351 -> 0.289° on two others, success
    # 89 -> 99 %, for 2.2x the learned matching time; 4 gained nothing more (BUILD_NOTES, "Night").
    c.learned_cell_divisor = 2
    # Learned features from the network on the image and on its mirror image, the mirror's outputs
    # flipped back: 'concat' puts both descriptor maps side by side (an ensemble of the network and its
    # mirror; keypoints and scores averaged), 'mean' averages them (a mirror-symmetric network), '' =
    # the network alone. The network's own filters shift dark, noisy features sideways; the mirror
    # shifts them the other way (BUILD_NOTES, "Night: a mirror-symmetric network").
    c.learned_mirror = "concat"
    c.export = True                       # write the jax.export extractor next to that checkpoint
    c.frame_stride = 1                    # evaluate every n-th repeat frame
    c.max_frames = 0                      # at most this many repeat frames per pair (0 = all)
    c.batch_size = 16                     # frames per jitted extraction / localization call
    c.cache_dir = ""                      # disparity / VO cache root ('' = $SELFSUP_JAX_CACHE or ~/.cache)
    c.train_pairs = ""                    # training manifest (pairs_train.csv) for the held-out subset
    c.plots = True

    # The stereo + RANSAC pipeline, identical for every method.
    c.localization = ml_collections.ConfigDict()
    c.localization.match_threshold = 0.0  # minimum ZNCC of a learned mutual-nearest-neighbour match
    # At night the learned matches are 5-8 % inliers: 2048 uniform minimal sets hold three inliers about
    # 0.3-1 times per frame, so RANSAC mostly returned a wrong consensus. 16384 sets, half of them drawn
    # in proportion to the match weights, within the prior bound below: night Δy RMSE 2.97 / 1.55 / 2.40 ->
    # 0.285 / 0.087 / 0.310 m, day 0.035 / 0.023 / 0.036 -> 0.032 / 0.022 / 0.029 m, SIFT unchanged
    # (BUILD_NOTES, "Night"). 512 -> 2048 earlier: day median inliers 117 -> 138.
    c.localization.num_hypotheses = 16384
    c.localization.chunk_size = 64
    c.localization.threshold = 2.0        # pixels in (u, v, d)
    c.localization.threshold_space = "stereo"
    c.localization.min_inliers = 10       # success = at least this many RANSAC inliers
    c.localization.refit = True
    c.localization.rescore = False        # refit again on the refit pose's inliers
    c.localization.guided_sampling = 0.5  # share of minimal sets drawn ∝ match weight (0 = uniform)
    # The teach & repeat prior as a bound on the pose (0 = none): metres and degrees from the keyframe.
    # Generous: the default world's true offsets from the nearest keyframe are at most 0.9 m and 7.2°
    # (ground-truth association); a pose beyond the bound is a failure, not a success far off.
    c.localization.max_translation = 3.0
    c.localization.max_rotation_deg = 15.0
    c.localization.min_depth = 0.1
    c.localization.max_depth = 400.0
    c.localization.depth_weighting = True  # weights ÷ (z_live z_map): far points no longer dominate the refit
    c.localization.depth_edge_px = 1.0    # no 3-D point where the 4 disparities of the bilinear cell span > 1 px
    # Learned features: 'dense' searches each live keypoint over the map frame's descriptor map (as the
    # training soft assignment does), 'sparse' matches the two frames' keypoints (mutual NN).
    c.localization.matcher = "dense"
    c.localization.dense_stride = 2       # coarse search grid (pixels)
    c.localization.dense_radius = 2       # full-resolution soft-argmax window half-width (pixels)
    c.localization.cycle_check_px = 0.0   # dense: keep a match only if searching back lands within this (0 = off)
    # dense: search each live keypoint only within this many pixels of its own position in the map
    # keyframe (the window of the teach & repeat prior that the repeat is near its nearest keyframe;
    # 0 = whole image). On the default world (relative offsets up to 1 m and a few degrees) 16 / 24 / 32 /
    # 48 px gave Δy RMSE 0.23 / 0.17 / 0.15 / 0.15 m on 10:00 -> 07:00 (whole image: 0.68 m).
    c.localization.search_radius_px = 32.0
    c.localization.dense_temperature = 0.0  # dense: tau of the sub-pixel window (0 = the model's matching temperature)
    # dense: weigh each match in the tracked window refit by the curvature of its ZNCC window
    c.localization.match_information = False

    # Temporal consistency along both drives' stage-1 VO (`localization.consistency`): a successful
    # localization counts only where one of the previous `window` repeat frames' successful
    # localizations, carried along the teach and repeat VO, agrees with it (0 = off; needs stage1.dir).
    c.consistency = ml_collections.ConfigDict()
    c.consistency.window = 0
    c.consistency.max_translation = 0.15  # metres
    c.consistency.max_rotation_deg = 1.5

    # Teach & repeat tracking (`localization.tracking`): each live frame's search is centred on the last
    # accepted localization of the previous `window` repeat frames, carried along both drives' stage-1
    # VO: dense matches within `search_radius_px` of each point's predicted pixel, classical matches
    # gated there, the pose within max_translation / max_rotation_deg of the prediction. 0 = off (the
    # main job turns it on); needs stage1.dir. `fallback` localizes a frame whose tracked search fails
    # again with the keyframe prior: with it (window 6 or 12) success 96-100 % at night, but Δy RMSE
    # 0.099 / 0.051 / 0.066 m against 0.062 / 0.044 / 0.047 m without it (window 9, 74-84 % success;
    # BUILD_NOTES, "Tracking"), so it is off: a frame with no pose is better for a repeat run than a
    # wrong one.
    c.tracking = ml_collections.ConfigDict()
    c.tracking.window = 0
    c.tracking.search_radius_px = 12.0
    c.tracking.max_translation = 0.5      # metres from the prediction
    c.tracking.max_rotation_deg = 3.0
    c.tracking.fallback = False
    c.tracking.gain = 1.0                 # < 1: a tracked pose is blended with its prediction (a constant-gain filter)
    # > 0: each success is refit with the RANSAC inliers of up to this many earlier accepted
    # localizations within `window`, carried along both drives' VO (a sliding-window refit).
    c.tracking.refit_frames = 0
    c.tracking.refit_threshold_px = 2.0   # a carried inlier joins while the refit pose explains it in (u, v, d)

    c.classical = ml_collections.ConfigDict()
    c.classical.max_keypoints = 500       # per frame, strongest first (OpenCV's ORB default)
    c.classical.ratio = 0.8               # Lowe's ratio test, both directions, plus a mutual check

    # SuperPoint (DeTone et al. 2018), Table I's learned baseline: 'superpoint' (or 'superpoint:budget')
    # in `methods`, with the keypoint budget and matching of the classical ones (L2, as SIFT).
    c.superpoint = ml_collections.ConfigDict()
    c.superpoint.weights = ""             # .npz converted from superpoint_v1.pth ('' = reported unavailable)
    c.superpoint.threshold = 0.015        # minimum heatmap probability of a keypoint
    c.superpoint.nms_radius = 4           # non-maximum suppression radius, pixels
    c.superpoint.border = 4               # no keypoints within this many pixels of the image border

    # Stage-1 association: a build_pairs output folder (correspondences.npz), or '' to run SeqSLAM +
    # VO validation on each pair with these settings.
    c.stage1 = ml_collections.ConfigDict()
    c.stage1.dir = ""
    c.stage1.matching = pairs_config.get_config()
    c.stage1.matching.sampling.num_train = 16   # one pair's graph: sampling is not used here
    c.stage1.matching.sampling.num_val = 4
    c.stage1.matching.plots = False

    if arg == "tiny":
        c.num_pairs = 2
        c.max_frames = 12
        c.frame_stride = 2
        c.batch_size = 6
        c.localization.num_hypotheses = 64
        c.localization.min_inliers = 6
        c.classical.max_keypoints = 200
        c.learned_cell_divisor = 1
        c.learned_mirror = ""
        c.stage1.matching = pairs_config.get_config("tiny")
        c.stage1.matching.sampling.num_train = 16
        c.stage1.matching.sampling.num_val = 4
        c.stage1.matching.plots = False
        c.stage1.matching.progress = False
    elif arg:
        raise ValueError(f"unknown evaluate config variant {arg!r} (known: tiny)")
    return c
