"""Stereo VO speed and drift: the full VO (sparse + direct refinement with its rescale) against the
sparse-only VO, on the same drives in one run, and where the time goes.

    python -m experiments.benchmarks.vo --data=runs/final/world --frames=80 [--drives=exp05_1200,exp11_2200]

For each drive (default: a noon drive and the last, night, one) both variants run on the first
`--frames` frames with a fresh result folder (no VO cache; disparities come from a fresh disparity
cache too, computed before the clock starts), so the figures are the VO's own. Printed per drive and
variant: frames/s, the ratio of the full VO's time to the sparse-only VO's measured in the same run,
and the drift against ground truth (end translation drift % and rotation drift °/m,
`odometry.evaluation.odometry_drift`). Then the ways of using both cores: the full VO of the drives
one after the other, against two at once in threads of this process and in two worker processes
pinned to a core each (`odometry.parallel.worker_pool`, as stage 1's `vo.workers=2`): frames/s and
the ratios to one after the other. The workers' figure is timed once they have started and run a
3-frame drive twice each (spawn, imports, XLA compilation; that start is printed apart), which stage
1 pays once for all its experiences. With two drives the slower one (night) sets the workers' time.
Last, the full VO's time by part, from a profile of one drive: keypoints, descriptor matching,
Lucas–Kanade sub-pixel / disparity refinement, RANSAC + Gauss–Newton, direct alignment (its compiled
program and the host work around it), everything else (Python, NumPy glue, image loading), and the
share of XLA compilation (zero once every program has been compiled for the image size).
"""

from __future__ import annotations

import concurrent.futures
import cProfile
import dataclasses
import pstats
import tempfile
import time

from absl import app, flags

from selfsup_jax.data import load_dataset
from selfsup_jax.data.disparity import DisparityCache, experience_disparity
from selfsup_jax.data.experience import Experience
from selfsup_jax.odometry.evaluation import odometry_drift
from selfsup_jax.odometry.parallel import odometry_job, picklable, worker_pool
from selfsup_jax.odometry.stereo_vo import estimate_odometry

_DATA = flags.DEFINE_string("data", None, "Dataset folder with ground truth (e.g. the main job's world).",
                            required=True)
_FRAMES = flags.DEFINE_integer("frames", 80, "Frames per drive (the first ones).")
_DRIVES = flags.DEFINE_list("drives", [], "Experience names (default: the one nearest noon and the last).")

# Functions of the VO grouped into the parts the profile reports (matched by name, cumulative time).
_PARTS = {
    "keypoints (detect)": ("detect",),
    "descriptor matching": ("match_ratio", "guided_candidates"),
    "Lucas-Kanade sub-pixel + disparity refinement": ("refine_matches", "refine_disparity", "track_klt"),
    "direct alignment (pixel selection, pyramid, program)": ("align_direct", "select_pixels"),
}
# The jitted RANSAC + Gauss-Newton call is C code to the profiler: it is `_Poser.pose` less the
# matching and refinement that `pose` calls.
_POSE_CHILDREN = ("match_ratio", "refine_matches", "track_klt", "stereo_coordinates")


def _first_frames(experience: Experience, count: int) -> Experience:
    """The experience cut to its first `count` frames (ground truth cut to match)."""
    n = min(count, len(experience))
    poses = experience.ground_truth()[:n]
    return dataclasses.replace(
        experience, left_paths=experience.left_paths[:n], right_paths=experience.right_paths[:n],
        timestamps=experience.timestamps[:n], vo=None if experience.vo is None else experience.vo[:n - 1],
        ground_truth_loader=lambda: poses)


def _run(experience: Experience, cache: DisparityCache, direct: bool) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as results:
        start = time.perf_counter()
        vo, _ = estimate_odometry(experience, cache, result_dir=results, progress=False, direct=direct)
        seconds = time.perf_counter() - start
    return seconds, odometry_drift(vo, experience.ground_truth())


def _timed_job(experience: Experience, cache: DisparityCache) -> float:
    """Seconds of a drive's full VO inside a worker (fresh result folder)."""
    with tempfile.TemporaryDirectory() as results:
        start = time.perf_counter()
        odometry_job(experience, cache, {"result_dir": results, "progress": False})
        return time.perf_counter() - start


def _workers(drives: list[Experience], cache: DisparityCache) -> tuple[float, float]:
    """Seconds to start two worker processes and run 3-frame drives in them (imports, XLA
    compilation), and the seconds of the drives' full VO in the started workers, both at once."""
    sent = [picklable(e) for e in drives]
    if any(e is None for e in sent):
        raise ValueError("a drive cannot be sent to a worker process (its transform cannot be pickled)")
    # Two short drives per worker, so that each worker most likely compiles before the clock starts
    # (a pool hands jobs to whichever worker is free first).
    warm_up = [picklable(_first_frames(e, 3)) for e in drives] * 2
    with worker_pool(2) as pool:
        start = time.perf_counter()
        list(pool.map(_timed_job, warm_up, [cache] * len(warm_up)))
        starting = time.perf_counter() - start
        start = time.perf_counter()
        list(pool.map(_timed_job, sent, [cache] * len(drives)))
        return starting, time.perf_counter() - start


def _profile_parts(experience: Experience, cache: DisparityCache) -> dict[str, float]:
    profiler = cProfile.Profile()
    with tempfile.TemporaryDirectory() as results:
        start = time.perf_counter()
        profiler.enable()
        estimate_odometry(experience, cache, result_dir=results, progress=False, direct=True)
        profiler.disable()
        total = time.perf_counter() - start
    stats = pstats.Stats(profiler).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    def cumulative(*names):
        return sum(ct for (_, _, name), (_, _, _, ct, _) in stats.items() if name in names)

    parts = {part: cumulative(*names) for part, names in _PARTS.items()}
    parts["RANSAC + Gauss-Newton (sparse pose)"] = max(cumulative("pose") - cumulative(*_POSE_CHILDREN), 0.0)
    parts["everything else (Python, NumPy, loading)"] = max(total - sum(parts.values()), 0.0)
    # Part of the above, not added: XLA compilation (a program compiled anew inside the loop, e.g. for
    # an input whose shape changes from frame to frame, shows here).
    parts["  of which XLA compilation"] = cumulative("backend_compile_and_load")
    parts["total"] = total
    return parts


def main(argv):
    del argv
    dataset = load_dataset(_DATA.value)
    if _DRIVES.value:
        drives = [dataset[name] for name in _DRIVES.value]
    else:
        hours = [float(e.metadata.get("hour", i)) for i, e in enumerate(dataset)]
        noon = min(range(len(dataset)), key=lambda i: abs(hours[i] - 12.0))
        drives = [dataset[noon], dataset[len(dataset) - 1]]
    with tempfile.TemporaryDirectory() as cache_dir:
        cache = DisparityCache(cache_dir)
        drives = [_first_frames(e, _FRAMES.value) for e in drives]
        for e in drives:  # disparities before the clock starts
            for k in range(len(e)):
                experience_disparity(e, k, cache)
        estimate_odometry(drives[0], cache, result_dir=None, progress=False, direct=True)  # compile once
        print(f"{'drive':14s} {'variant':12s} {'frames/s':>9s} {'time ratio':>10s} {'drift %':>8s} {'deg/m':>7s}")
        for e in drives:
            times = {}
            for label, direct in (("sparse only", False), ("full", True)):
                seconds, drift = _run(e, cache, direct)
                times[label] = seconds
                ratio = seconds / times["sparse only"]
                print(f"{e.name:14s} {label:12s} {(len(e) - 1) / seconds:9.2f} {ratio:10.2f} "
                      f"{drift['end_translation_drift_pct']:8.2f} {drift['end_rotation_drift_deg_per_m']:7.3f}")
        sequential = sum(_run(e, cache, True)[0] for e in drives)
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            start = time.perf_counter()
            list(pool.map(lambda e: _run(e, cache, True), drives))
            threads = time.perf_counter() - start
        starting, workers = _workers(drives, cache)
        steps = sum(len(e) - 1 for e in drives)
        print(f"\nfull VO of the {len(drives)} drives one after the other: {steps / sequential:.2f} frames/s")
        print(f"two at once, threads:                      {steps / threads:.2f} frames/s, {sequential / threads:.2f}x")
        print(f"two at once, worker processes (vo.workers=2): {steps / workers:.2f} frames/s, "
              f"{sequential / workers:.2f}x (their start: {starting:.1f} s more)")
        parts = _profile_parts(drives[-1], cache)
        print(f"\nfull VO on {drives[-1].name}, {len(drives[-1]) - 1} steps, by part (cumulative, profiled):")
        for part, seconds in parts.items():
            print(f"  {part:40s} {seconds:7.2f} s  {100 * seconds / parts['total']:5.1f} %")


if __name__ == "__main__":
    app.run(main)
