"""A configuration that trains on 2 CPU cores: width 0.25 at 128x256 (the synthetic world's default
camera), lighter decoders, matching on a 2-pixel target grid.

Run:
  python -m experiments.train --config=experiments/configs/cpu.py --workdir=DIR
"""

from experiments.configs import paper


def get_config(arg=None):
    if arg:
        raise ValueError(f"cpu config takes no option, got {arg!r}")
    config = paper.get_config()
    config.data_dir = "/tmp/selfsup_jax/world"  # synthetic world in the folder format
    config.pairs_dir = "/tmp/selfsup_jax/pairs"  # pair manifests sampled from that world

    config.model.width = 0.25  # 16-32-64-128-128 encoder channels; 240-channel descriptors
    config.model.decoder_width = 0.5  # the decoders are most of the FLOPs at full width
    config.model.image_height = 128  # synthetic camera rows
    config.model.image_width = 256  # synthetic camera columns
    config.model.match_chunk_size = 2048  # target points per scan step
    config.model.match_stride = 2  # 64x128 target grid: a quarter of the matching cost
    # 8x8 cells: 512 keypoints at 128x256, near the paper's 768 at 384x512 (16x16 cells would leave 128).
    # Untrained, on neighbouring frames: 95 RANSAC inliers per pair instead of 24; on stage-1 pairs 11
    # instead of 2.5 (tau 0.002; BUILD_NOTES, "Stage 2").
    config.model.cell_size = 8
    # The paper's tau = 0.01 suits spread-out ZNCC values of ImageNet features; the ZNCC of a randomly
    # initialised network varies little over the image, and tau = 0.01 gives a soft assignment 28 px
    # (median) from the true match on neighbouring frames, too far for any RANSAC inlier. tau = 0.002 halves
    # that and lets the EM loop start.
    config.model.matching_temperature = 0.002

    config.train.lr = 1e-4  # from scratch (no ImageNet weights): 1e-3 and 3e-4 collapsed the matching
    # Soft-assignment gradients spike (they scale as 1 / tau); clipping keeps Adam steady.
    config.train.grad_clip_norm = 1.0
    config.train.batch_size = 2  # image pairs per step
    # Optimiser steps: ~1.5 s each at batch 2 on 2 idle cores with every lever on, 22 min with validation.
    config.train.num_steps = 800
    config.train.log_every = 10  # steps between metric log lines
    config.train.eval_every = 200  # steps between validation runs
    config.train.checkpoint_every = 100  # steps between checkpoints
    config.train.num_val_pairs = 64  # validation pairs per evaluation
    config.train.loss_space = "image"  # (u, v) pixel error: 3-D errors of far points are stereo noise
    config.train.loss_cap = 10.0  # pixels
    config.train.temporal_fraction = 0.5  # bootstrap: random init finds too few inliers on stage-1 pairs alone
    # Ties the descriptors to real motion from the first step: temporal pairs train against the stage-1
    # VO pose of their drive (no ground truth), which is exact to ~1 %, instead of the E-step's.
    config.train.temporal_target = "vo"
    config.train.temporal_max_gap = 3  # 1..3 frames apart: with the VO teacher larger gaps need no E-step
    # A teacher that beats identity: depth-weighted E-step, enough hypotheses for inlier ratios of 10 %
    # (2048 minimal sets: 87 % chance of an all-inlier set; the step costs the same as with 1024),
    # inliers re-scored after the refit, and a pair in the loss only with a well-supported pose.
    config.train.depth_weighting = True
    config.train.ransac_hypotheses = 2048
    config.train.rescore = True
    config.train.min_inliers = 10
    # 1.0: no E-step pose is a target (an E-step pair would need every valid match to be an inlier). The
    # cross-drive pairs that the classical teacher refuses are the hardest ones, and their E-step poses
    # were a median 0.4 m off (split 'targets'); without them night Δy RMSE is 0.167 / 0.067 / 0.152 m
    # instead of 0.285 / 0.087 / 0.310, day 0.043 / 0.020 / 0.027, validation 90 % (BUILD_NOTES, "Night").
    # The loss then trains against the stage-1 VO (plain and re-lit) and the classical teacher only.
    config.train.min_inlier_ratio = 1.0
    # A loss that sharpens matches: the assignment's spread around the teacher's projection, a score
    # head that learns where matches land, and no assignment mass on pixels without depth.
    config.train.spread_weight = 1.0
    config.train.spread_cap = 10.0
    config.train.score_weight = 1.0
    config.model.match_valid_only = True
    # The soft assignment looks for each source point only within 32 px of where its prior puts it (the
    # VO or classical pose where the pair has one, else its own pixel, as localization searches): the
    # E-step beat the identity on 96 % of the day validation pairs at step 800 instead of 85 % (BUILD_NOTES).
    config.model.match_search_radius = 32.0
    # Descriptors that tell places apart across lighting: every block-map channel standardised over the
    # image removes the per-channel offset that ReLU features share at every pixel and that moves with
    # the light (ZNCC 0.8-1.0 everywhere without it; -0.2-0.3 between unrelated keypoints with it).
    config.model.descriptor_instance_norm = True
    # Cross-drive pairs train against their SIFT stereo pose where it has >= 30 inliers making up >= 30 %
    # of the matches (54 % of the day validation pairs, median error 2.5 cm, all within 0.1 m; BUILD_NOTES),
    # else against the E-step: the network learns from real geometry from the first step.
    config.train.classical_teacher = "sift"
    # Every neighbouring-frame pair (VO pose) gets one image re-lit towards night from its own disparity:
    # cross-lighting pairs with a known pose, the night bootstrap that needs no E-step. All of them rather
    # than half: on the same world and pairs, 12:00->22:00 Δθ RMSE 0.36 -> 0.30° (heading bias +0.20 ->
    # +0.17°, spread 0.30 -> 0.25°), success 83 -> 91 %, day unchanged (BUILD_NOTES, "Night: where the
    # learned matches' bias sits").
    config.train.relight_fraction = 1.0
    return config
