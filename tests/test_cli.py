"""The commands' answer to the project's own errors: one line `error: ...`, exit status 1, no traceback."""

import os
import pathlib
import subprocess
import sys

import pytest

from selfsup_jax import atomic, cli, locking
from selfsup_jax.data.experience import DataError
from selfsup_jax.training.checkpoints import CheckpointError

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("error, line", [
    (DataError("a/times.txt: line 3\n  is not a number"), "error: a/times.txt: line 3 is not a number"),
    (atomic.WriteError("out/report.json", OSError(28, "No space left on device"), True),
     "error: out/report.json: could not be written (No space left on device); the previous version is kept"),
    (CheckpointError("damaged checkpoint: step 3 (w/checkpoints/3): …"),
     "error: damaged checkpoint: step 3 (w/checkpoints/3): …"),
    (locking.WorkdirInUse("w: in use by another run"), "error: w: in use by another run"),
    (locking.LockUnavailable(37, "w/.lock: cannot be locked"), "error: w/.lock: cannot be locked"),
])
def test_the_projects_errors_end_the_command_with_one_line(error, line):
    with pytest.raises(SystemExit) as exit_:
        with cli.user_errors():
            raise error
    assert exit_.value.code == line  # SystemExit with a message: printed on stderr, exit status 1
    assert exit_.value.__cause__ is None and exit_.value.__suppress_context__


@pytest.mark.parametrize("error", [KeyError("params"), ValueError("shapes differ"), OSError(5, "I/O")])
def test_other_errors_keep_their_traceback(error):
    with pytest.raises(type(error)):
        with cli.user_errors():
            raise error


def _command(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)


def test_commands_print_one_error_line_and_exit_with_status_1(tmp_path):
    missing = tmp_path / "no_data"
    marker = tmp_path / "job" / "world" / "DONE.json"
    marker.parent.mkdir(parents=True)
    marker.write_bytes(b"\xff{")  # a damaged completion marker: StageError
    cases = [
        (("experiments.evaluate", f"--data={missing}", f"--out={tmp_path / 'eval'}"), f"error: {missing}"),
        (("experiments.build_pairs", f"--data={missing}", f"--out={tmp_path / 'pairs'}"), f"error: {missing}"),
        (("experiments.run", f"--workdir={tmp_path / 'job'}", "--config=experiments/configs/run.py:smoke"),
         f"error: {marker}: corrupt completion marker"),
    ]
    for args, start in cases:
        result = _command(*args)
        assert result.returncode == 1, (args, result.stderr[-2000:])
        assert "Traceback" not in result.stderr, args
        assert result.stderr.strip().splitlines()[-1].startswith(start), (args, result.stderr[-2000:])
