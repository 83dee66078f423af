"""Segmentation and trait metrics with hand-counted answers, and the ipens-eval command on real files."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ipens_plugin.evaluation.metrics import (
    class_scores,
    instance_scores,
    point_set_scores,
    trait_errors,
    transfer_labels,
)
from ipens_plugin.formats.instances import write_instances, write_ply_vertices


def test_instance_scores_by_shared_index() -> None:
    truth = np.array([1, 1, 1, 1, 2, 2, 0, 0])
    pred = np.array([1, 1, 1, 0, 2, 1, 0, 2])
    s = instance_scores(pred, truth)
    # id 1: TP 3, FP 1 (index 5), FN 1 (index 3)
    assert s[1]["iou"] == pytest.approx(3 / 5)
    assert s[1]["precision"] == pytest.approx(3 / 4) and s[1]["recall"] == pytest.approx(3 / 4)
    assert s[1]["f1"] == pytest.approx(0.75)
    # id 2: TP 1, FP 1 (index 7), FN 1 (index 5)
    assert s[2]["iou"] == pytest.approx(1 / 3)
    c = class_scores(s, {1: "leaf", 2: "leaf"})
    assert c["leaf"]["iou"] == pytest.approx(4 / 8)  # summed TP 4, FP 2, FN 2
    assert c["leaf"]["miou"] == pytest.approx((3 / 5 + 1 / 3) / 2)
    assert c["leaf"]["n_instances"] == 2


def test_nearest_neighbour_matching_equals_shared_index_on_the_same_points() -> None:
    rng = np.random.default_rng(0)
    pts = rng.random((400, 3)) * 10
    truth = rng.integers(0, 4, 400)
    pred = truth.copy()
    pred[:40] = (pred[:40] + 1) % 4
    shared = instance_scores(pred, truth)
    nn = point_set_scores(pts, pred, pts, truth, tol=1e-6)
    for i in shared:
        assert nn[i]["iou"] == pytest.approx(shared[i]["iou"])
        assert nn[i]["precision"] == pytest.approx(shared[i]["precision"])
        assert nn[i]["recall"] == pytest.approx(shared[i]["recall"])


def test_nearest_neighbour_tolerance_and_missed_instance() -> None:
    truth_pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]], float)
    truth_inst = np.array([1, 1, 1, 2])
    pred_pts = np.array([[0.05, 0, 0], [1.05, 0, 0], [5, 5, 5]], float)  # last one far from everything
    pred_inst = np.array([1, 1, 1])
    s = point_set_scores(pred_pts, pred_inst, truth_pts, truth_inst, tol=0.2)
    assert s[1]["precision"] == pytest.approx(2 / 3)  # the far point matches nothing
    assert s[1]["recall"] == pytest.approx(2 / 3)  # truth point at x=2 has no predicted point near
    assert s[2]["recall"] == 0.0 and s[2]["f1"] == 0.0


def test_label_transfer_is_the_nearest_true_point_within_tol_by_brute_force() -> None:
    """Far predicted points (the pot, the soil) get 0, near ones their nearest true point's id; one lies
    exactly at `tol` and counts as within it."""
    rng = np.random.default_rng(3)
    true_points = np.concatenate([rng.uniform(0, 1, (400, 3)), [[20.0, 20.0, 20.0]]])
    true_instance = np.concatenate([rng.integers(1, 6, 400), [9]])
    pred_points = np.concatenate([true_points[:50] + rng.normal(0, 0.02, (50, 3)), rng.uniform(3, 9, (50, 3)),
                                  [[20.25, 20.0, 20.0]]])
    tol = 0.25
    d = np.linalg.norm(pred_points[:, None] - true_points[None], axis=-1)
    expected = np.where(d.min(1) <= tol, true_instance[d.argmin(1)], 0)
    got = transfer_labels(pred_points, true_points, true_instance, tol)
    np.testing.assert_array_equal(got, expected)
    assert got[-1] == 9 and (got[50:100] == 0).all() and (got[:50] > 0).all()


def test_trait_errors_known_values() -> None:
    e = trait_errors(np.array([1.0, 2.0, 4.0, np.nan]), np.array([1.0, 3.0, 3.0, 7.0]))
    assert e["n"] == 3
    assert e["mae"] == pytest.approx(2 / 3)
    assert e["rmse"] == pytest.approx(np.sqrt(2 / 3))
    ss_tot = ((np.array([1, 3, 3]) - 7 / 3) ** 2).sum()
    assert e["r2"] == pytest.approx(1 - 2 / ss_tot)
    assert e["median_rel"] == pytest.approx(1 / 3)
    perfect = trait_errors(np.arange(1.0, 6.0), np.arange(1.0, 6.0))
    assert perfect["r2"] == 1.0 and perfect["rmse"] == 0.0


def _scene(tmp_path: Path) -> tuple:
    rng = np.random.default_rng(1)
    n = 3000
    leaf = np.stack([rng.random(n) * 10, (rng.random(n) - 0.5), np.full(n, 5.0)], 1)
    d = rng.normal(size=(n, 3))
    grain = d / np.linalg.norm(d, axis=1, keepdims=True) * [0.35, 0.15, 0.1] + [3, 3, 0]
    pot = rng.random((500, 3)) * [20, 20, 1] - [10, 10, 3]
    pts = np.vstack([leaf, grain, pot]).astype(np.float32)
    inst = np.concatenate([np.full(n, 1), np.full(n, 2), np.zeros(500)]).astype(np.int32)
    scene = tmp_path / "scene"
    (scene / "gt").mkdir(parents=True)
    write_ply_vertices(scene / "gt" / "surface.ply",
                       [("x", pts[:, 0]), ("y", pts[:, 1]), ("z", pts[:, 2]), ("red", np.zeros(len(pts), np.uint8)),
                        ("green", np.zeros(len(pts), np.uint8)), ("blue", np.zeros(len(pts), np.uint8)),
                        ("instance", inst)])
    truth = {"units": "cm", "instances": [
        {"id": 1, "class": "leaf", "traits": {"length": 10.0, "width": 1.0, "area": 10.0}},
        {"id": 2, "class": "grain", "traits": {"volume": 4 / 3 * np.pi * 0.35 * 0.15 * 0.1}}]}
    (scene / "gt" / "instances.json").write_text(json.dumps(truth))
    return scene, pts, inst


def test_ipens_eval_command(tmp_path: Path) -> None:
    scene, pts, inst = _scene(tmp_path)
    pred = inst.copy()
    leaf_idx = np.flatnonzero(inst == 1)
    pred[leaf_idx[:300]] = 0  # 10 % of the leaf missed
    rng = np.random.default_rng(2)
    jitter = pts + rng.normal(scale=0.001, size=pts.shape).astype(np.float32)
    export = write_instances(tmp_path / "export", jitter, np.zeros((len(pts), 3), np.uint8), pred,
                             np.ones(len(pts), np.float32), [{"id": 1, "label": "leaf"}, {"id": 2, "label": "grain"}], "cm")
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "ipens_plugin.evaluation.evaluate", str(export), str(scene), "--output", str(out), "--tol", "0.01"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr
    assert "leaf" in res.stdout and "volume" in res.stdout
    with open(out / "segmentation.csv") as f:
        seg = {(r["level"], r["name"]): r for r in csv.DictReader(f)}
    assert float(seg[("class", "leaf")]["recall"]) == pytest.approx(0.9, abs=0.01)
    assert float(seg[("class", "leaf")]["precision"]) == pytest.approx(1.0, abs=0.01)
    assert float(seg[("class", "grain")]["iou"]) == pytest.approx(1.0, abs=0.01)
    with open(out / "traits_eval.csv") as f:
        tr = {(r["trait"], r["class"]): r for r in csv.DictReader(f)}
    assert float(tr[("length", "leaf")]["mae"]) < 0.5  # 90 % of the leaf still spans most of it
    assert float(tr[("volume", "grain")]["median_rel"]) < 0.15
    png = (out / "traits_scatter.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "overwrite" in again.stderr
    missing = subprocess.run([sys.executable, "-m", "ipens_plugin.evaluation.evaluate", str(export), str(tmp_path / "nope"),
                              "--output", str(tmp_path / "e2")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "does not exist" in missing.stderr
