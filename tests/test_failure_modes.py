"""What is kept when things go wrong: damaged checkpoints and cache entries, full disks, a second run.

Each test damages real files the way a crash, a full disk or an interrupted copy leaves them, and
compares what the code then does with an expectation built independently of it (values saved by the
test, a fresh computation, the bytes on disk before the failure).
"""

import builtins
import errno
import io
import json
import os
import pathlib
import resource
import signal
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from selfsup_jax import atomic, locking
from selfsup_jax.data import DisparityCache, DisparityParams, StereoCalibration, compute_disparity
from selfsup_jax.data import experience as experience_module
from selfsup_jax.data.experience import Experience, write_image
from selfsup_jax.data.pairs import Pairs, read_pairs, write_pairs
from selfsup_jax.evaluation import report as report_lib
from selfsup_jax.extractor import export
from selfsup_jax.odometry.stereo_vo import estimate_odometry
from selfsup_jax.training import checkpoints
from selfsup_jax.training.train import MetricsLog
from training_data import tiny_config

REPO = pathlib.Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# One run per work directory


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_second_run_is_refused_and_a_killed_runs_lock_blocks_nothing(tmp_path):
    workdir = tmp_path / "work"
    with locking.WorkdirLock(workdir, "train"):
        with pytest.raises(locking.WorkdirInUse, match=rf"{workdir}: in use .*pid {os.getpid()}.*train"):
            locking.WorkdirLock(workdir, "train").acquire()
    assert not (workdir / locking.LOCK_FILE).exists()  # a run that ends normally leaves no lock file
    # A real process holds the lock and is killed with SIGKILL: no clean-up runs, the file stays.
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from selfsup_jax.locking import WorkdirLock; "
         f"WorkdirLock({str(workdir)!r}, 'run').acquire(); print('held', flush=True); time.sleep(600)"],
        cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(locking.WorkdirInUse, match=rf"pid {holder.pid}.*running run"):
            locking.WorkdirLock(workdir, "train").acquire()
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
        holder.stdout.close()
    assert json.loads((workdir / locking.LOCK_FILE).read_text())["pid"] == holder.pid  # the stale file
    with locking.WorkdirLock(workdir, "train") as lock:
        assert lock.previous_holder["pid"] == holder.pid


@pytest.mark.parametrize("code", [errno.ENOLCK, errno.ENOTSUP])
def test_a_file_system_without_locks_is_named_with_a_remedy(tmp_path, monkeypatch, code):
    def flock(fd, operation):  # what flock gives on NFS without a lock service, or on a FUSE mount
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(locking.fcntl, "flock", flock)
    lock = locking.WorkdirLock(tmp_path / "work", "train")
    with pytest.raises(OSError) as failure:
        lock.acquire()
    message = str(failure.value)
    assert message.startswith(f"{tmp_path / 'work' / locking.LOCK_FILE}: cannot be locked ({os.strerror(code)})")
    assert "use a work directory on a local disk" in message
    assert isinstance(failure.value, locking.LockUnavailable) and failure.value.errno == code and not lock.held


def test_train_run_and_build_pairs_refuse_a_work_directory_in_use(tmp_path):
    from experiments.configs import pairs as pairs_config
    from experiments.configs import run as run_config
    from selfsup_jax.pipeline import run_main_job
    from selfsup_jax.place_recognition.pipeline import build_pairs
    from selfsup_jax.training.train import train_and_evaluate

    with locking.WorkdirLock(tmp_path / "train"):
        with pytest.raises(locking.WorkdirInUse, match="train: in use"):
            train_and_evaluate(tiny_config(), tmp_path / "train")
    with locking.WorkdirLock(tmp_path / "job"):
        with pytest.raises(locking.WorkdirInUse, match="job: in use"):
            run_main_job(run_config.get_config("smoke"), tmp_path / "job")
    with locking.WorkdirLock(tmp_path / "pairs", inside=False):
        with pytest.raises(locking.WorkdirInUse, match="pairs: in use"):
            build_pairs(pairs_config.get_config("tiny"), tmp_path / "no_data", tmp_path / "pairs")
    assert not (tmp_path / "train" / "metrics.jsonl").exists() and not (tmp_path / "pairs").exists()


# --------------------------------------------------------------------------------------------------
# Checkpoints


def _state(step: int) -> dict:
    return {"w": jnp.full((64, 64), float(step), jnp.float32), "b": jnp.arange(8, dtype=jnp.float32) * step,
            "step": jnp.asarray(step, jnp.int32)}


def _largest_file(step_dir: pathlib.Path) -> pathlib.Path:
    return max((p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_resume_skips_damaged_checkpoints_and_reports_them(tmp_path):
    manager = checkpoints.checkpoint_manager(tmp_path)
    for step in range(1, 6):
        checkpoints.save(manager, step, _state(step), {checkpoints.BEST_METRIC: 10.0} if step == 2 else None)
        checkpoints.write_checksums(tmp_path / "checkpoints" / str(step))
    manager.close()
    # The two latest and the best (validated) one are kept.
    assert [s for s, _ in checkpoints.step_dirs(tmp_path)] == [2, 4, 5]

    target = _state(0)
    folder = tmp_path / "checkpoints"
    _largest_file(folder / "5").write_bytes(_largest_file(folder / "5").read_bytes()[:200])  # truncated copy
    data = bytearray(_largest_file(folder / "4").read_bytes())
    data[len(data) // 2] ^= 0x01  # one changed byte: Orbax alone would restore it silently
    _largest_file(folder / "4").write_bytes(bytes(data))
    messages = []
    step, state = checkpoints.restore_latest(tmp_path, target, warn=messages.append)
    assert step == 2
    for key, value in _state(2).items():
        np.testing.assert_array_equal(np.asarray(state[key]), np.asarray(value))
    text = "\n".join(messages)
    assert f"checkpoint step 5 ({folder / '5'}) cannot be used" in text and "has 200 bytes" in text
    assert f"checkpoint step 4 ({folder / '4'}) cannot be used" in text and "checksum" in text
    assert "resuming from step 2" in text
    assert [s for s, _ in checkpoints.step_dirs(tmp_path)] == [2]
    assert sorted(p.name for p in (tmp_path / checkpoints.CORRUPT_DIR).iterdir()) == ["4", "5"]

    # A manager on the folder now sees only the good checkpoint; new saves of steps 4, 5 work.
    manager = checkpoints.checkpoint_manager(tmp_path)
    assert manager.all_steps() == [2]
    checkpoints.save(manager, 4, _state(4))
    manager.close()


def test_checkpoint_without_checksums_is_tested_by_restoring_it(tmp_path):
    manager = checkpoints.checkpoint_manager(tmp_path)
    for step in (1, 2):
        checkpoints.save(manager, step, _state(step))
    manager.close()  # no CHECKSUMS.json: as if killed right after Orbax finished
    last = tmp_path / "checkpoints" / "2"
    _largest_file(last).write_bytes(b"")
    messages = []
    step, state = checkpoints.restore_latest(tmp_path, _state(0), warn=messages.append)
    assert step == 1 and float(state["w"][0, 0]) == 1.0
    assert "checkpoint step 2" in messages[0] and "restoring it failed" in messages[0]


def test_no_intact_checkpoint_is_an_error_naming_the_steps(tmp_path):
    manager = checkpoints.checkpoint_manager(tmp_path)
    for step in (3, 6):
        checkpoints.save(manager, step, _state(step))
        checkpoints.write_checksums(tmp_path / "checkpoints" / str(step))
    manager.close()
    for step in (3, 6):
        _largest_file(tmp_path / "checkpoints" / str(step)).write_bytes(b"\0" * 200)
    with pytest.raises(checkpoints.CheckpointError, match=r"no checkpoint can be restored \(tried steps 6, 3\)"):
        checkpoints.restore_latest(tmp_path, _state(0), warn=lambda m: None)
    # Nothing is moved when nothing could be used: the user decides.
    assert [s for s, _ in checkpoints.step_dirs(tmp_path)] == [3, 6]
    assert not (tmp_path / checkpoints.CORRUPT_DIR).exists()


def test_temporaries_in_a_checkpoint_folder_are_not_recorded(tmp_path):
    """A writer killed while writing CHECKSUMS.json (or the extractor) leaves its temporary in the
    checkpoint folder; recording it would make the good checkpoint 'damaged' once the temporary goes."""
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, _state(1))
    manager.close()
    step_dir = tmp_path / "checkpoints" / "1"
    files = sorted(p.relative_to(step_dir).as_posix() for p in step_dir.rglob("*") if p.is_file())
    stale = step_dir / f".{checkpoints.CHECKSUM_FILE}.{_dead_pid()}.abcd1234.tmp"
    stale.write_text('{"files": {')  # cut by the kill
    live = step_dir / f".{checkpoints.EXTRACTOR_FILE}.{os.getpid()}.wxyz5678.tmp.npz"  # a live writer's
    live.write_bytes(b"partial")
    checkpoints.write_checksums(step_dir)
    record = json.loads((step_dir / checkpoints.CHECKSUM_FILE).read_text())
    assert sorted(record["files"]) == files
    assert not stale.exists() and live.exists()  # the dead writer's removed, the live one's left alone
    live.unlink()  # the live writer finishes
    assert checkpoints.verify(step_dir) is None
    # A record that names a temporary (as an earlier version wrote them) does not condemn the checkpoint.
    record["files"][stale.name] = {"size": 11, "blake2b": "0" * 32}
    (step_dir / checkpoints.CHECKSUM_FILE).write_text(json.dumps(record))
    messages = []
    step, state = checkpoints.restore_latest(tmp_path, _state(0), warn=messages.append)
    assert step == 1 and float(state["w"][0, 0]) == 1.0 and messages == []
    assert not (tmp_path / checkpoints.CORRUPT_DIR).exists()


def test_unreadable_checksums_make_a_checkpoint_unusable_not_a_crash(tmp_path, monkeypatch):
    manager = checkpoints.checkpoint_manager(tmp_path)
    for step in (1, 2):
        checkpoints.save(manager, step, _state(step))
        checkpoints.write_checksums(tmp_path / "checkpoints" / str(step))
    manager.close()
    broken = tmp_path / "checkpoints" / "2" / checkpoints.CHECKSUM_FILE
    real_read_text = pathlib.Path.read_text

    def read_text(self, *args, **kwargs):  # a disk error on one file
        if self == broken:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(self))
        return real_read_text(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "read_text", read_text)
    messages = []
    step, state = checkpoints.restore_latest(tmp_path, _state(0), warn=messages.append)
    assert step == 1 and float(state["w"][0, 0]) == 1.0
    assert messages[0].startswith(f"checkpoint step 2 ({broken.parent}) cannot be used: its CHECKSUMS.json "
                                  f"cannot be read ({os.strerror(errno.EIO)})")


def test_only_storage_errors_of_a_save_are_write_errors(tmp_path, monkeypatch):
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, _state(1))
    folder = tmp_path / "checkpoints"

    def failing(error):
        def save(step, *args, **kwargs):
            (folder / f"{step}.orbax-checkpoint-tmp-7").mkdir()  # what Orbax leaves of a failed save
            raise error
        return save

    monkeypatch.setattr(manager, "save", failing(TypeError("unsupported leaf type")))
    with pytest.raises(TypeError, match="unsupported leaf type"):  # a bug: raised as it is
        checkpoints.save(manager, 2, _state(2))
    assert sorted(p.name for p in folder.iterdir()) == ["1"]
    tensorstore = ValueError('OUT_OF_RANGE: Error writing "w/0.0": Failed to write 512 bytes to file 12: '
                             "No space left on device [os_error_code='28']")
    monkeypatch.setattr(manager, "save", failing(tensorstore))
    with pytest.raises(atomic.WriteError) as failure:
        checkpoints.save(manager, 2, _state(2))
    assert failure.value.errno == errno.ENOSPC
    message = str(failure.value)
    assert message.startswith(f"{folder / '2'}: could not be written (ValueError: OUT_OF_RANGE")
    assert "No space left on device" in message and "the earlier checkpoint (step 1) is kept" in message
    assert sorted(p.name for p in folder.iterdir()) == ["1"]
    monkeypatch.undo()
    manager.close()


def _trained_workdir(workdir: pathlib.Path) -> dict:
    """A training work directory with checkpoints 1 (best), 2 (validated) and 3 (latest), each with
    its checksums, as the training leaves them. Returns each step's parameters."""
    import jax

    from selfsup_jax.training.state import create_state

    config = tiny_config()
    state = create_state(config, jax.random.key(0))[0]
    manager = checkpoints.checkpoint_manager(workdir)
    params = {}
    for step, metric in ((1, 5.0), (2, 1.0), (3, None)):
        saved = state.replace(params=jax.tree.map(lambda x: x + float(step), state.params))
        checkpoints.save(manager, step, saved, None if metric is None else {checkpoints.BEST_METRIC: metric})
        checkpoints.write_checksums(workdir / "checkpoints" / str(step))
        params[step] = jax.device_get(saved.params)
    manager.close()
    checkpoints.write_config(workdir, config)
    return params


def test_loading_a_checkpoint_checks_only_that_checkpoint(tmp_path, monkeypatch):
    import jax

    params = _trained_workdir(tmp_path)
    folder = tmp_path / "checkpoints"
    assert [s for s, _ in checkpoints.step_dirs(tmp_path)] == [1, 2, 3]
    latest = _largest_file(folder / "3")
    good = latest.read_bytes()
    changed = bytearray(good)
    changed[len(changed) // 2] ^= 0x01
    latest.write_bytes(bytes(changed))
    hashed = []
    real_record = atomic.file_record
    monkeypatch.setattr(atomic, "file_record", lambda path: hashed.append(path) or real_record(path))

    best = checkpoints.load_trained(tmp_path, "best")  # the damaged latest one is not asked for
    assert best.step == 1 and best.path == folder / "1"
    for x, y in zip(jax.tree.leaves(best.params), jax.tree.leaves(params[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)
    assert hashed and all(folder / "1" in p.parents for p in hashed)  # no other checkpoint is read
    with pytest.raises(checkpoints.CheckpointError,
                       match=rf"damaged checkpoint: step 3 \({folder / '3'}\): state/.* does not match its "
                             rf"checksum.*Resume the training once") as failure:
        checkpoints.load_trained(tmp_path, "latest")
    assert "step 1" not in str(failure.value) and "step 2" not in str(failure.value)

    # Step 2's metrics unreadable: the latest one still loads; which one is best cannot be told.
    latest.write_bytes(good)
    (folder / "2" / "metrics" / "metrics").write_bytes(b"\xff{")
    assert checkpoints.load_trained(tmp_path, "latest").step == 3
    with pytest.raises(checkpoints.CheckpointError,
                       match=rf"best cannot be told: step 2 \({folder / '2'}\): metrics/metrics is unreadable"):
        checkpoints.load_trained(tmp_path, "best")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoints", "config.json"]  # nothing moved


def test_failed_checkpoint_save_leaves_no_partial_folder(tmp_path):
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, _state(1))
    checkpoints.write_checksums(tmp_path / "checkpoints" / "1")
    before = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    # A real write failure inside TensorStore: no file may grow beyond 4 kB (EFBIG, as a full disk).
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, limits[1]))
    try:
        with pytest.raises(atomic.WriteError) as failure:
            noise = np.random.default_rng(0).random((256, 256)).astype(np.float32)  # incompressible
            checkpoints.save(manager, 2, {**_state(2), "w": jnp.asarray(noise)})
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
        signal.signal(signal.SIGXFSZ, handler)
    message = str(failure.value)
    assert str(tmp_path / "checkpoints" / "2") in message and "checkpoint (step 1) is kept" in message
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == before
    assert checkpoints.verify(tmp_path / "checkpoints" / "1") is None
    manager.close()


def _tiny_extractor_inputs():
    import jax

    from experiments.configs import paper
    from selfsup_jax.extractor import inference

    config = paper.get_config().model
    config.update(width=1 / 16, image_height=32, image_width=64)
    shapes = jax.eval_shape(inference.build_model(config).init, jax.random.key(0),
                            jnp.zeros((1, 32, 64, 3)))["params"]
    return config, shapes


def test_missing_or_damaged_extractor_is_written_again_from_the_checkpoint(tmp_path):
    import jax

    config, shapes = _tiny_extractor_inputs()
    params = jax.tree.map(lambda x: np.full(x.shape, 0.5, x.dtype), shapes)
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, _state(1))
    manager.close()
    step_dir = tmp_path / "checkpoints" / "1"
    extractor = step_dir / checkpoints.EXTRACTOR_FILE
    checkpoints.finish(step_dir, params, config)  # as after a save
    assert (step_dir / checkpoints.CHECKSUM_FILE).is_file() and checkpoints.extractor_intact(step_dir)
    files = export.artifact_paths(extractor)

    def contents():
        with np.load(files.weights) as artifact:
            return {k: artifact[k] for k in artifact.files}, json.loads(extractor.read_text())["model_config"]

    written = contents()
    assert written[0] and all(np.all(v == 0.5) for v in written[0].values())
    damages = [lambda f=f: f.write_bytes(f.read_bytes()[:1000]) for f in files] + [f.unlink for f in files]
    for damage in damages:
        damage()
        assert not checkpoints.extractor_intact(step_dir)
        checkpoints.finish(step_dir, params, config)
        assert checkpoints.extractor_intact(step_dir) and checkpoints.verify(step_dir) is None
        again = contents()  # the same parameters and model config
        assert again[0].keys() == written[0].keys() and again[1] == written[1]
        assert [k for k in written[0] if not np.array_equal(again[0][k], written[0][k])] == []


def test_evaluation_writes_a_missing_extractor_but_never_checksums(tmp_path):
    import jax
    import ml_collections

    config, shapes = _tiny_extractor_inputs()
    params = jax.tree.map(lambda x: np.full(x.shape, 0.25, x.dtype), shapes)
    manager = checkpoints.checkpoint_manager(tmp_path)
    checkpoints.save(manager, 1, _state(1))
    manager.close()  # killed before the training wrote the extractor and checksums
    step_dir = tmp_path / "checkpoints" / "1"
    trained = checkpoints.Trained(params, ml_collections.ConfigDict({"model": config.to_dict()}), 1, step_dir)

    extractor = checkpoints.export_next_to(trained)
    assert extractor == step_dir / checkpoints.EXTRACTOR_FILE and checkpoints.extractor_intact(step_dir)
    assert not (step_dir / checkpoints.CHECKSUM_FILE).exists()  # unverified: the training's to record
    written = extractor.stat()
    checkpoints.export_next_to(trained)  # intact: nothing is written
    assert (extractor.stat().st_ino, extractor.stat().st_mtime_ns) == (written.st_ino, written.st_mtime_ns)

    # With the training's record: a damaged extractor is written again, the record is left as it is.
    checkpoints.finish(step_dir, params, config)
    record = (step_dir / checkpoints.CHECKSUM_FILE).read_bytes()
    weights = export.artifact_paths(extractor).weights
    weights.write_bytes(weights.read_bytes()[:1000])
    assert not checkpoints.extractor_intact(step_dir)
    checkpoints.export_next_to(trained)
    assert export.check_files(extractor) is None
    with np.load(weights) as artifact:
        assert artifact.files and all(np.all(artifact[k] == 0.25) for k in artifact.files)
    assert (step_dir / checkpoints.CHECKSUM_FILE).read_bytes() == record


# --------------------------------------------------------------------------------------------------
# Caches


def _pair(seed: int = 0, height: int = 24, width: int = 48):
    rng = np.random.default_rng(seed)
    right = rng.integers(0, 256, (height, width + 8, 3), dtype=np.uint8)
    return np.ascontiguousarray(right[:, :width]), np.ascontiguousarray(right[:, 6:width + 6])


def _bare_npy(array: np.ndarray) -> bytes:
    """An .npy file's bytes: np.load gives an array, not an archive."""
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _garbled_zip_directory(data: bytes) -> bytes:
    """The archive with an unknown compression method in its first central directory entry: zipfile
    raises NotImplementedError when the member is opened."""
    start = data.index(b"PK\x01\x02")
    return data[:start + 10] + (99).to_bytes(2, "little") + data[start + 12:]


def test_corrupt_disparity_entries_are_removed_and_recomputed(tmp_path, capsys, monkeypatch):
    left, right = _pair()
    params = DisparityParams(num_disparities=16)
    expected = compute_disparity(left, right, params)
    cache = DisparityCache(tmp_path, params=params)
    cache.get(left, right)
    path = cache.path(cache.key(left, right))
    good = path.read_bytes()
    with np.load(path) as entry:
        digest = entry["digest"]
    damaged = {
        "truncated": good[:len(good) // 2],
        "empty": b"",
        # A well-formed entry whose values are not what was computed (stale digest).
        "wrong values": None,
        "bare .npy": _bare_npy(expected),
        "garbled zip directory": _garbled_zip_directory(good),
    }
    for name, data in damaged.items():
        if data is None:
            np.savez(path, disparity=np.zeros_like(expected), digest=digest)
        else:
            path.write_bytes(data)
        got = cache.get(left, right)
        np.testing.assert_array_equal(got, expected)
        assert f"{path}: corrupt disparity cache entry" in capsys.readouterr().err, name
        assert path.read_bytes() == good, name  # rewritten whole
    assert (cache.discarded, cache.computes, cache.hits) == (5, 6, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]

    # An entry that cannot be removed (a permission problem) is recomputed all the same, and replaced.
    path.write_bytes(b"")
    real_unlink = pathlib.Path.unlink

    def unlink(self, *args, **kwargs):
        if self == path:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_unlink(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "unlink", unlink)
    np.testing.assert_array_equal(cache.get(left, right), expected)
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert f"{path}: corrupt disparity cache entry (unreadable (EOFError" in err
    assert f"could not be removed ({os.strerror(errno.EACCES)}), recomputing" in err
    assert path.read_bytes() == good


def _constant_experience(root: pathlib.Path, n: int = 4, size=(48, 64)) -> Experience:
    """Frames without texture: VO falls back to the identity for every step (as in test_odometry)."""
    calib = StereoCalibration(fu=40.0, fv=40.0, cu=31.5, cv=23.5, baseline=0.24, width=size[1], height=size[0])
    lefts, rights = [], []
    for k in range(n):
        for paths, side in ((lefts, "l"), (rights, "r")):
            path = root / f"{side}{k}.png"
            write_image(path, np.full(size + (3,), 128, np.uint8))
            paths.append(path)
    return Experience("flat", calib, lefts, rights, np.arange(n, dtype=float))


def test_corrupt_vo_cache_entries_are_removed_and_recomputed(tmp_path, capsys):
    experience = _constant_experience(tmp_path)
    cache = DisparityCache(tmp_path / "cache")
    options = dict(progress=False, max_features=400, num_hypotheses=128)  # test_odometry's: compiled once
    identity = np.tile(np.eye(4), (3, 1, 1))
    vo, info = estimate_odometry(experience, cache, **options)
    assert not info["cached"]
    np.testing.assert_array_equal(vo, identity)
    (entry,) = (tmp_path / "cache" / "vo").iterdir()
    good = entry.read_bytes()
    start = good.find(identity.tobytes())
    assert start > 0  # np.savez stores the array's bytes as they are
    changed = bytearray(good)
    changed[start + 8 * 3 + 7] ^= 0x40  # the first step's x translation becomes 2 m, inside the zip member
    for name, data in (("truncated", good[:len(good) - 100]), ("changed byte", bytes(changed)),
                       ("bare .npy", _bare_npy(identity)), ("garbled zip directory", _garbled_zip_directory(good))):
        entry.write_bytes(data)
        again, info_again = estimate_odometry(experience, cache, **options)
        assert not info_again["cached"], name
        np.testing.assert_array_equal(again, identity)
        assert f"{entry}: corrupt VO cache entry" in capsys.readouterr().err, name
        assert estimate_odometry(experience, cache, **options)[1]["cached"]


# --------------------------------------------------------------------------------------------------
# A full disk


class _DiskFull:
    """Inside the `with` block, files opened for writing under ROOT fail with ENOSPC once `budget`
    bytes have been written in all.

    Writes up to the budget land on disk, as on a real disk that fills up, so a writer that does not
    clean up leaves a partial file.
    """

    def __init__(self, root: pathlib.Path, budget: int):
        self.root, self.budget = str(root), budget
        self.real_open = io.open
        self._patch = pytest.MonkeyPatch()

    def __enter__(self):
        self._patch.setattr(builtins, "open", self.open)
        self._patch.setattr(io, "open", self.open)
        return self

    def __exit__(self, *exc):
        self._patch.undo()

    def open(self, file, mode="r", *args, **kwargs):
        f = self.real_open(file, mode, *args, **kwargs)
        if isinstance(file, (str, os.PathLike)) and os.fspath(file).startswith(self.root) \
                and any(c in mode for c in "wax+"):
            return _Limited(f, self)
        return f


class _Limited:
    def __init__(self, f, disk: _DiskFull):
        self._f, self._disk = f, disk

    def write(self, data):
        room = max(0, self._disk.budget)
        self._disk.budget -= len(data)
        if len(data) > room:
            self._f.write(data[:room])
            self._f.flush()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def __getattr__(self, name):
        return getattr(self._f, name)


def _snapshot(folder: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"<dir>")
            for p in sorted(folder.rglob("*"))}


def _report(tag: str) -> tuple[dict, dict]:
    report = {"tag": tag, "methods": ["orb"], "reference_methods": [], "associations": [], "pairs": [],
              "results": {}, "unavailable": {}, "notes": [], "data": tag}
    return report, {"errors": np.random.default_rng(len(tag)).random(5000).astype(np.float32)}


def test_full_disk_leaves_the_earlier_outputs_and_no_partial_file(tmp_path, monkeypatch):
    out = tmp_path / "eval"
    monkeypatch.setattr(report_lib, "format_report", lambda report: f"# report {report['tag']}\n")
    report_lib.write_outputs(out, *_report("first"), min_inliers=6, plots=False)
    manifest = write_pairs(tmp_path / "pairs_train.csv", Pairs.from_rows([("a", 0, "b", 1, 0.5, 1)]))
    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.write({"step": 0, "split": "val", "median_inliers": 3.0})
    before = _snapshot(tmp_path)
    first_report = json.loads((out / "report.json").read_text())

    # The disk fills at different points: before anything, inside report.json, inside frames.npz.
    report_json = len(json.dumps(_report("second")[0], indent=2)) + 1
    for budget, where in ((0, "report.json"), (report_json // 2, "report.json"), (report_json + 5, "report.md"),
                          (12000, "frames.npz")):
        with _DiskFull(tmp_path, budget), pytest.raises(atomic.WriteError) as failure:
            report_lib.write_outputs(out, *_report("second"), min_inliers=6, plots=False, overwrite=True)
        assert failure.value.errno == errno.ENOSPC
        message = str(failure.value)
        assert str(out) in message and "previous version is kept" in message
        assert f"while writing {where}" in message, message
        assert _snapshot(tmp_path) == before, budget

    for budget in (0, 30):
        with _DiskFull(tmp_path, budget):
            with pytest.raises(atomic.WriteError, match=rf"{manifest}: could not be written .*previous .* kept"):
                write_pairs(manifest, Pairs.from_rows([("a", 1, "b", 2, 0.5, 1)] * 50), overwrite=True)
            with pytest.raises(atomic.WriteError, match=rf"{log.path}: could not be written"):
                log.write({"step": 1, "split": "train", "loss": 1.0, "padding": "x" * 100})
            with pytest.raises(atomic.WriteError, match=rf"{tmp_path / 'config.json'}: could not be written"):
                checkpoints.write_config(tmp_path, tiny_config())
        assert _snapshot(tmp_path) == before, budget

    # What the readers see afterwards is the earlier complete output.
    assert json.loads((out / "report.json").read_text()) == first_report
    assert list(read_pairs(manifest).rows()) == [("a", 0, "b", 1, 0.5, 1)]
    assert log.read() == [{"step": 0, "split": "val", "median_inliers": 3.0}]


def test_full_disk_keeps_the_earlier_extractor_and_dataset(tmp_path):
    import jax

    from selfsup_jax.data import DatasetWriter, load_dataset

    config, shapes = _tiny_extractor_inputs()
    path = tmp_path / "extractor.json"
    export.export_extractor(jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes), config, path)
    files = export.artifact_paths(path)
    ones = jax.tree.map(lambda x: np.ones(x.shape, x.dtype), shapes)

    calib = StereoCalibration(fu=30.0, fv=30.0, cu=9.5, cv=5.5, baseline=0.2, width=20, height=12)

    def write_dataset(value: int, overwrite: bool = False):
        with DatasetWriter(tmp_path / "world", overwrite=overwrite) as writer:
            with writer.experience("exp", calib) as ew:
                ew.add_frame(np.full((12, 20, 3), value, np.uint8), np.full((12, 20, 3), value, np.uint8), 0.0)

    write_dataset(1)
    before = _snapshot(tmp_path)
    with _DiskFull(tmp_path, 1000):
        with pytest.raises(atomic.WriteError, match=rf"{tmp_path / 'extractor'}.*: could not be written \(No space left"):
            export.export_extractor(ones, config, path, overwrite=True)
        # Images go through OpenCV (not this simulation); the disk fills at the text files after them.
        with pytest.raises(atomic.WriteError, match=rf"{tmp_path / 'world'}: could not be written .*while writing "
                                                    rf"exp/"):
            write_dataset(2, overwrite=True)
    assert _snapshot(tmp_path) == before
    assert export.check_files(path) is None  # still the earlier, complete artifact
    with np.load(files.weights) as artifact:
        assert not any(artifact[k].any() for k in artifact.files)  # the earlier (zero) parameters
    assert load_dataset(tmp_path / "world")[0].left(0)[0, 0, 0] == 1


def test_failed_image_write_leaves_no_partial_file(tmp_path, monkeypatch):
    image = np.full((12, 20, 3), 7, np.uint8)
    old = tmp_path / "old.png"
    write_image(old, image)
    before = old.read_bytes()

    def partial(name, pixels):  # OpenCV on a full disk: a cut file, and False
        with open(name, "wb") as f:
            f.write(before[:20])
        return False

    monkeypatch.setattr(experience_module.cv2, "imwrite", partial)
    path = tmp_path / "new.png"
    with pytest.raises(atomic.WriteError, match=rf"{path}: could not be written \(OpenCV could not write the "
                                                r"image.*nothing was left"):
        write_image(path, image)
    assert not path.exists()
    # A failure before OpenCV touched the file (e.g. no encoder) leaves an existing file as it was.
    monkeypatch.setattr(experience_module.cv2, "imwrite", lambda name, pixels: False)
    with pytest.raises(atomic.WriteError, match=rf"{old}: could not be written .*previous version is kept"):
        write_image(old, image)
    assert old.read_bytes() == before


def test_full_disk_while_caching_is_reported_and_the_run_goes_on(tmp_path, capsys):
    left, right = _pair(1)
    params = DisparityParams(num_disparities=16)
    with _DiskFull(tmp_path, 100):
        got = DisparityCache(tmp_path / "cache", params=params).get(left, right)
    np.testing.assert_array_equal(got, compute_disparity(left, right, params))
    err = capsys.readouterr().err
    assert str(tmp_path / "cache") in err and "No space left on device" in err and "not cached" in err
    assert list((tmp_path / "cache").iterdir()) == []


def test_leftovers_of_a_killed_writer_are_removed_and_a_moved_aside_output_is_put_back(tmp_path):
    dead = _dead_pid()
    out = tmp_path / "eval"
    out.mkdir()
    (out / "report.json").write_text("complete")
    # A writer killed while staging: its temporary folder and file stay behind.
    (tmp_path / f".eval.{dead}.abcd1234").mkdir()
    (tmp_path / f".eval.{dead}.abcd1234" / "report.json").write_text("half")
    (tmp_path / f".report.md.{dead}.wxyz5678.tmp").write_text("half")
    live = tmp_path / f".eval.{os.getpid()}.live0000"  # this process's own: never touched
    live.mkdir()
    with atomic.staged_folder(out, overwrite=True) as tmp:
        (tmp / "report.json").write_text("new")
    atomic.atomic_write_text(tmp_path / "report.md", "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["eval", "report.md", live.name])
    live.rmdir()
    # Killed between moving the old output aside and renaming the new one in: the old one is put back.
    os.replace(out, tmp_path / f".eval.old-{dead}")
    with pytest.raises(FileExistsError):
        with atomic.staged_folder(out):
            pass
    assert (out / "report.json").read_text() == "new"


def test_metrics_log_survives_damaged_lines(tmp_path, capsys):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step in range(4):
        log.write({"step": step, "split": "train"})
    text = log.path.read_bytes()
    second = text.index(b'{"step": 1')
    damaged = text[:second + 3] + b"\xff" + text[second + 4:]  # a changed byte in the second line
    log.path.write_bytes(damaged + b'{"step": 4, "spl')  # and a last line cut short by a kill
    assert [r["step"] for r in log.read()] == [0, 2, 3]
    log.truncate(2)
    assert log.path.read_text() == '{"step": 0, "split": "train"}\n{"step": 2, "split": "train"}\n'
    assert f"{log.path}: 2 damaged line(s) dropped" in capsys.readouterr().err
