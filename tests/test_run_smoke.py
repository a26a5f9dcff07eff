"""The main job end to end on the tiny world (`experiments/configs/run.py:smoke`), then reuse and refusal;
a second job from scratch, killed during training and then during evaluation and started again each
time, ends with the same report as the first, figure for figure (determinism and interruption).

The kills are simulated in-process (an exception no handler catches, raised where kill -9 would
strike), with the files a killed process leaves behind added by hand: stale lock records, a cut
metrics line, Orbax's temporary folder, a half-written staging folder, an output without its marker.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments.configs import run as run_config
from selfsup_jax import pipeline
from selfsup_jax.training import checkpoints, targets


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The uninterrupted job: (workdir, report)."""
    workdir = tmp_path_factory.mktemp("smoke") / "run"
    return workdir, pipeline.run_main_job(run_config.get_config("smoke"), workdir)


def test_main_job_smoke(smoke, capsys):
    workdir, report = smoke
    config = run_config.get_config("smoke")

    for stage in ("world", "pairs", "train", "eval"):
        marker = json.loads((workdir / stage / pipeline.MARKER).read_text())
        assert marker["stage"] == stage
    assert (workdir / "world" / "dataset.json").is_file()
    for name in ("pairs_train.csv", "pairs_val.csv", "correspondences.npz"):
        assert (workdir / "pairs" / name).is_file()
    checkpoint = report["checkpoints"]["learned"]
    assert checkpoint.startswith(str(workdir / "train" / "checkpoints"))
    assert list((workdir / "train" / "checkpoints").glob("*/extractor.json"))
    # Each validation also logs which target the monitored training pairs trained against (the world has
    # ground truth): every pair of the sample has one kind.
    records = [json.loads(line) for line in (workdir / "train" / "metrics.jsonl").read_text().splitlines()]
    val_steps = [r["step"] for r in records if r["split"] == "val"]
    monitored = [r for r in records if r["split"] == "targets"]
    assert [r["step"] for r in monitored] == val_steps
    assert monitored[0]["num_pairs"] == config.train.train.num_target_pairs
    assert sum(monitored[0][f"{k}_share"] for k in targets.SOURCES) == pytest.approx(1.0)
    for name in ("report.md", "report.json", "frames.npz"):
        assert (workdir / "eval" / name).is_file()
    assert list((workdir / "eval").glob("inliers_*.png"))

    assert report["methods"] == ["learned", "learned_sparse", "orb", "sift", "akaze"]
    text = (workdir / "eval" / "report.md").read_text()
    for association in ("ground_truth", "stage1"):
        results = report["results"][association]["all"]
        assert len(results) == len(report["pairs"]) >= 1
        for per_method in results.values():
            for method in report["methods"]:
                if method in report["unavailable"]:
                    assert method not in per_method
                else:
                    assert per_method[method]["frames"] > 0
        assert f"Association: {association}" in text
    for method in report["methods"]:
        assert f"| {method} |" in text

    # A second run reuses every stage; a changed stage config is refused, naming the field.
    capsys.readouterr()
    pipeline.run_main_job(config, workdir)
    assert capsys.readouterr().out.count("reusing") == 4
    config.evaluate.localization.min_inliers = 7
    with pytest.raises(pipeline.StageError, match=r"eval.*localization\.min_inliers"):
        pipeline.run_main_job(config, workdir)


def test_main_job_on_a_users_dataset_without_ground_truth(smoke, tmp_path):
    """`data_dir` in place of the world: no world stage, and an evaluation that reports what needs no
    ground truth (success, inliers, the stage-1 association) instead of raising."""
    import shutil

    workdir, _ = smoke
    data = tmp_path / "my_drives"
    shutil.copytree(workdir / "world", data, ignore=shutil.ignore_patterns(pipeline.MARKER, "poses_gt.txt"))
    config = run_config.get_config("smoke")
    config.data_dir = str(data)
    config.evaluate.methods, config.evaluate.num_pairs = ("learned",), 1  # the smoke job covers the others
    config.evaluate.tracking.window = config.evaluate.tracking.refit_frames = 0  # and tracking
    report = pipeline.run_main_job(config, tmp_path / "run")
    assert not (tmp_path / "run" / "world").exists()
    assert json.loads((tmp_path / "run" / "train" / checkpoints.CONFIG_FILE).read_text())["data_dir"] == str(data)
    assert report["ground_truth"] is False and report["associations"] == ["stage1"]
    assert any("no ground truth" in note for note in report["notes"])
    for per_method in report["results"]["stage1"]["all"].values():
        learned = per_method["learned"]
        assert learned["frames"] > 0 and learned["median_inliers"] is not None and learned["success_rate"] is not None
        assert learned["lateral_rmse_m"] is None and learned["share_lateral_below_identity"] is None
    text = (tmp_path / "run" / "eval" / "report.md").read_text()
    assert "Without ground truth" in text and "Association: ground_truth" not in text
    assert list((tmp_path / "run" / "eval").glob("inliers_stage1_*.png"))
    assert not list((tmp_path / "run" / "eval").glob("offsets_*.png"))
    # A folder that is not a dataset is named.
    config.data_dir = str(tmp_path / "nothing")
    with pytest.raises(pipeline.StageError, match=r"nothing/dataset.json: not found"):
        pipeline.run_main_job(config, tmp_path / "run2")


def test_the_information_weighted_refit_runs_the_tracked_evaluation_and_is_named(smoke):
    """`localization.match_information` on the smoke job's network, data and stage 1: the evaluation
    names the weighting in its notes, and its tracked learned successes stay on the track."""
    from selfsup_jax.data import load_dataset
    from selfsup_jax.evaluation import runner

    workdir, _ = smoke
    config = run_config.get_config("smoke").evaluate
    config.methods, config.num_pairs, config.plots = ("learned",), 1, False
    config.localization.match_information = True
    trained = checkpoints.load_learned(workdir / "train", "best")
    report, frames = runner.run_evaluation(config, load_dataset(workdir / "world"),
                                           {"learned": (trained.params, trained.config.model)},
                                           stage1_dir=workdir / "pairs", cache_root=workdir / "cache")
    assert any(note.startswith("refit weights:") for note in report["notes"])
    prefix = next(k for k in frames if k.startswith("ground_truth/") and k.endswith("/learned/success"))[:-len("/success")]
    tracked = frames[f"{prefix}/success"] & frames[f"{prefix}/tracked"]
    assert np.abs(frames[f"{prefix}/lateral"][tracked]).max(initial=0.0) < 0.5


def test_stage_with_missing_input_is_a_clear_error(tmp_path):
    config = run_config.get_config("smoke")
    workdir = tmp_path / "run"
    (workdir / "world").mkdir(parents=True)
    # A finished world stage whose dataset is gone: pairs must say what is missing and where.
    stage = pipeline.Stage("world", workdir / "world", config.world, (), lambda f: {})
    pipeline.run_stages([stage], log=lambda s: None)
    with pytest.raises(pipeline.StageError, match=r"world/dataset.json: missing dataset.*'pairs'"):
        pipeline.run_main_job(config, workdir)


class _Killed(BaseException):
    """Stands for kill -9: not an Exception, so no handler of the job catches it."""


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def _figures(report: dict, workdir) -> dict:
    """report.json without wall-clock times, with the work directory's path replaced."""
    text = json.dumps({k: v for k, v in report.items() if k != "timings_s"}, sort_keys=True)
    return json.loads(text.replace(str(workdir), "WORKDIR"))


def _frames(workdir) -> dict:
    with np.load(workdir / "eval" / "frames.npz") as frames:
        return {k: frames[k] for k in frames.files}


def _stale_lock(path, pid: int) -> None:
    """The lock file as a killed job leaves it: its holder's record, no process holding the lock."""
    path.write_text(json.dumps({"pid": pid, "host": os.uname().nodename, "started": "earlier",
                                "what": "run", "command": "killed"}) + "\n")


def test_interrupted_job_from_scratch_ends_with_the_same_report(smoke, tmp_path, monkeypatch, capsys):
    from selfsup_jax.evaluation import runner

    reference_dir, reference = smoke
    workdir = tmp_path / "run"
    config = run_config.get_config("smoke")
    dead = _dead_pid()

    def kill(*args, **kwargs):
        raise _Killed

    # 1. Killed during training: Orbax has written the last checkpoint, its extractor and checksums not.
    monkeypatch.setattr(checkpoints, "finish", kill)
    with pytest.raises(_Killed):
        pipeline.run_main_job(config, workdir)
    monkeypatch.undo()
    train = workdir / "train"
    assert not (train / pipeline.MARKER).exists() and not (workdir / "eval").exists()
    (last,) = [p for _, p in checkpoints.step_dirs(train)]
    assert not (last / checkpoints.EXTRACTOR_FILE).exists()
    # What kill -9 leaves besides: the locks' records, a metrics line cut short, Orbax's temporary folder.
    _stale_lock(workdir / ".lock", dead)
    _stale_lock(train / ".lock", dead)
    with open(train / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "split": "tra')
    (train / "checkpoints" / "3.orbax-checkpoint-tmp-1").mkdir()

    # 2. Started again: training resumes and finishes; killed as the evaluation starts.
    capsys.readouterr()
    monkeypatch.setattr(runner, "run_evaluation", kill)
    with pytest.raises(_Killed):
        pipeline.run_main_job(config, workdir)
    monkeypatch.undo()
    captured = capsys.readouterr()
    for stage in ("world", "pairs"):
        assert f"{stage}] reusing" in captured.out
    assert "train] running" in captured.out and "eval] running" in captured.out
    assert "taking over the lock" in captured.err
    assert f"resuming {train} from step {last.name}" in captured.out
    assert (train / pipeline.MARKER).is_file()
    assert (last / checkpoints.EXTRACTOR_FILE).is_file() and checkpoints.verify(last) is None
    assert not (train / "checkpoints" / "3.orbax-checkpoint-tmp-1").exists()
    # What a kill later in the evaluation leaves: a report moved into place but no marker (here a stale
    # one that must not be trusted), a half-written staging folder of another attempt, the lock's record.
    (workdir / "eval").mkdir()
    (workdir / "eval" / "report.json").write_text('{"results": "stale"}')
    leftover = workdir / f".eval.{dead}.abcd1234"
    leftover.mkdir()
    (leftover / "report.json").write_text('{"data": ')
    _stale_lock(workdir / ".lock", dead)

    # 3. Started again: only the evaluation runs.
    report = pipeline.run_main_job(config, workdir)
    captured = capsys.readouterr()
    for stage in ("world", "pairs", "train"):
        assert f"{stage}] reusing" in captured.out
    assert "eval] removing the unfinished" in captured.out and "eval] running" in captured.out
    assert not leftover.exists()
    # Determinism: a job from scratch gives the first job's report and per-frame results exactly.
    assert _figures(report, workdir) == _figures(reference, reference_dir)
    assert json.loads((workdir / "eval" / "report.json").read_text())["results"] == reference["results"]
    for name, values in _frames(reference_dir).items():
        np.testing.assert_array_equal(_frames(workdir)[name], values, err_msg=name)
    for name in ("pairs_train.csv", "pairs_val.csv"):
        assert (workdir / "pairs" / name).read_bytes() == (reference_dir / "pairs" / name).read_bytes()


def test_only_the_cut_stage_is_redone(tmp_path):
    """Stages a, b, c; b was killed mid-way (output folder, no marker): a is reused, b and c run."""
    runs = []

    def stage(name, inputs=()):
        def run(folder):
            runs.append(name)
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "out.txt").write_text(name)
            return {"name": name}
        return pipeline.Stage(name, tmp_path / name, {"name": name}, inputs, run)

    stages = [stage("a"), stage("b", ("a",)), stage("c", ("b",))]
    pipeline.run_stages(stages[:1], log=lambda s: None)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "partial.txt").write_text("half")
    runs.clear()
    pipeline.run_stages(stages, log=lambda s: None)
    assert runs == ["b", "c"]
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [pipeline.MARKER, "out.txt"]
    runs.clear()
    pipeline.run_stages(stages, log=lambda s: None)
    assert runs == []


def test_a_finished_stage_is_reused_under_new_switches_that_are_off(tmp_path):
    """A stage finished before its config gained fields: reused when each new field is off (False, 0,
    '', zeros), so the stage ran as asked; redone with a clear error when one is on or a value changed."""
    runs = []

    def stages(config):
        def run(name):
            def fn(folder):
                runs.append(name)
                folder.mkdir(parents=True, exist_ok=True)
                return {}
            return fn
        return [pipeline.Stage("a", tmp_path / "a", config, (), run("a")),
                pipeline.Stage("b", tmp_path / "b", {"x": 1}, ("a",), run("b"))]

    old = {"train": {"lr": 0.1}}
    pipeline.run_stages(stages(old), log=lambda s: None)
    runs.clear()
    logged = []
    new = {"train": {"lr": 0.1, "relight_shading": 0.0, "bounds": (0.0, 0.0), "teacher": "", "ema": False}}
    pipeline.run_stages(stages(new), log=logged.append)
    assert runs == []  # neither a nor the stage after it is redone
    assert any("predates" in line and "train.relight_shading" in line and "train.bounds" in line for line in logged)
    with pytest.raises(pipeline.StageError, match="train.relight_shading"):
        pipeline.run_stages(stages({"train": {"lr": 0.1, "relight_shading": 0.5}}), log=lambda s: None)
    with pytest.raises(pipeline.StageError, match="train.lr"):
        pipeline.run_stages(stages({"train": {"lr": 0.2, "relight_shading": 0.0}}), log=lambda s: None)


@pytest.mark.slow
def test_main_job_smoke_with_ablations(tmp_path):
    config = run_config.get_config("smoke")
    config.ablations = True
    report = pipeline.run_main_job(config, tmp_path / "run")
    assert report["methods"][:3] == ["learned", "learned_supervised_gt_pose", "learned_gt_pairs"]
    for name in ("supervised", "gt_pairs"):
        assert list((tmp_path / "run" / "ablations" / name / "checkpoints").glob("*/extractor.json"))
    assert (tmp_path / "run" / "ablations" / "gt_pairs_manifest" / "pairs_train.csv").is_file()
