"""Checkpoints of a training work directory (Orbax) and the run's config, for resuming and evaluation.

Layout of WORKDIR:
  config.json          the training config (ConfigDict JSON): rebuilds the model
  checkpoints/<step>/  Orbax checkpoints of the `TrainState` (item 'state': a dict of its fields that
                       are not None); the two latest and the best one by validation median inlier count
                       are kept. Each also holds the exported extractor of the network it validated (its
                       moving average of the weights where one is kept, else its parameters;
                       extractor.json + .jaxexport + _weights.npz) and CHECKSUMS.json, the size and
                       BLAKE2 digest of every file, written once the checkpoint is complete
  checkpoints_corrupt/<step>/  checkpoints found damaged on resume, set aside (never deleted)
  metrics.jsonl        one JSON object per logged step (see `train.py`)

Resuming (`restore_latest`) verifies each checkpoint against its CHECKSUMS.json (a checkpoint saved
but killed before its checksums were written is verified by restoring it) and takes the latest one
that is intact and restores; each damaged one is reported on stderr with its step, folder and
reason, and moved to checkpoints_corrupt/. When none is usable the error names every step tried.
Orbax alone would not notice most damage: a changed byte in an array file restores silently.

Only the training writes CHECKSUMS.json (`finish`, for a checkpoint it just saved or resumed from),
so a record always describes a checkpoint known to be intact. Evaluation verifies only the checkpoint
it loads (`load_trained`, `load_learned`) and writes at most that checkpoint's missing or damaged extractor
(`write_extractor`).
Hidden names in a checkpoint folder (temporaries of a writer, `.NAME.<pid>.<random>.tmp`) are not
part of the checkpoint: they are neither recorded nor checked.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import re
import shutil
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from selfsup_jax import atomic, plain
from selfsup_jax.extractor import export
from selfsup_jax.training.state import TrainState, create_state

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
CORRUPT_DIR = "checkpoints_corrupt"
CHECKSUM_FILE = "CHECKSUMS.json"
EXTRACTOR_FILE = export.FILENAME  # the artifact's JSON, which holds the digests of its other two files
EXTRACTOR_FILES = tuple(p.name for p in export.artifact_paths(EXTRACTOR_FILE))
BEST_METRIC = "val_median_inliers"
KEEP_LATEST = 2  # so that a damaged latest checkpoint leaves an intact one to resume from


class CheckpointError(ValueError):
    """No usable checkpoint, or a damaged one; the message names the steps, folders and reasons."""

# Orbax warns on every save without metrics; checkpoints between validations are meant to have none.
logging.getLogger("absl").addFilter(lambda record: "did not provide metrics" not in record.getMessage())


def _best_value(metrics: dict) -> float:
    return float(metrics[BEST_METRIC])


def checkpoint_manager(workdir: str | pathlib.Path, read_only: bool = False) -> ocp.CheckpointManager:
    """Manager of WORKDIR/checkpoints keeping the KEEP_LATEST latest steps and the best validated one.

    Saves are synchronous so that a checkpoint on disk is complete when `save` returns; Orbax
    writes into a temporary folder and renames it, so a kill mid-save leaves the previous checkpoints
    intact (the temporary folder is cleaned up on the next start).
    """
    directory = pathlib.Path(workdir).absolute() / CHECKPOINT_DIR
    policy = checkpoint_managers.AnyPreservationPolicy([
        checkpoint_managers.LatestN(n=KEEP_LATEST),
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


def step_dirs(workdir: str | pathlib.Path) -> list[tuple[int, pathlib.Path]]:
    """(step, folder) of every finished checkpoint of WORKDIR, oldest first (Orbax's temporary folders
    of an interrupted save are not listed)."""
    directory = pathlib.Path(workdir).absolute() / CHECKPOINT_DIR
    if not directory.is_dir():
        return []
    found = [(int(p.name), p) for p in directory.iterdir() if p.name.isdigit() and p.is_dir()]
    return sorted(found)


def _hidden(relative: str | pathlib.PurePath) -> bool:
    """Whether a path inside a checkpoint folder has a hidden part: a writer's temporary file or folder."""
    return any(part.startswith(".") for part in pathlib.PurePosixPath(relative).parts)


def _checkpoint_files(step_dir: pathlib.Path) -> list[pathlib.Path]:
    """The files CHECKSUMS.json records: all but itself, the extractor (recorded apart) and hidden names
    (a temporary such as `.CHECKSUMS.json.<pid>.<random>.tmp` is deleted by the next atomic write)."""
    found = []
    for path in step_dir.rglob("*"):
        relative = path.relative_to(step_dir).as_posix()
        if not _hidden(relative) and relative not in (CHECKSUM_FILE, *EXTRACTOR_FILES) and path.is_file():
            found.append(path)
    return sorted(found)


def write_checksums(step_dir: str | pathlib.Path) -> pathlib.Path:
    """STEP_DIR/CHECKSUMS.json: size and digest of every file of a complete checkpoint (and extractor).

    The temporaries that killed writers left in the folder are removed first.
    """
    step_dir = pathlib.Path(step_dir)
    atomic.remove_stale_temporaries_in(step_dir)
    record = {"files": {p.relative_to(step_dir).as_posix(): atomic.file_record(p) for p in _checkpoint_files(step_dir)}}
    if (step_dir / EXTRACTOR_FILE).is_file():
        record["extractor"] = atomic.file_record(step_dir / EXTRACTOR_FILE)
    return atomic.atomic_write_text(step_dir / CHECKSUM_FILE, json.dumps(record, indent=1, sort_keys=True) + "\n")


def _read_checksums(step_dir: pathlib.Path) -> dict | None:
    """The checksum record, None when there is none; CheckpointError when it is unreadable."""
    path = step_dir / CHECKSUM_FILE
    if not path.is_file():
        return None
    try:
        text = path.read_text()
    except OSError as e:
        raise CheckpointError(f"its {CHECKSUM_FILE} cannot be read ({e.strerror or e})") from None
    try:
        record = json.loads(text)
        if not isinstance(record, dict) or not isinstance(record.get("files"), dict):
            raise ValueError("no 'files' object")
        entries = list(record["files"].values()) + ([record["extractor"]] if "extractor" in record else [])
        if not all(isinstance(entry, dict) for entry in entries):
            raise ValueError("an entry is not an object")
        return record
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError is a ValueError
        raise CheckpointError(f"its {CHECKSUM_FILE} is unreadable ({e})") from None


def _compare(path: pathlib.Path, expected: dict, name: str) -> str | None:
    if not path.is_file():
        return f"{name} is missing"
    size = path.stat().st_size
    if size != expected.get("size"):
        return f"{name} has {size} bytes, {expected.get('size')} were written (truncated or replaced)"
    if atomic.file_record(path)["blake2b"] != expected.get("blake2b"):
        return f"{name} does not match its checksum (changed since it was written)"
    return None


def _read_metric(step_dir: pathlib.Path) -> float | None:
    """The checkpoint's BEST_METRIC, None when it was not validated (no metrics file); ValueError saying
    why when its metrics file cannot be read."""
    path = step_dir / "metrics" / "metrics"
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text())
        if not isinstance(value, dict) or isinstance(value.get(BEST_METRIC), bool) \
                or not isinstance(value.get(BEST_METRIC), (int, float)):
            raise ValueError(f"no number '{BEST_METRIC}'")
    except (ValueError, RecursionError, OSError) as e:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"metrics/metrics is unreadable ({e})") from None
    return _best_value(value)


def _verify(step_dir: pathlib.Path) -> str | None:
    if not step_dir.is_dir():
        return "the folder is missing"
    try:
        record = _read_checksums(step_dir)
    except CheckpointError as e:
        return str(e)
    if record is not None:
        for name, expected in sorted(record["files"].items()):
            if _hidden(name):  # a writer's temporary, recorded by an earlier version: not part of it
                continue
            problem = _compare(step_dir / name, expected, name)
            if problem:
                return problem
        return None
    try:
        _read_metric(step_dir)
    except ValueError as e:
        return str(e)
    return None


def verify(step_dir: str | pathlib.Path) -> str | None:
    """Why the checkpoint in STEP_DIR is damaged, or None when it passes every check there is.

    With CHECKSUMS.json every file is compared with it (the extractor is checked by
    `extractor_intact`); without one (a save killed before it) only the metrics file, which Orbax
    parses on start, is checked, and restoring the state is the test. A file that cannot be read (an
    I/O error) makes the checkpoint unusable too.
    """
    step_dir = pathlib.Path(step_dir)
    try:
        return _verify(step_dir)
    except OSError as e:
        where = f": {e.filename}" if getattr(e, "filename", None) else ""
        return f"a file cannot be read ({e.strerror or e}{where})"


def extractor_intact(step_dir: str | pathlib.Path) -> bool:
    """Whether the exported extractor in STEP_DIR is complete: its JSON matches the checksum record
    (or, without one, reads), and the module and weights files match the JSON's digests."""
    step_dir = pathlib.Path(step_dir)
    path = step_dir / EXTRACTOR_FILE
    if not path.is_file():
        return False
    try:
        record = _read_checksums(step_dir)
    except CheckpointError:
        record = None
    try:
        if record is not None and "extractor" in record and _compare(path, record["extractor"], EXTRACTOR_FILE):
            return False
        return export.check_files(path) is None
    except (OSError, ValueError):  # unreadable, or not an artifact of this version: write it again
        return False


def write_extractor(step_dir: str | pathlib.Path, params: Any, model_config: Any) -> bool:
    """Writes the exported extractor of STEP_DIR again from `params` when it is missing or damaged (so that it always
    holds this step's parameters); True when it did. Writes no checksums: evaluation calls this, and
    only the training, which knows a checkpoint is intact, records checksums (`finish`)."""
    step_dir = pathlib.Path(step_dir)
    if extractor_intact(step_dir):
        return False
    export.export_extractor(params, model_config, step_dir / EXTRACTOR_FILE, overwrite=True)
    return True


def finish(step_dir: str | pathlib.Path, params: Any, model_config: Any) -> None:
    """Completes a checkpoint the training has just saved, or resumed from (restored, so intact): its
    exported extractor (`write_extractor`), then CHECKSUMS.json when missing or out of date.

    For the training only: a record written elsewhere would vouch for files nobody checked.
    """
    step_dir = pathlib.Path(step_dir)
    if write_extractor(step_dir, params, model_config) or not (step_dir / CHECKSUM_FILE).is_file():
        write_checksums(step_dir)


def _short(error: BaseException, limit: int = 300) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return f"{type(error).__name__}: {text[:limit]}{'…' if len(text) > limit else ''}"


# How TensorStore (and Orbax through it) reports a failed file operation: a ValueError or RuntimeError
# whose text carries the OS error, e.g. `... Failed to write 230692 bytes to file 12: File too large
# [os_error_code='27']` (older versions: `[OS error: ...]`).
_STORAGE_MESSAGE = re.compile(r"os_error_code|OS error|No space left|Disk quota|File too large|"
                              r"Read-only file system|Input/output error")
_OS_ERROR_CODE = re.compile(r"os_error_code\W*(\d+)")


def _storage_error(error: BaseException) -> OSError | None:
    """The OSError behind a failed save (the error itself, or one made from TensorStore's message), or
    None when the failure is not a file operation's (a bug, a wrong state: those are not wrapped)."""
    if isinstance(error, OSError):
        return error
    if isinstance(error, (ValueError, RuntimeError)) and _STORAGE_MESSAGE.search(str(error)):
        code = _OS_ERROR_CODE.search(str(error))
        return OSError(int(code.group(1)) if code else None, _short(error))
    return None


def _tree(state: Any) -> Any:
    """What is written of a state: a TrainState as a dict of its fields, those that are None (no moving
    average kept) left out, so that checkpoints written before a field existed read as they are."""
    if not isinstance(state, TrainState):
        return state
    fields = ((f.name, getattr(state, f.name)) for f in dataclasses.fields(state))
    return {name: value for name, value in fields if value is not None}


def _state(tree: Any, target: Any) -> Any:
    """The restored `tree` as the type of `target` (a TrainState again where the target is one)."""
    return TrainState(**tree) if isinstance(target, TrainState) else tree


def save(manager: ocp.CheckpointManager, step: int, state: Any, metrics: dict | None = None) -> None:
    """Saves `state` at `step`; `metrics` (with BEST_METRIC) marks a validated checkpoint.

    A save that fails leaves no partial folder: Orbax's temporary folder is removed and the earlier
    checkpoints stay. A failed file operation (a full disk: an OSError, or TensorStore's ValueError
    naming the OS error) is a `WriteError` naming the step's folder; any other error is raised as it is.
    """
    directory = pathlib.Path(manager.directory)
    try:
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_tree(state))), metrics=metrics,
                     force=True)
        manager.wait_until_finished()
    except Exception as e:  # noqa: BLE001 (re-raised below unless it is a storage error)
        for partial in directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(partial, ignore_errors=True)
        cause = _storage_error(e)
        if cause is None:
            raise
        kept = [s for s, _ in step_dirs(directory.parent) if s != step]
        raise atomic.WriteError(
            directory / str(step), cause,
            bool(kept), kept=(f"the earlier checkpoint (step {kept[0]}) is kept" if len(kept) == 1 else
                              f"the earlier checkpoints (steps {', '.join(map(str, kept))}) are kept" if kept
                              else "no checkpoint was left")) from e


def restore(manager: ocp.CheckpointManager, step: int, target: Any) -> Any:
    """Restores the state saved at `step` with the structure, dtypes and shardings of `target`."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _tree(target))
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return _state(restored.state, target)


def _restore_folder(step_dir: pathlib.Path, target: Any) -> Any:
    """Restores one checkpoint folder without a manager (which would parse every checkpoint's metrics)."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _tree(target))
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        restored = checkpointer.restore(step_dir, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return _state(restored.state, target)


def _set_aside(workdir: pathlib.Path, step_dir: pathlib.Path) -> pathlib.Path:
    folder = workdir / CORRUPT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    destination, n = folder / step_dir.name, 1
    while destination.exists():
        destination, n = folder / f"{step_dir.name}-{n}", n + 1
    step_dir.rename(destination)
    return destination


def _warn(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def restore_latest(workdir: str | pathlib.Path, target: Any,
                   warn: Callable[[str], None] = _warn) -> tuple[int | None, Any]:
    """(step, state) of the latest intact checkpoint of WORKDIR, or (None, target) when there is none.

    Checkpoints are tried newest first: each damaged one (checksum mismatch, unreadable metrics, or a
    failed restore) is reported through `warn` with its step, folder and reason; once an intact one is
    restored, the damaged ones are moved to WORKDIR/checkpoints_corrupt/, so that the manager sees only
    good checkpoints and training can save those steps again. When none can be used, nothing is moved
    and CheckpointError names every step tried.
    """
    workdir = pathlib.Path(workdir).absolute()
    found = step_dirs(workdir)
    if not found:
        return None, target
    damaged: list[tuple[int, pathlib.Path, str]] = []
    chosen, state = None, target
    for step, step_dir in reversed(found):
        reason = verify(step_dir)
        if reason is None and chosen is None:
            try:
                state, chosen = _restore_folder(step_dir, target), step
            except Exception as e:  # noqa: BLE001 (TensorStore and Orbax raise many types)
                reason = f"restoring it failed ({_short(e)})"
        if reason is not None:
            damaged.append((step, step_dir, reason))
            warn(f"checkpoint step {step} ({step_dir}) cannot be used: {reason}")
    if chosen is None:
        tried = "; ".join(f"step {s} ({p}): {r}" for s, p, r in damaged)
        raise CheckpointError(
            f"{workdir / CHECKPOINT_DIR}: no checkpoint can be restored (tried steps "
            f"{', '.join(str(s) for s, _, _ in damaged)}): {tried}. Move the folder away (or delete it) "
            f"to start the training afresh")
    for step, step_dir, _ in damaged:
        destination = _set_aside(workdir, step_dir)
        warn(f"checkpoint step {step}: moved to {destination}")
    if damaged:
        warn(f"resuming from step {chosen}, the latest intact checkpoint ({workdir / CHECKPOINT_DIR / str(chosen)})")
    return chosen, state


def write_config(workdir: str | pathlib.Path, config: ml_collections.ConfigDict) -> pathlib.Path:
    """Writes WORKDIR/config.json atomically."""
    return atomic.atomic_write_text(pathlib.Path(workdir) / CONFIG_FILE,
                                    config.to_json(indent=1, sort_keys=True) + "\n")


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
    # The network the checkpoint validated and exports (its moving average where it keeps one); None:
    # `params`.
    exported_params: Any = None


def _resume_hint(workdir: str | pathlib.Path) -> str:
    return (f"resume the training once (same --workdir: damaged checkpoints are moved to {CORRUPT_DIR}/) "
            f"or move the damaged one out of {pathlib.Path(workdir).absolute() / CHECKPOINT_DIR}")


def _choose(workdir: str | pathlib.Path, which: str) -> tuple[int, pathlib.Path]:
    """(step, folder) of the best or latest checkpoint, as Orbax's manager picks them (the best: the
    highest BEST_METRIC, the later step on a tie; the latest when none was validated), without reading
    more than the metrics files (a manager would fail on any damaged one, and 'latest' needs none)."""
    found = step_dirs(workdir)
    if not found:
        raise FileNotFoundError(f"{pathlib.Path(workdir).absolute() / CHECKPOINT_DIR}: no checkpoint found")
    if which == "best":
        validated, unreadable = [], []
        for step, step_dir in found:
            try:
                value = _read_metric(step_dir)
            except ValueError as e:
                unreadable.append(f"step {step} ({step_dir}): {e}")
                continue
            if value is not None:
                validated.append((value, step, step_dir))
        if unreadable:
            raise CheckpointError("which checkpoint is the best cannot be told: " + "; ".join(unreadable)
                                  + f". Ask for the latest checkpoint, or {_resume_hint(workdir)}")
        if validated:
            _, step, step_dir = sorted(validated, key=lambda v: v[0])[-1]
            return step, step_dir
    return found[-1]


def load_trained(workdir: str | pathlib.Path, which: str = "best", averaged: bool = True) -> Trained:
    """Parameters of the best (by validation inliers) or latest checkpoint of a work directory.

    A training with a moving average of its weights (`train.ema_decay`) is read as that average, the
    network it validated and exported, unless `averaged` is False (then its last weights; 'best' is
    still the checkpoint whose average validated best).

    'best' falls back to the latest checkpoint when no checkpoint was validated. Only the checkpoint
    loaded is verified (`verify`); when it is damaged, the CheckpointError names its step, folder and
    the damage (resuming the training once sets damaged checkpoints aside). Other checkpoints are not
    read, except for their metrics files when the best one is asked for. Nothing is written.
    """
    if which not in ("best", "latest"):
        raise ValueError(f"checkpoint must be 'best' or 'latest', got {which!r}")
    config = read_config(workdir)
    step, path = _choose(workdir, which)
    reason = verify(path)
    if reason is not None:
        hint = _resume_hint(workdir)
        raise CheckpointError(f"damaged checkpoint: step {step} ({path}): {reason}. "
                              f"{hint[0].upper()}{hint[1:]}")
    target = jax.eval_shape(lambda: create_state(config, jax.random.key(0))[0])
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), target)
    try:
        state = _restore_folder(path, target)
    except Exception as e:  # noqa: BLE001 (TensorStore raises many types for unreadable files)
        # A ValueError: load_learned adds the arrays that do not fit the config, if any.
        raise CheckpointError(f"checkpoint step {step} ({path}) cannot be restored ({_short(e)})") from e
    return Trained(state.inference_params if averaged else state.params, config, int(step), path,
                   state.inference_params)


def _shape_mismatches(checkpoint_dir: pathlib.Path, config: Any) -> list[str]:
    """Parameter arrays whose shape in the checkpoint differs from the network that `config` builds."""
    expected = jax.eval_shape(lambda: create_state(config, jax.random.key(0))[0]).params
    try:
        metadata = ocp.StandardCheckpointer().metadata(checkpoint_dir / "state")
        saved = metadata.item_metadata.tree["params"]
    except Exception:  # the metadata layout is Orbax's; without it only the original error remains
        return []
    flat_saved = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(saved)}
    out = []
    first = flat_saved.get("['encoder']['conv1_1']['kernel']")
    if first is not None and len(getattr(first, "shape", ())) == 4:
        # VGG16's first block has 64 channels at width 1: the saved count reveals the trained width.
        implied = first.shape[-1] / 64
        if abs(implied - float(config.model.width)) > 0.5 / 64:
            out.append(f"model.width: the checkpoint's conv1_1 has {first.shape[-1]} channels (width ≈ "
                       f"{implied:g}) but the config says {config.model.width}")
    for path, leaf in jax.tree_util.tree_leaves_with_path(expected):
        name = jax.tree_util.keystr(path)
        shape = tuple(getattr(flat_saved.get(name), "shape", ()) or ())
        if name not in flat_saved:
            out.append(f"{name}: missing in the checkpoint")
        elif shape != tuple(leaf.shape):
            out.append(f"{name}: {shape} in the checkpoint vs {tuple(leaf.shape)} from the config")
    return out


def load_learned(workdir: str | pathlib.Path, which: str = "best", requested_model: Any = None,
                 averaged: bool = True) -> Trained:
    """The trained network of a work directory (`load_trained`), with errors that name the remedy.

    Args:
      workdir: training work directory (config.json, checkpoints/).
      which: 'best' or 'latest'.
      requested_model: optional model config the caller expects; any field that differs from the
        saved config.json's model section is an error naming it.
      averaged: read a checkpoint's moving average of the weights where it has one (`load_trained`).
    """
    workdir = pathlib.Path(workdir)
    config_path = workdir / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: not found; {workdir} is not a training work directory "
                              f"(run experiments.train first)")
    saved = read_config(workdir)
    if requested_model is not None:
        differences = plain.config_differences(saved.model, requested_model, "model.")
        if differences:
            raise CheckpointError(f"{config_path}: the checkpoint was trained with a different model config: "
                                  + "; ".join(differences))
    directory = workdir / CHECKPOINT_DIR
    if not directory.is_dir() or not any(p.name.isdigit() for p in directory.iterdir()):
        raise CheckpointError(f"{directory}: no checkpoint found (train first: python -m experiments.train "
                              f"--workdir={workdir} ...)")
    try:
        return load_trained(workdir, which, averaged)
    except (ValueError, TypeError, KeyError) as e:
        folders = sorted((p for p in directory.iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
        mismatches = _shape_mismatches(folders[-1], saved) if folders else []
        if mismatches:
            raise CheckpointError(
                f"{folders[-1]}: the checkpoint does not fit the network described by {config_path} "
                f"(model section {saved.model.to_dict()}): " + "; ".join(mismatches[:5])) from e
        raise


def export_next_to(trained: Trained) -> pathlib.Path:
    """The jax.export extractor in the folder of a loaded checkpoint (written if missing or damaged).

    Nothing else is written: the checkpoint's CHECKSUMS.json is the training's to write (a checkpoint
    without one stays unverified until the training resumes from it), so a read-only checkpoint with an
    intact extractor is never written to.
    """
    params = trained.params if trained.exported_params is None else trained.exported_params
    write_extractor(trained.path, params, trained.config.model)
    return pathlib.Path(trained.path) / EXTRACTOR_FILE
