"""Trait extraction on analytic shapes with known answers, and the ipens-traits command on real files."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ipens_plugin.formats.instances import write_instances
from ipens_plugin.synth import organs as og
from ipens_plugin.traits.leaf import arap_flatten, leaf_width, robust_section_widths
from ipens_plugin.traits.length import centerline, paper_walk_length
from ipens_plugin.traits.meshing import check_manifold, mesh_area, sheet_alpha_mesh
from ipens_plugin.traits.preprocess import (config_for, mean_spacing, preprocess, project_to_local_planes,
                                            project_to_local_quadrics, voxel_downsample)
from ipens_plugin.traits.shape import (ShapePrior, _prior_penalty, ball_height_share, estimate_noise,
                                       fit_ellipsoid_noisy, fit_plant_grains, fit_shared_noise)
from ipens_plugin.formats.traits_csv import COLUMNS, REQUIRED_COLUMNS
from ipens_plugin.traits.table import PlantNoise, compute_traits, organ_threads, traits_rows
from ipens_plugin.traits.volume import TraitError, alpha_solid, volume_voxels


def ellipsoid_surface(a: float, b: float, c: float, n: int, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * np.array([a, b, c])


def rectangle(length: float, width: float, density: float, rng: np.random.Generator) -> np.ndarray:
    n = int(length * width * density)
    return np.stack([rng.random(n) * length, (rng.random(n) - 0.5) * width, np.zeros(n)], 1)


def ribbon(length: float, width: float, radius: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """A strip bent along a circular arc of the given radius (midrib arc length = length)."""
    n = int(length * width * density)
    u, v = rng.random(n) * length, (rng.random(n) - 0.5) * width
    th = u / radius
    return np.stack([radius * np.sin(th), v, radius * (1 - np.cos(th))], 1)


def test_units_convert_default_sizes() -> None:
    cm, note = config_for("grain", "cm")
    mm, _ = config_for("grain", "mm")
    m, _ = config_for("grain", "m")
    assert note is None and mm.voxel_size == pytest.approx(10 * cm.voxel_size)
    assert m.voxel_size == pytest.approx(cm.voxel_size / 100)
    assert config_for("leaf", "furlong")[1] is not None


def test_voxel_downsample_and_denoise_keep_the_organ() -> None:
    rng = np.random.default_rng(0)
    pts = rectangle(10, 1, 400, rng)
    down = voxel_downsample(pts, 0.1)
    assert 900 <= len(down) <= 1100  # one point per occupied 1 mm voxel of a 10 x 1 cm sheet
    floaters = np.array([[5.0, 0.0, 3.0], [2.0, 4.0, -2.0]])
    kept = preprocess(np.vstack([pts, floaters]), config_for("leaf", "cm")[0])
    assert not np.any(np.abs(kept[:, 2]) > 1.0)
    assert kept[:, 0].min() < 0.1 and kept[:, 0].max() > 9.9  # rim and ends survive


def test_ellipsoid_volume_and_paper_voxel_volume() -> None:
    rng = np.random.default_rng(1)
    a, b, c = 0.35, 0.15, 0.1
    pts = voxel_downsample(ellipsoid_surface(a, b, c, 20000, rng), 0.02)
    solid = alpha_solid(pts, mean_spacing(pts))
    true = 4 / 3 * np.pi * a * b * c
    assert solid.volume == pytest.approx(true, rel=0.04)
    assert volume_voxels(len(pts), 0.02) == pytest.approx(len(pts) * 8e-6)
    # two grains apart: the sum of their volumes, not their convex hull
    two = np.vstack([pts, pts + [1.5, 0, 0]])
    assert alpha_solid(two, mean_spacing(two)).volume == pytest.approx(2 * true, rel=0.05)


def test_flat_points_have_no_volume() -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(TraitError, match="flat"):
        alpha_solid(rectangle(2, 1, 200, rng), 0.05)


def test_rectangle_length_width_area() -> None:
    rng = np.random.default_rng(3)
    row = compute_traits(rectangle(20, 1.2, 400, rng), "leaf", "cm", 4)
    assert row["length"] == pytest.approx(20, rel=0.02)
    assert row["width"] == pytest.approx(1.2, rel=0.06)
    assert row["area"] == pytest.approx(24, rel=0.05)
    assert row["area_hull"] <= row["area_repaired"] <= row["area"] * 1.05
    assert "note" not in row


def test_curved_ribbon_arc_length_beats_the_chord() -> None:
    rng = np.random.default_rng(4)
    pts = ribbon(20, 1.0, 8.0, 400, rng)  # 143 degrees of arc; chord 15.6
    row = compute_traits(pts, "leaf", "cm")
    assert row["length"] == pytest.approx(20, rel=0.03)
    assert row["width"] == pytest.approx(1.0, rel=0.08)
    assert row["area"] == pytest.approx(20, rel=0.06)
    walk, base = paper_walk_length(voxel_downsample(pts, 0.08))
    assert walk > 14 and len(base) > 10


def test_hole_is_filled() -> None:
    rng = np.random.default_rng(5)
    pts = rectangle(6, 2, 600, rng)
    pts = pts[np.linalg.norm(pts[:, :2] - [3, 0], axis=1) > 0.4]  # a 0.8 cm hole
    pts = voxel_downsample(pts, 0.05)
    h = mean_spacing(pts)
    faces_alpha, faces_rep = sheet_alpha_mesh(pts, pts[:, :2], alpha=2.5 * h)
    hole = np.pi * 0.4 ** 2
    assert mesh_area(pts, faces_rep) - mesh_area(pts, faces_alpha) == pytest.approx(hole, rel=0.25)


def test_arap_flattens_a_bent_sheet_isometrically() -> None:
    rng = np.random.default_rng(6)
    pts = voxel_downsample(ribbon(10, 2.0, 6.0, 400, rng), 0.1)  # 95 degrees of arc
    line = centerline(pts, mean_spacing(pts))
    # a short, wide strip: the straight end extrapolation over a half-width costs ~3 % here
    assert line.length == pytest.approx(10, rel=0.05)
    h = mean_spacing(pts)
    # a deliberately distorted start: the chord-projected coordinates
    init = pts[:, [0, 1]]
    from scipy.spatial import Delaunay

    faces = Delaunay(np.stack([line.s, pts[:, 1]], 1)).simplices
    from ipens_plugin.traits.meshing import triangle_circumradius

    faces = faces[triangle_circumradius(pts, faces) < 2.5 * h]
    res = arap_flatten(pts, faces, init)
    extent = np.ptp(res.uv, axis=0)
    assert max(extent) == pytest.approx(10, rel=0.04)
    width, raw = leaf_width(res.uv, faces)
    assert width == pytest.approx(2.0 - 0.1, abs=0.12) and raw >= width - 1e-9


def test_non_manifold_mesh_is_refused() -> None:
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    with pytest.raises(TraitError, match="non-manifold"):
        check_manifold(faces)


def test_stem_length_and_rules() -> None:
    rng = np.random.default_rng(7)
    z = rng.random(20000) * 30
    th = rng.random(20000) * 2 * np.pi
    stem = np.stack([0.25 * np.cos(th), 0.25 * np.sin(th), z], 1)
    row = compute_traits(stem, "Stem", "cm")
    assert row["length"] == pytest.approx(30, rel=0.01)
    assert "volume" not in row and "width" not in row
    grain = compute_traits(ellipsoid_surface(0.35, 0.15, 0.1, 6000, rng), "grain", "cm")
    assert grain["volume"] == pytest.approx(4 / 3 * np.pi * 0.35 * 0.15 * 0.1, rel=0.12)
    assert grain["volume_voxels"] > 0 and "length" not in grain
    other = compute_traits(ellipsoid_surface(1, 0.5, 0.5, 6000, rng), "pot", "cm")
    assert {"volume", "area", "length"} <= set(other)


def test_branched_stem_is_measured_along_its_main_axis() -> None:
    # a culm of 30 cm, a rachis bending over 15 cm and six side branches along it, 6 cm long at its base to 1.5 cm
    # near its tip (a rice main tiller with its panicle): the centreline's bins held points of several branches,
    # and their centroids zig-zagged between them (65.7 cm read for 45.0)
    angle = np.linspace(0.0, np.pi / 2, 30)
    rachis = np.stack([10 / np.pi * (1 - np.cos(angle)) * 3, np.zeros(30), 30 + 30 / np.pi * np.sin(angle)], 1)
    axis = np.vstack([[[0.0, 0.0, 0.0]], rachis])
    tubes = [og.make_tube(axis, np.full(len(axis), 0.15))]
    for k in range(6):
        base = rachis[4 + 4 * k]
        direction = og.unit(np.array([np.cos(k), np.sin(k), -0.5]))
        tubes.append(og.make_tube(np.stack([base, base + (6.0 - 0.9 * k) * direction]), np.full(2, 0.05)))
    points, _, _ = og.sample_surface([v for v, _ in tubes], [f for _, f in tubes], list(range(1, 8)),
                                     np.random.default_rng(9), n_points=18000)
    row = compute_traits(points, "stem", "cm")
    truth = og.polyline_length(axis)
    assert row["length"] == pytest.approx(truth, rel=0.04)


def test_degenerate_inputs_give_empty_values_and_notes() -> None:
    rng = np.random.default_rng(8)
    few = compute_traits(rng.random((5, 3)), "leaf", "cm")
    assert "length" not in few and "too few" in few["note"]
    line = np.stack([np.linspace(0, 10, 500), np.zeros(500), np.zeros(500)], 1)
    flat_line = compute_traits(line, "grain", "cm")
    assert "volume" not in flat_line and "degenerate" in flat_line["note"]
    leaf_line = compute_traits(line, "leaf", "cm")
    assert "width" not in leaf_line and "area" not in leaf_line and leaf_line["note"]
    nan = ellipsoid_surface(0.35, 0.15, 0.1, 3000, rng)
    nan[:10] = np.nan
    row = compute_traits(nan, "grain", "cm")
    assert "dropped 10 non-finite" in row["note"] and row["volume"] > 0
    all_nan = compute_traits(np.full((50, 3), np.nan), "leaf", "cm")
    assert "length" not in all_nan and all_nan["note"]


def _write_export(tmp_path: Path) -> Path:
    rng = np.random.default_rng(9)
    leaf = rectangle(12, 1.0, 300, rng) + [0, 0, 5]
    grain = area_uniform_ellipsoid(np.array([0.35, 0.15, 0.1]), 3000, rng) + [3, 3, 3]
    stem = np.stack([0.2 * np.cos(t := rng.random(6000) * 6.3), 0.2 * np.sin(t), rng.random(6000) * 20], 1) + [-3, 0, 0]
    pts = np.vstack([leaf, grain, stem, rng.random((100, 3)) * 30])
    inst = np.concatenate([np.full(len(leaf), 1), np.full(len(grain), 2), np.full(len(stem), 3), np.zeros(100)]).astype(np.int32)
    targets = [{"id": 1, "label": "leaf"}, {"id": 2, "label": "grain"}, {"id": 3, "label": "stem"},
               {"id": 4, "label": "panicle"}]
    return write_instances(tmp_path / "export", pts, np.full((len(pts), 3), 90, np.uint8), inst,
                           np.ones(len(pts), np.float32), targets, "cm")


def _run_cli(args: list) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ipens_plugin.traits.cli", *args], capture_output=True, text=True,
                          timeout=240)


def test_ipens_traits_command_on_export_and_folder(tmp_path: Path) -> None:
    out = _write_export(tmp_path)
    res = _run_cli([str(out / "instances.ply"), "--output", str(tmp_path / "traits.csv"), "--quiet"])
    assert res.returncode == 0, res.stderr
    with open(tmp_path / "traits.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames[: len(REQUIRED_COLUMNS)] == REQUIRED_COLUMNS
        assert reader.fieldnames == COLUMNS
        rows = {int(r["id"]): r for r in reader}
    assert rows[1]["label"] == "leaf" and rows[1]["units"] == "cm"
    assert float(rows[1]["length"]) == pytest.approx(12, rel=0.03)
    assert float(rows[1]["area"]) == pytest.approx(12, rel=0.08)
    assert rows[1]["volume"] == ""
    assert float(rows[2]["volume"]) == pytest.approx(4 / 3 * np.pi * 0.35 * 0.15 * 0.1, rel=0.15)
    assert float(rows[3]["length"]) == pytest.approx(20, rel=0.02)
    assert rows[4]["n_points"] == "0" and rows[4]["volume"] == "" and "too few" in rows[4]["note"]
    # exists -> refused with exit code 2; the per-instance folder gives the same figures
    res = _run_cli([str(out / "instances.ply"), "--output", str(tmp_path / "traits.csv"), "--quiet"])
    assert res.returncode == 2 and "exists" in res.stderr
    res = _run_cli([str(out / "instances"), "--output", str(tmp_path / "t2.csv"), "--quiet"])
    assert res.returncode == 0, res.stderr
    with open(tmp_path / "t2.csv") as f:
        rows2 = {int(r["id"]): r for r in csv.DictReader(f)}
    assert rows2[1]["length"] == rows[1]["length"] and rows2[2]["volume"] == rows[2]["volume"]
    res = _run_cli([str(tmp_path / "missing.ply"), "--output", str(tmp_path / "t3.csv")])
    assert res.returncode == 2 and "no such" in res.stderr


def jittered_plane(sigma: float, rng: np.random.Generator, size: float = 10.0, density: float = 400.0) -> np.ndarray:
    n = int(size * size * density)
    pts = np.stack([rng.random(n) * size, rng.random(n) * size, np.zeros(n)], 1)
    return pts + rng.normal(scale=sigma, size=pts.shape)


def test_noise_estimate_recovers_sigma_on_a_jittered_plane() -> None:
    rng = np.random.default_rng(3)
    assert estimate_noise(jittered_plane(0.0, rng)) < 1e-6
    # 0.005: patches far wider than the jitter keep all of its variance; 0.1: the patch grows to 5 sigma and keeps 90 %
    for sigma in (0.005, 0.02, 0.1):
        assert estimate_noise(jittered_plane(sigma, rng, size=6.0)) == pytest.approx(sigma, rel=0.03)


def test_ball_keeps_the_share_of_height_variance_a_monte_carlo_sheet_keeps() -> None:
    rng = np.random.default_rng(8)
    sheet = jittered_plane(0.0, rng, size=14.0, density=200.0)
    sheet[:, 2] = rng.normal(size=len(sheet))  # heights N(0, 1): radii below are in sigmas
    tree = cKDTree(sheet)
    probes = sheet[(np.abs(sheet[:, :2] - 7.0) < 2.0).all(axis=1)][:400]
    for radius in (3.0, 5.0):
        kept = [np.var(sheet[i, 2]) for i in tree.query_ball_point(probes, radius)]
        assert np.mean(kept) == pytest.approx(float(ball_height_share(np.array(radius))), rel=0.03)


def area_uniform_ellipsoid(semi: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points spread uniformly by area on an ellipsoid (rejection on the sphere map's area element)."""
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = np.sqrt(((d / semi) ** 2).sum(axis=1))
    return (d[rng.random(len(d)) < w / w.max()] * semi)[:n]


def test_noise_aware_ellipsoid_fit_undoes_the_jitter() -> None:
    rng = np.random.default_rng(4)
    semi = np.array([0.35, 0.15, 0.1])  # a 7 x 3 x 2 mm rice grain, in cm
    true = 4 / 3 * np.pi * semi.prod()
    clean = area_uniform_ellipsoid(semi, 20000, rng)
    fit = fit_ellipsoid_noisy(clean)
    assert fit.volume == pytest.approx(true, rel=0.01)
    assert fit.semi_axes == pytest.approx(semi, rel=0.01) and fit.residual < 0.05
    for sigma, tol in ((0.05, 0.03), (0.1, 0.03)):  # 0.5 mm and 1 mm: a quarter and half of the grain's thickness
        noisy = clean + rng.normal(scale=sigma, size=clean.shape)
        fit = fit_ellipsoid_noisy(noisy)
        assert fit.volume == pytest.approx(true, rel=tol)
        assert fit.sigma == pytest.approx(sigma, rel=0.05)
        assert alpha_solid(noisy, mean_spacing(noisy)).volume > 2 * true  # what the plain solid does with it


def random_grain(rng: np.random.Generator) -> tuple:
    """A clean 7 x 3 x 2 mm rice grain (+-8 % an axis, any orientation), 400 points per cm^2: (180 points, volume)."""
    semi = np.sort(np.array([0.35, 0.15, 0.1]) * rng.uniform(0.92, 1.08, size=3))[::-1]
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    return area_uniform_ellipsoid(semi, 180, rng) @ rot.T, 4 / 3 * np.pi * semi.prod()


def degraded_grain(rng: np.random.Generator) -> tuple:
    """A generated rice grain at 400 points per cm^2 (~180), 1 mm jitter, 20 % dropped on one side: (points, volume)."""
    clean, volume = random_grain(rng)
    pts = clean + rng.normal(scale=0.1, size=clean.shape)
    side = (pts - pts.mean(axis=0)) @ np.array([1.0, 0.0, 0.0]) > 0
    drop = side & (rng.random(len(pts)) < 0.2 / side.mean())
    return pts[~drop], volume


def test_small_noisy_grains_keep_their_volume_within_a_quarter() -> None:
    # ~150 points with noise as wide as the grain's half-thickness: the method of moments collapsed the thin axis on a
    # quarter of such grains (median |error| 42 %); the likelihood fit uses the whole distribution
    rng = np.random.default_rng(21)
    errors = []
    for _ in range(24):
        pts, true = degraded_grain(rng)
        errors.append(abs(compute_traits(pts, "grain", "cm")["volume"] / true - 1.0))
    assert np.median(errors) < 0.3
    clean = [area_uniform_ellipsoid(np.array([0.35, 0.15, 0.1]), 180, rng) for _ in range(6)]
    clean_errors = [abs(fit_ellipsoid_noisy(p).volume / (4 / 3 * np.pi * 0.35 * 0.15 * 0.1) - 1.0) for p in clean]
    assert np.median(clean_errors) < 0.02  # the moments read 3.2 % at this size


def test_known_noise_is_held_fixed_and_a_clean_grain_still_fits_its_own() -> None:
    rng = np.random.default_rng(22)
    semi = np.array([0.35, 0.15, 0.1])
    noisy = area_uniform_ellipsoid(semi, 400, rng) + rng.normal(scale=0.1, size=(400, 3))
    fit = fit_ellipsoid_noisy(noisy, sigma=0.1)
    assert fit.sigma_given and fit.sigma == pytest.approx(0.1, rel=1e-9)
    assert fit.volume == pytest.approx(4 / 3 * np.pi * semi.prod(), rel=0.3)
    # a clean cloud's leaves read ~1e-4: far below the components' spacing, so the grain fits its own sigma
    clean = area_uniform_ellipsoid(semi, 2000, rng)
    fit = fit_ellipsoid_noisy(clean, sigma=1e-4)
    assert not fit.sigma_given and fit.volume == pytest.approx(4 / 3 * np.pi * semi.prod(), rel=0.01)


def noisy_plant(n_grains: int, n_leaves: int, rng: np.random.Generator) -> tuple:
    """One reconstruction, 1 mm jitter everywhere: leaves (6000 points each), then grains of ~180 points.

    (points, instance, labels, grain volumes)."""
    leaves = [rectangle(10, 1.5, 400, rng) for _ in range(n_leaves)]
    made = [random_grain(rng) for _ in range(n_grains)]
    grains, volumes = [g for g, _ in made], [v for _, v in made]
    clouds = [c + rng.normal(scale=0.1, size=c.shape) for c in leaves + grains]
    labels = {k + 1: "leaf" if k < n_leaves else "grain" for k in range(len(clouds))}
    instance = np.repeat(np.arange(1, len(clouds) + 1), [len(c) for c in clouds])
    return np.concatenate(clouds), instance, labels, volumes


def test_many_grains_share_one_noise_fitted_jointly() -> None:
    rng = np.random.default_rng(30)
    points, instance, labels, volumes = noisy_plant(40, 2, rng)
    rows = traits_rows(points, instance, labels, "cm", progress=False)
    assert [r["id"] for r in rows] == list(range(1, 43))
    leaf_sigma = np.median([rows[0]["noise_sigma"], rows[1]["noise_sigma"]])
    assert leaf_sigma == pytest.approx(0.1, rel=0.05)
    shared = rows[2]["noise_sigma"]
    assert shared == pytest.approx(0.1, rel=0.05) and shared != pytest.approx(leaf_sigma, rel=1e-6)
    for row in rows[2:]:
        assert row["noise_sigma"] == pytest.approx(shared, rel=1e-9) and "joint fit of 40 grains" in row["note"]
        assert "axis ratios drawn to the mean of the plant's 40 grains" in row["note"]
    joint = np.median([abs(r["volume"] / v - 1.0) for r, v in zip(rows[2:], volumes)])
    grains = [points[instance == k + 3] for k in range(40)]
    own = np.median([abs(compute_traits(c, "grain", "cm")["volume"] / v - 1.0) for c, v in zip(grains, volumes)])
    # 40 grains hold sigma to a standard error of ~1.6 %; the volume follows sigma about 4x (d ln V / d ln sigma ~ -4
    # at this size), where each grain's own sigma scatters by tens of per cent
    assert joint < 0.22 < own


def test_joint_grain_noise_reports_its_own_scatter() -> None:
    # 12 plants of 8 grains with 1 mm jitter: the joint sigma scatters from plant to plant as its standard error says
    rng = np.random.default_rng(32)
    fits = []
    for _ in range(12):
        clouds = []
        for _ in range(8):
            clean, _ = random_grain(rng)
            clouds.append(clean + rng.normal(scale=0.1, size=clean.shape))
        fits.append(fit_shared_noise(clouds, max_misfit=0.2))
    log_sigma = np.log([f.sigma for f in fits])
    assert all(f.n_grains == 8 for f in fits)
    assert np.exp(log_sigma.mean()) == pytest.approx(0.1, rel=0.06)  # 0.096: the maximum likelihood reads a little low
    assert 0.5 < log_sigma.std(ddof=1) / np.mean([f.log_se for f in fits]) < 2.0
    clean = [area_uniform_ellipsoid(np.array([0.35, 0.15, 0.1]), 180, rng) for _ in range(8)]
    assert fit_shared_noise(clean, max_misfit=0.2) is None


def box_surface(n: int, rng: np.random.Generator, size=(0.7, 0.3, 0.2)) -> np.ndarray:
    """n points spread uniformly by area on a box's six faces (cm)."""
    half = np.asarray(size) / 2
    areas = np.repeat([half[1] * half[2], half[0] * half[2], half[0] * half[1]], 2)
    face = rng.choice(6, n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, size=(n, 3)) * half
    axis = face // 2
    pts[np.arange(n), axis] = np.where(face % 2 == 0, 1.0, -1.0) * half[axis]
    return pts


def test_a_grain_is_an_ellipsoid_unless_its_points_show_otherwise() -> None:
    # 150 noisy points scatter their six moments by chance as far as a box's: a fixed 0.2 gate sent one such grain in
    # 40 to the alpha solid, which the jitter inflates several times
    rng = np.random.default_rng(44)
    grains = [degraded_grain(rng) for _ in range(40)]
    fits = [fit_ellipsoid_noisy(pts, sigma=0.1) for pts, _ in grains]
    worst = int(np.argmax([f.residual for f in fits]))
    assert fits[worst].residual > 0.2 and all(f.is_ellipsoid(0.2) for f in fits)
    pts, volume = grains[worst]
    row = compute_traits(pts, "grain", "cm", plant_noise=PlantNoise(0.1, "the test's"))
    assert row["volume"] == row["volume_ellipsoid"] and row["volume_alpha"] > 2 * volume
    # a clean, well-sampled box shows it is none
    box = box_surface(2000, rng)
    assert not fit_ellipsoid_noisy(box).is_ellipsoid(0.2)
    row = compute_traits(box, "grain", "cm")
    assert row["volume"] == row["volume_alpha"] == pytest.approx(0.7 * 0.3 * 0.2, rel=0.05)
    assert "volume = alpha solid" in row["note"]


def test_shape_prior_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(40)
    theta = np.concatenate([(np.diag([1.0, 0.45, 0.3]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]).ravel(),
                            rng.normal(size=3), [np.log(0.3)]])
    prior = ShapePrior(np.log([0.5, 0.25]), 0.2)
    value, grad = _prior_penalty(theta, prior)
    s = np.linalg.svd(theta[:9].reshape(3, 3), compute_uv=False)
    assert value == pytest.approx(0.5 * (((np.log(s[1:] / s[0]) - prior.log_ratios) / 0.2) ** 2).sum())
    step = 1e-6
    numeric = [(_prior_penalty(theta + step * e, prior)[0] - _prior_penalty(theta - step * e, prior)[0]) / (2 * step)
               for e in np.eye(len(theta))]
    assert grad == pytest.approx(numeric, abs=1e-6)


def test_a_plants_noisy_grains_fitted_together_keep_their_volumes_better_than_alone() -> None:
    # grains 2 mm thick under 1 mm noise: alone, one in five collapses its thin axis (the skewed likelihood); fitted
    # with their plant's mean shape as a prior, those come back and every grain keeps its own size
    rng = np.random.default_rng(41)
    own, pooled, long_axis = [], [], []
    for _ in range(4):
        made = [degraded_grain(rng) for _ in range(8)]
        clouds, volumes = [c for c, _ in made], np.array([v for _, v in made])
        alone = [fit_ellipsoid_noisy(c, sigma=0.1) for c in clouds]
        together = fit_plant_grains(clouds, 0.1, max_misfit=0.2)
        assert sum(f.pooled_with > 0 for f in together) >= 5
        for a, t, v in zip(alone, together, volumes):
            if t.pooled_with:
                own.append(np.log(a.volume / v))
                pooled.append(np.log(t.volume / v))
                long_axis.append(t.semi_axes[0] / a.semi_axes[0])
            else:
                assert t.volume == pytest.approx(a.volume, rel=1e-9)  # not pooled: its own fit, unchanged
    own, pooled = np.array(own), np.array(pooled)
    assert np.median(np.abs(np.expm1(pooled))) < 0.85 * np.median(np.abs(np.expm1(own)))
    assert abs(pooled.mean()) < 0.7 * abs(own.mean())
    assert np.median(np.abs(np.log(long_axis))) < 0.05  # the size is each grain's own
    # a grain of another shape keeps it where its points show it: a round one among seven rice grains
    semi = np.array([0.22, 0.2, 0.17])
    odd = area_uniform_ellipsoid(semi, 2000, rng) + rng.normal(scale=0.1, size=(2000, 3))
    together = fit_plant_grains([degraded_grain(rng)[0] for _ in range(7)] + [odd], 0.1, max_misfit=0.2)[-1]
    assert together.pooled_with == 8
    assert together.semi_axes == pytest.approx(fit_ellipsoid_noisy(odd, sigma=0.1).semi_axes, rel=0.05)


def test_grains_are_not_pooled_without_the_plants_noise_or_enough_of_them() -> None:
    rng = np.random.default_rng(42)
    clouds = [degraded_grain(rng)[0] for _ in range(6)]
    assert all(f.pooled_with == 0 for f in fit_plant_grains(clouds[:4], 0.1, max_misfit=0.2))  # fewer than 5
    assert all(f.pooled_with == 0 and not f.sigma_given for f in fit_plant_grains(clouds, None, max_misfit=0.2))
    clean = [random_grain(rng)[0] for _ in range(6)]  # sigma below the fit's resolution: each fits its own
    assert all(f.pooled_with == 0 for f in fit_plant_grains(clean, 1e-4, max_misfit=0.2))
    assert fit_plant_grains([clouds[0][:10]] + clouds[1:], 0.1, max_misfit=0.2)[0] is None  # too few for a fit


def test_few_grains_take_the_leaves_noise_or_their_joint_one() -> None:
    rng = np.random.default_rng(31)
    points, instance, labels, _ = noisy_plant(8, 2, rng)
    rows = traits_rows(points, instance, labels, "cm", progress=False)
    leaf_sigma = np.median([rows[0]["noise_sigma"], rows[1]["noise_sigma"]])
    for row in rows[2:]:  # 8 grains fix sigma to ~3.5 %: the leaves' is better
        assert row["noise_sigma"] == pytest.approx(leaf_sigma, rel=1e-9) and "median of 2 leaves" in row["note"]
    grains_only = instance > 2
    rows = traits_rows(points[grains_only], instance[grains_only] - 2, {k: "grain" for k in range(1, 9)}, "cm",
                       progress=False)
    assert all("joint fit of 8 grains" in r["note"] for r in rows)
    assert all(r["noise_sigma"] == pytest.approx(rows[0]["noise_sigma"], rel=1e-9) for r in rows)
    assert rows[0]["noise_sigma"] == pytest.approx(0.1, rel=0.12)
    alone = traits_rows(points[instance >= 9], instance[instance >= 9] - 8, {1: "grain", 2: "grain"}, "cm",
                        progress=False)
    assert all("nor enough noisy grains" in r["note"] for r in alone)


def test_rows_do_not_depend_on_how_many_organs_run_side_by_side(monkeypatch: pytest.MonkeyPatch) -> None:
    # organs and the grains' pooled fits run on threads (`table.organ_threads`); each row is the same either way
    rng = np.random.default_rng(33)
    points, instance, labels, _ = noisy_plant(8, 2, rng)
    by_threads = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        assert organ_threads() == int(threads)
        by_threads[threads] = traits_rows(points, instance, labels, "cm", progress=False)
    one, three = by_threads["1"], by_threads["3"]
    assert [r["id"] for r in three] == list(range(1, 11))
    assert all("axis ratios drawn to the mean of the plant's 8 grains" in r["note"] for r in three[2:])
    assert one == three


def test_a_grain_flatter_than_the_plants_noise_is_flagged() -> None:
    # A radiance-field grain can come out as a flat blob: its thickness scatter (here 0.3 mm) is less than the 1 mm the
    # plant's leaves show, so the fit with that sigma held flattens it to a disc of near-zero volume; the note says so.
    rng = np.random.default_rng(32)
    points, instance, labels, _ = noisy_plant(2, 2, rng)
    radius, angle = np.sqrt(rng.random(200)), rng.random(200) * 2 * np.pi
    blob = np.column_stack([0.5 * radius * np.cos(angle), 0.25 * radius * np.sin(angle), np.zeros(200)])
    blob = blob + rng.normal(scale=0.03, size=blob.shape) + [5.0, 5.0, 5.0]
    rows = traits_rows(np.vstack([points, blob]), np.concatenate([instance, np.full(200, 5)]), {**labels, 5: "grain"},
                       "cm", progress=False)
    flat, grains = rows[4], rows[2:4]
    assert "ellipsoid flat" in flat["note"] and "no thickness" in flat["note"]
    assert flat["volume_ellipsoid"] < 0.05 * (4 / 3 * np.pi * 0.5 * 0.25 * 0.1)
    assert not any("ellipsoid flat" in r["note"] for r in grains)


def test_quadric_projection_denoises_without_shrinking() -> None:
    rng = np.random.default_rng(5)
    d = rng.normal(size=(6000, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True) * (1.0 + rng.normal(scale=0.03, size=(6000, 1)))
    quad = np.linalg.norm(project_to_local_quadrics(sphere, 40), axis=1)
    plane = np.linalg.norm(project_to_local_planes(sphere, 40, iterations=1), axis=1)
    assert quad.std() < 0.4 * 0.03
    assert abs(quad.mean() - 1.0) < 0.003 < abs(plane.mean() - 1.0)


def test_section_widths_from_side_quantiles_ignore_in_plane_noise() -> None:
    rng = np.random.default_rng(6)
    strip = rectangle(20, 1.5, 400, rng)[:, :2]
    noisy = strip + rng.normal(scale=0.1, size=strip.shape)
    widths, areas, _ = robust_section_widths(noisy, strip, sigma=0.1)
    assert np.median(widths[5:-5]) == pytest.approx(1.5, rel=0.02)
    assert areas.sum() == pytest.approx(30.0, rel=0.03)
    raw_extent = np.ptp(noisy[(noisy[:, 0] > 9) & (noisy[:, 0] < 10), 1])
    assert raw_extent > 1.5 + 0.2  # min/max across a section grows by the noise


def test_noisy_leaf_and_grain_rows_stay_close() -> None:
    rng = np.random.default_rng(7)
    leaf = rectangle(20, 1.5, 400, rng)
    leaf = leaf + rng.normal(scale=0.1, size=leaf.shape)
    row = compute_traits(leaf, "leaf", "cm")
    assert row["width"] == pytest.approx(1.5, rel=0.08) and row["area"] == pytest.approx(30.0, rel=0.08)
    assert row["width_mesh"] > 1.1 * 1.5  # the mesh's rim follows the jitter
    assert row["noise_sigma"] == pytest.approx(0.1, rel=0.2)
    grain = area_uniform_ellipsoid(np.array([0.35, 0.15, 0.1]), 3000, rng)
    row = compute_traits(grain, "grain", "cm")
    assert row["volume"] == pytest.approx(4 / 3 * np.pi * 0.35 * 0.15 * 0.1, rel=0.05)
    assert row["volume_alpha"] > 0 and row["volume_ellipsoid"] == row["volume"]


def pointed_strip(rng: np.random.Generator, n: int, length: float = 20.0, width: float = 1.0,
                  taper: float = 0.4) -> np.ndarray:
    """n points uniform on a flat strip with a square base and a tip narrowing linearly over `taper` of its length."""
    x, y = rng.random(8 * n) * length, (rng.random(8 * n) - 0.5) * width
    inside = np.abs(y) <= 0.5 * width * np.clip((length - x) / (taper * length), 0.0, 1.0)
    return np.stack([x[inside], y[inside], np.zeros(inside.sum())], 1)[:n]


@pytest.mark.parametrize("n", [2000, 500])
def test_length_counts_the_gap_beyond_the_outermost_points(n: int) -> None:
    # the outermost points of a pointed tip fall short of it, the more so the sparser the sample
    lengths, ranges = [], []
    for seed in range(8):
        pts = pointed_strip(np.random.default_rng(seed), n)
        line = centerline(pts, mean_spacing(pts))
        lengths.append(line.length / 20.0 - 1.0)
        ranges.append(np.ptp(line.s) / 20.0 - 1.0)
    assert np.mean(ranges) < -0.01  # the points' own extent reads short
    assert abs(np.mean(lengths)) < 0.006 and abs(np.mean(lengths)) < 0.5 * abs(np.mean(ranges))
