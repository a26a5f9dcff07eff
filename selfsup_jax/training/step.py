"""One jitted EM training step and the matching evaluation step (docs/CONVENTIONS.md for frames and units).

    train_step = make_train_step(model, tx, settings, mesh)
    state, metrics = train_step(state, batch, key)

The batch is sharded over the mesh's 'data' axis and the state is replicated; the step is written for
the global batch (GSPMD partitions it), so each pair's RANSAC key is `fold_in(key, pair index in the
global batch)` whatever the device count.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from selfsup_jax import geometry
from selfsup_jax.features import matching
from selfsup_jax.training import losses
from selfsup_jax.training.parallel import batch_sharding, replicated
from selfsup_jax.training import state as state_lib
from selfsup_jax.training.state import TrainState


@flax.struct.dataclass
class Batch:
    """A batch of B image pairs, ready for the device.

    Attributes:
      source_image, target_image: (B, H, W, 3) float32 in [0, 1], left images.
      source_disparity, target_disparity: (B, H, W) float32 pixels, 0 where invalid.
      source_valid, target_valid: (B, H, W) bool, valid disparity.
      camera: `StereoCamera` with (B,) float32 fields (the pair's rectified intrinsics).
      T_ts_gt: (B, 4, 4) float32 ground-truth source → target pose, or None. Only the supervised
        ablation carries it; the self-supervised data path never reads ground truth.
      T_ts_prior: (B, 4, 4) float32 prior source → target pose (the stage-1 VO of a temporal pair), or
        None; prior_valid: (B,) bool, the pairs whose prior is the M-step's teacher (`losses.Teacher`).
    """

    source_image: jax.Array
    target_image: jax.Array
    source_disparity: jax.Array
    target_disparity: jax.Array
    source_valid: jax.Array
    target_valid: jax.Array
    camera: geometry.StereoCamera
    T_ts_gt: jax.Array | None = None
    T_ts_prior: jax.Array | None = None
    prior_valid: jax.Array | None = None

    @property
    def size(self) -> int:
        return self.source_image.shape[0]


def pair_keys(key: jax.Array, batch_size: int) -> jax.Array:
    """(B,) keys, one per pair: fold_in(key, global pair index)."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(batch_size))


def _network(model: nn.Module, params: Any, batch: Batch):
    """The network on both images of every pair: (logits, scores, maps), each with leading (B, 2)."""
    b = batch.size
    # Source and target of a pair stay next to each other, so a batch shard holds whole pairs.
    images = jnp.stack([batch.source_image, batch.target_image], axis=1)
    out = model.apply({"params": params}, images.reshape((2 * b,) + images.shape[2:]))
    split = lambda x: x.reshape((b, 2) + x.shape[1:])
    return split(out.keypoint_logits), split(out.scores), tuple(split(m) for m in out.descriptor_maps)


def _pair_e_step(logits, scores, maps, src_disp, src_valid, trg_disp, trg_valid, camera, key, settings,
                 prior_pose=None):
    corr = losses.correspondences(
        logits[0], scores[0], tuple(m[0] for m in maps), scores[1], tuple(m[1] for m in maps),
        src_disp, src_valid, trg_disp, trg_valid, camera, settings, prior_pose,
    )
    return corr, losses.e_step(corr, key, camera, settings)


def forward(model: nn.Module, params: Any, batch: Batch, keys: jax.Array,
            settings: losses.LossSettings):
    """Network on both images, then per-pair correspondences and E-step (no loss, no update).

    Returns:
      (corr, estimate): `losses.Correspondences` and `geometry.PoseEstimate` with a leading (B,) axis.
    """
    logits, scores, maps = _network(model, params, batch)
    return jax.vmap(lambda *a: _pair_e_step(*a, settings))(
        logits, scores, maps, batch.source_disparity, batch.source_valid, batch.target_disparity,
        batch.target_valid, batch.camera, keys,
    )


def _teacher_losses(model: nn.Module, params: Any, batch: Batch, keys: jax.Array,
                    settings: losses.LossSettings):
    """Per-pair E-step, teacher (`losses.make_teacher`) and M-step loss with the spread/score terms."""
    logits, scores, maps = _network(model, params, batch)
    b = batch.size
    prior = batch.T_ts_prior
    use_prior = batch.prior_valid if batch.prior_valid is not None else jnp.zeros((b,), bool)

    def per_pair(logits, scores, maps, src_disp, src_valid, trg_disp, trg_valid, camera, key, T_prior, use):
        # The soft assignment's prior windows sit where the prior pose puts each point, else at its own pixel.
        window_pose = None if T_prior is None else jnp.where(use, T_prior, jnp.eye(4, dtype=T_prior.dtype))
        corr, estimate = _pair_e_step(logits, scores, maps, src_disp, src_valid, trg_disp, trg_valid, camera,
                                      key, settings, window_pose)
        teacher = losses.make_teacher(corr, estimate, settings, camera, trg_disp, trg_valid, T_prior, use)
        spread = None
        if settings.spread_weight > 0:
            _, spread = matching.soft_assign_maps(
                corr.desc_src, tuple(m[1] for m in maps), settings.match_temperature, settings.match_chunk_size,
                settings.match_stride, settings.descriptor_eps, trg_valid if settings.match_valid_only else None,
                targets=losses.spread_targets(corr, teacher, camera), cap=settings.spread_cap,
                centres=corr.search_centres, radius=settings.match_search_radius)
        loss, terms = losses.teacher_loss(corr, teacher, settings, camera, spread)
        return corr, estimate, teacher, loss, terms

    return jax.vmap(per_pair, in_axes=(0,) * 9 + (None if prior is None else 0, 0))(
        logits, scores, maps, batch.source_disparity, batch.source_valid, batch.target_disparity,
        batch.target_valid, batch.camera, keys, prior, use_prior,
    )


def _loss_fn(params, model, batch: Batch, key, settings: losses.LossSettings):
    keys = pair_keys(key, batch.size)
    T_gt = batch.T_ts_gt
    if settings.loss == "supervised" and T_gt is None:
        raise ValueError("train.loss='supervised' needs a batch with T_ts_gt (ground-truth poses)")
    extra = {}
    if settings.loss == "selfsup" and (settings.uses_teacher or batch.T_ts_prior is not None):
        if settings.svd_gradient or settings.weighted_loss:
            raise ValueError("train.svd_gradient / train.weighted_loss cannot be combined with the VO prior "
                             "of temporal pairs (train.temporal_target='vo')")
        corr, estimate, teacher, pair_losses, terms = _teacher_losses(model, params, batch, keys, settings)
        counts = teacher.counts
        n = jnp.maximum(jnp.sum(counts), 1)
        extra = {f"loss_{k}": jnp.sum(v) / n for k, v in terms.items()}
        extra["prior_pairs_in_loss"] = jnp.sum(counts & teacher.from_prior).astype(jnp.float32)
    else:
        corr, estimate = forward(model, params, batch, keys, settings)
        pair_losses, counts = jax.vmap(
            lambda c, e, cam, t: losses.pair_loss(c, e, settings, cam, t),
            in_axes=(0, 0, 0, None if T_gt is None else 0),
        )(corr, estimate, batch.camera, T_gt)
    num_counted = jnp.sum(counts)
    loss = jnp.sum(pair_losses) / jnp.maximum(num_counted, 1)
    num_valid = jnp.sum(corr.valid, axis=-1)
    aux = {
        "num_inliers": jnp.mean(estimate.num_inliers.astype(jnp.float32)),
        "inlier_ratio": jnp.mean(estimate.num_inliers / jnp.maximum(num_valid, 1)),
        "num_valid": jnp.mean(num_valid.astype(jnp.float32)),
        "mean_weight": jnp.sum(corr.weights) / jnp.maximum(jnp.sum(num_valid), 1),
        "success_rate": jnp.mean(estimate.success.astype(jnp.float32)),
        "pairs_in_loss": num_counted.astype(jnp.float32),
        **extra,
    }
    return loss, aux


def train_step(state: TrainState, batch: Batch, key: jax.Array, *, model: nn.Module,
               tx: optax.GradientTransformation, settings: losses.LossSettings, ema_decay: float = 0.0):
    """One EM step: E-step (RANSAC + SVD) and an optimiser step on the M-step loss.

    A non-finite loss or gradient leaves params, optimiser state and the parameters' moving average
    exactly as they were; the step counter still advances and `skipped_steps` counts the event. The
    moving average (where the state keeps one) moves towards the new parameters by (1 - ema_decay).

    Returns:
      (new state, metrics): metrics are () float32 scalars: loss, grad_norm, num_inliers,
      inlier_ratio, num_valid, mean_weight, success_rate, pairs_in_loss, skipped (0 or 1) and
      skipped_steps (running total).
    """
    (loss, aux), grads = jax.value_and_grad(_loss_fn, has_aux=True)(
        state.params, model, batch, key, settings
    )
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
    skipped = jnp.logical_not(finite).astype(jnp.int32)
    if state.average_params is not None and not 0.0 < ema_decay < 1.0:
        raise ValueError(f"train_step: the state keeps a moving average of the weights but ema_decay is "
                         f"{ema_decay} (make_train_step(..., ema_decay=config.train.ema_decay))")
    average = state_lib.update_average(state.average_params, params, ema_decay)
    new_state = TrainState(
        step=state.step + 1,
        params=keep(params, state.params),
        opt_state=keep(opt_state, state.opt_state),
        skipped_steps=state.skipped_steps + skipped,
        average_params=None if average is None else keep(average, state.average_params),
    )
    metrics = dict(aux, loss=loss, grad_norm=grad_norm, skipped=skipped.astype(jnp.float32),
                   skipped_steps=new_state.skipped_steps.astype(jnp.float32))
    return new_state, metrics


def eval_step(params: Any, batch: Batch, key: jax.Array, *, model: nn.Module,
              settings: losses.LossSettings):
    """Pose estimates of a batch without gradients (validation).

    Returns:
      dict of per-pair arrays: T_ts (B, 4, 4), num_inliers (B,) int32, num_valid (B,) int32,
      success (B,) bool.
    """
    corr, estimate = forward(model, params, batch, pair_keys(key, batch.size), settings)
    return {
        "T_ts": estimate.T_ts,
        "num_inliers": estimate.num_inliers,
        "num_valid": jnp.sum(corr.valid, axis=-1).astype(jnp.int32),
        "success": estimate.success,
    }


def make_train_step(model: nn.Module, tx: optax.GradientTransformation,
                    settings: losses.LossSettings, mesh: jax.sharding.Mesh, ema_decay: float = 0.0):
    """Jitted `train_step(state, batch, key) -> (state, metrics)` over `mesh` (`ema_decay`: the moving
    average's, for a state that keeps one).

    The batch must be placed with `parallel.shard_batch` (or be host arrays: jit then places them);
    the state and the metrics are replicated.
    """
    fn = functools.partial(train_step, model=model, tx=tx, settings=settings, ema_decay=float(ema_decay))
    rep = replicated(mesh)
    return jax.jit(fn, in_shardings=(rep, batch_sharding(mesh), rep), out_shardings=(rep, rep),
                   donate_argnums=(0,))


def make_eval_step(model: nn.Module, settings: losses.LossSettings, mesh: jax.sharding.Mesh):
    """Jitted `eval_step(params, batch, key) -> per-pair dict`, outputs sharded like the batch."""
    fn = functools.partial(eval_step, model=model, settings=settings)
    rep = replicated(mesh)
    return jax.jit(fn, in_shardings=(rep, batch_sharding(mesh), rep), out_shardings=batch_sharding(mesh))
