"""Generation of the multi-experience world dataset (folder format) from a world config.

Workers render frames; the parent alone writes them, in order, through `DatasetWriter`, so the
output appears atomically and never holds more than a few frames in memory. The dataset metadata
records the whole config, from which `world_from_metadata` rebuilds the exact scene, drives and
conditions (e.g. to re-render exact disparity for an evaluation).
"""

from __future__ import annotations

import multiprocessing
import os
import pathlib
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from selfsup_jax.data import DatasetWriter, StereoCalibration, default_T_sv
from selfsup_jax.plain import plain_config
from selfsup_jax.progress import Progress
from selfsup_jax.world.lighting import conditions_for_hour
from selfsup_jax.world.render import render_stereo
from selfsup_jax.world.route import Route
from selfsup_jax.world.scene import World, build_route, build_world
from selfsup_jax.world.trajectory import Drive, make_drive

GENERATOR = "selfsup_jax.world"


_REQUIRED = {
    "": ("seed", "hours", "frames_per_experience", "route", "scene", "camera", "trajectory", "lighting", "sensor"),
    "route": ("length", "lead_in", "run_out", "wavelengths", "max_curvature"),
    "scene": ("tile_size", "road_half_width", "shoulder_width", "clearance", "near_spacing", "far_spacing",
              "far_lateral", "structure_mix"),
    "camera": ("width", "height", "focal_ratio", "baseline", "mount_height", "pitch_down_deg"),
    "trajectory": ("max_lateral_offset", "offset_wavelengths", "max_extra_yaw_deg", "yaw_wavelengths",
                   "speed_variation", "speed_wavelengths", "end_ramp", "frame_interval"),
}


def validate_config(config: Mapping[str, Any]) -> None:
    """Raises ValueError naming the field of a world config that is missing or out of range."""
    def fail(field, why):
        raise ValueError(f"world config: field '{field}' {why}")

    for block, keys in _REQUIRED.items():
        values = config if not block else config[block]
        for key in keys:
            if key not in values:
                fail(f"{block}.{key}".lstrip("."), "is missing")
    hours = list(config["hours"])
    if not hours or any(not np.isfinite(float(h)) for h in hours):
        fail("hours", f"must be a non-empty list of finite hours, got {hours}")
    if any(b < a for a, b in zip(hours, hours[1:])):
        fail("hours", f"must be in temporal order, got {hours}")
    if int(config["frames_per_experience"]) < 2:
        fail("frames_per_experience", f"must be at least 2, got {config['frames_per_experience']}")
    size = int(config["scene"]["tile_size"])
    if size < 4 or size & (size - 1):
        fail("scene.tile_size", f"must be a power of two >= 4, got {size}")
    for key in ("length", "max_curvature"):
        if not float(config["route"][key]) > 0:
            fail(f"route.{key}", f"must be positive, got {config['route'][key]}")
    if not float(config["scene"]["near_spacing"]) > 0 or not float(config["scene"]["far_spacing"]) > 0:
        fail("scene.near_spacing", "and far_spacing must be positive")
    mix = config["scene"]["structure_mix"]
    if not mix or any(float(v) < 0 for v in mix.values()) or sum(float(v) for v in mix.values()) <= 0:
        fail("scene.structure_mix", f"needs non-negative weights with a positive sum, got {dict(mix)}")
    if not 0 <= float(config["trajectory"]["speed_variation"]) < 1:
        fail("trajectory.speed_variation", "must lie in [0, 1)")
    if not float(config["camera"]["focal_ratio"]) > 0:
        fail("camera.focal_ratio", "must be positive")


def calibration(config: Mapping[str, Any]) -> StereoCalibration:
    """The rig of a world config: pinhole with fu = fv = focal_ratio · width, centred principal point."""
    cam = config["camera"]
    width, height = int(cam["width"]), int(cam["height"])
    f = float(cam["focal_ratio"]) * width
    return StereoCalibration(
        fu=f, fv=f, cu=(width - 1) / 2, cv=(height - 1) / 2, baseline=float(cam["baseline"]),
        width=width, height=height,
        T_sv=default_T_sv(float(cam["mount_height"]), float(cam["pitch_down_deg"])),
        source="world config 'camera'")


def seasonal_state(config: Mapping[str, Any], index: int) -> dict[str, float] | None:
    """Seasonal albedo change of experience `index` when `seasons` is on: autumn colours over the
    first half of the experiences, then snow cover over the second half."""
    if not config.get("seasons", False):
        return None
    n = len(config["hours"])
    phase = index / max(n - 1, 1)
    return {"autumn": float(np.clip(2 * phase, 0, 1)), "snow": float(np.clip(2 * phase - 1, 0, 1))}


def experience_conditions(config: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Conditions dict of every experience, in the config's (temporal) order."""
    return [conditions_for_hour(float(hour), config["lighting"], config["sensor"], seasonal_state(config, i))
            for i, hour in enumerate(config["hours"])]


def experience_names(config: Mapping[str, Any]) -> list[str]:
    names = []
    for i, hour in enumerate(config["hours"]):
        minutes = int(round(float(hour) * 60))
        names.append(f"exp{i:02d}_{minutes // 60:02d}{minutes % 60:02d}")
    return names


def make_drives(route: Route, config: Mapping[str, Any]) -> list[Drive]:
    """The drive of every experience (deterministic from the seed)."""
    calib = calibration(config)
    drives = []
    for i, hour in enumerate(config["hours"]):
        rng = np.random.default_rng([int(config["seed"]), 1000 + i])
        drives.append(make_drive(route, rng, int(config["frames_per_experience"]), calib.T_sv,
                                 config["trajectory"], start_time=float(hour) * 3600.0))
    return drives


def _frame_seed(config: Mapping[str, Any], experience: int, frame: int) -> list[int]:
    return [int(config["seed"]), 2000 + experience, frame]


# Per-process state of the render workers (built once by `_init_worker`).
_STATE: dict[str, Any] = {}


def _init_worker(config: Mapping[str, Any]) -> None:
    cv2.setNumThreads(1)
    world = build_world(config)
    _STATE.update(config=config, world=world, calib=calibration(config),
                  conditions=experience_conditions(config), drives=make_drives(world.route, config))


def _render_task(task: tuple[int, Sequence[int]]) -> list[tuple[np.ndarray, np.ndarray]]:
    experience, frames = task
    s = _STATE
    drive = s["drives"][experience]
    return [render_stereo(s["world"], drive.T_world_cam[k], s["calib"], s["conditions"][experience],
                          noise_seed=_frame_seed(s["config"], experience, k))[:2] for k in frames]


def _tasks(config: Mapping[str, Any], chunk: int) -> list[tuple[int, list[int]]]:
    n = int(config["frames_per_experience"])
    return [(i, list(range(k, min(k + chunk, n)))) for i in range(len(config["hours"]))
            for k in range(0, n, chunk)]


def _rendered(config: Mapping[str, Any], workers: int, chunk: int) -> Iterator[list]:
    tasks = _tasks(config, chunk)
    if workers <= 1:
        _init_worker(config)
        try:
            yield from map(_render_task, tasks)
        finally:
            _STATE.clear()
        return
    # 'spawn' builds each worker from the config alone: no state inherited from the parent process.
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, initializer=_init_worker, initargs=(config,)) as pool:
        yield from pool.imap(_render_task, tasks)


def generate_world(config: Any, out: str | pathlib.Path, overwrite: bool = False,
                   workers: int | None = None, chunk: int = 8) -> dict[str, Any]:
    """Renders every experience of `config` into the folder-format dataset `out`.

    Args:
      config: world config (ConfigDict or mapping; see experiments/configs/world.py).
      out: dataset folder; refused if it exists unless `overwrite`.
      workers: render processes (default config.workers; 1 renders in this process).
      chunk: frames per task handed to a worker.
    Returns:
      {'path', 'experiences', 'frames', 'seconds', 'frames_per_second'}.
    """
    config = plain_config(config)
    validate_config(config)
    out = pathlib.Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass --overwrite to replace it)")
    workers = int(config.get("workers", 1) if workers is None else workers)
    workers = max(1, min(workers, os.cpu_count() or 1))
    calib = calibration(config)
    conditions = experience_conditions(config)
    names = experience_names(config)
    n_frames = int(config["frames_per_experience"])
    drives = make_drives(build_route(config), config)
    metadata = {"generator": GENERATOR, "world_config": config,
                "description": "procedural multi-experience stereo world, dawn to night"}
    start = time.perf_counter()
    progress = Progress("render world", total=n_frames * len(names), unit="frames")
    results = _rendered(config, workers, chunk)
    try:
        with DatasetWriter(out, config.get("name", out.name), metadata, overwrite=overwrite) as writer:
            for name, cond, drive in zip(names, conditions, drives):
                with writer.experience(name, calib, cond) as ew:
                    while len(ew) < n_frames:
                        for left, right in next(results):
                            k = len(ew)
                            ew.add_frame(left, right, drive.times[k], drive.T_world_cam[k])
                            progress.update(extra=f"{name} ({cond['label']})")
    finally:
        results.close()  # stops the worker pool, also on error
    seconds = time.perf_counter() - start
    progress.close()
    total = n_frames * len(names)
    return {"path": str(out), "experiences": len(names), "frames": total, "seconds": seconds,
            "frames_per_second": total / seconds}


def world_from_metadata(metadata: Mapping[str, Any]) -> tuple[World, dict[str, Any]]:
    """Rebuilds the world of a generated dataset from its `dataset.json` metadata.

    Returns the world and the (plain) config. Raises ValueError if the metadata is not a world's.
    """
    if metadata.get("generator") != GENERATOR or "world_config" not in metadata:
        raise ValueError("dataset metadata has no 'world_config' from selfsup_jax.world "
                         "(was it generated by experiments.make_world?)")
    config = metadata["world_config"]
    return build_world(config), config
