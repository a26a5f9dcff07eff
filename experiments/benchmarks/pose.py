"""Pose-estimation benchmark: RANSAC + weighted SVD refit, jitted JAX against vectorised NumPy.

    python -m experiments.benchmarks.pose [--points 768] [--outliers 0.5] [--hypotheses 256]
        [--chunk 64] [--batch 32] [--repeats 50] [--json PATH]

Problems: --points 3-D correspondences in front of a camera (x ±10 m, y ±2 m, z 2–30 m), a random
relative pose (≈ 6° rotation, ≈ 1 m translation), 1 cm target noise, a fraction --outliers of the
targets replaced by random points; metric threshold 10 cm.

Both implementations run the same algorithm: --hypotheses minimal sets of three distinct
correspondences (near-collinear ones rejected), scored --chunk at a time by inlier count (ties by
weight sum), the best one refit by weighted SVD on its inliers. JAX: `selfsup_jax.geometry.ransac_pose`
(closed-form three-point pose, `lax.scan` over chunks, `vmap` inside); NumPy: batched
`np.linalg.svd` of the chunk's 3×3 matrices and one (K, N) array per coordinate for the residuals
(the fastest of the NumPy formulations tried: (K, N, 3) einsum or matmul are 2–9× slower), in this run.

Figures (after a warm-up call: medians over --repeats of wall and process CPU time, and the best
wall time, which a loaded machine disturbs least):
  numpy        ms per problem, one problem at a time
  jax          ms per problem, one jitted call per problem
  jax (vmap)   one jitted call on --batch problems; ms per problem and problems per second
and the ratios against NumPy. Run with XLA's default optimisations (no JAX_DISABLE_MOST_OPTIMIZATIONS).
On a shared machine the figures move with the load; the load average is printed.
"""

import argparse
import functools
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks.seqslam import write_json
from selfsup_jax import geometry

THRESHOLD = 0.1  # metres
MIN_HEIGHT_RATIO = 0.05  # kabsch_three_points' default


def make_problems(num: int, num_points: int, outlier_fraction: float, seed: int = 0):
    """(T_true (B, 4, 4), p_src (B, N, 3), p_trg (B, N, 3)) float32."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-10.0, -2.0, 2.0]), np.array([10.0, 2.0, 30.0])
    xi = np.concatenate([rng.normal(size=(num, 3)), rng.normal(scale=0.06, size=(num, 3))], axis=1)
    T_true = np.asarray(geometry.exp(jnp.asarray(xi, jnp.float32)), np.float64)
    p_src = rng.uniform(lo, hi, size=(num, num_points, 3))
    p_trg = np.einsum("bij,bnj->bni", T_true[:, :3, :3], p_src) + T_true[:, None, :3, 3]
    p_trg += rng.normal(scale=0.01, size=p_trg.shape)
    num_outliers = int(round(outlier_fraction * num_points))
    p_trg[:, num_points - num_outliers:] = rng.uniform(lo, hi, size=(num, num_outliers, 3))
    return T_true.astype(np.float32), p_src.astype(np.float32), p_trg.astype(np.float32)


def _numpy_kabsch(p, q, w):
    """Batched weighted Kabsch: (..., n, 3), (..., n, 3), (..., n) -> (C (..., 3, 3), r (..., 3))."""
    w = w / w.sum(-1, keepdims=True)
    p_mean = np.einsum("...n,...ni->...i", w, p)
    q_mean = np.einsum("...n,...ni->...i", w, q)
    H = np.einsum("...n,...ni,...nj->...ij", w, q - q_mean[..., None, :], p - p_mean[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]
    C = U @ Vt
    return C, q_mean - np.einsum("...ij,...j->...i", C, p_mean)


def numpy_ransac(p_src, p_trg, weights, valid, rng, num_hypotheses, chunk_size, threshold):
    """The same algorithm in vectorised NumPy; returns (T_ts (4, 4), inliers (N,))."""
    index = np.flatnonzero(valid)
    m = len(index)
    if m < 3:
        return np.eye(4, dtype=np.float32), np.zeros(len(p_src), bool)
    span = np.array([m, m - 1, m - 2])
    i0, i1, i2 = np.minimum((rng.random((num_hypotheses, 3)) * span).astype(np.int64), span - 1).T
    i1 = i1 + (i1 >= i0)
    lo, hi = np.minimum(i0, i1), np.maximum(i0, i1)
    i2 = i2 + (i2 >= lo)
    i2 = i2 + (i2 >= hi)
    sets = index[np.stack([i0, i1, i2], axis=-1)]

    src, trg = p_src.T, p_trg.T
    best = (-1, -np.inf, None, None)
    for start in range(0, num_hypotheses, chunk_size):
        idx = sets[start:start + chunk_size]
        ps, qs = p_src[idx], p_trg[idx]
        ok = np.ones(len(idx), bool)
        for tri in (ps, qs):
            e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            longest2 = np.maximum(np.maximum((e1 ** 2).sum(-1), (e2 ** 2).sum(-1)), ((e2 - e1) ** 2).sum(-1))
            ok &= np.linalg.norm(np.cross(e1, e2), axis=-1) > MIN_HEIGHT_RATIO * longest2
        C, r = _numpy_kabsch(ps, qs, np.ones(idx.shape))
        # One (K, N) array per coordinate: several times faster than (K, N, 3) einsums in NumPy too.
        err2 = 0.0
        for i in range(3):
            d = C[:, i, 0, None] * src[0] + C[:, i, 1, None] * src[1] + C[:, i, 2, None] * src[2]
            d += r[:, i, None] - trg[i]
            err2 = err2 + d * d
        inliers = valid & (err2 < threshold ** 2)
        counts = np.where(ok, inliers.sum(-1), -1)
        wsums = np.where(ok, inliers @ weights, -np.inf)
        k = np.argmax(np.where(counts == counts.max(), wsums, -np.inf))
        if counts[k] > best[0] or (counts[k] == best[0] and wsums[k] > best[1]):
            best = (counts[k], wsums[k], C[k], r[k])
    if best[0] < 0:
        return np.eye(4, dtype=np.float32), np.zeros(len(p_src), bool)
    _, _, C, r = best
    residual = p_src @ C.T + r - p_trg
    inliers = valid & (np.einsum("ni,ni->n", residual, residual) < threshold ** 2)
    if (weights * inliers).sum() > geometry.MIN_TOTAL_WEIGHT:
        C, r = _numpy_kabsch(p_src, p_trg, weights * inliers)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3], T[:3, 3] = C, r
    return T, inliers


def _time(fn, repeats):
    """Median wall, median CPU and best wall seconds of fn() after one warm-up call."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), min(walls)


def _errors(T_est, T_true):
    delta = geometry.compose(geometry.inverse(jnp.asarray(T_true)), jnp.asarray(T_est))
    return (float(np.median(np.degrees(geometry.rotation_angle(delta)))),
            float(np.median(np.linalg.norm(np.asarray(delta)[..., :3, 3], axis=-1))))


def run(num_points, outlier_fraction, num_hypotheses, chunk_size, batch, repeats) -> dict:
    T_true, p_src, p_trg = make_problems(batch, num_points, outlier_fraction)
    weights = np.ones((batch, num_points), np.float32)
    valid = np.ones((batch, num_points), bool)
    keys = jax.random.split(jax.random.key(0), batch)
    solve = functools.partial(geometry.ransac_pose, num_hypotheses=num_hypotheses, chunk_size=chunk_size,
                              threshold=THRESHOLD)
    single = jax.jit(solve)
    batched = jax.jit(jax.vmap(solve))

    counter = iter(range(10**9))

    def jax_single():
        i = next(counter) % batch
        return jax.block_until_ready(single(p_src[i], p_trg[i], weights[i], valid[i], keys[i]))

    def jax_batched():
        return jax.block_until_ready(batched(p_src, p_trg, weights, valid, keys))

    rng = np.random.default_rng(1)

    def numpy_single():
        i = next(counter) % batch
        return numpy_ransac(p_src[i], p_trg[i], weights[i], valid[i], rng, num_hypotheses, chunk_size, THRESHOLD)

    numpy_wall, numpy_cpu, numpy_best = _time(numpy_single, repeats)
    single_wall, single_cpu, single_best = _time(jax_single, repeats)
    batch_wall, batch_cpu, batch_best = _time(jax_batched, max(3, repeats // 5))

    est = jax_batched()
    numpy_T = np.stack([numpy_ransac(p_src[i], p_trg[i], weights[i], valid[i], rng, num_hypotheses, chunk_size,
                                     THRESHOLD)[0] for i in range(batch)])
    return {
        "points": num_points, "outlier_fraction": outlier_fraction, "hypotheses": num_hypotheses,
        "chunk": chunk_size, "batch": batch, "repeats": repeats,
        "numpy_ms": 1e3 * numpy_wall, "numpy_cpu_ms": 1e3 * numpy_cpu, "numpy_best_ms": 1e3 * numpy_best,
        "jax_ms": 1e3 * single_wall, "jax_cpu_ms": 1e3 * single_cpu, "jax_best_ms": 1e3 * single_best,
        "jax_vmap_ms_per_problem": 1e3 * batch_wall / batch, "jax_vmap_cpu_ms_per_problem": 1e3 * batch_cpu / batch,
        "jax_vmap_best_ms_per_problem": 1e3 * batch_best / batch,
        "numpy_problems_per_s": 1.0 / numpy_wall,
        "jax_problems_per_s": 1.0 / single_wall,
        "jax_vmap_problems_per_s": batch / batch_wall,
        "speedup_single": numpy_wall / single_wall,
        "speedup_vmap": numpy_wall / (batch_wall / batch),
        "speedup_single_cpu_time": numpy_cpu / single_cpu,
        "speedup_vmap_cpu_time": numpy_cpu / (batch_cpu / batch),
        "speedup_single_best": numpy_best / single_best,
        "speedup_vmap_best": numpy_best / (batch_best / batch),
        "success_rate_jax": float(np.mean(est.success)),
        "median_rotation_error_deg": {"jax": _errors(est.T_ts, T_true)[0], "numpy": _errors(numpy_T, T_true)[0]},
        "median_translation_error_m": {"jax": _errors(est.T_ts, T_true)[1], "numpy": _errors(numpy_T, T_true)[1]},
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=768, help="correspondences per problem")
    parser.add_argument("--outliers", type=float, default=0.5, help="fraction of outlier correspondences")
    parser.add_argument("--hypotheses", type=int, default=256, help="RANSAC hypotheses")
    parser.add_argument("--chunk", type=int, default=64, help="hypotheses scored at once")
    parser.add_argument("--batch", type=int, default=32, help="problems per vmapped call")
    parser.add_argument("--repeats", type=int, default=50, help="timed repeats (the median is reported)")
    parser.add_argument("--json", help="write the figures to this file (refuses to overwrite)")
    args = parser.parse_args(argv)
    if args.json and os.path.exists(args.json):
        parser.error(f"--json {args.json} exists; not overwriting it")
    if os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS"):
        print("warning: JAX_DISABLE_MOST_OPTIMIZATIONS is set; these figures are not the optimised ones")

    f = run(args.points, args.outliers, args.hypotheses, args.chunk, args.batch, args.repeats)
    f.update(device=str(jax.devices()[0]), cpu_count=os.cpu_count(), load_average=os.getloadavg(),
             xla_optimisations_disabled=bool(os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS")))
    print(f"RANSAC + refit: {f['points']} correspondences, {f['outlier_fraction']:.0%} outliers, "
          f"{f['hypotheses']} hypotheses in chunks of {f['chunk']}; {f['device']}, {f['cpu_count']} CPUs, "
          f"load average {f['load_average'][0]:.1f}")
    print(f"{'implementation':<18}{'ms/problem':>12}{'CPU ms':>10}{'best ms':>10}{'problems/s':>12}"
          f"{'vs NumPy':>10}{'(CPU)':>8}{'(best)':>8}")
    rows = [
        ("numpy", "numpy_ms", "numpy_cpu_ms", "numpy_best_ms", "numpy_problems_per_s", None),
        ("jax", "jax_ms", "jax_cpu_ms", "jax_best_ms", "jax_problems_per_s", "single"),
        (f"jax (vmap x{f['batch']})", "jax_vmap_ms_per_problem", "jax_vmap_cpu_ms_per_problem",
         "jax_vmap_best_ms_per_problem", "jax_vmap_problems_per_s", "vmap"),
    ]
    for name, ms, cpu_ms, best_ms, rate, kind in rows:
        ratios = (1.0, 1.0, 1.0) if kind is None else tuple(
            f[f"speedup_{kind}{suffix}"] for suffix in ("", "_cpu_time", "_best"))
        print(f"{name:<18}{f[ms]:>12.3f}{f[cpu_ms]:>10.3f}{f[best_ms]:>10.3f}{f[rate]:>12.1f}"
              f"{ratios[0]:>9.1f}x{ratios[1]:>7.1f}x{ratios[2]:>7.1f}x")
    print(f"median rotation error: JAX {f['median_rotation_error_deg']['jax']:.3f} deg, "
          f"NumPy {f['median_rotation_error_deg']['numpy']:.3f} deg; median translation error: "
          f"JAX {100 * f['median_translation_error_m']['jax']:.2f} cm, "
          f"NumPy {100 * f['median_translation_error_m']['numpy']:.2f} cm; JAX success {f['success_rate_jax']:.0%}")
    print("goal on 2 cores: <= 5 ms per problem and >= 10x NumPy")
    if args.json:
        write_json(args.json, f)


if __name__ == "__main__":
    main()
