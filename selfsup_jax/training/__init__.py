"""Stage 2 training: the EM step (E-step RANSAC + SVD, M-step keypoint loss), the loop, checkpoints.

- `losses`: correspondences of a pair, `e_step`, `keypoint_loss`, `pose_loss`, `pair_loss`, `LossSettings`.
- `step`: `Batch`, `train_step` / `make_train_step`, `eval_step` / `make_eval_step`.
- `state`: `TrainState`, `create_optimizer`, `create_train_state`.
- `parallel`: the device mesh and batch sharding.
- `data`: `PairLoader`, `make_batch`, deterministic `train_indices`, `Prefetcher`.
- `checkpoints`: Orbax manager of a work directory, `load_trained(workdir, 'best' | 'latest')`.
- `train`: `train_and_evaluate(config, workdir)`, the loop behind `python -m experiments.train`.
"""
