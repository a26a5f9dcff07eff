"""Helpers of the world report (experiments.world_report) and the report command on the tiny world."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from experiments.configs.world import get_config
from selfsup_jax.evaluation import world_inliers
from selfsup_jax.plain import plain_config
from selfsup_jax.world import build_world, calibration, exact_disparity, experience_conditions, make_drives, render_stereo
from selfsup_jax.world import report as wr
from selfsup_jax.world.render import T_left_right, render_depth

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_place_frames_are_the_nearest_cameras():
    rng = np.random.default_rng(0)
    poses = []
    for n in (20, 25):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, 3] = rng.uniform(-10, 10, (n, 3))
        poses.append(T)
    places = rng.uniform(-10, 10, (7, 3))
    frames = wr.place_frames(poses, places)
    for e, T in enumerate(poses):
        for p, x in enumerate(places):
            dist = [np.linalg.norm(T[k, :3, 3] - x) for k in range(len(T))]
            assert frames[e, p] == int(np.argmin(dist))


def test_inliers_by_gap_averages_each_diagonal():
    m = np.full((4, 4, 2), np.nan)
    for a in range(4):
        for b in range(4):
            if a != b:
                m[a, b] = [10 * abs(a - b) + a, 10 * abs(a - b) + b]
    gaps = world_inliers.inliers_by_gap(m)
    # Gap g pairs (a, a+g): mean over places of (10g + a, 10g + a + g), then over a.
    for g in (1, 2, 3):
        expected = np.mean([10 * g + a + g / 2 for a in range(4 - g)])
        assert gaps[g] == pytest.approx(expected)


def test_disparity_and_photometric_metrics_on_an_exact_pair():
    config = plain_config(get_config("tiny"))
    world = build_world(config)
    calib = calibration(config)
    T = make_drives(world.route, config)[1].T_world_cam[12]
    cond = experience_conditions(config)[1]
    left, right, depth = render_stereo(world, T, calib, cond, noise_seed=None)
    depth_r = render_depth(world, T @ T_left_right(calib), calib)
    photo = wr.photometric_consistency(left, right, depth, depth_r, calib)
    assert photo["mean_abs_diff"] < 2.5 and photo["visible_fraction"] > 0.6
    # Swapping in an unrelated right image makes the same metric large: it measures alignment.
    other, _, _ = render_stereo(world, make_drives(world.route, config)[1].T_world_cam[20], calib, cond)
    assert wr.photometric_consistency(left, other, depth, depth_r, calib)["mean_abs_diff"] > 10
    acc = wr.disparity_accuracy(left, right, depth, calib)
    assert acc["median_abs_error_px"] < 0.5 and acc["coverage"] > 0.5
    # Occlusion mask: pixels whose match would fall left of the right image are never visible.
    vis = wr.visible_in_right(depth, depth_r, calib)
    u_right = np.arange(calib.width)[None, :] - exact_disparity(depth, calib)
    assert not vis[u_right < 0].any()


@pytest.mark.slow
def test_world_report_command_on_the_tiny_world(tmp_path):
    data, out = tmp_path / "world", tmp_path / "report"
    subprocess.run([sys.executable, "-m", "experiments.make_world", "--config=experiments/configs/world.py:tiny",
                    f"--out={data}"], cwd=REPO, check=True, capture_output=True, timeout=600)
    proc = subprocess.run([sys.executable, "-m", "experiments.world_report", f"--data={data}", f"--out={out}",
                           "--orb_places=4", "--disparity_frames=2", "--photometric_frames=2"],
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert len(report["experiences"]) == 4
    assert set(report["checks"]) == {"sgbm_day_median_le_0.5px", "orb_gap1_at_least_3x_noon_night"}
    for name in ("contact_sheet.png", "disparity.png", "orb_inliers.png", "report.md"):
        assert (out / name).is_file()
