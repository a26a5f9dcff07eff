"""Small geometry kernels under XLA on CPUs: a rotation of (N, 3) points as a matmul against the
broadcast products of `se3.rotate_points`, and the stereo VO's Gauss–Newton pose refinement.

    python -m experiments.benchmarks.geometry_ops [--points 2000] [--repeats 300]

XLA's CPU backend sends an (N, 3) × (3, 3) dot to a matrix library whose call costs far more than
the few multiplies of N points; written as three broadcast products the same rotation is one fused
elementwise loop. Printed, all measured in this run (median of --repeats jitted calls after a
warm-up, microseconds): the matmul, `rotate_points`, their ratio and the largest difference of their
results; a batch of 64 poses on 100 points each; and `stereo_vo.refine_pose` (5 steps on --points / 2
correspondences), which applies poses to points in every step.
"""

from __future__ import annotations

import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from selfsup_jax.geometry import se3
from selfsup_jax.geometry.stereo import StereoCamera, points_to_stereo
from selfsup_jax.odometry.stereo_vo import refine_pose

_POINTS = flags.DEFINE_integer("points", 2000, "Points per rotation.")
_REPEATS = flags.DEFINE_integer("repeats", 300, "Timed calls per figure.")


def _median_us(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(_REPEATS.value):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return 1e6 * statistics.median(times)


def _matmul_rotation(C, p):
    return jnp.matmul(p, jnp.swapaxes(C, -1, -2))  # what `se3.transform_points` did before


def main(argv):
    del argv
    rng = np.random.default_rng(0)
    C = np.asarray(se3.exp(jnp.asarray([0.0, 0.0, 0.0, 0.05, -0.1, 0.02], jnp.float32))[:3, :3])
    p = rng.uniform(-5, 5, size=(_POINTS.value, 3)).astype(np.float32)
    C_batch = np.tile(C, (64, 1, 1))
    p_batch = rng.uniform(-5, 5, size=(64, 100, 3)).astype(np.float32)
    matmul, broadcast = jax.jit(_matmul_rotation), jax.jit(se3.rotate_points)
    print(f"{'kernel':34s} {'matmul us':>10s} {'rotate_points us':>17s} {'ratio':>6s} {'max diff':>9s}")
    kernels = ((f"(N, 3) x (3, 3), N = {len(p)}", (C, p)), ("64 x (100, 3) x (3, 3)", (C_batch, p_batch)))
    for label, (rot, pts) in kernels:
        a, b = _median_us(matmul, rot, pts), _median_us(broadcast, rot, pts)
        diff = float(np.abs(np.asarray(matmul(rot, pts)) - np.asarray(broadcast(rot, pts))).max())
        print(f"{label:34s} {a:10.1f} {b:17.1f} {a / b:6.2f} {diff:9.1e}")

    camera = StereoCamera(fu=200.0, fv=200.0, cu=128.0, cv=64.0, baseline=0.24)
    n = _POINTS.value // 2
    points = np.stack([rng.uniform(-4, 4, n), rng.uniform(-1, 1.5, n), rng.uniform(3, 25, n)], 1)
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = [0.05, 0.0, -1.0]
    uvd_src = points_to_stereo(jnp.asarray(points, jnp.float32), camera)
    uvd_trg = points_to_stereo(se3.transform_points(jnp.asarray(T), jnp.asarray(points, jnp.float32)), camera)
    refine = jax.jit(functools.partial(refine_pose, camera=camera, iterations=5, huber=1.0))
    us = _median_us(refine, jnp.eye(4), uvd_src, uvd_trg + 0.2, jnp.ones(n, bool))
    print(f"\nrefine_pose, 5 Gauss-Newton steps on {n} correspondences: {us:.0f} us")


if __name__ == "__main__":
    app.run(main)
