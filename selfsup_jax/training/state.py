"""Training state, optimiser and model construction from a config.

`create_state(config, key)` builds all three from a training config; the checkpoint reader uses it
for the structure it restores into, the loop for step 0.
"""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from selfsup_jax.features import pretrained
from selfsup_jax.features.unet import FeatureNet, feature_net_from_config


@flax.struct.dataclass
class TrainState:
    """Everything a training step reads and writes; a pytree, saved whole by the checkpointer.

    Attributes:
      step: () int32, number of steps taken (skipped ones included), so that the data order and the
        step's PRNG key are functions of it.
      params: the 'params' collection of `FeatureNet`.
      opt_state: optax state of the optimiser.
      skipped_steps: () int32, steps whose update was dropped because the loss or a gradient was not
        finite.
      average_params: an exponential moving average of `params` over the steps (`train.ema_decay`), or
        None when the config keeps none. Where it exists it is the network that is validated, exported
        and evaluated (`inference_params`): one noisy step of a constant-rate walk matters less.
    """

    step: jax.Array
    params: Any
    opt_state: Any
    skipped_steps: jax.Array
    average_params: Any = None

    @property
    def inference_params(self) -> Any:
        """The parameters to validate, export and evaluate: the moving average where one is kept."""
        return self.params if self.average_params is None else self.average_params


def ema_decay(train_config) -> float:
    """Config field train.ema_decay in [0, 1): the weight of the old average at each step (0 = none kept)."""
    decay = float(train_config.get("ema_decay", 0.0))
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"config field 'train.ema_decay' must be in [0, 1) (0 = no average), got {decay}")
    return decay


def update_average(average: Any, params: Any, decay: float) -> Any:
    """average + (1 - decay) (params - average), leaf by leaf; None stays None (no average kept)."""
    if average is None:
        return None
    return jax.tree.map(lambda a, p: a + (1.0 - decay) * (p - a), average, params)


def create_optimizer(train_config) -> optax.GradientTransformation:
    """Adam with the configured learning rate, after optional global-norm clipping.

    Args:
      train_config: the config's `train` sub-dict (`lr`, `grad_clip_norm`: 0 = off; optional
        `lr_decay_fraction`: the learning rate falls linearly from `lr` towards 0 over this share of
        the final `num_steps` steps (`lr_schedule`), so the last weights are not one noisy step of a
        constant-rate walk; 0 or absent = constant).
    """
    lr = float(train_config.lr)
    if not lr > 0:
        raise ValueError(f"config field 'train.lr' must be positive, got {lr}")
    clip = float(train_config.grad_clip_norm)
    if clip < 0:
        raise ValueError(f"config field 'train.grad_clip_norm' must be >= 0 (0 = off), got {clip}")
    decay = float(train_config.get("lr_decay_fraction", 0.0))
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"config field 'train.lr_decay_fraction' must be in [0, 1], got {decay}")
    adam = optax.adam(lr_schedule(lr, int(train_config.num_steps), decay) if decay > 0 else lr)
    return optax.chain(optax.clip_by_global_norm(clip), adam) if clip > 0 else adam


def lr_schedule(lr: float, num_steps: int, decay_fraction: float) -> optax.Schedule:
    """Learning rate of update k (0-based): `lr` up to the last ceil(decay_fraction · num_steps) updates,
    then falling linearly, reaching lr / (decay steps) at the final update (never 0 within the run)."""
    if num_steps < 1:
        raise ValueError(f"lr_schedule: num_steps must be >= 1, got {num_steps}")
    decay_steps = max(1, int(math.ceil(decay_fraction * num_steps)))

    def schedule(count):
        # Update `start` still has (almost) the full rate; update num_steps - 1 has lr / decay_steps.
        remaining = jnp.clip(num_steps - count, 1, decay_steps)
        return lr * remaining / decay_steps
    return schedule


def create_train_state(params: Any, tx: optax.GradientTransformation, average: bool = False) -> TrainState:
    """Step 0 state for `params` (float32 parameters) and the optimiser `tx`; with `average`, a moving
    average of the parameters that starts at them."""
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        skipped_steps=jnp.zeros((), jnp.int32),
        average_params=jax.tree.map(jnp.copy, params) if average else None,
    )


def init_params(config: ml_collections.ConfigDict, key: jax.Array) -> Any:
    """The network's 'params' collection at initialisation (VGG16 weights loaded when configured)."""
    model = feature_net_from_config(config.model)
    if not config.model.image_height or not config.model.image_width:
        raise ValueError("config fields model.image_height / model.image_width are unset (0: from the data); "
                         "train_and_evaluate takes them from the training images (`train.with_image_size`), "
                         "elsewhere set them")
    height, width = int(config.model.image_height), int(config.model.image_width)
    params = model.init(key, jnp.zeros((1, height, width, 3), jnp.float32))["params"]
    if config.model.pretrained_weights:
        params = pretrained.load_vgg16_weights(config.model.pretrained_weights, params)
    return params


def create_state(config: ml_collections.ConfigDict,
                 key: jax.Array) -> tuple[TrainState, FeatureNet, optax.GradientTransformation]:
    """(TrainState at step 0, model, optimiser) described by a training config."""
    tx = create_optimizer(config.train)
    state = create_train_state(init_params(config, key), tx, average=ema_decay(config.train) > 0)
    return state, feature_net_from_config(config.model), tx
