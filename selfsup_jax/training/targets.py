"""Which pose each training pair trains against, and how often each kind of target is right.

Monitoring only: the figures read ground truth; nothing here feeds the training path. A training pair's
M-step target (`losses.make_teacher`) is one of
  vo          a pair within one drive: its stage-1 VO pose;
  vo_relit    the same, with one image re-lit towards night (`relight.NightRelight`);
  relit_self  one frame against itself re-lit, the identity pose (`train.relight_self_fraction`);
  classical   a pair across two drives that the classical stereo teacher answered for;
  classical_relit  the same, with one image re-lit towards night (`train.relight_cross_fraction`);
  estep       any other pair: the learned E-step's pose, in the loss only when it is well supported
              (RANSAC success and `min_inlier_ratio`).
`target_report` takes a fixed sample of training pairs (the batches of the first steps, as
`training_rows` draws them) and reports, per kind and over the pairs that touch a night experience,
how many there are, how many enter the loss and how far their target is from the true pose.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from selfsup_jax.localization import metrics
from selfsup_jax.training import data as data_lib

SOURCES = ("vo", "vo_relit", "relit_self", "classical", "classical_relit", "estep")
# A target within this distance of the true pose is counted as right.
RIGHT_WITHIN_M = 0.1


def pair_sources(loader: data_lib.PairLoader, rows: Sequence[data_lib.Row], prior_valid: np.ndarray) -> list[str]:
    """The kind of target (`SOURCES`) of each pair of a batch that `loader.load_rows(rows)` built.

    Args:
      loader: the training loader (its VO, classical teacher and re-lighting decide the kinds).
      rows: the batch's pairs; prior_valid: (B,) bool, the batch's `prior_valid` (None = no priors).
    """
    out = []
    for j, row in enumerate(rows):
        has_prior = prior_valid is not None and bool(prior_valid[j])
        if has_prior and row[0] == row[2]:
            relit = loader.relit_side(row) is not None
            out.append(("relit_self" if loader.effective_row(row) != tuple(row) else "vo_relit") if relit else "vo")
        else:
            relit = has_prior and loader.relit_side(row) is not None
            out.append(("classical_relit" if relit else "classical") if has_prior else "estep")
    return out


def summarise(sources: Sequence[str], in_loss: np.ndarray, T_target: np.ndarray, T_gt: np.ndarray,
              night: np.ndarray) -> dict:
    """Per kind (and per kind over the night pairs, prefixed 'night_'): share of the pairs, share in the
    loss, and over the pairs in the loss the median translation error (m) and the share within
    `RIGHT_WITHIN_M` of the true pose.

    Args:
      sources: (K,) kinds; in_loss: (K,) bool; T_target, T_gt: (K, 4, 4) the target and true T_ts;
      night: (K,) bool, the pair touches a night experience.
    """
    sources = np.asarray(sources)
    in_loss, night = np.asarray(in_loss, bool), np.asarray(night, bool)
    translation, _ = metrics.pose_errors(np.asarray(T_target, np.float64), np.asarray(T_gt, np.float64))
    out = {"num_pairs": int(len(sources)), "night_num_pairs": int(night.sum())}
    for prefix, subset in (("", np.ones(len(sources), bool)), ("night_", night)):
        total = max(int(subset.sum()), 1)
        for kind in SOURCES:
            sel = subset & (sources == kind)
            used = sel & in_loss
            out[f"{prefix}{kind}_share"] = float(sel.sum() / total)
            out[f"{prefix}{kind}_in_loss_share"] = float(used.sum() / total)
            out[f"{prefix}{kind}_median_error_m"] = float(np.median(translation[used])) if used.any() else None
            out[f"{prefix}{kind}_right_share"] = float(np.mean(translation[used] < RIGHT_WITHIN_M)) \
                if used.any() else None
    return out


def target_report(loader: data_lib.PairLoader, rows: Sequence[data_lib.Row], estimate: Callable,
                  T_gt: np.ndarray, night: np.ndarray, batch_size: int, min_inlier_ratio: float) -> dict:
    """`summarise` of the targets of `rows` under the current network.

    Args:
      loader: the training loader; rows: (K,) training pairs (K a multiple of batch_size).
      estimate: batch -> dict of per-pair host arrays T_ts, num_inliers, num_valid, success (the
        validation E-step, `step.eval_step`, on the current parameters).
      T_gt: (K, 4, 4) true T_ts; night: (K,) bool.
      min_inlier_ratio: the E-step gate of `losses.make_teacher`.
    """
    sources, in_loss, targets = [], [], []
    for start in range(0, len(rows), batch_size):
        chunk = list(rows[start:start + batch_size])
        batch = loader.load_rows(chunk)
        kinds = pair_sources(loader, chunk, batch.prior_valid)
        out = estimate(batch)
        for j, kind in enumerate(kinds):
            if kind == "estep":
                targets.append(np.asarray(out["T_ts"][j], np.float64))
                in_loss.append(bool(out["success"][j])
                               and out["num_inliers"][j] >= min_inlier_ratio * out["num_valid"][j])
            else:
                targets.append(np.asarray(batch.T_ts_prior[j], np.float64))
                in_loss.append(True)
        sources += kinds
    return summarise(sources, np.array(in_loss), np.stack(targets), T_gt, night)
