"""Leaf traits on what real reconstructions give (issue 17): sparse, one-sided, curled leaves, fallbacks, notes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ipens_plugin.formats.instances import write_instances
from ipens_plugin.formats.traits_csv import read_traits_csv
from ipens_plugin.traits.leaf import midrib_chart, robust_section_widths, sample_quantile_level, side_extent
from ipens_plugin.traits import leaf_surface as surface
from ipens_plugin.traits.leaf_surface import leaf_surface, slab_estimates, smooth_sheet
from ipens_plugin.traits.length import centerline
from ipens_plugin.traits.preprocess import mean_spacing
from ipens_plugin.traits.shape import estimate_noise
from ipens_plugin.traits.table import compute_traits, write_trait_table

REAL_LEAF = Path(__file__).parent / "data" / "traits_real_leaf_mm.txt"


def strip(length: float, width: float, n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([rng.random(n) * length, (rng.random(n) - 0.5) * width, np.zeros(n)], 1)


def test_sparse_real_leaf_gets_every_trait_and_keeps_them_when_halved() -> None:
    leaf = np.loadtxt(REAL_LEAF)
    row = compute_traits(leaf, "leaf", "mm")
    assert all(row.get(t) is not None for t in ("area", "length", "width")), row.get("note")
    assert row["method"] == "arap" and 0.0 < row["confidence"] <= 1.0
    # the flattened leaf's area lies between its straight extent's and its bounding box's
    assert 0.5 * row["length"] * row["width"] < row["area"] < row["length"] * row["width"]
    changes = []
    for seed in range(3):
        half = leaf[np.random.default_rng(seed).random(len(leaf)) < 0.5]
        sub = compute_traits(half, "leaf", "mm")
        changes += [abs(sub[t] / row[t] - 1.0) for t in ("area", "length", "width")]
    # 135 to 162 points left, 3 area slabs: one half reads its area 21 % larger (the per-side quantile of a slab
    # over which the blade tapers follows its wider end); the median is 1.9 %
    assert np.median(changes) < 0.04 and max(changes) < 0.25


def test_sparse_strip_is_measured_against_its_true_size() -> None:
    # 300 points on 20 x 1.2 cm (12 per cm^2): the fixed 50 slabs of 0.1.x left each with 6 and gave no width
    rng = np.random.default_rng(3)
    row = compute_traits(strip(20.0, 1.2, 300, rng), "leaf", "cm")
    assert row["width"] == pytest.approx(1.2, rel=0.12)
    assert row["area"] == pytest.approx(24.0, rel=0.1)
    assert row["length"] == pytest.approx(20.0, rel=0.05)


def test_one_sided_sampling_does_not_narrow_the_slab_width() -> None:
    rng = np.random.default_rng(4)
    pts = strip(20.0, 1.2, 9600, rng)
    one_sided = pts[(pts[:, 1] > 0) | (rng.random(len(pts)) < 0.25)][:, :2]
    widths, areas, _ = robust_section_widths(one_sided, one_sided, 0.0, n_sections=20)
    assert np.median(widths) == pytest.approx(1.2, rel=0.06)
    assert areas.sum() == pytest.approx(24.0, rel=0.06)


def test_interior_hole_does_not_widen_the_slab_width() -> None:
    # the inner half of the blade missing over its middle half: the variance width read 1.59 there (+32 %); a holed
    # slab's sides are uniform on [0.3, 0.6], whose 0.9 quantile reads 0.633 (+5.5 %), and the widest of ten such
    # slabs adds their scatter
    rng = np.random.default_rng(11)
    pts = strip(20.0, 1.2, 9600, rng)[:, :2]
    holed = pts[~((np.abs(pts[:, 1]) < 0.3) & (pts[:, 0] > 5.0) & (pts[:, 0] < 15.0))]
    widths, areas, _ = robust_section_widths(holed, holed, 0.0, n_sections=20)
    assert np.median(widths[5:15]) < 1.2 * 1.07
    assert widths.max() < 1.2 * 1.1
    assert areas.sum() == pytest.approx(24.0, rel=0.06)


def test_shifted_slab_grid_keeps_width_and_area() -> None:
    # a quarter-slab shift adds one slab; the end slabs are 3/4 and 1/4 of a step long inside the strip
    rng = np.random.default_rng(21)
    pts = strip(20.0, 1.2, 9600, rng)[:, :2]
    widths, areas, step = robust_section_widths(pts, pts, 0.0, n_sections=20, phase=0.25)
    assert len(widths) == 21 and step == pytest.approx(1.0, rel=0.01)
    assert np.median(widths) == pytest.approx(1.2, rel=0.06)
    assert areas.sum() == pytest.approx(24.0, rel=0.03)


def lanceolate_blade(n: int, rng: np.random.Generator) -> np.ndarray:
    """n flat points of a 20 x 1.2 blade whose width follows sin(pi x / 20) ** 0.5."""
    x, y = rng.random(4 * n) * 20.0, rng.uniform(-0.6, 0.6, 4 * n)
    return np.stack([x, y], 1)[np.abs(y) < 0.6 * np.sin(np.pi * x / 20.0) ** 0.5][:n]


def test_width_over_shifted_grids_moves_less_when_the_leaf_is_halved(monkeypatch: pytest.MonkeyPatch) -> None:
    # one grid's widest slab depends on where its boundaries fall, which a half of the points moves; at 1500 points
    # the 15 % window already averages that out (1.08 / 1.09 %), so the blade has 600 (20 slabs, a window of 3)
    changes = {}
    for phases in (1, surface.WIDTH_PHASES):
        monkeypatch.setattr(surface, "WIDTH_PHASES", phases)
        moved, errors = [], []
        for seed in range(12):
            rng = np.random.default_rng(seed)
            pts = lanceolate_blade(600, rng)
            width = slab_estimates(pts, pts, 0.0).width
            errors.append(width / 1.2 - 1.0)
            moved += [abs(slab_estimates(pts[rng.random(len(pts)) < 0.5], pts, 0.0).width / width - 1.0)
                      for _ in range(6)]
        changes[phases] = float(np.median(moved))
        assert abs(np.median(errors)) < 0.04
    # one grid 2.10 %, four 1.54 % (at 1500 points and a tenth's window: 1.35 / 1.23 %)
    assert changes[surface.WIDTH_PHASES] < 0.95 * changes[1]


def test_sparse_tapering_blade_is_cut_into_enough_width_slabs(monkeypatch: pytest.MonkeyPatch) -> None:
    # 90 points hold 3 slabs of 30: each averages a third of the tapering blade, and the widest reads narrow
    def median_error() -> float:
        return float(np.median([slab_estimates(pts, pts, 0.0).width / 1.2 - 1.0
                                for pts in (lanceolate_blade(90, np.random.default_rng(seed)) for seed in range(40))]))
    at_least_5 = median_error()
    monkeypatch.setattr(surface, "WIDTH_MIN_SLABS", 3)
    at_least_3 = median_error()
    # at least 5 slabs: +0.2 %; at least 3: -3.8 %
    assert abs(at_least_5) < 0.015
    assert at_least_3 < at_least_5 - 0.02


def test_noisy_tapering_blade_area_is_not_read_large() -> None:
    # a 0.6-wide blade tapering to its tip under 1 mm noise: judged by its own noisy width, a slab was kept when it
    # read wide and counted by its points when it read narrow, and the area read a median 7 % large
    errors = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        x, y = rng.random(12000) * 20.0, rng.uniform(-0.3, 0.3, 12000)
        pts = np.stack([x, y], 1)[np.abs(y) < 0.3 * (1.0 - x / 20.0) ** 0.6]
        noisy = pts + rng.normal(scale=0.1, size=pts.shape)
        _, areas, _ = robust_section_widths(noisy, pts, sigma=0.1, n_sections=50, min_points=20)
        errors.append(areas.sum() / (0.6 * 20.0 / 1.6) - 1.0)
    assert abs(np.median(errors)) < 0.03


def test_side_extent_takes_the_noise_blur_out_of_the_rim() -> None:
    rng = np.random.default_rng(12)
    for sigma in (0.0, 0.1, 0.3):
        across = rng.uniform(-1.0, 1.0, 200000) + rng.normal(scale=sigma, size=200000) if sigma else \
            rng.uniform(-1.0, 1.0, 200000)
        d = across[across >= 0]
        raw = np.quantile(d, 0.9) / 0.9
        assert float(side_extent(np.quantile(d, 0.9), 0.9, sigma)) == pytest.approx(1.0, rel=0.01)
        if sigma >= 0.3:
            assert raw > 1.05  # the uncorrected quantile grows with the noise


@pytest.mark.parametrize("n", [2, 7, 15, 60])
def test_sample_quantile_sits_at_its_order_statistics_level(n: int) -> None:
    # 20 000 draws of n uniform distances on [0, 1]: the mean of their 0.9 quantile is the level, not 0.9
    d = np.random.default_rng(n).random((20000, n))
    mean = float(np.quantile(d, 0.9, axis=1).mean())
    assert mean == pytest.approx(float(sample_quantile_level(0.9, n)), abs=0.003)
    if n <= 15:
        assert mean < 0.9 * 0.95  # read as sitting at 0.9, such a side comes out 5 % or more short


def test_sparse_slabs_read_the_strip_width_on_average() -> None:
    # 30 points a slab (15 a side): read at q = 0.9, these slabs came out 5 % narrow on average
    rng = np.random.default_rng(31)
    widths = []
    for _ in range(40):
        pts = strip(10.0, 1.0, 300, rng)[:, :2]
        w, _, _ = robust_section_widths(pts, pts, 0.0, n_sections=10, min_points=6)
        widths.append(w[w > 0])
    assert float(np.mean(np.concatenate(widths))) == pytest.approx(1.0, abs=0.015)


def test_noisy_sparse_side_is_read_at_its_sample_size() -> None:
    # sides of 15 points, sigma a sixth of the extent: read at their order statistic's mean level alone they came out
    # 2.3 % wide (the noise bends the density near the rim: the second-order term)
    rng = np.random.default_rng(42)
    estimates = []
    for _ in range(2000):
        x = rng.uniform(-0.6, 0.6, 30) + rng.normal(scale=0.1, size=30)
        d = x[x >= 0]
        estimates.append(float(side_extent(np.quantile(d, 0.9), 0.9, 0.1, far=np.array(0.6), sizes=np.array(len(d)))))
    assert float(np.mean(estimates)) / 0.6 == pytest.approx(1.0, abs=0.01)


def test_noise_estimate_does_not_grow_when_a_curved_sheet_is_thinned() -> None:
    # a cylinder of radius 1: a local plane's residual holds the curvature, which grows as the patch widens
    rng = np.random.default_rng(13)
    sigma = 0.02
    estimates = []
    for density in (400.0, 25.0):
        n = int(6.0 * 6.0 * density)
        angle, z = rng.random(n) * 6.0, rng.random(n) * 6.0
        pts = np.stack([np.cos(angle), np.sin(angle), z], 1) + rng.normal(scale=sigma, size=(n, 3))
        estimates.append(estimate_noise(pts))
    assert estimates[0] == pytest.approx(sigma, rel=0.15) and estimates[1] == pytest.approx(sigma, rel=0.15)


def test_curled_cross_section_unrolls_in_the_midrib_chart() -> None:
    rng = np.random.default_rng(5)
    n, length, width = 6000, 20.0, 1.2
    s, u = rng.random(n) * length, rng.random(n) - 0.5  # u: arc position across, in widths
    theta = np.pi  # a U: the section bends through 180 degrees
    radius = width / theta
    a = theta * u
    pts = np.stack([s, radius * np.sin(a), radius * (1.0 - np.cos(a))], 1)
    line = centerline(pts, mean_spacing(pts))
    chart = midrib_chart(pts, line, bin_width=0.5)
    across = chart.uv[:, 1]
    # uniform across the unrolled width: std = W / sqrt(12); a projection would give 2 / pi of the width
    assert np.std(across) * np.sqrt(12.0) == pytest.approx(width, rel=0.03)
    assert abs(np.corrcoef(across, u)[0, 1]) > 0.99
    assert chart.curl_radius == pytest.approx(radius, rel=0.05)
    flat_pts = strip(length, width, n, rng)
    flat = midrib_chart(flat_pts, centerline(flat_pts, mean_spacing(flat_pts)), bin_width=0.5)
    assert flat.curl_radius == np.inf


def rolled_twisted_blade(rng: np.random.Generator, width: float, length: float) -> np.ndarray:
    """A blade rolled 300 deg across and twisted 180 deg along its length, sampled at 400 points / cm^2."""
    theta = np.radians(300.0)
    radius = width / theta
    n = int(width * length * 400)
    arc, x = (rng.random(n) - 0.5) * width, rng.random(n) * length
    y, z = radius * np.sin(arc / radius), radius * (1.0 - np.cos(arc / radius))
    tau = np.pi * x / length
    return np.stack([x, np.cos(tau) * y - np.sin(tau) * z, np.sin(tau) * y + np.cos(tau) * z], 1)


@pytest.mark.parametrize("seed", [21, 24])
def test_blade_rolled_tighter_than_the_voxel_is_measured_again_finer(seed: int) -> None:
    # a wheat blade 6 mm wide rolled to a 1.15 mm radius: at the 0.8 mm leaf voxel the mesh cuts across the roll
    width, length = 0.6, 12.0
    pts = rolled_twisted_blade(np.random.default_rng(seed), width, length)
    row = compute_traits(pts, "leaf", "cm")
    assert "curls tighter than its voxel" in row["note"]
    assert row["voxel_size"] < 0.5 * 0.08
    assert row["area"] == pytest.approx(width * length, rel=0.07)
    assert row["width"] == pytest.approx(width, rel=0.08)
    fixed = compute_traits(pts, "leaf", "cm", voxel_cm=0.08)  # a voxel the user sets is kept
    assert fixed["voxel_size"] == pytest.approx(0.08) and "curls" not in str(fixed.get("note", ""))
    assert abs(fixed["area"] / (width * length) - 1.0) > abs(row["area"] / (width * length) - 1.0)
    flat = compute_traits(strip(length, width, len(pts), np.random.default_rng(seed)), "leaf", "cm")
    assert flat["voxel_size"] == pytest.approx(0.08) and "curls" not in str(flat.get("note", ""))


def test_tightly_rolled_blade_keeps_its_width_through_the_smoothing() -> None:
    # a rice blade 1.1 cm wide rolled 300 deg (radius 2.1 mm, under the 2.8 mm smoothing patch): the quadric fit
    # pulled the roll's points across it and the blade read 35 % narrow; the smoothing now moves no point further
    # than the noise explains
    rng = np.random.default_rng(21)
    width, length, theta = 1.1, 20.0, np.radians(300.0)
    radius = width / theta
    n = int(width * length * 400)
    arc, x = (rng.random(n) - 0.5) * width, rng.random(n) * length
    angle = arc / radius
    pts = np.stack([x, radius * np.sin(angle), radius * (1.0 - np.cos(angle))], 1)
    row = compute_traits(pts, "leaf", "cm")
    assert row["width"] == pytest.approx(width, rel=0.08)
    assert row["area"] == pytest.approx(width * length, rel=0.08)


def test_noise_widens_the_smoothing_patch_and_the_mesh_voxel() -> None:
    rng = np.random.default_rng(6)
    pts = strip(10.0, 1.2, 4800, rng)
    noisy = pts + rng.normal(scale=0.2, size=pts.shape)
    vertices, sigma, edge = smooth_sheet(noisy, noisy, 0.08)
    assert sigma == pytest.approx(0.2, rel=0.15)
    assert edge >= 1.5 * sigma - 1e-9
    assert np.std(vertices[:, 2]) < 0.35 * np.std(noisy[:, 2])  # jitter across the sheet mostly gone


def test_pca_plane_fallback_when_there_is_no_midrib() -> None:
    rng = np.random.default_rng(7)
    pts = strip(6.0, 1.5, 2000, rng)
    out, note = leaf_surface(pts, None, mean_spacing(pts), 0.0, pts, 0.0)
    assert out["method"] == "pca plane" and "PCA plane" in note
    assert out["area"] == pytest.approx(9.0, rel=0.05)
    # the widest of 50 noisy slab widths (5-slab mean) of a parallel-sided strip reads a few % high
    assert out["width"] == pytest.approx(1.5, rel=0.08)
    assert 0.0 < out["confidence"] <= 1.0 and out["area_hull"] <= out["area_repaired"]


def test_instance_note_and_new_columns_reach_the_trait_table(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    leaf = strip(10.0, 1.0, 3000, rng)
    n = len(leaf)
    export = write_instances(tmp_path / "organs", leaf, np.full((n, 3), 120, np.uint8), np.ones(n, np.int32),
                             np.ones(n, np.float32), [{"id": 1, "label": "leaf"}, {"id": 2, "label": "leaf"}], "cm")
    meta = json.loads((export / "instances.json").read_text())
    meta["targets"][1]["note"] = "no points: the mask never reached this target"
    (export / "instances.json").write_text(json.dumps(meta))
    rows = write_trait_table(export, tmp_path / "traits.csv", progress=False)
    read = {r["id"]: r for r in read_traits_csv(tmp_path / "traits.csv")}
    assert read[2]["note"].startswith("no points: the mask never reached this target")
    assert read[2]["area"] is None and read[2]["confidence"] is None
    assert read[1]["method"] == "arap" and 0.0 < read[1]["confidence"] <= 1.0
    assert read[1]["area"] == pytest.approx(rows[0]["area"], rel=1e-5)
