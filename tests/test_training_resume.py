"""A training run killed with SIGKILL and restarted ends exactly like an uninterrupted one, and a run
whose latest checkpoint was damaged afterwards resumes from the previous one and ends the same.

The runs are real `python -m experiments.train` processes with the tiny config on a small dataset
that has no ground-truth poses (so the self-supervised path runs without them). They share a
persistent compilation cache, so only the first one compiles.
"""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from selfsup_jax.training import checkpoints
from selfsup_jax.training.train import TIME_KEY, MetricsLog
from training_data import write_plane_dataset

REPO = pathlib.Path(__file__).resolve().parents[1]
NUM_STEPS = 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    data = root / "plane"
    write_plane_dataset(data, num_experiences=2, num_frames=4, height=32, width=64, disparity=6,
                        with_ground_truth=False)
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(root / "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return root, data, env


def _command(workdir, data, cache):
    return [sys.executable, "-m", "experiments.train", "--config=experiments/configs/tiny.py",
            f"--workdir={workdir}", f"--config.data_dir={data}", f"--config.pairs_dir={data}",
            f"--config.cache_dir={cache}", f"--config.num_steps={NUM_STEPS}", "--config.train.lr=3e-3",
            "--config.train.checkpoint_every=2", "--config.train.eval_every=4", "--config.train.log_every=1"]


def _finished_steps(workdir: pathlib.Path) -> list[int]:
    folder = workdir / checkpoints.CHECKPOINT_DIR
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() else []


def _lines(workdir):
    return [{k: v for k, v in r.items() if k != TIME_KEY} for r in MetricsLog(workdir / "metrics.jsonl").read()]


def _uninterrupted(root, data, env) -> pathlib.Path:
    """The reference run (made once per module)."""
    straight = root / "straight"
    if not (straight / "val_inliers.png").is_file():  # the curves are written after the last step
        subprocess.run(_command(straight, data, root / "cache"), cwd=REPO, env=env, check=True,
                       capture_output=True)
    return straight


def test_killed_and_restarted_run_matches_uninterrupted_run(setup):
    root, data, env = setup
    cache = root / "cache"
    straight, killed = _uninterrupted(root, data, env), root / "killed"

    process = subprocess.Popen(_command(killed, data, cache), cwd=REPO, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while not _finished_steps(killed) and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert process.poll() is None, "the run ended before it could be killed after a checkpoint"
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    finally:
        if process.poll() is None:
            process.kill()
    reached = _finished_steps(killed)
    assert reached and max(reached) < NUM_STEPS
    cut = _lines(killed)
    assert max(r["step"] for r in cut) < NUM_STEPS

    resumed = subprocess.run(_command(killed, data, cache), cwd=REPO, env=env, check=True,
                             capture_output=True, text=True)
    assert "resuming" in resumed.stdout
    # The killed run's lock file was left behind; it did not block the resume.
    assert "taking over the lock left by an earlier run" in resumed.stderr

    reference = _lines(straight)
    assert [r["step"] for r in reference if r["split"] == "train"] == list(range(1, NUM_STEPS + 1))
    assert [r["step"] for r in reference if r["split"] == "val"] == [0, 4, 8]
    assert _lines(killed) == reference
    a = checkpoints.load_trained(straight, "latest")
    b = checkpoints.load_trained(killed, "latest")
    assert a.step == b.step == NUM_STEPS
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-7)
    assert json.loads((killed / checkpoints.CONFIG_FILE).read_text())["model"]["width"] == a.config.model.width


def test_damaged_latest_checkpoint_resumes_from_the_previous_one(setup):
    """The report of issue 17: one data file of the latest checkpoint cut to 200 bytes, then resume."""
    root, data, env = setup
    cache = root / "cache"
    straight, damaged = _uninterrupted(root, data, env), root / "damaged"
    shutil.copytree(straight, damaged)  # a finished run, then one file of its latest checkpoint is cut
    latest = damaged / checkpoints.CHECKPOINT_DIR / str(NUM_STEPS)
    assert _finished_steps(damaged)[-2:] == [NUM_STEPS - 2, NUM_STEPS]  # the two latest are kept
    biggest = max((p for p in (latest / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    biggest.write_bytes(biggest.read_bytes()[:200])

    again = subprocess.run(_command(damaged, data, cache), cwd=REPO, env=env, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"checkpoint step {NUM_STEPS} ({latest}) cannot be used" in again.stderr
    assert "200 bytes" in again.stderr
    assert f"resuming {damaged} from step {NUM_STEPS - 2}" in again.stdout
    assert (damaged / checkpoints.CORRUPT_DIR / str(NUM_STEPS)).is_dir()
    # Steps NUM_STEPS-1 and NUM_STEPS were trained again: the log has each step once, as without damage.
    assert _lines(damaged) == _lines(straight)
    a = checkpoints.load_trained(straight, "latest")
    b = checkpoints.load_trained(damaged, "latest")
    assert b.step == NUM_STEPS
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-7)
    # The exported extractor next to the checkpoint holds that checkpoint's parameters.
    with np.load(b.path / "extractor_weights.npz") as artifact:
        stored = {k: artifact[k] for k in artifact.files}
    expected = jax.tree_util.tree_flatten_with_path(b.params)[0]
    assert len(stored) == len(expected)
    for key_path, leaf in expected:
        np.testing.assert_array_equal(stored["/".join(k.key for k in key_path)], np.asarray(leaf))
    assert checkpoints.verify(b.path) is None
