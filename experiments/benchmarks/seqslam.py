"""SeqSLAM benchmark: jitted JAX against vectorised NumPy, and time and peak memory of a long run.

    python -m experiments.benchmarks.seqslam [--size 1000] [--large-size 20000] [--json PATH]

(a) ``--size`` x ``--size`` frames of 64x32 preprocessed images: the whole SeqSLAM (difference
    matrix, contrast enhancement, sequence search, selection) with OpenSeqSLAM defaults, JAX after a
    warm-up call against a vectorised NumPy implementation of the same algorithm, both in this run;
    prints both times, the ratio and their agreement.
(b) ``--large-size`` x ``--large-size`` frames in a fresh subprocess (so its peak resident memory,
    ``ru_maxrss``, belongs to this run only): wall time including compilation, peak memory, and
    peak memory before SeqSLAM (the synthetic images). ``--large-size 0`` skips it. The run keeps
    only D as a full-size matrix (``return_enhanced=False``) unless ``--keep-enhanced``.

The images are a synthetic route: smoothly changing frames for the references, and a time-warped
(0.8-1.2 frames per query), lower-contrast, noisy copy for the queries.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

from selfsup_jax.place_recognition import line_offsets, patch_normalize, seqslam_preprocessed

DS, WINDOW, RWINDOW = 10, 10, 10
VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)


def synthetic_route(n: int, seed: int = 0, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Preprocessed references and queries, (n, 32, 64) float32 each, and the true reference per query.

    Built in chunks so that the generator's own peak memory stays near the two outputs.
    """
    rng = np.random.default_rng(seed)
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 2.0) ** 2).astype(np.float32)
    base = rng.standard_normal((n + len(kernel) - 1, 32, 64), dtype=np.float32)
    frames = np.empty((n, 32, 64), np.float32)
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        frames[s:e] = sum(w * base[s + k:e + k] for k, w in enumerate(kernel))
    del base
    j = np.arange(n)
    truth = np.clip(np.round(j + 9.0 * np.sin(2 * np.pi * j / 300.0)), 0, n - 1).astype(np.int64)
    query = np.empty_like(frames)
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        query[s:e] = patch_normalize(0.6 * frames[truth[s:e]] + rng.standard_normal((e - s, 32, 64), dtype=np.float32))
    for s in range(0, n, chunk):
        frames[s:s + chunk] = patch_normalize(frames[s:s + chunk])
    return frames, query, truth


def numpy_seqslam(reference: np.ndarray, query: np.ndarray, chunk: int = 8) -> dict:
    """The same SeqSLAM, vectorised NumPy; returns matches, ratios, D and per-stage seconds."""
    times = {}
    t0 = time.perf_counter()
    ref = reference.reshape(len(reference), -1)
    qry = query.reshape(len(query), -1)
    n_ref, n_query = len(ref), len(qry)
    d = np.empty((n_ref, n_query), np.float32)
    for s in range(0, n_ref, chunk):
        d[s:s + chunk] = np.abs(ref[s:s + chunk, None, :] - qry[None]).mean(axis=-1)
    times["difference"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    h = WINDOW // 2
    windows = np.lib.stride_tricks.sliding_window_view(
        np.pad(d, ((h, h), (0, 0)), constant_values=np.nan), 2 * h + 1, axis=0)
    mean = np.nanmean(windows, axis=-1)
    count = np.sum(~np.isnan(windows), axis=-1)
    std = np.sqrt(np.nansum((windows - mean[..., None]) ** 2, axis=-1) / np.maximum(count - 1, 1))
    contrast = std > 1e-5 * np.abs(mean)
    z = np.where(contrast, (d - mean) / np.where(contrast, std, 1.0), 0.0).astype(np.float32)
    enhanced = z - z.min()
    times["enhance"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    offsets = np.unique(line_offsets(DS, VELOCITIES), axis=0)
    margin, half = int(np.abs(offsets).max()), DS // 2
    padded = np.pad(enhanced, ((margin, margin), (half, half)), constant_values=np.inf)
    scores = np.full((n_ref, n_query), np.inf, np.float32)
    for row in offsets:
        total = np.zeros((n_ref, n_query), np.float32)
        for k, o in zip(range(-half, half + 1), row):
            total += padded[margin + o:margin + o + n_ref, half + k:half + k + n_query]
        np.minimum(scores, total, out=scores)
    times["search"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    best_row = np.argmin(scores, axis=0)
    best = scores[best_row, np.arange(n_query)]
    near = np.abs(np.arange(n_ref)[:, None] - best_row[None, :]) <= RWINDOW
    second = np.where(near, np.inf, scores).min(axis=0)
    matched = np.isfinite(best)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = np.where(matched, np.where(second > 0, best / second, 1.0), np.inf)
    times["select"] = time.perf_counter() - t0
    return {"matches": np.where(matched, best_row, -1), "ratios": ratios, "difference": d, "times": times}


def run_jax(reference, query, block_size: int, return_enhanced: bool):
    result = seqslam_preprocessed(reference, query, block_size=block_size, return_enhanced=return_enhanced)
    return jax.block_until_ready(result)


def timed(fn, *args):
    """(result, wall seconds, CPU seconds of this process over all threads)."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def recall(matches: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of all queries matched within +-1 frame of the truth (-1 counts as a miss)."""
    return float(np.mean((matches >= 0) & (np.abs(matches - truth) <= 1)))


def compare(size: int, block_size: int, repeats: int) -> dict:
    print(f"[a] synthetic route, {size} x {size} frames", file=sys.stderr, flush=True)
    reference, query, truth = synthetic_route(size)
    reference_j, query_j = jax.device_put(reference), jax.device_put(query)
    _, compile_s, _ = timed(run_jax, reference_j, query_j, block_size, True)
    jax_times, numpy_times = [], []
    for _ in range(repeats):
        result, wall, cpu = timed(run_jax, reference_j, query_j, block_size, True)
        jax_times.append((wall, cpu))
        print(f"  jax run: {wall:.3f} s wall, {cpu:.3f} s CPU", file=sys.stderr, flush=True)
    for _ in range(repeats):
        baseline, wall, cpu = timed(numpy_seqslam, reference, query)
        numpy_times.append((wall, cpu))
        print(f"  numpy run: {wall:.3f} s wall, {cpu:.3f} s CPU", file=sys.stderr, flush=True)
    matches = np.asarray(result.matches)
    (jax_s, jax_cpu_s), (numpy_s, numpy_cpu_s) = min(jax_times), min(numpy_times)
    return {
        "size": size,
        "block_size": block_size,
        "jax_first_call_s": compile_s,
        "jax_s": jax_s,
        "numpy_s": numpy_s,
        "speedup": numpy_s / jax_s,
        "jax_cpu_s": jax_cpu_s,
        "numpy_cpu_s": numpy_cpu_s,
        "speedup_cpu_time": numpy_cpu_s / jax_cpu_s,
        "numpy_stage_s": baseline["times"],
        "max_abs_difference_D": float(np.abs(np.asarray(result.difference) - baseline["difference"]).max()),
        "matches_equal_fraction": float(np.mean(matches == baseline["matches"])),
        "recall_jax": recall(matches, truth),
        "recall_numpy": recall(baseline["matches"], truth),
    }


def large_child(size: int, block_size: int, keep_enhanced: bool) -> dict:
    reference, query, truth = synthetic_route(size)
    reference, query = jax.device_put(reference), jax.device_put(query)
    rss_inputs = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    result, seconds, cpu_seconds = timed(run_jax, reference, query, block_size, keep_enhanced)
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "size": size,
        "block_size": block_size,
        "return_enhanced": keep_enhanced,
        "seconds_including_compile": seconds,
        "cpu_seconds": cpu_seconds,
        "peak_rss_gb": rss_peak / 1e9,
        "peak_rss_before_seqslam_gb": rss_inputs / 1e9,
        "difference_matrix_gb": size * size * 4 / 1e9,
        "recall": recall(np.asarray(result.matches), truth),
    }


def large(size: int, block_size: int, keep_enhanced: bool) -> dict:
    print(f"[b] {size} x {size} frames in a subprocess (this takes a while)", file=sys.stderr, flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "large.json")
        command = [sys.executable, "-m", "experiments.benchmarks.seqslam", "--child-large", out,
                   "--large-size", str(size), "--block-size", str(block_size)]
        if keep_enhanced:
            command.append("--keep-enhanced")
        subprocess.run(command, check=True)
        with open(out) as f:
            return json.load(f)


def write_json(path: str, data: dict) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    with tempfile.NamedTemporaryFile("w", dir=directory, suffix=".tmp", delete=False) as f:
        json.dump(data, f, indent=2)
    os.replace(f.name, path)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1000, help="frames per side for the JAX vs NumPy run")
    parser.add_argument("--large-size", type=int, default=20000, help="frames per side of the long run; 0 skips")
    parser.add_argument("--block-size", type=int, default=256, help="reference rows per block")
    parser.add_argument("--repeats", type=int, default=2, help="timed repeats (the best is reported)")
    parser.add_argument("--keep-enhanced", action="store_true", help="long run also returns the enhanced matrix")
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--child-large", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.json and os.path.exists(args.json):
        parser.error(f"--json {args.json} exists; not overwriting it")
    if args.child_large:
        write_json(args.child_large, large_child(args.large_size, args.block_size, args.keep_enhanced))
        return

    figures = {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    figures["compare"] = c = compare(args.size, args.block_size, args.repeats)
    print(f"(a) {c['size']}x{c['size']}: JAX {c['jax_s']:.3f} s, NumPy {c['numpy_s']:.3f} s "
          f"(difference {c['numpy_stage_s']['difference']:.2f}, enhance {c['numpy_stage_s']['enhance']:.2f}, "
          f"search {c['numpy_stage_s']['search']:.2f}, select {c['numpy_stage_s']['select']:.2f}), "
          f"speed-up {c['speedup']:.1f}x (goal >= 20x; CPU time {c['jax_cpu_s']:.3f} s vs "
          f"{c['numpy_cpu_s']:.3f} s, {c['speedup_cpu_time']:.1f}x); matches equal {c['matches_equal_fraction']:.4f}, "
          f"max |dD| {c['max_abs_difference_D']:.2e}, recall JAX {c['recall_jax']:.3f} NumPy {c['recall_numpy']:.3f}")
    if args.large_size > 0:
        figures["large"] = g = large(args.large_size, args.block_size, args.keep_enhanced)
        print(f"(b) {g['size']}x{g['size']} (return_enhanced={g['return_enhanced']}): "
              f"{g['seconds_including_compile']:.1f} s ({g['cpu_seconds']:.1f} s CPU), peak RSS {g['peak_rss_gb']:.2f} GB (goal < 4 GB; "
              f"{g['peak_rss_before_seqslam_gb']:.2f} GB before SeqSLAM, D alone {g['difference_matrix_gb']:.2f} GB), "
              f"recall {g['recall']:.3f}")
    if args.json:
        write_json(args.json, figures)


if __name__ == "__main__":
    main()
