"""Segmentation and trait metrics.

Segmentation (paper Tables 5-6): predicted and true labelled point sets are matched either by
shared indices (the same points, two labellings) or by nearest neighbour within a tolerance (a
predicted point takes the instance of the closest true point within `tol`, else background 0).
Per instance id: IoU = TP / (TP + FP + FN), precision = TP / (TP + FP), recall = TP / (TP + FN),
F1 = 2PR / (P + R), counted over points. Per class: the same counts summed over the instances of
the class (micro average), and the mean of the per-instance figures (macro).

Traits: RMSE, MAE, R^2 = 1 - SS_res / SS_tot and the median absolute relative error.
"""

from __future__ import annotations

from typing import Dict, Iterable, List, Mapping, Optional

import numpy as np
from scipy.spatial import cKDTree


def transfer_labels(pred_points: np.ndarray, true_points: np.ndarray, true_instance: np.ndarray,
                    tol: float) -> np.ndarray:
    """The true instance at each predicted point: that of its nearest true point within `tol`, else 0.

    The search stops at `tol`: the tree cannot prune an unbounded query from an export's pot and soil
    points, far from the plant's surface (10 s a call in the demo's evaluation, 0.2 s bounded)."""
    out = np.zeros(len(pred_points), dtype=np.int64)
    if len(true_points) == 0 or len(pred_points) == 0:
        return out
    d, j = cKDTree(np.asarray(true_points, np.float64)).query(
        np.asarray(pred_points, np.float64), k=1, distance_upper_bound=np.nextafter(tol, np.inf)
    )
    hit = np.isfinite(d)
    out[hit] = np.asarray(true_instance, np.int64)[j[hit]]
    return out


def _scores(tp: float, fp: float, fn: float) -> Dict[str, float]:
    nan = float("nan")
    precision = tp / (tp + fp) if tp + fp > 0 else nan
    recall = tp / (tp + fn) if tp + fn > 0 else nan
    iou = tp / (tp + fp + fn) if tp + fp + fn > 0 else nan
    f1 = 2 * precision * recall / (precision + recall) if tp > 0 else (0.0 if tp + fp + fn > 0 else nan)
    return {"iou": iou, "precision": precision, "recall": recall, "f1": f1,
            "tp": float(tp), "fp": float(fp), "fn": float(fn)}


def instance_scores(pred: np.ndarray, truth: np.ndarray, ids: Optional[Iterable[int]] = None
                    ) -> Dict[int, Dict[str, float]]:
    """IoU/precision/recall/F1 per instance id from two labellings of the same points ([N] ints, 0 = none)."""
    pred = np.asarray(pred, np.int64)
    truth = np.asarray(truth, np.int64)
    if pred.shape != truth.shape:
        raise ValueError(f"labellings differ in shape: {pred.shape} vs {truth.shape}")
    if ids is None:
        ids = sorted(set(np.unique(pred).tolist()) | set(np.unique(truth).tolist()) - {0})
    out = {}
    for i in ids:
        p, t = pred == i, truth == i
        tp = float(np.count_nonzero(p & t))
        out[int(i)] = _scores(tp, float(np.count_nonzero(p & ~t)), float(np.count_nonzero(~p & t)))
    return out


def point_set_scores(pred_points: np.ndarray, pred_instance: np.ndarray, true_points: np.ndarray,
                     true_instance: np.ndarray, tol: float, ids: Optional[Iterable[int]] = None
                     ) -> Dict[int, Dict[str, float]]:
    """Per-instance scores for two point sets matched by nearest neighbour within `tol`.

    Precision counts predicted points (a predicted point of instance i is correct if its nearest
    true point within tol has instance i); recall counts true points (a true point of instance i
    is found if its nearest predicted point within tol has instance i). IoU = TP / (TP + FP + FN)
    with TP the mean of the two true-positive counts, so it equals the shared-index IoU when both
    sets are the same points.
    """
    pred_instance = np.asarray(pred_instance, np.int64)
    true_instance = np.asarray(true_instance, np.int64)
    truth_at_pred = transfer_labels(pred_points, true_points, true_instance, tol)
    pred_at_truth = transfer_labels(true_points, pred_points, pred_instance, tol)
    if ids is None:
        ids = sorted(set(np.unique(pred_instance).tolist()) | set(np.unique(true_instance).tolist()) - {0})
    out = {}
    for i in ids:
        p = pred_instance == i
        t = true_instance == i
        tp_pred = float(np.count_nonzero(p & (truth_at_pred == i)))
        fp = float(np.count_nonzero(p)) - tp_pred
        tp_true = float(np.count_nonzero(t & (pred_at_truth == i)))
        fn = float(np.count_nonzero(t)) - tp_true
        scores = _scores(0.5 * (tp_pred + tp_true), fp, fn)
        precision = tp_pred / (tp_pred + fp) if tp_pred + fp > 0 else float("nan")
        recall = tp_true / (tp_true + fn) if tp_true + fn > 0 else float("nan")
        scores["precision"], scores["recall"] = precision, recall
        scores["f1"] = (2 * precision * recall / (precision + recall) if precision + recall > 0
                        else (0.0 if np.isfinite(precision) or np.isfinite(recall) else float("nan")))
        out[int(i)] = scores
    return out


def class_scores(per_instance: Mapping[int, Mapping[str, float]], class_of: Mapping[int, str]
                 ) -> Dict[str, Dict[str, float]]:
    """Per class: micro figures from summed TP/FP/FN (`iou`, `precision`, ...) and macro means (`miou`, `mf1`)."""
    groups: Dict[str, List[int]] = {}
    for i in per_instance:
        groups.setdefault(str(class_of.get(i, "unknown")), []).append(i)
    out = {}
    for cls, members in sorted(groups.items()):
        tp = sum(per_instance[i]["tp"] for i in members)
        fp = sum(per_instance[i]["fp"] for i in members)
        fn = sum(per_instance[i]["fn"] for i in members)
        micro = _scores(tp, fp, fn)
        micro["n_instances"] = float(len(members))
        micro["miou"] = float(np.nanmean([per_instance[i]["iou"] for i in members]))
        micro["mf1"] = float(np.nanmean([per_instance[i]["f1"] for i in members]))
        out[cls] = micro
    return out


def trait_errors(pred: np.ndarray, true: np.ndarray) -> Dict[str, float]:
    """RMSE, MAE, R^2 and the median |relative error| over pairs where both are finite; n is that count."""
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64)
    ok = np.isfinite(pred) & np.isfinite(true)
    p, t = pred[ok], true[ok]
    nan = float("nan")
    if len(p) == 0:
        return {"n": 0.0, "rmse": nan, "mae": nan, "r2": nan, "median_rel": nan}
    res = p - t
    ss_tot = float(((t - t.mean()) ** 2).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(res / t)
    return {"n": float(len(p)), "rmse": float(np.sqrt((res ** 2).mean())), "mae": float(np.abs(res).mean()),
            "r2": 1.0 - float((res ** 2).sum()) / ss_tot if ss_tot > 0 else nan,
            "median_rel": float(np.median(rel[np.isfinite(rel)])) if np.isfinite(rel).any() else nan}
