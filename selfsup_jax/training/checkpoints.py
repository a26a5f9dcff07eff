"""Checkpoints of a training work directory (Orbax) and the run's config, for resuming and evaluation.

Layout of WORKDIR:
  config.json          the training config (ConfigDict JSON): rebuilds the model
  checkpoints/<step>/  Orbax checkpoints of the whole `TrainState` (item 'state'); the latest one and
                       the best one by validation median inlier count are kept
  metrics.jsonl        one JSON object per logged step (see `train.py`)
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
from typing import Any, NamedTuple

import jax
import ml_collections
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
BEST_METRIC = "val_median_inliers"

# Orbax warns on every save without metrics; checkpoints between validations are meant to have none.
logging.getLogger("absl").addFilter(lambda record: "did not provide metrics" not in record.getMessage())


def _best_value(metrics: dict) -> float:
    return float(metrics[BEST_METRIC])


def checkpoint_manager(workdir: str | pathlib.Path, read_only: bool = False) -> ocp.CheckpointManager:
    """Manager of WORKDIR/checkpoints keeping the latest step and the best validated one.

    Saves are synchronous so that a checkpoint on disk is complete when `save` returns; Orbax
    writes into a temporary folder and renames it, so a kill mid-save leaves the previous checkpoints
    intact (the temporary folder is cleaned up on the next start).
    """
    directory = pathlib.Path(workdir).absolute() / CHECKPOINT_DIR
    policy = checkpoint_managers.AnyPreservationPolicy([
        checkpoint_managers.LatestN(n=1),
        checkpoint_managers.BestN(get_metric_fn=_best_value, n=1, keep_checkpoints_without_metrics=False),
    ])
    options = ocp.CheckpointManagerOptions(
        best_fn=_best_value,
        best_mode="max",
        preservation_policy=None if read_only else policy,
        enable_async_checkpointing=False,
        cleanup_tmp_directories=not read_only,
        read_only=read_only,
        create=not read_only,
    )
    return ocp.CheckpointManager(directory, options=options)


def save(manager: ocp.CheckpointManager, step: int, state: Any, metrics: dict | None = None) -> None:
    """Saves `state` at `step`; `metrics` (with BEST_METRIC) marks a validated checkpoint."""
    manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)), metrics=metrics,
                 force=True)


def restore(manager: ocp.CheckpointManager, step: int, target: Any) -> Any:
    """Restores the state saved at `step` with the structure, dtypes and shardings of `target`."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return restored.state


def write_config(workdir: str | pathlib.Path, config: ml_collections.ConfigDict) -> pathlib.Path:
    """Writes WORKDIR/config.json atomically."""
    path = pathlib.Path(workdir) / CONFIG_FILE
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(config.to_json(indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def read_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
    """The training config saved in WORKDIR/config.json."""
    path = pathlib.Path(workdir) / CONFIG_FILE
    try:
        return ml_collections.ConfigDict(json.loads(path.read_text()))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: not found; is {workdir} a training work directory?") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


class Trained(NamedTuple):
    """A trained network read back from a work directory."""

    params: Any  # the Flax 'params' collection
    config: ml_collections.ConfigDict  # the full training config (config.model builds the network)
    step: int
    path: pathlib.Path  # the checkpoint folder


def load_trained(workdir: str | pathlib.Path, which: str = "best") -> Trained:
    """Parameters of the best (by validation inliers) or latest checkpoint of a work directory.

    'best' falls back to the latest checkpoint when no checkpoint was validated.
    """
    from selfsup_jax.training.train import create_state  # the model and optimiser from the config

    if which not in ("best", "latest"):
        raise ValueError(f"checkpoint must be 'best' or 'latest', got {which!r}")
    config = read_config(workdir)
    manager = checkpoint_manager(workdir, read_only=True)
    step = manager.best_step() if which == "best" else manager.latest_step()
    if step is None:
        step = manager.latest_step()
    if step is None:
        raise FileNotFoundError(f"{pathlib.Path(workdir) / CHECKPOINT_DIR}: no checkpoint found")
    target = jax.eval_shape(lambda: create_state(config, jax.random.key(0))[0])
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), target)
    state = restore(manager, step, target)
    return Trained(state.params, config, int(step), pathlib.Path(manager.directory) / str(step))
