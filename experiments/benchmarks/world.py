"""World rendering benchmark: stereo frames per second and the extrapolated default-world time.

    python -m experiments.benchmarks.world [--frames-per-experience 6] [--workers 2] [--json PATH]

(a) Renders `--frames-per-experience` stereo frames of every experience of the default world in
    this process (one core), with noise and shadows, exactly as `make_world` does; prints wall and
    CPU milliseconds per stereo frame by experience and the extrapolated time of the whole default
    world on `--workers` render processes (rendering only; the parent's PNG writing overlaps it).
(b) Baseline, same run: the camera rays of a few frames cast against every primitive (no screen
    rectangles), against the culled cast that the renderer uses; prints both times, the ratio and
    whether both give the same depth.
"""

import argparse
import json
import time

import cv2
import numpy as np

from experiments.configs.world import get_config
from selfsup_jax.plain import plain_config
from selfsup_jax.world import build_world, calibration, cast, experience_conditions, make_drives, render_stereo
from selfsup_jax.world.raycast import ground_hit, primitive_hit
from selfsup_jax.world.render import camera_rays


def brute_force_depth(world, T_world_cam, calib) -> np.ndarray:
    """(H·W,) depth: every pixel's ray against every primitive, no culling."""
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = camera_rays(calib) @ R.T
    depth = ground_hit(o[2], d[:, 2])
    for j in range(len(world.primitives)):
        t, _ = primitive_hit(world.primitives, j, o[0], o[1], o[2], d[:, 0], d[:, 1], d[:, 2], 0.05)
        depth = np.minimum(depth, t)
    return depth


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames-per-experience", type=int, default=6)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the figures to this file")
    args = parser.parse_args()
    cv2.setNumThreads(1)

    config = plain_config(get_config())
    t0 = time.perf_counter()
    world = build_world(config)
    build_s = time.perf_counter() - t0
    calib = calibration(config)
    conditions = experience_conditions(config)
    drives = make_drives(world.route, config)
    n = int(config["frames_per_experience"])
    frames = np.linspace(3, n - 4, args.frames_per_experience).round().astype(int)

    rows = []
    for i, (cond, drive) in enumerate(zip(conditions, drives)):
        w0, c0 = time.perf_counter(), time.process_time()
        for k in frames:
            render_stereo(world, drive.T_world_cam[k], calib, cond, noise_seed=[0, i, int(k)])
        rows.append({"experience": i, "label": cond["label"],
                     "wall_ms": 1e3 * (time.perf_counter() - w0) / len(frames),
                     "cpu_ms": 1e3 * (time.process_time() - c0) / len(frames)})
        print(f"exp {i:2d} {cond['label']:9s} {rows[-1]['wall_ms']:6.1f} ms wall  "
              f"{rows[-1]['cpu_ms']:6.1f} ms CPU per stereo frame")
    wall_ms = float(np.mean([r["wall_ms"] for r in rows]))
    cpu_ms = float(np.mean([r["cpu_ms"] for r in rows]))
    total = n * len(conditions)
    print(f"mean {wall_ms:.1f} ms wall, {cpu_ms:.1f} ms CPU per stereo frame "
          f"({1e3 / wall_ms:.1f} frames/s per process); world build {build_s:.1f} s")
    print(f"default world: {total} stereo frames; extrapolated rendering time on {args.workers} processes: "
          f"{total * wall_ms / 1e3 / args.workers:.0f} s (wall rate), {total * cpu_ms / 1e3 / args.workers:.0f} s "
          f"(CPU rate)")

    # Baseline: no culling.
    poses = [drives[5].T_world_cam[k] for k in frames[:3]]
    t0 = time.process_time()
    culled = [cast(world, T, calib).depth for T in poses]
    culled_ms = 1e3 * (time.process_time() - t0) / len(poses)
    t0 = time.process_time()
    brute = [brute_force_depth(world, T, calib) for T in poses]
    brute_ms = 1e3 * (time.process_time() - t0) / len(poses)
    same = all(np.array_equal(a, b) for a, b in zip(culled, brute))
    print(f"camera-ray cast: culled (with surface frames) {culled_ms:.1f} ms, brute force over "
          f"{len(world.primitives)} primitives {brute_ms:.1f} ms CPU: {brute_ms / culled_ms:.1f}x; same depth: {same}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"per_experience": rows, "wall_ms_per_stereo_frame": wall_ms,
                       "cpu_ms_per_stereo_frame": cpu_ms, "world_build_s": build_s,
                       "extrapolated_world_s_wall": total * wall_ms / 1e3 / args.workers,
                       "extrapolated_world_s_cpu": total * cpu_ms / 1e3 / args.workers,
                       "workers": args.workers, "cast_culled_ms": culled_ms, "cast_brute_ms": brute_ms,
                       "cast_speedup": brute_ms / culled_ms, "cast_same_depth": same}, f, indent=1)


if __name__ == "__main__":
    main()
