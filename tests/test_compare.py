"""ipens-compare on real ipens-eval folders of a generated scene: side-by-side figures and what limits the first row."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from ipens_plugin.evaluation import compare, evaluate
from ipens_plugin.formats.instances import write_instances
from ipens_plugin.synth import generate_scene
from ipens_plugin.synth.generate import read_surface_ply


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """A scene, and ipens-eval folders of three exports of its true surface: all organs; all but the grains, which
    are targets without points; all but the grains, which are no targets (as if nobody had clicked them)."""
    root = tmp_path_factory.mktemp("compare")
    scene = generate_scene(root / "scene", "rice", seed=1, frames=8, width=160, height=120)
    points, colours, instance = read_surface_ply(scene / "gt" / "surface.ply")
    meta = json.loads((scene / "gt" / "instances.json").read_text())
    class_of = {int(i["id"]): i["class"] for i in meta["instances"]}
    targets = [{"id": i, "label": c} for i, c in sorted(class_of.items())]
    without_grains = np.where(np.isin(instance, [i for i, c in class_of.items() if c == "grain"]), 0, instance)
    folders = {}
    unclicked = [t for t in targets if t["label"] != "grain"]
    for name, labels, listed in (("no-grains", without_grains, targets), ("truth", instance, targets),
                                 ("unclicked-grains", without_grains, unclicked)):
        export = write_instances(root / name, points, colours, labels, np.ones(len(points), np.float32), listed, "cm")
        assert evaluate.main([str(export), str(scene), "--output", str(root / name / "eval"), "--quiet"]) == 0
        folders[name] = root / name / "eval"
    return scene, folders


def test_organ_widths_follow_the_masks(scored, tmp_path):
    scene, _ = scored
    widths = compare.organ_widths_px(scene)
    assert set(widths) == {"grain", "leaf", "stem"}
    assert all(0.5 < w < 20 for w in widths.values())
    # A mask drawn 3 px wider everywhere measures about 3 px wider.
    wide = tmp_path / "wide"
    (wide / "gt").mkdir(parents=True)
    (wide / "gt" / "instances.json").write_bytes((scene / "gt" / "instances.json").read_bytes())
    (wide / "gt" / "masks").mkdir()
    for path in sorted((scene / "gt" / "masks").glob("*.png")):
        labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        canvas = np.zeros_like(labels)
        for row in range(20, 100, 20):
            canvas[row : row + 3, 10:150] = labels.max()
        cv2.imwrite(str(wide / "gt" / "masks" / path.name), canvas)
    measured = compare.organ_widths_px(wide)
    assert list(measured.values()) == [pytest.approx(3.0, abs=0.3)]


def test_report_sets_rows_side_by_side_and_blames_the_masks_for_missing_grains(scored, capsys):
    scene, folders = scored
    assert compare.main([str(scene), f"no-grains={folders['no-grains']}", f"truth={folders['truth']}"]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    iou_rows = lines[lines.index(next(line for line in lines if line.startswith("3D segmentation IoU"))):]
    grain_row = next(line for line in iou_rows if line.strip().startswith("grain "))
    assert grain_row.split()[1:] == ["0.000", "1.000"]
    grain_limit = next(line for line in text.splitlines() if "grain" in line and "limited by" in line)
    assert "the 2D masks" in grain_limit
    leaf_limit = next(line for line in text.splitlines() if "leaf" in line and "limited by" in line)
    assert "neither half" in leaf_limit


def test_organs_without_prompts_are_counted_apart_and_the_verdict_is_on_the_targets(scored, capsys):
    scene, folders = scored
    grains = sum(i["class"] == "grain" for i in json.loads((scene / "gt" / "instances.json").read_text())["instances"])
    assert compare.class_targets(folders["unclicked-grains"])["grain"] == (0, grains)
    assert compare.class_targets(folders["no-grains"])["grain"] == (grains, grains)
    assert compare.class_iou(folders["unclicked-grains"])["grain"] == 0.0
    assert "grain" not in compare.class_iou(folders["unclicked-grains"], "targets")
    assert compare.class_iou(folders["unclicked-grains"], "targets")["leaf"] == pytest.approx(1.0)
    # the grains that nobody clicked are no target's values missing: their volumes are counted apart
    volume = evaluate_rows(folders["unclicked-grains"] / "traits_eval.csv")[("volume", "grain")]
    assert (int(volume["n"]), int(volume["n_missing"]), int(volume["n_untargeted"])) == (0, 0, grains)
    volume = evaluate_rows(folders["no-grains"] / "traits_eval.csv")[("volume", "grain")]
    assert (int(volume["n"]), int(volume["n_missing"]), int(volume["n_untargeted"])) == (0, grains, 0)

    assert compare.main([str(scene), f"unclicked={folders['unclicked-grains']}", f"truth={folders['truth']}"]) == 0
    lines = capsys.readouterr().out.splitlines()
    prompted = lines[lines.index(next(line for line in lines if line.startswith("Organs with prompts"))) + 1]
    assert prompted.split() == ["grain", "0", "of", str(grains), str(grains), "of", str(grains)]
    verdicts = [line for line in lines if line.strip().startswith("grain") and ("prompt" in line or "limited" in line)]
    assert len(verdicts) == 1 and f"{grains} of {grains} have no prompt" in verdicts[0]
    # missing from the export while being targets: the masks are blamed, as before
    assert compare.main([str(scene), f"no-grains={folders['no-grains']}", f"truth={folders['truth']}"]) == 0
    text = capsys.readouterr().out
    assert "have no prompt" not in text
    assert "the 2D masks" in next(line for line in text.splitlines() if line.strip().startswith("grain") and "limited" in line)


def evaluate_rows(path):
    with open(path, newline="") as handle:
        return {(r["trait"], r["class"]): r for r in csv.DictReader(handle)}


def test_eval_folders_an_older_ipens_eval_wrote_are_refused(scored, tmp_path, capsys):
    scene, folders = scored
    old = tmp_path / "old-eval"
    old.mkdir()
    rows = (folders["truth"] / "segmentation.csv").read_text().splitlines()
    (old / "segmentation.csv").write_text("\n".join(r for r in rows if not r.startswith("targets,")) + "\n")
    traits = list(evaluate_rows(folders["truth"] / "traits_eval.csv").values())
    with open(old / "traits_eval.csv", "w", newline="") as handle:  # as ipens-eval wrote it before n_untargeted
        writer = csv.DictWriter(handle, [k for k in traits[0] if k != "n_untargeted"], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(traits)
    assert compare.main([str(scene), f"old={old}"]) == 2
    assert "an older ipens-eval" in capsys.readouterr().err
    header_only = tmp_path / "no-traits"
    header_only.mkdir()
    (header_only / "segmentation.csv").write_bytes((folders["truth"] / "segmentation.csv").read_bytes())
    (header_only / "traits_eval.csv").write_text((folders["truth"] / "traits_eval.csv").read_text().splitlines()[0] + "\n")
    assert compare.main([str(scene), f"no-traits={header_only}"]) == 0


def test_bad_rows_are_refused(scored, tmp_path, capsys):
    scene, folders = scored
    assert compare.main([str(scene), "no-equals-sign"]) == 2
    assert compare.main([str(scene), f"missing={tmp_path}"]) == 2
    assert "segmentation.csv is missing" in capsys.readouterr().err


def test_the_scenes_true_points_score_the_trait_estimators_alone(scored, tmp_path):
    # gt/surface.ply carries instance ids but no labels: each id takes the scene's class for its trait rule (it was
    # scored as "other", a closed solid: leaves got no width and a solid's area)
    scene, _ = scored
    out = tmp_path / "eval"
    assert evaluate.main([str(scene / "gt" / "surface.ply"), str(scene), "--output", str(out), "--quiet"]) == 0
    errors = compare.trait_median_errors(out)
    for trait in ("area", "length", "width"):
        error, measured, missing = errors[(trait, "leaf")]
        assert measured > 0 and missing == 0 and error < 0.1, (trait, error, measured, missing)
    assert compare.class_iou(out)["leaf"] == pytest.approx(1.0)


def test_trait_limits_blame_the_clouds_only_where_the_true_points_measure_well():
    exact = {("area", "leaf"): (0.03, 14, 0), ("volume", "grain"): (0.25, 50, 0), ("width", "leaf"): (0.03, 14, 0)}
    first = {("area", "leaf"): (0.27, 13, 1), ("volume", "grain"): (7.6, 7, 44), ("width", "leaf"): (0.04, 13, 1)}
    lines = compare.trait_limits(first, exact)
    assert len(lines) == 3
    area, volume, width = lines
    assert "leaf area: 27 %" in area and "organ clouds" in area
    assert "estimator too: 25 %" in volume
    assert "neither by much" in width
    assert compare.trait_limits({("area", "leaf"): (0.0, 0, 14)}, exact) == []  # nothing measured: no line


def test_report_explains_each_rows_traits_against_the_true_points_row(scored, capsys):
    scene, folders = scored
    assert compare.main([str(scene), f"no-grains={folders['no-grains']}", f"truth={folders['truth']}"]) == 0
    text = capsys.readouterr().out
    assert "What limits the traits of 'no-grains':" in text and "What limits the traits of 'truth'" not in text
    explained = text.split("What limits the traits of 'no-grains':")[1].strip().splitlines()
    # the same leaf and stem points in both rows: the same figures, so neither is blamed; no grain was exported
    assert explained and all("neither by much" in line for line in explained)
    assert not any("grain" in line for line in explained)
