"""The procedural world: exact ray casting, stereo consistency, shadows, lighting, drives,
generation through the real command, determinism."""

import dataclasses
import json
import math
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from experiments.configs.world import get_config
from selfsup_jax.data import StereoCalibration, default_T_sv, load_dataset
from selfsup_jax.plain import plain_config
from selfsup_jax.world import (
    build_world,
    calibration,
    exact_disparity,
    experience_conditions,
    generate_world,
    make_drives,
    render_depth,
    render_frame,
    render_stereo,
)
from selfsup_jax.world.lighting import conditions_for_hour, sun_direction
from selfsup_jax.world.raycast import BOX, CYLINDER, caster_grid, primitive_hit, screen_rectangles
from selfsup_jax.world.render import T_left_right
from selfsup_jax.world.scene import Primitives
from selfsup_jax.world.textures import TextureAtlas, mip_pyramid

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny():
    config = plain_config(get_config("tiny"))
    world = build_world(config)
    return config, world, calibration(config)


def _flat_world(world, primitives=None):
    """The same world with only the given primitives (none: a bare ground plane)."""
    if primitives is None:
        primitives = Primitives.from_lists(*([[]] * 7))
    return dataclasses.replace(world, primitives=primitives)


def _camera_pose(x, y, yaw, height, pitch_deg):
    """T_world_cam of a camera on a vehicle at (x, y) heading `yaw`, via the data module's T_sv."""
    T_wv = np.eye(4)
    T_wv[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T_wv[:2, 3] = (x, y)
    return T_wv @ np.linalg.inv(default_T_sv(height, pitch_deg))


def _calib(width=64, height=32, f=32.0):
    return StereoCalibration(fu=f, fv=f, cu=(width - 1) / 2, cv=(height - 1) / 2, baseline=0.24,
                             width=width, height=height)


def test_ground_depth_matches_closed_form(tiny):
    _, world, _ = tiny
    calib = _calib()
    h, pitch = 1.5, 15.0
    depth = render_depth(_flat_world(world), _camera_pose(3.0, -2.0, 0.7, h, pitch), calib)
    # Ray ((u-cu)/fu, (v-cv)/fv, 1) of a camera pitched down by θ descends by sinθ + cosθ (v-cv)/fv
    # per metre of depth, whatever u and the heading.
    th = math.radians(pitch)
    drop = math.sin(th) + math.cos(th) * (np.arange(calib.height) - calib.cv) / calib.fv
    expected = np.where(drop > 0, h / np.where(drop > 0, drop, 1.0), np.inf)[:, None].repeat(calib.width, 1)
    below = np.isfinite(expected)
    assert below.any() and (~below).any()
    np.testing.assert_allclose(depth[below], expected[below], rtol=1e-5)
    assert np.all(np.isinf(depth[~below]))


def test_box_and_cylinder_depth_in_front(tiny):
    _, world, _ = tiny
    calib = _calib()
    prims = Primitives.from_lists(kind=[BOX, CYLINDER], centre=[[6.0, 0.0], [4.0, 3.0]],
                                  half=[[1.0, 1.5], [0.5, 0.5]], yaw=[0.0, 0.0], z0=[0.0, 0.0],
                                  z1=[3.0, 3.0], material=["brick", "bark"])
    # Level camera at 1.5 m looking along +x: the box's front face is the plane x = 5.
    T = _camera_pose(0.0, 0.0, 0.0, 1.5, 0.0)
    depth = render_depth(_flat_world(world, prims), T, calib)
    u = np.arange(calib.width) - calib.cu
    v = np.arange(calib.height) - calib.cv
    # A ray at depth 5 is at lateral y = -u/fu * 5 and height 1.5 - v/fv * 5.
    lateral = -u[None, :] / calib.fu * 5.0
    height = 1.5 - v[:, None] / calib.fv * 5.0
    on_face = (np.abs(lateral) < 1.5 - 0.05) & (height > 0.05) & (height < 2.95)
    assert on_face.sum() > 50
    np.testing.assert_allclose(depth[on_face], 5.0, rtol=1e-6)
    # The cylinder's axis at (4, 3) is seen along the ray with -u/fu = 0.75: nearest point at 4 - ...
    col = int(round(calib.cu - 0.75 * calib.fu))
    ray = np.array([1.0, -(col - calib.cu) / calib.fu])  # world (x, y) per metre of depth
    centre = np.array([4.0, 3.0])
    # Solve |t ray - centre| = r for the smaller t (closed form, in the test).
    a, b, c = ray @ ray, -2 * ray @ centre, centre @ centre - 0.25
    t = (-b - math.sqrt(b * b - 4 * a * c)) / (2 * a)
    row = int(round(calib.cv))
    assert depth[row, col] == pytest.approx(t, rel=1e-6)


def _inside(prims, j, p, eps=1e-7):
    """(N,) bool: points (N, 3) inside primitive j, grown by eps (NumPy reference)."""
    p = np.atleast_2d(p)
    c, s = math.cos(prims.yaw[j]), math.sin(prims.yaw[j])
    rx, ry = p[:, 0] - prims.centre[j, 0], p[:, 1] - prims.centre[j, 1]
    ok = (p[:, 2] >= prims.z0[j] - eps) & (p[:, 2] <= prims.z1[j] + eps)
    if prims.kind[j] == BOX:
        lx, ly = c * rx + s * ry, -s * rx + c * ry
        return ok & (np.abs(lx) <= prims.half[j, 0] + eps) & (np.abs(ly) <= prims.half[j, 1] + eps)
    return ok & (np.hypot(rx, ry) <= prims.half[j, 0] + eps)


def test_primitive_hit_properties():
    rng = np.random.default_rng(0)
    prims = Primitives.from_lists(kind=[BOX, CYLINDER], centre=[[0.0, 0.0], [0.5, -0.3]],
                                  half=[[1.2, 0.4], [0.7, 0.7]], yaw=[0.6, 0.0], z0=[0.0, 0.5],
                                  z1=[2.0, 1.7], material=["paint", "foliage"])
    ts = np.linspace(0, 20, 4001)
    for j in range(2):
        o = rng.uniform(-6, 6, (300, 3))
        o[:, 2] = rng.uniform(0, 4, 300)
        # Aim near the primitive so that both hits and misses occur.
        target = np.column_stack([prims.centre[j] + rng.uniform(-2, 2, (300, 2)), rng.uniform(-0.5, 2.5, 300)])
        d = (target - o) / 10.0
        t, _ = primitive_hit(prims, j, o[:, 0], o[:, 1], o[:, 2], d[:, 0], d[:, 1], d[:, 2])
        hits = 0
        for k in range(300):
            if _inside(prims, j, o[k], eps=-1e-9)[0]:
                continue  # origins inside the solid are not a use case
            inside = _inside(prims, j, o[k] + ts[:, None] * d[k])
            if np.isfinite(t[k]):
                hits += 1
                # The hit is on the surface: just before it outside, just after it inside.
                assert _inside(prims, j, o[k] + t[k] * d[k], eps=1e-6)[0]
                assert not _inside(prims, j, o[k] + (t[k] - 1e-4) * d[k], eps=0)[0]
                assert not inside[ts < t[k] - 1e-2].any()
            else:
                # No hit: dense sampling of the ray finds no point inside either.
                assert not inside.any()
        assert 50 < hits < 280


def test_screen_rectangles_contain_projected_hull_points():
    rng = np.random.default_rng(1)
    calib = _calib(80, 40, 40.0)
    hulls = rng.normal(0, 2, (30, 8, 3)) + np.array([0, 0, 2.0])  # many straddle the near plane
    rects = screen_rectangles(hulls, calib.fu, calib.fv, calib.cu, calib.cv, calib.width, calib.height)
    for hull, (u0, u1, v0, v1) in zip(hulls, rects):
        w = rng.dirichlet(np.ones(8), 2000)
        p = w @ hull
        p = p[p[:, 2] >= 0.05]
        u = calib.fu * p[:, 0] / p[:, 2] + calib.cu
        v = calib.fv * p[:, 1] / p[:, 2] + calib.cv
        seen = (u > -0.5) & (u < calib.width - 0.5) & (v > -0.5) & (v < calib.height - 0.5)
        if seen.any():
            assert u0 <= u1 and v0 <= v1
            assert np.all((u[seen] >= u0 - 0.5) & (u[seen] <= u1 + 0.5))
            assert np.all((v[seen] >= v0 - 0.5) & (v[seen] <= v1 + 0.5))


def test_caster_grid_lists_every_caster(tiny):
    _, world, _ = tiny
    prims = world.primitives
    L = np.array([0.5, -0.4, 0.35])
    L /= np.linalg.norm(L)
    grid = caster_grid(prims, L)
    rng = np.random.default_rng(2)
    lo, hi = prims.centre.min(0) - 10, prims.centre.max(0) + 10
    pts = np.column_stack([rng.uniform(lo[0], hi[0], 3000), rng.uniform(lo[1], hi[1], 3000),
                           rng.uniform(0, 2, 3000)])
    point, j = grid.pairs(pts[:, :2])
    listed = set(zip(point.tolist(), j.tolist()))
    found = 0
    for k in range(len(prims)):
        t, _ = primitive_hit(prims, k, pts[:, 0], pts[:, 1], pts[:, 2], L[0], L[1], L[2])
        for i in np.nonzero(np.isfinite(t))[0]:
            found += 1
            assert (i, k) in listed
    assert found > 20


def test_atlas_sampling_matches_reference_bilinear():
    rng = np.random.default_rng(3)
    tiles = {"a": rng.random((16, 16, 3)).astype(np.float32), "b": rng.random((16, 16, 3)).astype(np.float32)}
    atlas = TextureAtlas.build(tiles, {"a": 0.01, "b": 0.02})
    levels = mip_pyramid(tiles["b"])

    def reference(level, x, y):
        n = level.shape[0]
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        g = lambda yy, xx: level[yy % n, xx % n]
        return ((1 - fy) * ((1 - fx) * g(y0, x0) + fx * g(y0, x0 + 1))
                + fy * ((1 - fx) * g(y0 + 1, x0) + fx * g(y0 + 1, x0 + 1)))

    x = rng.uniform(-100, 100, 500)
    y = rng.uniform(-100, 100, 500)
    for level in (0, 1, 2):
        # A footprint of exactly 2^l texels selects level l alone; level-l texel j sits at (j+0.5)2^l-0.5.
        got = atlas.sample(1, x, y, np.full(500, 2.0 ** level))
        s = 0.5 ** level
        np.testing.assert_allclose(got, reference(levels[level], (x + 0.5) * s - 0.5, (y + 0.5) * s - 0.5),
                                   atol=2e-3)
    mid = atlas.sample(1, x, y, np.full(500, 2.0 ** 1.5))
    lo, hi = atlas.sample(1, x, y, np.full(500, 2.0)), atlas.sample(1, x, y, np.full(500, 4.0))
    np.testing.assert_allclose(mid, 0.5 * (lo + hi), atol=2e-3)
    # Periodic, and the other strip is a different texture.
    np.testing.assert_allclose(atlas.sample(1, x + 16, y - 32, np.ones(500)), atlas.sample(1, x, y, np.ones(500)),
                               atol=2e-3)
    assert np.abs(atlas.sample(0, x, y, np.ones(500)) - atlas.sample(1, x, y, np.ones(500))).mean() > 0.1


def _warp(right, disparity):
    """Right image sampled at (u - d, v) by linear interpolation along the row (NumPy reference)."""
    h, w = disparity.shape
    u = np.arange(w)[None, :] - disparity
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    f = np.clip(u - u0, 0, 1)
    rows = np.arange(h)[:, None]
    return (1 - f) * right[rows, u0] + f * right[rows, u0 + 1]


def test_right_image_is_left_warped_by_exact_disparity(tiny):
    config, world, calib = tiny
    drives = make_drives(world.route, config)
    conditions = experience_conditions(config)[1]  # noon
    errors = []
    for k in (3, 15, 26):
        T = drives[1].T_world_cam[k]
        left, right, depth = render_stereo(world, T, calib, conditions, noise_seed=None, shadows=False)
        depth_right = render_depth(world, T @ T_left_right(calib), calib)
        d = exact_disparity(depth, calib)
        grey_l = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(float)
        grey_r = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY).astype(float)
        warped = _warp(grey_r, d)
        # Visible in the right camera: the right depth at the matching pixel is the same surface.
        u_r = np.clip(np.round(np.arange(calib.width)[None, :] - d).astype(int), 0, calib.width - 1)
        z_r = depth_right[np.arange(calib.height)[:, None], u_r]
        with np.errstate(invalid="ignore"):
            visible = np.isfinite(depth) & (np.arange(calib.width)[None, :] - d >= 0) & \
                (np.abs(z_r - depth) < 0.01 * depth)
        assert visible.mean() > 0.6
        errors.append(np.abs(grey_l - warped)[visible])
    err = np.concatenate(errors)
    assert err.mean() < 2.0
    assert np.percentile(err, 99) < 20.0
    # The same comparison without the disparity shift is much worse: the test can fail.
    assert np.abs(grey_l - grey_r)[visible].mean() > 3 * err.mean()


def test_point_behind_box_is_in_shadow(tiny):
    config, world, _ = tiny
    calib = _calib(96, 48, 48.0)
    box = Primitives.from_lists(kind=[BOX], centre=[[0.0, 0.0]], half=[[1.0, 1.0]], yaw=[0.0], z0=[0.0],
                                z1=[2.0], material=["brick"])
    w = _flat_world(world, box)
    # Sun in the east at 45°: the box's shadow covers x in [-3, -1], |y| <= 1 on the ground.
    cond = dict(conditions_for_hour(12.0, config["lighting"], config["sensor"]))
    cond["sun_direction"] = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)]
    T = _camera_pose(0.0, -7.0, math.pi / 2, 4.0, 25.0)  # looking north at the box, from above

    def pixel(p):
        q = np.linalg.inv(T) @ np.append(p, 1.0)
        return int(round(calib.cv + calib.fv * q[1] / q[2])), int(round(calib.cu + calib.fu * q[0] / q[2]))

    cond["headlight_rgb"] = [0.0, 0.0, 0.0]
    with_shadows, _ = render_frame(w, T, calib, cond, shadows=True)
    without, _ = render_frame(w, T, calib, cond, shadows=False)

    def linear(image, rc):  # inverse sRGB of one pixel, per channel
        c = image[rc].astype(float) / 255.0
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)

    shadowed, lit = pixel([-2.0, 0.0, 0.0]), pixel([2.5, -0.3, 0.0])
    sky, sun = np.array(cond["sky_rgb"]), np.array(cond["sun_rgb"])
    # Same albedo in both renders, so the ratio is the irradiance ratio: sky only vs sky + sun cos 45°.
    np.testing.assert_allclose(linear(with_shadows, shadowed) / linear(without, shadowed),
                               sky / (sky + sun * math.sin(math.pi / 4)), atol=0.03)
    np.testing.assert_allclose(linear(with_shadows, lit), linear(without, lit), rtol=0.02)


def test_sun_position_closed_form():
    lat, dec = math.radians(43.8), math.radians(20.0)
    noon = sun_direction(13.3, lat, dec, 13.3)
    assert math.degrees(math.asin(noon[2])) == pytest.approx(90 - 43.8 + 20.0, abs=1e-9)
    assert noon[0] == pytest.approx(0.0, abs=1e-12) and noon[1] < 0  # due south
    morning, evening = sun_direction(9.3, lat, dec, 13.3), sun_direction(17.3, lat, dec, 13.3)
    assert morning[0] > 0 and evening[0] < 0 and morning[2] == pytest.approx(evening[2])
    np.testing.assert_allclose(np.linalg.norm(morning), 1.0)


def test_conditions_go_from_day_to_dark_and_noisy():
    config = plain_config(get_config())
    conds = experience_conditions(config)
    hours = [c["hour"] for c in conds]
    assert hours == sorted(hours) and len(conds) >= 12
    noon = max(conds, key=lambda c: c["sun_elevation"])
    night = conds[-1]
    assert night["label"] == "night" and noon["label"] == "noon"
    assert night["ambient"] < 0.01 * noon["ambient"] and max(night["sun_rgb"]) == 0
    assert night["noise_sigma"] > 3 * noon["noise_sigma"]
    low = next(c for c in conds if 0 < c["sun_elevation"] < math.radians(12) and c["sun_rgb"][2] > 0)
    # A low sun is redder than the noon sun.
    assert low["sun_rgb"][0] / low["sun_rgb"][2] > 1.5 * noon["sun_rgb"][0] / noon["sun_rgb"][2]
    json.dumps(conds)  # metadata must be JSON


def test_drives_share_start_and_end_and_stay_near_the_route():
    config = plain_config(get_config())
    from selfsup_jax.world import build_route

    route = build_route(config)
    drives = make_drives(route, config)
    for d in drives:
        np.testing.assert_allclose(d.T_world_cam[0], drives[0].T_world_cam[0], atol=1e-9)
        np.testing.assert_allclose(d.T_world_cam[-1], drives[0].T_world_cam[-1], atol=1e-9)
        assert np.max(np.abs(d.offset)) <= config["trajectory"]["max_lateral_offset"] + 1e-9
        # Distance from the centreline, measured independently on the route samples.
        xy = d.T_world_vehicle[:, :2, 3]
        dist = np.min(np.linalg.norm(xy[:, None] - route.xy[None, ::2], axis=-1), axis=1)
        assert np.max(dist) < 0.6
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert 0.7 < step.min() / step.mean() and step.max() / step.mean() < 1.3
        yaw_dev = np.angle(np.exp(1j * (d.heading - route.heading_at(d.s))))
        assert np.max(np.abs(np.degrees(yaw_dev))) < 8.0
        # The camera sits at the mount height.
        np.testing.assert_allclose(d.T_world_cam[:, 2, 3], config["camera"]["mount_height"], atol=1e-9)
    # Different experiences take different paths and do not align frame by frame.
    assert max(np.abs(d.s - drives[0].s).max() for d in drives) > 3.0
    assert min(np.abs(d.offset - drives[0].offset).max() for d in drives[1:]) > 0.1


def test_make_world_command_writes_a_readable_dataset(tmp_path):
    out = tmp_path / "world"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.make_world", "--config=experiments/configs/world.py:tiny",
         f"--out={out}"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "wrote 4 experiences" in proc.stdout and "render world" in proc.stderr
    config = plain_config(get_config("tiny"))
    dataset = load_dataset(out)
    assert len(dataset) == len(config["hours"])
    assert dataset.metadata["world_config"]["seed"] == config["seed"]
    for exp, hour in zip(dataset, config["hours"]):
        assert len(exp) == config["frames_per_experience"]
        assert exp.metadata["hour"] == hour and exp.metadata["label"]
        assert {"sun_elevation", "ambient", "noise_sigma"} <= set(exp.metadata)
        poses = exp.ground_truth()
        assert np.all(np.isfinite(poses))
        left, right = exp.stereo(0)
        assert left.shape == (64, 128, 3) and left.dtype == np.uint8
        assert exp.calibration.width == 128 and exp.calibration.baseline == pytest.approx(0.24)
    # Refuses to overwrite without --overwrite.
    again = subprocess.run(
        [sys.executable, "-m", "experiments.make_world", "--config=experiments/configs/world.py:tiny",
         f"--out={out}"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "already exists" in again.stderr


def _small(seed=0):
    config = get_config("tiny")
    config.hours = (12.0, 22.0)
    config.frames_per_experience = 3
    config.seed = seed
    return config


def test_generation_is_deterministic_and_independent_of_workers(tmp_path):
    a = generate_world(_small(), tmp_path / "a", workers=1)
    b = generate_world(_small(), tmp_path / "b", workers=2)
    c = generate_world(_small(seed=1), tmp_path / "c", workers=1)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    png = pathlib.Path("exp00_1200/left/000001.png")
    assert (tmp_path / "a" / png).read_bytes() != (tmp_path / "c" / png).read_bytes()
    assert a["frames"] == 6 and b["frames"] == 6 and c["frames"] == 6


def test_night_is_darker_and_noisier_than_day(tiny):
    config, world, calib = tiny
    drives = make_drives(world.route, config)
    conds = experience_conditions(config)
    T = drives[0].T_world_cam[10]
    day, _ = render_frame(world, T, calib, conds[1], noise_seed=[0])
    night, _ = render_frame(world, T, calib, conds[-1], noise_seed=[0])
    night2, _ = render_frame(world, T, calib, conds[-1], noise_seed=[1])
    day2, _ = render_frame(world, T, calib, conds[1], noise_seed=[1])
    assert night.mean() < 0.5 * day.mean()
    # Noise: the difference of two draws, relative to the brightness.
    noise_night = np.std(night.astype(float) - night2) / max(night.mean(), 1)
    noise_day = np.std(day.astype(float) - day2) / day.mean()
    assert noise_night > 3 * noise_day


@pytest.mark.parametrize("field, value, message", [
    ("hours", (), "hours"), ("hours", (12.0, 6.0), "temporal order"), ("frames_per_experience", 1, "frames"),
])
def test_bad_config_is_refused_with_the_field_name(tmp_path, field, value, message):
    config = _small()
    setattr(config, field, value)
    with pytest.raises(ValueError, match=message):
        generate_world(config, tmp_path / "w")
    assert not (tmp_path / "w").exists()


def test_bad_tile_size_names_the_field(tmp_path):
    config = _small()
    config.scene.tile_size = 100
    with pytest.raises(ValueError, match="scene.tile_size"):
        generate_world(config, tmp_path / "w")


def test_snow_whitens_upward_surfaces_only(tiny):
    config, world, calib = tiny
    T = make_drives(world.route, config)[0].T_world_cam[12]
    cond = experience_conditions(config)[1]
    snowy = dict(cond, seasonal={"snow": 1.0, "autumn": 0.0})
    hits_depth = render_depth(world, T, calib)
    plain, _ = render_frame(world, T, calib, cond, shadows=False)
    white, _ = render_frame(world, T, calib, snowy, shadows=False)
    ground = np.isfinite(hits_depth) & (np.arange(calib.height)[:, None] > calib.height * 0.8)
    assert white[ground].mean() > plain[ground].mean() + 40
    # The sky is not a surface and does not change.
    sky = ~np.isfinite(hits_depth)
    np.testing.assert_array_equal(white[sky], plain[sky])


def test_seasons_switch_progresses_from_autumn_to_snow():
    config = plain_config(get_config())
    assert all(not c["seasonal"] for c in experience_conditions(config))
    config["seasons"] = True
    seasonal = [c["seasonal"] for c in experience_conditions(config)]
    assert seasonal[0] == {"autumn": 0.0, "snow": 0.0} and seasonal[-1] == {"autumn": 1.0, "snow": 1.0}
    snow = [s["snow"] for s in seasonal]
    assert snow == sorted(snow)
