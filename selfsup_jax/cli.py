"""What the commands (`experiments/*.py`) show for the project's own errors: one line, exit status 1.

    def main(argv):
        with cli.user_errors():
            ...

Inside the block, an error the project raises to tell the user what is wrong and what to do (a
damaged input file, an output that could not be written, a damaged checkpoint, a work directory in
use, ...) ends the command with `error: MESSAGE` on stderr and exit status 1 instead of a traceback;
its message already names the file and the remedy. Any other exception (a bug) propagates with its
traceback.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

# (module, class) of every user-facing error. A class is looked up only in modules already imported:
# an error of a module that was never imported cannot have been raised, and the commands need not
# import every part of the project to report the errors of the parts they use.
USER_ERRORS = (
    ("selfsup_jax.data.experience", "DataError"),
    ("selfsup_jax.data.calibration", "CalibrationError"),
    ("selfsup_jax.atomic", "WriteError"),
    ("selfsup_jax.locking", "WorkdirInUse"),
    ("selfsup_jax.locking", "LockUnavailable"),
    ("selfsup_jax.training.checkpoints", "CheckpointError"),
    ("selfsup_jax.pipeline", "StageError"),
    ("selfsup_jax.evaluation.errors", "EvaluationError"),
)


def user_error_types() -> tuple[type[BaseException], ...]:
    """The classes of USER_ERRORS whose modules are imported."""
    return tuple(getattr(sys.modules[module], name) for module, name in USER_ERRORS
                 if module in sys.modules and hasattr(sys.modules[module], name))


def one_line(error: BaseException) -> str:
    """`error: MESSAGE`, the message's line breaks turned into spaces."""
    return "error: " + " ".join(line.strip() for line in str(error).splitlines() if line.strip())


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turns a user-facing error inside the block into SystemExit('error: ...') (exit status 1)."""
    try:
        yield
    except Exception as e:  # noqa: BLE001 (only the project's user-facing errors are turned into a line)
        if isinstance(e, user_error_types()):
            raise SystemExit(one_line(e)) from None
        raise
