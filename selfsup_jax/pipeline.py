"""The end-to-end main job: world → stage-1 pairs → training → teach & repeat evaluation.

    python -m experiments.run --workdir=DIR [--config=experiments/configs/run.py[:smoke]]
    python -m experiments.run --workdir=DIR --config.data_dir=DATA     # a dataset in the folder format

Stages and their outputs (each in its own folder of WORKDIR):
  world   WORKDIR/world   the procedural multi-experience dataset (`world.generate_world`); with
                          `data_dir` set, that dataset instead (no world stage; the network's input is
                          its image size; without ground truth the evaluation reports success, inliers
                          and the stage-1 association only)
  pairs   WORKDIR/pairs   SeqSLAM + VO validation + experience graph → training pairs (`build_pairs`)
  train   WORKDIR/train   EM training of the network (`train_and_evaluate`), checkpoints + exports
  eval    WORKDIR/eval    Table I: learned vs classical features, both keyframe associations
With `ablations=True`, before eval:
  ablation_supervised  WORKDIR/ablations/supervised   trained with the ground-truth pose loss (upper reference)
  ablation_gt_pairs    WORKDIR/ablations/gt_pairs     self-supervised, on pairs chosen by ground truth
and the eval table gains their rows.

Re-running reuses finished stages: a stage writes WORKDIR/<stage folder>/DONE.json only after its
outputs are complete. The marker records the stage's config and a key chaining the keys of the stages
it reads, so a finished stage made with another config (or from changed inputs) is an error that
names the differing fields, never a silent reuse. An unfinished stage is redone from scratch, except
training, which resumes from its latest intact checkpoint. Disparity and VO caches live in WORKDIR/cache.

A job killed at any point (kill -9 included) and started again with the same command redoes only the
stage that was cut and ends with the same report: every output is written to a temporary name and
renamed into place, the marker last, so a stage is either finished or redone, and the leftovers of
the killed process are removed when the stage runs again. One job per work directory: a second one
is refused while the first runs (`locking.WorkdirInUse`); a killed job's lock blocks nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import shutil
import time
from collections.abc import Callable
from typing import Any

import ml_collections

from selfsup_jax import atomic, locking
from selfsup_jax.data import load_dataset
from selfsup_jax.data.pairs import TRAIN_FILE, VAL_FILE, ground_truth_pairs, write_pairs
from selfsup_jax.evaluation import report as report_lib
from selfsup_jax.evaluation import runner
from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.place_recognition.pipeline import build_pairs
from selfsup_jax.plain import config_differences, plain_config
from selfsup_jax.training import checkpoints
from selfsup_jax.training.checkpoints import CheckpointError
from selfsup_jax.training.train import train_and_evaluate
from selfsup_jax.world import generate_world

MARKER = "DONE.json"


class StageError(RuntimeError):
    """A stage cannot run or cannot be reused; the message names the folder and the cause."""


@dataclasses.dataclass
class Stage:
    """One step of the job.

    name: label and marker name; folder: its output folder; config: what shapes its outputs;
    inputs: names of the stages whose outputs it reads; run: (folder) -> summary dict;
    resumable: an unfinished folder is continued rather than removed.
    """

    name: str
    folder: pathlib.Path
    config: Any
    inputs: tuple[str, ...]
    run: Callable[[pathlib.Path], dict]
    resumable: bool = False


def _key(config: Any, input_keys: list[str]) -> str:
    h = hashlib.blake2b(digest_size=12)
    h.update(json.dumps({"config": plain_config(config), "inputs": input_keys}, sort_keys=True).encode())
    return h.hexdigest()


def _is_off(value: Any) -> bool:
    """False, 0, '', None, or a list / tuple of such: how a switch reads when it is off."""
    if isinstance(value, (list, tuple)):
        return all(_is_off(v) for v in value)
    return value is None or value is False or value == 0 or value == ""


def _with_new_fields(saved: dict, requested: dict, prefix: str = "") -> tuple[dict, list[str]] | None:
    """`saved` with every leaf of `requested` that it lacks added, if all of those are off; and their
    names. None when a missing leaf is on."""
    merged, added = dict(saved), []
    for key, value in requested.items():
        name = f"{prefix}{key}"
        if key not in saved:
            if isinstance(value, dict) or not _is_off(value):
                return None
            merged[key] = value
            added.append(name)
        elif isinstance(value, dict) and isinstance(saved[key], dict):
            inner = _with_new_fields(saved[key], value, f"{name}.")
            if inner is None:
                return None
            merged[key], more = inner
            added += more
    return merged, added


def _new_switches_off(marker: dict, stage: "Stage", input_keys: list[str], key: str) -> list[str]:
    """Names of the config fields that a finished stage predates, when they are all off and nothing
    else differs (the stage then ran as they now ask: it is reused); else [].

    This rests on the project's rule for a new option: off (False, 0, '', zeros) is the behaviour from
    before it existed, and the code reads an absent field as off. A field whose off value meant
    something else would need its own entry here.
    """
    if marker.get("key") == key or not isinstance(marker.get("config"), dict):
        return []
    merged = _with_new_fields(marker["config"], plain_config(stage.config))
    if merged is None or not merged[1] or _key(merged[0], input_keys) != key:
        return []
    return merged[1]


def read_marker(folder: pathlib.Path) -> dict | None:
    path = folder / MARKER
    if not path.is_file():
        return None
    try:
        marker = json.loads(path.read_text())
        if not isinstance(marker, dict):
            raise ValueError(f"a JSON {type(marker).__name__}, not an object")
        return marker
    except ValueError as e:  # also UnicodeDecodeError (not UTF-8)
        raise StageError(f"{path}: corrupt completion marker ({e}); delete {folder} to redo the stage") from None


def _write_marker(folder: pathlib.Path, record: dict) -> None:
    atomic.atomic_write_text(folder / MARKER, json.dumps(record, indent=2) + "\n")


def run_stages(stages: list[Stage], log: Callable[[str], None] = print) -> dict[str, dict]:
    """Runs or reuses each stage in order; returns {name: marker record}."""
    records: dict[str, dict] = {}
    start = time.perf_counter()
    for i, stage in enumerate(stages, start=1):
        key = _key(stage.config, [records[n]["key"] for n in stage.inputs])
        marker = read_marker(stage.folder)
        prefix = f"[{i}/{len(stages)} {stage.name}]"
        if marker is not None:
            added = _new_switches_off(marker, stage, [records[n]["key"] for n in stage.inputs], key)
            if added:
                log(f"{prefix} {stage.folder} predates {', '.join(added)} (off, as it ran)")
            elif marker.get("key") != key:
                differences = config_differences(marker.get("config", {}), plain_config(stage.config))
                why = ("config differs: " + "; ".join(differences[:8])) if differences else \
                    f"its inputs changed ({', '.join(stage.inputs)} were redone or made with another config)"
                raise StageError(f"{stage.folder}: finished with a different setup ({why}); delete it "
                                 f"(and the later stages) or use another --workdir")
            log(f"{prefix} reusing {stage.folder} (finished {marker.get('finished', '?')}, "
                f"{marker.get('seconds', 0):.0f} s)")
            records[stage.name] = marker
            continue
        if stage.folder.exists() and not stage.resumable:
            log(f"{prefix} removing the unfinished {stage.folder}")
            shutil.rmtree(stage.folder)
        log(f"{prefix} running → {stage.folder}  (job elapsed {time.perf_counter() - start:.0f} s)")
        tick = time.perf_counter()
        summary = stage.run(stage.folder)
        seconds = time.perf_counter() - tick
        record = {"stage": stage.name, "key": key, "config": plain_config(stage.config), "inputs": list(stage.inputs),
                  "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "seconds": seconds,
                  "summary": plain_config(summary)}
        stage.folder.mkdir(parents=True, exist_ok=True)
        _write_marker(stage.folder, record)
        log(f"{prefix} done in {seconds:.0f} s")
        records[stage.name] = record
    return records


def _require(path: pathlib.Path, what: str, stage: str) -> pathlib.Path:
    if not path.exists():
        raise StageError(f"{path}: missing {what}, needed by stage '{stage}' (was the earlier stage finished?)")
    return path


def _train_config(base: ml_collections.ConfigDict, data: pathlib.Path, pairs: pathlib.Path,
                  cache: pathlib.Path, **train_overrides) -> ml_collections.ConfigDict:
    config = base.copy_and_resolve_references()
    config.data_dir, config.pairs_dir, config.cache_dir = str(data), str(pairs), str(cache)
    for field, value in train_overrides.items():
        config.train[field] = value
    return config


def _train(config: ml_collections.ConfigDict, folder: pathlib.Path, stage: str) -> dict:
    _require(pathlib.Path(config.pairs_dir) / "pairs_train.csv", "training pairs", stage)
    if (folder / checkpoints.CONFIG_FILE).is_file():
        differences = config_differences(checkpoints.read_config(folder).model, config.model, "model.")
        if differences:
            raise StageError(f"{folder / checkpoints.CONFIG_FILE}: the unfinished training used another model config "
                             f"({'; '.join(differences)}); delete {folder} or use another --workdir")
    return train_and_evaluate(config, folder)


def _ground_truth_pairs(config: ml_collections.ConfigDict, data: pathlib.Path, folder: pathlib.Path) -> dict:
    """Manifests sampled with ground truth (the ablation's pairs), written like stage 1's."""
    dataset = load_dataset(data)
    folder.mkdir(parents=True, exist_ok=True)
    c = config.ablation_gt_pairs
    train = ground_truth_pairs(dataset, int(c.num_train), seed=int(c.seed), max_distance=float(c.max_distance))
    val = ground_truth_pairs(dataset, int(c.num_val), seed=int(c.seed) + 1, max_distance=float(c.max_distance))
    write_pairs(folder / TRAIN_FILE, train, overwrite=True)
    write_pairs(folder / VAL_FILE, val, overwrite=True)
    return {"train": len(train), "val": len(val)}


def run_main_job(config: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> dict:
    """Runs (or reuses) every stage in WORKDIR and returns the evaluation report.

    Refused (`locking.WorkdirInUse`) while another job runs in WORKDIR.
    """
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    with locking.WorkdirLock(workdir, "run"):
        return _run_main_job(config, workdir)


def _user_data(config: ml_collections.ConfigDict) -> pathlib.Path | None:
    """The user's dataset folder (`data_dir`), checked, or None for the generated world."""
    data_dir = str(config.get("data_dir", "") or "")
    if not data_dir:
        return None
    folder = pathlib.Path(data_dir).absolute()
    if not (folder / "dataset.json").is_file():
        raise StageError(f"{folder / 'dataset.json'}: not found; config field 'data_dir' must name a dataset in "
                         "the folder format (README, 'Your own data'; experiments.convert writes one)")
    return folder


def _run_main_job(config: ml_collections.ConfigDict, workdir: pathlib.Path) -> dict:
    pairs, train, evaluation = (workdir / n for n in ("pairs", "train", "eval"))
    cache = workdir / "cache"
    user_data = _user_data(config)
    world = user_data or workdir / "world"
    pairs_config = config.pairs.copy_and_resolve_references()
    pairs_config.cache_dir = str(cache)
    train_base = config.train
    if user_data is not None:
        # The network's input is the data's image size (as it is the world camera's for the world).
        height, width = load_dataset(user_data)[0].calibration.image_shape
        train_base = config.train.copy_and_resolve_references()
        train_base.model.image_height, train_base.model.image_width = int(height), int(width)
    main_train = _train_config(train_base, world, pairs, cache)

    def make_world(folder):
        return generate_world(config.world, folder)

    def make_pairs(folder):
        _require(world / "dataset.json", "dataset", "pairs")
        report = build_pairs(pairs_config, world, folder)
        return {"sampling": report.get("sampling")}

    # A user's dataset replaces the world stage; its folder is part of the pairs stage's key, so the
    # pairs of another dataset are never reused.
    data_stage = () if user_data is not None else ("world",)
    pairs_stage_config = pairs_config if user_data is None else \
        ml_collections.ConfigDict({"pairs": pairs_config.to_dict(), "data_dir": str(user_data)})
    stages = [] if user_data is not None else [Stage("world", world, config.world, (), make_world)]
    stages += [
        Stage("pairs", pairs, pairs_stage_config, data_stage, make_pairs),
        Stage("train", train, main_train, ("pairs",), lambda f: _train(main_train, f, "train"), resumable=True),
    ]
    learned_runs = {"learned": train}
    if config.ablations:
        supervised = _train_config(train_base, world, pairs, cache, loss="supervised")
        supervised_dir = workdir / "ablations" / "supervised"
        gt_pairs_dir = workdir / "ablations" / "gt_pairs_manifest"
        gt_train = _train_config(train_base, world, gt_pairs_dir, cache)
        gt_train_dir = workdir / "ablations" / "gt_pairs"
        stages += [
            Stage("ablation_supervised", supervised_dir, supervised, ("pairs",),
                  lambda f: _train(supervised, f, "ablation_supervised"), resumable=True),
            Stage("ablation_gt_pairs_manifest", gt_pairs_dir, config.ablation_gt_pairs, data_stage,
                  lambda f: _ground_truth_pairs(config, world, f)),
            Stage("ablation_gt_pairs", gt_train_dir, gt_train, ("ablation_gt_pairs_manifest",),
                  lambda f: _train(gt_train, f, "ablation_gt_pairs"), resumable=True),
        ]
        learned_runs.update({"learned_supervised_gt_pose": supervised_dir, "learned_gt_pairs": gt_train_dir})

    eval_config = config.evaluate.copy_and_resolve_references()
    eval_config.stage1.dir = str(pairs)
    eval_config.train_pairs = str(pairs / "pairs_train.csv")
    eval_config.cache_dir = str(cache)

    def run_eval(folder):
        dataset = load_dataset(_require(world / "dataset.json", "dataset", "eval").parent)
        learned = {}
        paths = {}
        for name, run_dir in learned_runs.items():
            trained = checkpoints.load_learned(run_dir, eval_config.checkpoint, main_train.model,
                                               averaged=bool(eval_config.get("averaged_weights", True)))
            if eval_config.export:
                checkpoints.export_next_to(trained)
            learned[name] = (trained.params, trained.config.model)
            paths[name] = str(trained.path)
        report, frames = runner.run_evaluation(
            eval_config, dataset, learned, stage1_dir=pairs, train_pairs=eval_config.train_pairs,
            cache_root=cache, checkpoint=paths["learned"], data_label=str(world))
        report["checkpoints"] = paths
        report_lib.write_outputs(folder, report, frames, int(eval_config.localization.min_inliers),
                                 bool(eval_config.plots), overwrite=True)
        return {"report": str(folder / report_lib.REPORT_MD)}

    eval_inputs = ("train",) + (("ablation_supervised", "ablation_gt_pairs") if config.ablations else ())
    stages.append(Stage("eval", evaluation, eval_config, eval_inputs, run_eval))
    try:
        records = run_stages(stages)
    except (EvaluationError, CheckpointError, FileNotFoundError) as e:
        raise StageError(str(e)) from e
    report = json.loads((evaluation / report_lib.REPORT_JSON).read_text())
    for association in report["associations"]:
        print(f"\nTeach & repeat, association '{association}' (all frames):\n")
        print(report_lib.format_tables(report, association, "all"))
    total = sum(r.get("seconds", 0.0) for r in records.values())
    print("stage times: " + ", ".join(f"{n} {r.get('seconds', 0):.0f} s" for n, r in records.items())
          + f" (sum {total:.0f} s)")
    print(f"report: {evaluation / report_lib.REPORT_MD}")
    return report
