"""The paper's setting: full-width VGG16 U-Net at 384x512, soft matching over every target pixel,
Adam with learning rate 1e-5 (Chen & Barfoot, RA-L 2023, §III-B and §IV-C).

Run:
  python -m experiments.train --config=experiments/configs/paper.py --workdir=DIR \
      --config.data_dir=DATASET --config.pairs_dir=PAIRS
"""

import ml_collections


def get_config(arg=None):
    if arg:
        raise ValueError(f"paper config takes no option, got {arg!r}")
    config = ml_collections.ConfigDict()
    config.data_dir = ""  # dataset root (folder format: docs/CONVENTIONS.md); no default for real data: pass --config.data_dir
    config.pairs_dir = ""  # training/validation pair manifests from place recognition (stage 1)
    config.cache_dir = ""  # disparity cache root ('' = $SELFSUP_JAX_CACHE or ~/.cache/selfsup_jax)
    config.num_steps = ml_collections.FieldReference(100_000)  # optimiser steps; train.num_steps is this

    config.model = ml_collections.ConfigDict()
    config.model.width = 1.0  # channel multiplier; 1.0 = VGG16 (needed for pretrained weights)
    config.model.decoder_width = 1.0  # decoder channels relative to the encoder skip they join
    config.model.dtype = "float32"  # compute dtype of the convolutions ("bfloat16" on accelerators)
    config.model.imagenet_normalize = True  # standardise RGB input with ImageNet mean/std inside the net
    config.model.pretrained_weights = ""  # local .npz of VGG16 conv weights ('' = random init)
    config.model.image_height = 384  # network input rows (multiple of 16); UTIAS images are 384x512
    config.model.image_width = 512  # network input columns (multiple of 16)
    config.model.cell_size = 16  # keypoint cell side in pixels: one keypoint per cell
    config.model.softmax_temperature = 1.0  # spatial-softmax temperature inside a cell
    config.model.matching_temperature = 0.01  # tau in softmax(zncc / tau) of the soft assignment
    config.model.match_chunk_size = 4096  # target pixels per scan step (memory ~ keypoints x chunk)
    config.model.match_stride = 1  # target grid stride of the soft assignment; 1 = every pixel
    config.model.descriptor_eps = 1e-6  # variance guard of the per-pixel descriptor normalisation
    config.model.match_valid_only = False  # soft assignment over target pixels with a valid disparity only
    # Soft assignment only within this many pixels of each point's prior location (0 = whole image).
    config.model.match_search_radius = 0.0
    config.model.descriptor_block_norm = False  # every encoder block weighs the same in the descriptor ZNCC
    config.model.descriptor_instance_norm = False  # every descriptor channel standardised over the image
    config.model.descriptor_head = 0  # channels of a learned full-resolution descriptor map (0 = none)
    config.model.descriptor_head_width = 1.0  # its decoder's channels relative to the encoder skips

    config.train = ml_collections.ConfigDict()
    config.train.lr = 1e-5  # Adam learning rate (paper)
    config.train.batch_size = 4  # image pairs per step (not stated in the paper)
    config.train.num_steps = config.get_ref("num_steps")  # alias of the top-level num_steps (paper: 50 epochs)
    config.train.seed = 0  # PRNG seed for initialisation, pair order and RANSAC
    config.train.log_every = 50  # steps between metric log lines
    config.train.eval_every = 2_000  # steps between validation runs
    config.train.checkpoint_every = 2_000  # steps between checkpoints
    config.train.grad_clip_norm = 0.0  # clip gradients to this global norm (0 = off)
    # Share of the final steps over which the learning rate falls linearly towards 0, the last step at
    # lr / (those steps) (0 = constant, the paper).
    config.train.lr_decay_fraction = 0.0
    # Weight of the old average in a moving average of the parameters, updated after every step (0 = none
    # kept). Where it is kept it is the network validated, exported and evaluated.
    config.train.ema_decay = 0.0
    config.train.num_devices = 0  # data-parallel devices (0 = all); batch_size must divide evenly
    config.train.num_val_pairs = 256  # validation pairs evaluated at each eval (0 = all of pairs_val)
    # Training pairs (the first steps' batches) whose target kind and error are logged at each validation
    # (split 'targets'; monitoring with ground truth; 0 = off).
    config.train.num_target_pairs = 64
    config.train.loss = "selfsup"  # 'selfsup' (EM keypoint loss) or 'supervised' (ground-truth pose, ablation)
    config.train.svd_gradient = False  # ablation: differentiate through the weighted-SVD refit of T_ts
    config.train.weighted_loss = False  # ablation: weight the keypoint loss by the normalised w_i
    config.train.depth_weighting = False  # E-step weights ÷ (z_src z_trg), like localization (not the paper)
    config.train.loss_space = "metric"  # keypoint-loss error: 'metric' (3-D m, paper), 'stereo' (u,v,d px), 'image' (u,v px)
    config.train.loss_cap = 1.0  # squared errors capped at loss_cap^2 (units of loss_space; 0 = no cap)
    config.train.ransac_hypotheses = 256  # minimal 3-point sets per pair in the E-step
    config.train.ransac_chunk_size = 64  # hypotheses scored at once
    config.train.ransac_threshold = 2.0  # E-step inlier threshold (pixels in (u, v, d) for 'stereo')
    config.train.ransac_threshold_space = "stereo"  # 'stereo' (u, v, d) or 'metric' (3-D, metres)
    config.train.min_inliers = 6  # fewer RANSAC inliers: the pair is left out of the loss
    config.train.temporal_fraction = 0.0  # share of batch pairs replaced by neighbouring frames of one drive
    config.train.temporal_max_gap = 3  # those neighbours are 1..temporal_max_gap frames apart
    # Curriculum over the lighting gap (training/curriculum.py): cross-drive pairs of similar light
    # first, night last; batches are drawn from the easiest `curriculum_start` share of the manifest at
    # step 0, growing linearly to all of it at step `curriculum_steps` (0 = no curriculum).
    config.train.curriculum_steps = 0
    config.train.curriculum_start = 0.5
    # Levers beyond the paper (all off here; experiments/configs/cpu.py turns them on, BUILD_NOTES has
    # the ablation): temporal pairs' teacher, E-step re-scoring and gating, spread and score terms.
    config.train.temporal_target = "estep"  # temporal pairs train against 'estep' (the paper) or 'vo' (stage-1 VO)
    config.train.rescore = False  # E-step inliers re-scored with the refit pose, then refit again
    # Cross-drive pairs train against the classical stereo pose of the pair ('sift', 'orb', 'akaze')
    # where it is well supported, else against the E-step ('' = the E-step always, the paper).
    config.train.classical_teacher = ""
    config.train.classical_min_inliers = 30  # the classical pose teaches with at least this many inliers
    config.train.classical_min_inlier_ratio = 0.3  # ... making up at least this share of its matches
    # Share of pairs within one drive (VO pose) that have one image re-lit towards night from its own
    # stereo depth (training/relight.py): cross-lighting pairs with a known pose (0 = none).
    config.train.relight_fraction = 0.0
    # Share of pairs across two drives with a classical pose that have one image re-lit the same way:
    # a change of daylight and the change to night in one pair, as a day <-> night pair has (0 = none).
    config.train.relight_cross_fraction = 0.0
    # Share of those re-lit pairs within one drive that pair the re-lit frame with itself as recorded:
    # the identity pose exactly, only the light changes (0 = none).
    config.train.relight_self_fraction = 0.0
    # Bounds (pitch, yaw, roll) in degrees of a random rotation of a same-frame pair's target view about
    # the camera centre (the homography K R K^-1, pose (R, 0) exactly): the true match of a pixel is then
    # not the pixel itself ((0, 0, 0) = unrotated).
    config.train.relight_self_rotation_deg = (0.0, 0.0, 0.0)
    # The re-lit night's light on the surfaces that the re-lit image's disparity shows (normals of its
    # 3-D points): the headlight weighted by the cosine of its incidence, and the day radiance re-shaded
    # by a Lambertian term of a random sun-like direction with a strength drawn in [0, relight_shading]
    # (the day image keeps its own sun shading, which night removes; 0 = off).
    config.train.relight_incidence = False
    config.train.relight_shading = 0.0
    # Only drives whose mean brightness is at least this share of the brightest drive's are re-lit (0 = all).
    config.train.relight_min_brightness = 0.0
    # Ablation (reads ground truth): every pair trains against its ground-truth pose through the
    # self-supervised loss, in place of the VO / classical / E-step teachers: the ceiling of any bootstrap.
    config.train.ground_truth_teacher = False
    config.train.min_inlier_ratio = 0.0  # an E-step pair counts only with inliers >= this share of valid matches
    config.train.spread_weight = 0.0  # weight of E_p[min(|q - t|^2, spread_cap^2)], the assignment's spread
    config.train.spread_cap = 10.0  # pixels
    config.train.score_weight = 0.0  # weight of the score head's cross-entropy (hit = match within score_threshold)
    config.train.score_threshold = 2.0  # pixels
    config.train.offset_weight = 0.0  # weight of |mean (q - t)|^2 over a pair's matches within offset_radius of t
    config.train.offset_radius = 3.0  # pixels
    config.train.visibility_threshold = 1.0  # prior pairs: |projected - target disparity| <= this (px) to count
    config.train.min_depth = 0.1  # valid depth range of 3-D points (m)
    config.train.max_depth = 400.0
    config.train.supervised_inlier_threshold = 1.0  # supervised: inliers within this of T_gt p_s (m)
    config.train.supervised_keypoint_weight = 1.0  # supervised: keypoint loss against T_gt
    config.train.supervised_rotation_weight = 10.0  # supervised: mean (C_est^T C_gt - I)^2 (predecessor: 10)
    config.train.supervised_translation_weight = 1.0  # supervised: mean (r_est - r_gt)^2 (predecessor: 1)
    return config
