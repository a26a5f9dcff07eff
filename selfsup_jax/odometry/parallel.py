"""The stereo VO of several experiences at once, one worker process per CPU core.

Each experience's VO is sequential (every frame pair starts from the previous motion), so the cores
are used by running experiences side by side. Threads in one process do not do it: XLA's CPU
runtime and OpenCV each split the small per-frame operations over every core, and two threads of
VO then fight over both cores; on 2 cores they gave 1.1–1.3× one drive's rate. Processes pinned to
one core each (`os.sched_setaffinity`) run every operation on their own core and gave 2× (BUILD_NOTES,
"Stereo VO: speed").

Workers are started by 'spawn' (JAX is not fork-safe) and receive each experience without its
ground-truth loader, which VO never reads and which is often a closure that cannot be pickled. An
experience that cannot be pickled even so (a user's `transform` closure) runs in this process, unpinned.
One that pickles by reference to something a fresh interpreter cannot import (a function defined in
a notebook or in `python -c`) stops the pool with an error; set `vo.workers=1` for such data. The
result of each experience is that of `estimate_odometry` alone: the same program on the same inputs.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import os
import pickle
from typing import Any, Iterator, Sequence

import cv2
import numpy as np

from selfsup_jax.data.disparity import DisparityCache
from selfsup_jax.data.experience import Experience
from selfsup_jax.odometry.stereo_vo import estimate_odometry


def available_cores() -> list[int]:
    """The CPU cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _pin_worker(cores: list[int], counter) -> None:
    """Initialiser of a worker: its own core (in start order), and single-threaded OpenCV."""
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cores[index % len(cores)]})
    cv2.setNumThreads(1)


def picklable(experience: Experience) -> Experience | None:
    """The experience as a worker receives it (no ground-truth loader), None if it cannot be sent."""
    sent = dataclasses.replace(experience, ground_truth_loader=None)
    try:
        pickle.dumps(sent)
    except Exception:  # PicklingError, or whatever a member's own __reduce__ raises
        return None
    return sent


# Libraries that start their thread pools when imported, before a worker's initializer pins it:
# one thread each is what a worker on one core needs. Spawned workers inherit the environment.
_SINGLE_THREADED = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """`workers` spawned processes, each pinned to one of the available cores (round robin), with
    OpenCV and the BLAS / OpenMP pools single-threaded. On an error the jobs not yet started are
    cancelled."""
    context = multiprocessing.get_context("spawn")
    counter = context.Value("i", 0)
    saved = {name: os.environ.get(name) for name in _SINGLE_THREADED}
    os.environ.update(_SINGLE_THREADED)  # read by the workers, which start with the first jobs
    try:
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_pin_worker,
                                                    initargs=(available_cores(), counter)) as pool:
            try:
                yield pool
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def odometry_job(experience: Experience, cache: DisparityCache, kwargs: dict[str, Any]):
    """`estimate_odometry(experience, cache, **kwargs)`, as a worker runs it."""
    return estimate_odometry(experience, cache, **kwargs)


def estimate_odometry_all(experiences: Sequence[Experience], cache: DisparityCache, workers: int,
                          **kwargs) -> list[tuple[np.ndarray, dict[str, Any]]]:
    """`estimate_odometry(e, cache, **kwargs)` of every experience, `workers` at once.

    Args:
      experiences: the experiences.
      cache: disparity cache (workers open the same directory; its writes are atomic).
      workers: processes (`worker_pool`); ≤ 1, or a single experience, runs everything in this process.
      **kwargs: `estimate_odometry`'s keyword arguments (detector, result_dir, progress, VOParams fields).
    Returns:
      (vo, info) per experience, in order.
    """
    workers = min(int(workers), len(experiences))
    if workers <= 1:
        return [estimate_odometry(e, cache, **kwargs) for e in experiences]
    sent = [picklable(e) for e in experiences]
    results: list[Any] = [None] * len(experiences)
    with worker_pool(workers) as pool:
        futures = {i: pool.submit(odometry_job, e, cache, kwargs) for i, e in enumerate(sent) if e is not None}
        for i, e in enumerate(experiences):
            if sent[i] is None:  # runs here while the workers run the others
                results[i] = estimate_odometry(e, cache, **kwargs)
        for i, future in futures.items():
            results[i] = future.result()
    return results
