"""Stage 1 after SeqSLAM: VO validation, experience graph, pair sampling and the build_pairs pipeline."""

import itertools
import json

import cv2
import networkx as nx
import numpy as np
import pytest

from experiments.configs.pairs import get_config
from experiments.configs.world import get_config as get_world_config
from selfsup_jax.data import DataError, Dataset, Experience, StereoCalibration, load_dataset, write_image
from selfsup_jax.data.pairs import TRAIN_FILE, VAL_FILE, read_pairs
from selfsup_jax.place_recognition.graph import ExperienceGraph, invert_map
from selfsup_jax.place_recognition.pairs import sample_pairs
from selfsup_jax.place_recognition.pipeline import build_pairs, match_experiences
from selfsup_jax.place_recognition.validation import (
    NO_CANDIDATE,
    REJECTED,
    VALIDATED,
    DirectCorrespondences,
    validate_matches,
)
from selfsup_jax.world.generate import generate_world


# ---------------------------------------------------------------------------------------------------
# VO validation


def _forward_vo(steps):
    """vo for a camera moving straight ahead (+z) by steps[k] metres between frames k and k+1."""
    vo = np.tile(np.eye(4), (len(steps), 1, 1))
    vo[:, 2, 3] = -np.asarray(steps)  # T_{k+1,k} maps frame-k points into frame k+1
    return vo


def _reference_validation(s_q, s_r, candidates, e, radius, rate):
    """Independent 1-D implementation: positions along a straight route, scalar arithmetic only."""
    n_q, n_r = len(s_q), len(s_r)
    reference, status, dist = [0], [VALIDATED], [0.0]
    qm, rm = 0, 0
    for q in range(1, n_q):

        def d(j):
            return abs((s_r[j] - s_r[rm]) - (s_q[q] - s_q[qm]))

        c = candidates[q]
        if c >= 0 and d(c) <= e:
            reference.append(c), status.append(VALIDATED), dist.append(d(c))
            qm, rm = q, c
            continue
        w = radius + int(np.ceil(rate * (q - qm)))
        window = range(max(0, rm - w), min(n_r, rm + w + 1))
        best = min(window, key=lambda j: (d(j), j))
        reference.append(best), status.append(REJECTED if c >= 0 else NO_CANDIDATE), dist.append(d(best))
    return np.array(reference), np.array(status), np.array(dist)


def test_validation_matches_independent_1d_implementation():
    rng = np.random.default_rng(0)
    steps_q = rng.uniform(0.7, 1.3, 59)
    steps_r = rng.uniform(0.7, 1.3, 69)
    s_q = np.concatenate([[0], np.cumsum(steps_q)])
    s_r = np.concatenate([[0], np.cumsum(steps_r)])
    truth = np.array([int(np.argmin(np.abs(s_r - s))) for s in s_q])
    candidates = truth.copy()
    outliers = [7, 8, 20, 33, 34, 35, 50]
    candidates[outliers] = (truth[outliers] + rng.choice([-1, 1], len(outliers)) * rng.integers(8, 20, len(outliers))
                            ).clip(0, len(s_r) - 1)
    candidates[[0, 1, 2, 57, 58, 59]] = -1  # no full SeqSLAM window at the ends
    out = validate_matches(_forward_vo(steps_q), _forward_vo(steps_r), candidates, threshold=2.0,
                           search_radius=5, search_rate=2.0)
    ref, status, dist = _reference_validation(s_q, s_r, candidates, 2.0, 5, 2.0)
    np.testing.assert_array_equal(out.reference, ref)
    np.testing.assert_array_equal(out.status, status)
    np.testing.assert_allclose(out.distance, dist, atol=1e-9)
    assert set(np.flatnonzero(out.status == REJECTED)) == set(outliers)
    assert np.all(out.status[[1, 2, 57, 58, 59]] == NO_CANDIDATE)
    # Replacements land on the truly nearest reference frame (VO is exact here).
    assert np.all(np.abs(out.reference - truth) <= 1)
    assert out.cost == pytest.approx(np.mean(status != VALIDATED))


def test_rejection_does_not_update_last_validated_match():
    rng = np.random.default_rng(1)
    steps_q = rng.uniform(0.6, 1.4, 19)
    steps_r = rng.uniform(0.6, 1.4, 19)
    s_q = np.concatenate([[0], np.cumsum(steps_q)])
    s_r = np.concatenate([[0], np.cumsum(steps_r)])
    candidates = np.array([int(np.argmin(np.abs(s_r - s))) for s in s_q])
    candidates[10] = 19  # far away: rejected
    out = validate_matches(_forward_vo(steps_q), _forward_vo(steps_r), candidates, threshold=1.5)
    assert out.status[9] == VALIDATED and out.status[10] == REJECTED and out.status[11] == VALIDATED
    c = candidates[11]
    # Anchored at the last validated match (9, candidates[9]) ...
    kept = abs((s_r[c] - s_r[candidates[9]]) - (s_q[11] - s_q[9]))
    # ... not at the rejected frame's replacement.
    moved = abs((s_r[c] - s_r[out.reference[10]]) - (s_q[11] - s_q[10]))
    assert out.candidate_distance[11] == pytest.approx(kept, abs=1e-9)
    assert abs(kept - moved) > 1e-3
    d_rejected = abs((s_r[19] - s_r[candidates[9]]) - (s_q[10] - s_q[9]))
    assert out.candidate_distance[10] == pytest.approx(d_rejected, abs=1e-9)


def test_reanchoring_recovers_from_a_stale_match():
    # The query's VO misjudges its first metres (0.2 m instead of 1 m per frame): with the paper's rule
    # every later, correct candidate is rejected; re-anchoring accepts them once W of them agree.
    steps_q = np.r_[np.full(4, 0.2), np.ones(25)]
    candidates = np.arange(30)
    candidates[:3] = -1
    vo_q, vo_r = _forward_vo(steps_q), _forward_vo(np.ones(29))
    paper = validate_matches(vo_q, vo_r, candidates, threshold=2.0)
    assert np.all(paper.status[5:] == REJECTED) and not paper.reanchored.any()
    out = validate_matches(vo_q, vo_r, candidates, threshold=2.0, reanchor_window=5)
    window = np.flatnonzero(paper.status == REJECTED)[:5]  # the first 5 consecutive rejections
    np.testing.assert_array_equal(window, np.arange(window[0], window[0] + 5))
    np.testing.assert_array_equal(np.flatnonzero(out.reanchored), window)
    assert np.all(out.status[window[0]:] == VALIDATED)
    np.testing.assert_array_equal(out.reference[window[0]:], candidates[window[0]:])
    # A run of candidates that VO cannot reconcile with each other is never re-anchored.
    noisy = candidates.copy()
    noisy[5:] = np.random.default_rng(0).permutation(np.arange(5, 30))
    assert not validate_matches(vo_q, vo_r, noisy, threshold=2.0, reanchor_window=5).reanchored.any()


def _curve_poses(s):
    """T_world_cam along a planar arc (camera y down, turning about it), at arc lengths s (N,)."""
    radius = 15.0
    theta = s / radius
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    # Camera z (forward) is the arc tangent in the x-z plane; rotation about the camera y axis.
    c, n = np.cos(theta), np.sin(theta)
    poses[:, 0, 0], poses[:, 0, 2], poses[:, 2, 0], poses[:, 2, 2] = c, n, -n, c
    poses[:, 0, 3] = radius * (1 - np.cos(theta))
    poses[:, 2, 3] = radius * np.sin(theta)
    poses[:, 1, 3] = 0.1 * np.sin(s)  # some height change too
    return poses


def _vo_from_poses(T_world_cam):
    return np.linalg.inv(T_world_cam[1:]) @ T_world_cam[:-1]


def test_vo_distance_equals_true_distance_when_anchor_is_exact():
    s_q = np.cumsum(np.r_[0.0, np.full(30, 0.9)])
    s_r = np.cumsum(np.r_[0.0, np.full(40, 0.7)])
    P_q, P_r = _curve_poses(s_q), _curve_poses(s_r)
    candidates = np.full(len(s_q), -1)
    candidates[5] = 30  # far, rejected; only the starting anchor (0, 0) is ever used here
    out = validate_matches(_vo_from_poses(P_q), _vo_from_poses(P_r), candidates, threshold=1.0,
                           search_radius=60)
    true = np.linalg.norm(P_q[:, None, :3, 3] - P_r[None, :, :3, 3], axis=-1)  # (Nq, Nr)
    np.testing.assert_allclose(out.distance, true[np.arange(len(s_q)), out.reference], atol=1e-9)
    np.testing.assert_array_equal(out.reference, np.argmin(true, axis=1))
    assert out.candidate_distance[5] == pytest.approx(true[5, 30], abs=1e-9)


def test_validation_rejects_bad_candidates():
    vo = _forward_vo(np.ones(4))
    with pytest.raises(ValueError, match="shape"):
        validate_matches(vo, vo, np.zeros(3, int))
    with pytest.raises(ValueError, match="reference frame"):
        validate_matches(vo, vo, np.array([0, 1, 9, 3, 4]))


# ---------------------------------------------------------------------------------------------------
# Experience graph


def _brute_invert(forward, n_ref):
    out = []
    for f in range(n_ref):
        gaps = [abs(int(g) - f) for g in forward]
        hits = [q for q, g in enumerate(gaps) if g == min(gaps)]
        out.append(hits[len(hits) // 2])
    return np.array(out)


def test_invert_map_against_brute_force():
    rng = np.random.default_rng(2)
    for n_q, n_r in ((30, 30), (25, 40), (40, 20)):
        forward = np.clip(np.round(np.arange(n_q) * n_r / n_q + rng.normal(0, 1.5, n_q)), 0, n_r - 1).astype(int)
        np.testing.assert_array_equal(invert_map(forward, n_r), _brute_invert(forward, n_r))


def _direct(forward, cost_frames=0):
    status = np.zeros(len(forward), np.int8)
    status[:cost_frames] = REJECTED
    return DirectCorrespondences(np.asarray(forward, np.int64), status, np.zeros(len(forward)),
                                 np.asarray(forward, np.int64), np.zeros(len(forward)))


def _random_graph(seed, num=6, k=2):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(20, 35, num)
    direct = {}
    for q in range(num):
        for r in range(max(0, q - k), q):
            fwd = np.clip(np.round(np.arange(lengths[q]) * lengths[r] / lengths[q] + rng.normal(0, 1, lengths[q])),
                          0, lengths[r] - 1).astype(int)
            direct[(q, r)] = _direct(fwd, cost_frames=int(rng.integers(0, lengths[q] // 2)))
    return ExperienceGraph(lengths, direct), direct, lengths


def test_graph_correspondence_against_brute_force_path_and_composition():
    graph, direct, lengths = _random_graph(3)
    g = nx.Graph()
    for (q, r), d in direct.items():
        g.add_edge(q, r, cost=d.cost)
    for a, b in itertools.permutations(range(len(lengths)), 2):
        corr = graph.correspondence(a, b)
        costs = {tuple(p): sum(g.edges[x, y]["cost"] for x, y in zip(p[:-1], p[1:]))
                 for p in nx.all_simple_paths(g, a, b)}
        assert corr.cost == pytest.approx(min(costs.values()))
        assert costs[corr.path] == pytest.approx(corr.cost)
        # Compose frame by frame with explicit direct / brute-force inverted maps.
        expected = []
        for f in range(lengths[a]):
            x = f
            for u, v in zip(corr.path[:-1], corr.path[1:]):
                x = direct[(u, v)].reference[x] if (u, v) in direct else _brute_invert(direct[(v, u)].reference, lengths[u])[x]
            expected.append(x)
        np.testing.assert_array_equal(corr.frames, expected)
        assert corr.hops == len(corr.path) - 1


def test_graph_prefers_cheap_indirect_path():
    n = 20
    ident = np.arange(n)
    direct = {(1, 0): _direct(ident), (2, 1): _direct(ident), (2, 0): _direct(ident, cost_frames=15)}
    graph = ExperienceGraph([n, n, n], direct)
    assert graph.path(2, 0) == [2, 1, 0]
    assert graph.correspondence(2, 0).hops == 2
    graph = ExperienceGraph([n, n, n], {(1, 0): _direct(ident)})
    with pytest.raises(ValueError, match="not connected"):
        graph.path(2, 0)


# ---------------------------------------------------------------------------------------------------
# Pair sampling


def test_sampled_pairs_are_valid_stratified_and_disjoint():
    graph, _, lengths = _random_graph(4, num=6, k=3)
    train, val, info = sample_pairs(graph, num_train=500, num_val=60, seed=0, skip_frames=2, num_blocks=10,
                                    val_fraction=0.2)
    assert len(train) == 500 and len(val) == 60
    names = np.array(graph.names)
    index = {n: i for i, n in enumerate(names)}
    for pairs in (train, val):
        src = np.array([index[n] for n in pairs.source_experience])
        trg = np.array([index[n] for n in pairs.target_experience])
        assert np.all(src != trg)
        assert np.all((pairs.source_frame >= 2) & (pairs.source_frame < np.array(lengths)[src] - 2))
        assert np.all((pairs.target_frame >= 0) & (pairs.target_frame < np.array(lengths)[trg]))
        for s, f, t, tf, cost, hops in zip(src, pairs.source_frame, trg, pairs.target_frame, pairs.path_cost,
                                           pairs.hops):
            corr = graph.correspondence(s, t)
            assert tf == corr.frames[f] and hops == corr.hops and cost == pytest.approx(corr.cost)
        keys = set(zip(src, pairs.source_frame, trg, pairs.target_frame))
        assert len(keys) == len(pairs)
    # No image is shared between the splits.
    images = lambda p: set(zip(p.source_experience, p.source_frame)) | set(zip(p.target_experience, p.target_frame))
    assert not images(train) & images(val)
    # Every experience gap gets an equal share; small strata are used up and the rest share the remainder.
    gaps = np.abs(np.array([index[n] for n in train.source_experience]) -
                  np.array([index[n] for n in train.target_experience]))
    counts = np.bincount(gaps, minlength=len(lengths))[1:]
    available = np.array([info["train"]["available_per_gap"][g] for g in range(1, len(lengths))])
    full = counts == available
    assert full.any() and not full.all()
    assert counts[~full].max() - counts[~full].min() <= 1
    assert counts[~full].min() >= counts[full].max()
    assert info["train"]["sampled"] == 500


def test_sampling_returns_all_when_fewer_candidates():
    n = 12
    graph = ExperienceGraph([n, n], {(1, 0): _direct(np.arange(n))})
    train, val, info = sample_pairs(graph, num_train=1000, num_val=1000, skip_frames=1, num_blocks=4,
                                    val_fraction=0.25)
    assert len(train) == info["train"]["available"] < 1000
    assert len(val) == info["val"]["available"] > 0


# ---------------------------------------------------------------------------------------------------
# Pipeline


def _textured_experience(root, name, n, size=(64, 128), seed=0, constant=False, step=1.0):
    """An experience whose frames are crops of one random texture sliding by 4 px per frame, with VO."""
    rng = np.random.default_rng(seed)
    h, w = size
    texture = cv2.GaussianBlur(rng.integers(0, 256, (h, w + 4 * n + 8)).astype(np.uint8), (3, 3), 0)
    lefts, rights = [], []
    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        image = np.full((h, w, 3), 100, np.uint8) if constant else np.repeat(texture[:, 4 * k:4 * k + w, None], 3, 2)
        for side, paths in (("l", lefts), ("r", rights)):
            path = root / f"{name}_{side}{k:03d}.png"
            write_image(path, image)
            paths.append(path)
    calib = StereoCalibration(fu=64.0, fv=64.0, cu=(w - 1) / 2, cv=(h - 1) / 2, baseline=0.24, width=w, height=h)
    vo = np.tile(np.eye(4), (n - 1, 1, 1))
    vo[:, 2, 3] = -step
    return Experience(name, calib, lefts, rights, np.arange(n, dtype=float), vo=vo)


def _small_config(**overrides):
    config = get_config("tiny")
    config.progress = False
    config.plots = False
    config.sampling.num_train, config.sampling.num_val = 50, 10
    for key, value in overrides.items():
        node = config
        *path, last = key.split(".")
        for p in path:
            node = node[p]
        node[last] = value
    return config


def test_different_image_sizes_are_rejected(tmp_path):
    a = _textured_experience(tmp_path, "a", 12)
    b = _textured_experience(tmp_path, "b", 12, size=(32, 64))
    with pytest.raises(DataError, match="'b'.*64x32"):
        match_experiences(Dataset((a, b)), _small_config(), tmp_path / "cache")


def test_k_larger_than_available_uses_all_previous_and_short_experiences_get_vo_matches(tmp_path):
    # Experience 'short' has fewer frames than the SeqSLAM window: SeqSLAM gives no candidate for any
    # of its frames, so its matches come from VO alone (status NO_CANDIDATE; only the shared start counts
    # as validated).
    experiences = [_textured_experience(tmp_path, f"e{i}", 24) for i in range(3)]  # one place, same texture
    experiences.append(_textured_experience(tmp_path, "short", 6))
    result = match_experiences(Dataset(tuple(experiences)), _small_config(**{"validation.k": 5}), tmp_path / "c")
    assert sorted(result.direct) == sorted((q, r) for q in range(4) for r in range(q))
    short = [result.direct[(3, r)] for r in range(3)]
    for corr in short:
        assert np.all(corr.candidate == -1) and np.all(corr.status[1:] == NO_CANDIDATE)
        assert corr.cost == pytest.approx(5 / 6)
        np.testing.assert_array_equal(corr.reference, np.arange(6))  # same 1 m steps in both
    # Full-length neighbours: every frame with a SeqSLAM window is matched and validated.
    corr = result.direct[(1, 0)]
    has = corr.candidate >= 0
    assert has.sum() >= 24 - 10
    np.testing.assert_array_equal(corr.candidate[has], np.flatnonzero(has))
    assert np.all(corr.status[has] == VALIDATED)


def test_constant_images_give_no_nan(tmp_path):
    # Flat images carry no appearance information: every SeqSLAM score ties (uniqueness ratio 1), the
    # candidates are dropped (seqslam.max_ratio = 1.0) and VO alone places every frame. (With the
    # data-quality gate on, such experiences are left out: see the quality tests below.)
    experiences = tuple(_textured_experience(tmp_path, f"c{i}", 30, constant=True) for i in range(2))
    result = match_experiences(Dataset(experiences), _small_config(**{"quality.enabled": False}), tmp_path / "c")
    matches, ratios = result.seqslam[(1, 0)]
    assert np.all(ratios[matches >= 0] == 1.0)
    corr = result.direct[(1, 0)]
    assert np.all(np.isfinite(corr.distance)) and np.all(corr.candidate == -1)
    np.testing.assert_array_equal(corr.reference, np.arange(30))
    assert len(result.train) > 0


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world") / "tiny"
    generate_world(get_world_config("tiny"), root, workers=1)
    return root


@pytest.fixture(scope="module")
def stage1_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("stage1_cache")


def test_build_pairs_on_tiny_world(tiny_world, stage1_cache, tmp_path):
    config = get_config("tiny")
    config.progress = False
    config.cache_dir = str(stage1_cache)
    out = tmp_path / "pairs"
    report = build_pairs(config, tiny_world, out)
    dataset = load_dataset(tiny_world)
    train, val = read_pairs(out / TRAIN_FILE), read_pairs(out / VAL_FILE)
    train.validate(dataset)
    val.validate(dataset)
    assert len(train) == report["sampling"]["train"]["sampled"] > 0
    assert {p.name for p in out.iterdir()} >= {TRAIN_FILE, VAL_FILE, "report.json", "correspondences.npz",
                                                "graph.png", "pair_distances.png"}
    with np.load(out / "correspondences.npz") as data:
        edges = [tuple(e) for e in data["edges"]]
        assert len(edges) == 6  # 4 experiences, k = 3: every pair
        for q, r in edges:
            assert data[f"reference_{q}_{r}"].shape == (len(dataset[q]),)
    evaluation = report["ground_truth_evaluation"]
    assert set(evaluation) >= {"raw_seqslam", "vo_validated", "train_pairs", "vo_drift"}
    # Candidates that VO accepted are right (within 3 m), even on this small, hard world.
    with np.load(out / "correspondences.npz") as data:
        accepted = np.concatenate([
            _true_distances(dataset, q, r, data[f"reference_{q}_{r}"])[data[f"status_{q}_{r}"] == VALIDATED]
            for q, r in edges])
    assert accepted.size > 20 and np.mean(accepted <= 3.0) >= 0.8
    assert evaluation["vo_validated_status_validated"]["within_3m"] == pytest.approx(np.mean(accepted <= 3.0))
    # The data-quality gate leaves every experience and frame of the world in, night included, with a
    # margin: the least textured frame has more than twice the threshold.
    gate = report["quality"]
    assert gate["left_out_experiences"] == [] and gate["left_out_frames"] == {}
    assert set(gate["experiences"]) == set(dataset.names)
    lowest = min(e["textured_share_min"] for e in gate["experiences"].values())
    assert lowest > 2 * config.quality.min_textured_share, gate["experiences"]
    assert all(e["vo_fallback_share"] <= config.quality.max_vo_fallback_share for e in gate["experiences"].values())
    with pytest.raises(FileExistsError):
        build_pairs(config, tiny_world, out)
    build_pairs(config, tiny_world, out, overwrite=True)
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_tiny_configs_fit_each_other(tiny_world, stage1_cache, tmp_path):
    # world.py:tiny -> pairs.py:tiny -> train with tiny.py as it is: the network takes the image size
    # of the data (128x64), and config.json records it.
    from experiments.configs import tiny
    from selfsup_jax.training import checkpoints
    from selfsup_jax.training.train import train_and_evaluate

    config = get_config("tiny")
    config.progress = False
    config.plots = False
    config.cache_dir = str(stage1_cache)
    build_pairs(config, tiny_world, tmp_path / "pairs")
    train_config = tiny.get_config()
    assert train_config.model.image_height == 0 and train_config.model.image_width == 0
    train_config.data_dir, train_config.pairs_dir = str(tiny_world), str(tmp_path / "pairs")
    train_config.cache_dir = str(stage1_cache)
    # With a curriculum over two steps from half the manifest: step 2's batch comes from 3/4 of it.
    train_config.train.curriculum_steps, train_config.train.curriculum_start = 2, 0.5
    final = train_and_evaluate(train_config, tmp_path / "train")
    assert final["step"] == train_config.train.num_steps == 2 and np.isfinite(final["train_loss"])
    logged = [json.loads(line) for line in (tmp_path / "train" / "metrics.jsonl").read_text().splitlines()]
    assert [r["curriculum_share"] for r in logged if r.get("split") == "train"][-1] == pytest.approx(0.75)
    saved = checkpoints.read_config(tmp_path / "train").model
    camera = get_world_config("tiny").camera
    assert (saved.image_height, saved.image_width) == (camera.height, camera.width) == (64, 128)
    assert train_config.model.image_height == 0  # the caller's config is left as it is
    # A size that is set must be the data's: the error names the manifest.
    train_config.model.image_height, train_config.model.image_width = 32, 64
    with pytest.raises(ValueError, match=r"pairs_train.csv: images are 128x64 .* are 64x32"):
        train_and_evaluate(train_config, tmp_path / "train_fixed")


def _true_distances(dataset, q, r, reference):
    gt_q, gt_r = dataset[q].ground_truth(), dataset[r].ground_truth()
    return np.linalg.norm(gt_q[:, :3, 3] - gt_r[reference, :3, 3], axis=1)


def test_matching_path_never_reads_ground_truth(tiny_world, tmp_path, monkeypatch):
    def forbidden(self):
        raise AssertionError(f"ground truth of '{self.name}' read on the matching path")

    monkeypatch.setattr(Experience, "ground_truth", forbidden)
    config = get_config("tiny")
    config.progress = False
    config.cache_dir = str(tmp_path / "fresh_cache")  # no cached VO: odometry really runs
    config.evaluate_with_ground_truth = False
    report = build_pairs(config, tiny_world, tmp_path / "pairs")
    assert report["ground_truth_evaluation"] == "disabled"
    assert all(v["source"] == "stereo_vo" and not v["cached"] for v in report["vo"].values())
    assert read_pairs(tmp_path / "pairs" / TRAIN_FILE).source_frame.size > 0


# ---------------------------------------------------------------------------------------------------
# Data-quality gate


def _blacken(root, experience: str, frames=None):
    """Overwrites the left and right images of `frames` (all when None) of an experience with black."""
    for side in ("left", "right"):
        paths = sorted((root / experience / side).glob("*.png"))
        for k in (range(len(paths)) if frames is None else frames):
            image = cv2.imread(str(paths[k]), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(paths[k]), np.zeros_like(image))


@pytest.fixture(scope="module")
def damaged_world(tiny_world, stage1_cache, tmp_path_factory):
    """The tiny world with one experience all black (a capped lens) and frames 10-12 of another black;
    stage 1 run on it (stderr captured)."""
    import contextlib
    import io
    import shutil

    root = tmp_path_factory.mktemp("damaged") / "world"
    shutil.copytree(tiny_world, root)
    names = load_dataset(root).names
    black, spotted = names[1], names[2]
    _blacken(root, black)
    _blacken(root, spotted, frames=(10, 11, 12))
    config = get_config("tiny")
    config.progress = False
    config.plots = False
    config.cache_dir = str(stage1_cache)  # the untouched experiences' VO is cached by the tiny-world test
    out = root.parent / "pairs"
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        report = build_pairs(config, root, out)
    return root, out, report, stderr.getvalue(), black, spotted


def test_black_experience_is_left_out_warned_and_reported(damaged_world):
    root, out, report, stderr, black, _ = damaged_world
    dataset = load_dataset(root)
    train, val = read_pairs(out / TRAIN_FILE), read_pairs(out / VAL_FILE)
    assert len(train) > 0 and len(val) > 0
    used = {}
    for name, pairs in (("train", train), ("val", val)):
        used[name] = set(pairs.source_experience.tolist()) | set(pairs.target_experience.tolist())
        assert black not in used[name]
    # Every other experience is paired. Whether a drive's pairs land in the training or the validation
    # split depends on where its frames are located along the route (through experience 0), which for
    # the tiny world's 22:00 drive rests on a VO that drifts by more than 80 %; so only the union is
    # asserted, and that the validation split pairs experiences too.
    assert used["train"] | used["val"] == set(dataset.names) - {black}
    assert len(used["val"]) >= 2
    gate = report["quality"]
    assert gate["left_out_experiences"] == [black]
    entry = gate["experiences"][black]
    assert entry["left_out"] and entry["usable_frames"] == 0 and entry["textured_share_median"] == 0.0
    assert "too little texture" in entry["reason"] and entry["vo_fallback_share"] is None  # no VO was run
    assert f"experience '{black}' is left out of the pairs" in stderr
    assert black not in report["vo"] and not any(black in edge for edge in report["edges"])
    with np.load(out / "correspondences.npz") as data:
        assert black not in data["names"].tolist() and len(data["names"]) == len(dataset) - 1
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["quality"]["left_out_experiences"] == [black]
    assert on_disk["experiences"] == dataset.names  # the input is still listed in full


def test_black_frames_inside_a_good_drive_are_in_no_pair(damaged_world):
    root, out, report, stderr, black, spotted = damaged_world
    gate = report["quality"]
    assert not gate["experiences"][spotted]["left_out"]
    assert [f["frame"] for f in gate["left_out_frames"][spotted]] == [10, 11, 12]
    assert all(f["textured_share"] == 0.0 for f in gate["left_out_frames"][spotted])
    assert list(gate["left_out_frames"]) == [spotted]
    assert f"3 of 30 frames of experience '{spotted}'" in stderr and "frames 10-12" in stderr
    # Training's temporal pairs read the same record and leave the same frames out.
    from selfsup_jax.training.data import read_exclusions, temporal_rows

    excluded = read_exclusions(out / "report.json")
    assert excluded[spotted] == {10, 11, 12} and excluded[black] is None
    rows = temporal_rows(np.random.default_rng(0), load_dataset(root), 400, 3, excluded)
    assert black not in {r[0] for r in rows}
    assert not [r for r in rows if r[0] == spotted and {r[1], r[3]} & {10, 11, 12}]
    used = set()
    for pairs in (read_pairs(out / TRAIN_FILE), read_pairs(out / VAL_FILE)):
        used |= {int(k) for e, k in zip(pairs.source_experience, pairs.source_frame) if e == spotted}
        used |= {int(k) for e, k in zip(pairs.target_experience, pairs.target_frame) if e == spotted}
    assert used and not used & {10, 11, 12}


def _damaged_world_evaluation(damaged_world):
    """(root, pairs folder, black, spotted, good, tiny evaluation config of good→black and good→spotted)."""
    from experiments.configs import evaluate as evaluate_config

    root, out, _, _, black, spotted = damaged_world
    good = next(n for n in load_dataset(root).names if n not in (black, spotted))
    config = evaluate_config.get_config("tiny")
    config.pairs = (f"{good}:{black}", f"{good}:{spotted}")
    return root, out, black, spotted, good, config


def test_evaluation_skips_the_stage1_association_of_a_left_out_experience(damaged_world, stage1_cache):
    from selfsup_jax.evaluation import report as report_lib
    from selfsup_jax.evaluation import runner

    root, out, black, spotted, good, config = _damaged_world_evaluation(damaged_world)
    config.methods = ()  # the identity only: the associations are what is tested
    config.associations = ("ground_truth", "stage1")
    report, _ = runner.run_evaluation(config, load_dataset(root), None, stage1_dir=out, cache_root=stage1_cache)
    with_black, kept = f"{good}_{black}", f"{good}_{spotted}"
    assert with_black not in report["results"]["stage1"]["all"] and kept in report["results"]["stage1"]["all"]
    assert with_black in report["results"]["ground_truth"]["all"]
    assert any(f"stage 1 left {black} out" in note for note in report["notes"])
    table = report_lib.format_tables(report, "stage1").splitlines()
    row = next(line for line in table if line.startswith(f"| {good}→{black} | "))
    assert row.count("n/a") == 8


def _black_frames(experience, frames):
    """The same experience with the given frames' images replaced by black ones (new files)."""
    lefts, rights = list(experience.left_paths), list(experience.right_paths)
    for k in frames:
        for paths in (lefts, rights):
            path = paths[k].with_name("black_" + paths[k].name)
            write_image(path, np.zeros((experience.calibration.height, experience.calibration.width, 3), np.uint8))
            paths[k] = path
    return Experience(experience.name, experience.calibration, lefts, rights, experience.timestamps,
                      vo=experience.vo)


def test_frame_gate_on_synthetic_drives(tmp_path):
    # Three drives over one textured place (dataset VO); frames 8-9 and 15 of the second are black.
    experiences = [_textured_experience(tmp_path, f"e{i}", 24) for i in range(3)]
    experiences[1] = _black_frames(experiences[1], (8, 9, 15))
    config = _small_config(**{"sampling.num_train": 10_000, "sampling.num_val": 10_000})
    result = match_experiences(Dataset(tuple(experiences)), config, tmp_path / "c")
    assert result.dataset.names == ["e0", "e1", "e2"]
    np.testing.assert_array_equal(np.flatnonzero(~result.usable[1]), [8, 9, 15])
    assert all(u.all() for u in (result.usable[0], result.usable[2]))
    rows = [(s, int(a), t, int(b)) for pairs in (result.train, result.val)
            for s, a, t, b in zip(pairs.source_experience, pairs.source_frame, pairs.target_experience,
                                  pairs.target_frame)]
    assert rows
    bad = {("e1", 8), ("e1", 9), ("e1", 15)}
    assert not [r for r in rows if (r[0], r[1]) in bad or (r[2], r[3]) in bad]
    # Without the gate the same sampling does use them (the test above can fail).
    config.quality.enabled = False
    open_ = match_experiences(Dataset(tuple(experiences)), config, tmp_path / "c")
    rows = [(s, int(a)) for s, a in zip(open_.train.source_experience, open_.train.source_frame)]
    assert bad & set(rows)


def test_experience_whose_vo_mostly_falls_back_is_left_out(tmp_path, monkeypatch, capsys):
    from selfsup_jax.place_recognition import pipeline

    experiences = tuple(_textured_experience(tmp_path, f"e{i}", 24) for i in range(3))

    def fake_odometry(experience, cache, **kwargs):
        n = len(experience)
        fallback = np.zeros(n - 1, bool)
        if experience.name == "e1":
            fallback[:20] = True  # 20 of 23 steps: 87 %
        elif experience.name == "e2":
            fallback[:15] = True  # 15 of 23: 65 %, kept
        return experience.vo, {"fallback": fallback, "num_inliers": np.full(n - 1, 50), "cached": False}

    monkeypatch.setattr(pipeline, "estimate_odometry_all",
                        lambda experiences, cache, workers, **kwargs: [fake_odometry(e, cache) for e in experiences])
    config = _small_config(**{"vo.recompute": True})
    result = match_experiences(Dataset(experiences), config, tmp_path / "c")
    assert result.dataset.names == ["e0", "e2"]
    entry = result.quality["experiences"]["e1"]
    assert entry["left_out"] and entry["vo_fallback_share"] == pytest.approx(20 / 23)
    assert "20 of 23 steps" in entry["reason"]
    assert result.quality["experiences"]["e2"]["vo_fallback_share"] == pytest.approx(15 / 23)
    assert "experience 'e1' is left out" in capsys.readouterr().err
    assert "e1" not in set(result.train.source_experience) | set(result.train.target_experience)
    # Too few experiences left: a clear error naming the reasons.
    config.quality.max_vo_fallback_share = 0.6
    with pytest.raises(DataError, match=r"leaves 1 of 3 experiences.*'e1': VO fell back.*'e2': VO fell back"):
        match_experiences(Dataset(experiences), config, tmp_path / "c")


def test_constant_experiences_are_a_clear_error_with_the_gate(tmp_path):
    experiences = tuple(_textured_experience(tmp_path, f"c{i}", 12, constant=True) for i in range(2))
    with pytest.raises(DataError, match=r"leaves 0 of 2 experiences.*'c0': 12 of 12 frames have too little texture"):
        match_experiences(Dataset(experiences), _small_config(), tmp_path / "c")


def test_consistency_check_uses_stage1_vo_and_only_removes_successes(damaged_world, stage1_cache):
    from selfsup_jax.evaluation import runner
    from selfsup_jax.evaluation.errors import EvaluationError

    root, out, black, spotted, good, config = _damaged_world_evaluation(damaged_world)
    config.methods = ("sift",)
    config.associations = ("ground_truth",)
    config.consistency.window = 4
    config.consistency.max_translation = 0.5
    config.consistency.max_rotation_deg = 5.0
    with pytest.raises(EvaluationError, match="consistency.window.*stage1.dir"):
        runner.run_evaluation(config, load_dataset(root), None, cache_root=stage1_cache)
    report, frames = runner.run_evaluation(config, load_dataset(root), None, stage1_dir=out, cache_root=stage1_cache)
    assert any(f"no consistency check, stage 1 has no VO of {black}" in note for note in report["notes"])
    assert f"ground_truth/{good}_{black}/sift/ransac_success" not in frames
    prefix = f"ground_truth/{good}_{spotted}/sift"
    raw, kept = frames[f"{prefix}/ransac_success"], frames[f"{prefix}/success"]
    assert raw.sum() >= 3 and not (kept & ~raw).any()
    assert not kept[np.argmax(raw)]  # the first success has nothing earlier to agree with
    # The successes the check keeps are the accurate ones (ground truth only scores them here).
    assert np.abs(frames[f"{prefix}/lateral"][kept]).max() < 0.5
    assert report["consistency"]["window"] == 4


def test_tracking_uses_stage1_vo_and_records_which_frames_were_tracked(damaged_world, stage1_cache):
    from selfsup_jax.evaluation import runner
    from selfsup_jax.evaluation.errors import EvaluationError

    root, out, black, spotted, good, config = _damaged_world_evaluation(damaged_world)
    config.methods = ("sift",)
    config.associations = ("ground_truth",)
    config.tracking.window = 4
    with pytest.raises(EvaluationError, match="tracking.window.*stage1.dir"):
        runner.run_evaluation(config, load_dataset(root), None, cache_root=stage1_cache)
    report, frames = runner.run_evaluation(config, load_dataset(root), None, stage1_dir=out, cache_root=stage1_cache)
    assert report["tracking"]["window"] == 4
    assert any(note.startswith("tracking:") for note in report["notes"])
    assert f"ground_truth/{good}_{black}/sift/tracked" not in frames  # stage 1 has no VO of it
    assert any(f"no tracking, stage 1 has no VO of {black}" in note for note in report["notes"])
    prefix = f"ground_truth/{good}_{spotted}/sift"
    attempted, tracked, success = (frames[f"{prefix}/{k}"] for k in ("track_attempted", "tracked", "success"))
    assert not attempted[0] and not (tracked & ~attempted).any()
    # A frame is tracked exactly when an accepted localization precedes it within the window (stride 2).
    live = frames[f"ground_truth/{good}_{spotted}/frames"]
    for i in range(1, len(live)):
        earlier = np.flatnonzero(success[:i])
        assert attempted[i] == bool(len(earlier) and live[i] - live[earlier[-1]] <= 4)
    assert tracked.any()
    # Tracked successes stay on the track (ground truth only scores them here).
    assert np.abs(frames[f"{prefix}/lateral"][tracked & success]).max() < 0.5
    # The sliding-window refit: named in the notes, still on the track; without tracking, an error.
    config.tracking.refit_frames = 2
    report, frames = runner.run_evaluation(config, load_dataset(root), None, stage1_dir=out, cache_root=stage1_cache)
    assert any(note.startswith("refit:") for note in report["notes"])
    refit_success = frames[f"{prefix}/success"] & frames[f"{prefix}/tracked"]
    assert refit_success.any() and np.abs(frames[f"{prefix}/lateral"][refit_success]).max() < 0.5
    config.tracking.window = 0
    with pytest.raises(EvaluationError, match="refit_frames"):
        runner.run_evaluation(config, load_dataset(root), None, stage1_dir=out, cache_root=stage1_cache)
