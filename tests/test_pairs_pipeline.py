"""Stage 1 after SeqSLAM: VO validation, experience graph, pair sampling and the build_pairs pipeline."""

import itertools

import networkx as nx
import numpy as np
import pytest

from selfsup_jax.place_recognition.graph import ExperienceGraph, invert_map
from selfsup_jax.place_recognition.pairs import sample_pairs
from selfsup_jax.place_recognition.validation import (
    NO_CANDIDATE,
    REJECTED,
    VALIDATED,
    DirectCorrespondences,
    validate_matches,
)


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
