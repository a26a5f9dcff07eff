"""The main job end to end on the tiny world (`experiments/configs/run.py:smoke`), then reuse and refusal."""

import json

import pytest

from experiments.configs import run as run_config
from selfsup_jax.localization import main_job


def test_main_job_smoke(tmp_path, capsys):
    workdir = tmp_path / "run"
    config = run_config.get_config("smoke")
    report = main_job.run_main_job(config, workdir)

    for stage in ("world", "pairs", "train", "eval"):
        marker = json.loads((workdir / stage / main_job.MARKER).read_text())
        assert marker["stage"] == stage
    assert (workdir / "world" / "dataset.json").is_file()
    for name in ("pairs_train.csv", "pairs_val.csv", "correspondences.npz"):
        assert (workdir / "pairs" / name).is_file()
    checkpoint = report["checkpoints"]["learned"]
    assert checkpoint.startswith(str(workdir / "train" / "checkpoints"))
    assert list((workdir / "train" / "checkpoints").glob("*/extractor.npz"))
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
    main_job.run_main_job(config, workdir)
    assert capsys.readouterr().out.count("reusing") == 4
    config.evaluate.localization.min_inliers = 7
    with pytest.raises(main_job.StageError, match=r"eval.*localization\.min_inliers"):
        main_job.run_main_job(config, workdir)


def test_stage_with_missing_input_is_a_clear_error(tmp_path):
    config = run_config.get_config("smoke")
    workdir = tmp_path / "run"
    (workdir / "world").mkdir(parents=True)
    # A finished world stage whose dataset is gone: pairs must say what is missing and where.
    stage = main_job.Stage("world", workdir / "world", config.world, (), lambda f: {})
    main_job.run_stages([stage], log=lambda s: None)
    with pytest.raises(main_job.StageError, match=r"world/dataset.json: missing dataset.*'pairs'"):
        main_job.run_main_job(config, workdir)


@pytest.mark.slow
def test_main_job_smoke_with_ablations(tmp_path):
    config = run_config.get_config("smoke")
    config.ablations = True
    report = main_job.run_main_job(config, tmp_path / "run")
    assert report["methods"][:3] == ["learned", "learned_supervised_gt_pose", "learned_gt_pairs"]
    for name in ("supervised", "gt_pairs"):
        assert list((tmp_path / "run" / "ablations" / name / "checkpoints").glob("*/extractor.npz"))
    assert (tmp_path / "run" / "ablations" / "gt_pairs_manifest" / "pairs_train.csv").is_file()
