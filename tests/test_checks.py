"""`ipens-check`: every fault of a generated scene, its prompts and masks is found and named (file, frame,
target, field), all of one broken dataset together, and nothing in the dataset is written."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Dict, List, Tuple

import cv2
import numpy as np
import pytest

from ipens_plugin.checks.cli import main
from ipens_plugin.checks.preflight import check_inputs
from ipens_plugin.checks.problems import Problem
from ipens_plugin.formats.dataset import load_dataset_frames
from ipens_plugin.prompting.rear_frames import find_rear_frames
from ipens_plugin.synth import generate_scene


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("checks") / "scene", "rice", seed=0, frames=16, width=96, height=72)


@pytest.fixture
def scene(pristine: Path, tmp_path: Path) -> Path:
    """A fresh copy of the generated scene for one test to break."""
    return Path(shutil.copytree(pristine, tmp_path / "scene"))


def _meta(scene: Path) -> dict:
    return json.loads((scene / "transforms.json").read_text())


def _write_meta(scene: Path, meta: dict) -> None:
    (scene / "transforms.json").write_text(json.dumps(meta))


def _prompts(scene: Path) -> dict:
    return json.loads((scene / "prompts.json").read_text())


def _write_prompts(scene: Path, doc: dict) -> Path:
    path = scene / "prompts.json"
    path.write_text(json.dumps(doc))
    return path


def _only(problems: List[Problem], severity: str, where_part: str) -> Problem:
    found = [p for p in problems if p.severity == severity and where_part in p.where]
    assert len(found) == 1, f"expected one {severity} at {where_part!r}, got:\n" + "\n".join(p.line() for p in problems)
    return found[0]


def _errors(problems: List[Problem]) -> List[Problem]:
    return [p for p in problems if p.severity == "error"]


def _tree(root: Path) -> Dict[str, Tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


# --- the scene as generated --------------------------------------------------------------------


def test_the_generated_scene_has_no_error_and_nothing_is_written(scene: Path, capsys) -> None:
    before = _tree(scene)
    code = main([str(scene), "--prompts", str(scene / "prompts.json"), "--masks-dir", str(scene / "gt" / "masks"),
                 "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["ok"] is True
    assert not [p for p in report["problems"] if p["severity"] == "error"]
    assert _tree(scene) == before


# --- transforms.json -------------------------------------------------------------------------


def test_broken_transforms_json_names_the_file(scene: Path) -> None:
    (scene / "transforms.json").write_text('{"frames": [')
    problem = _only(check_inputs(scene), "error", "transforms.json")
    assert "not valid JSON" in problem.message


def test_no_frames(scene: Path) -> None:
    meta = _meta(scene)
    meta["frames"] = []
    _write_meta(scene, meta)
    assert "no frames" in _only(check_inputs(scene), "error", "transforms.json: frames").message


def test_malformed_frames_are_all_named(scene: Path) -> None:
    meta = _meta(scene)
    meta["frames"][2]["transform_matrix"] = [[1, 0], [0, 1]]
    del meta["frames"][5]["file_path"]
    _write_meta(scene, meta)
    problems = check_inputs(scene)
    _only(problems, "error", "transforms.json: frames[2].transform_matrix")
    _only(problems, "error", "transforms.json: frames[5].file_path")


def test_missing_image(scene: Path) -> None:
    name = _meta(scene)["frames"][3]["file_path"]
    (scene / name).unlink()
    problem = _only(check_inputs(scene), "error", f"{name} (frames[3])")
    assert "cannot read" in problem.message


def test_truncated_image_with_an_intact_header(scene: Path) -> None:
    name = _meta(scene)["frames"][4]["file_path"]
    data = (scene / name).read_bytes()
    (scene / name).write_bytes(data[: len(data) // 2])
    problem = _only(check_inputs(scene), "error", f"{name} (frames[4])")
    assert "cannot decode" in problem.message


def test_image_size_unlike_transforms_json(scene: Path) -> None:
    name = _meta(scene)["frames"][1]["file_path"]
    image = cv2.imread(str(scene / name))
    cv2.imwrite(str(scene / name), cv2.resize(image, (48, 36)))
    problem = _only(check_inputs(scene), "error", f"{name} (frames[1])")
    assert "48x36" in problem.message and "w=96, h=72" in problem.message


def test_missing_units_is_a_warning(scene: Path) -> None:
    meta = _meta(scene)
    del meta["units"]
    _write_meta(scene, meta)
    problems = check_inputs(scene)
    _only(problems, "warning", "transforms.json: units")
    assert not _errors(problems)


def test_a_pose_that_is_not_a_rotation(scene: Path) -> None:
    meta = _meta(scene)
    pose = np.asarray(meta["frames"][6]["transform_matrix"])
    pose[:3, :3] *= 1.2
    meta["frames"][6]["transform_matrix"] = pose.tolist()
    _write_meta(scene, meta)
    problem = _only(check_inputs(scene), "error", "transforms.json: frames[6].transform_matrix")
    assert "not a rotation" in problem.message


def test_an_orbit_with_a_gap_names_the_gap(scene: Path) -> None:
    meta = _meta(scene)
    meta["frames"] = meta["frames"][:12]  # 16 frames 22.5 degrees apart: the last four leave 112.5 degrees
    _write_meta(scene, meta)
    problem = _only(check_inputs(scene), "warning", "transforms.json: frames")
    gap_deg = float(re.search(r"a (\d+) degree gap", problem.message).group(1))
    assert 100 <= gap_deg <= 125
    assert "frames 11" in problem.message and "0 (" in problem.message


def test_duplicate_frames(scene: Path) -> None:
    meta = _meta(scene)
    frames = meta["frames"]
    frames[7]["file_path"] = frames[2]["file_path"]
    shutil.copy(scene / frames[0]["file_path"], scene / frames[9]["file_path"])
    frames[11]["transform_matrix"] = frames[10]["transform_matrix"]
    _write_meta(scene, meta)
    problems = check_inputs(scene)
    assert "also frame 2" in _only(problems, "error", "transforms.json: frames[7].file_path").message
    assert "same image as frame 0" in _only(problems, "warning", "(frames[9])").message
    assert "same pose as frame 10" in _only(problems, "warning", "frames[11].transform_matrix").message


# --- prompts -----------------------------------------------------------------------------------


def test_unknown_frame(scene: Path) -> None:
    doc = _prompts(scene)
    doc["targets"][1]["prompts"][0]["frame"] = 99
    problem = _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "prompts.json: targets[1].prompts[0].frame")
    assert f"target {doc['targets'][1]['id']}" in problem.message and "99" in problem.message


def test_unknown_image(scene: Path) -> None:
    doc = _prompts(scene)
    prompt = doc["targets"][0]["prompts"][0]
    del prompt["frame"]
    prompt["image"] = "images/nope.png"
    _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "prompts.json: targets[0].prompts[0].image")


def test_point_outside_the_image(scene: Path) -> None:
    doc = _prompts(scene)
    doc["targets"][2]["prompts"][0]["points"][0] = [500, 10]
    problem = _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "targets[2].prompts[0].points")
    assert "outside the 96x72 image" in problem.message


def test_wrong_version(scene: Path) -> None:
    doc = _prompts(scene)
    doc["version"] = 2
    assert "expected 1, got 2" in _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "prompts.json: version").message


def test_missing_point_labels(scene: Path) -> None:
    doc = _prompts(scene)
    del doc["targets"][3]["prompts"][0]["point_labels"]
    _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "prompts.json: targets[3].prompts[0].point_labels")


def test_broken_prompts_json(scene: Path) -> None:
    path = scene / "prompts.json"
    path.write_text('{"version": 1, "targets": [')
    problem = _only(check_inputs(scene, path), "error", str(path))
    assert "not valid JSON" in problem.message


def test_duplicate_ids(scene: Path) -> None:
    doc = _prompts(scene)
    doc["targets"][4]["id"] = doc["targets"][0]["id"]
    problem = _only(check_inputs(scene, _write_prompts(scene, doc)), "error", "prompts.json: targets[4].id")
    assert "duplicate id" in problem.message


def test_a_click_on_what_few_cameras_see(scene: Path) -> None:
    doc = _prompts(scene)
    doc["targets"][0]["prompts"][0] = {"frame": 0, "points": [[1, 1]], "point_labels": [1]}
    problems = check_inputs(scene, _write_prompts(scene, doc), rear_frames=False)
    problem = _only(problems, "warning", "prompts.json: targets[0].prompts[0].points[0]")
    assert "(1, 1)" in problem.message and not _errors(problems)


def test_rear_frames_without_prompts_name_the_targets(scene: Path) -> None:
    doc = _prompts(scene)
    for target in doc["targets"]:
        target["prompts"] = [p for p in target["prompts"] if p["frame"] == 0]
    doc["targets"] = [t for t in doc["targets"] if t["prompts"]]
    problems = check_inputs(scene, _write_prompts(scene, doc))
    problem = _only(problems, "warning", "prompts.json: targets")
    assert "None has a prompt yet" in problem.message


def test_every_target_on_a_rear_frame_is_quiet(scene: Path) -> None:
    frames = load_dataset_frames(scene)
    rear = find_rear_frames([frames.image_path(i) for i in range(len(frames))], sizes_wh=frames.sizes_wh)
    assert rear.frames, "the generated orbit has rear frames"
    doc = _prompts(scene)
    for target in doc["targets"]:
        if not any(p["frame"] in rear.frames for p in target["prompts"]):
            on_front = target["prompts"][0]
            target["prompts"].append({**on_front, "frame": rear.best})
    problems = check_inputs(scene, _write_prompts(scene, doc))
    assert not [p for p in problems if p.where.endswith("prompts.json: targets")]


# --- masks ---------------------------------------------------------------------------------------


def test_mask_of_the_wrong_size(scene: Path) -> None:
    path = scene / "gt" / "masks" / "frame_00005.png"
    cv2.imwrite(str(path), np.zeros((10, 20), np.uint8))
    problem = _only(check_inputs(scene, masks_dir=scene / "gt" / "masks"), "error", f"{path} (frames[5])")
    assert "20x10" in problem.message and "96x72" in problem.message


def test_mask_with_colour_channels(scene: Path) -> None:
    path = scene / "gt" / "masks" / "frame_00002.png"
    cv2.imwrite(str(path), np.zeros((72, 96, 3), np.uint8))
    assert "3 channels" in _only(check_inputs(scene, masks_dir=scene / "gt" / "masks"), "error", str(path)).message


def test_mask_ids_that_are_not_targets(scene: Path) -> None:
    masks = scene / "gt" / "masks"
    problems = check_inputs(scene, scene / "prompts.json", masks, rear_frames=False)
    problem = _only(problems, "warning", str(masks))
    target_ids = sorted(t["id"] for t in _prompts(scene)["targets"])
    present = {int(v) for p in masks.glob("*.png") for v in np.unique(cv2.imread(str(p), cv2.IMREAD_UNCHANGED))}
    extra = sorted(present - set(target_ids) - {0})
    assert extra and f"{extra[0]} (in " in problem.message and str(target_ids) in problem.message


def test_masks_named_unlike_the_images(scene: Path, tmp_path: Path) -> None:
    folder = tmp_path / "other"
    folder.mkdir()
    cv2.imwrite(str(folder / "mask_0.png"), np.zeros((72, 96), np.uint8))
    problem = _only(check_inputs(scene, masks_dir=folder), "error", str(folder))
    assert "frame_00000.png" in problem.message
    assert "does not exist" in _only(check_inputs(scene, masks_dir=tmp_path / "nope"), "error", "nope").message


# --- all together, and the command's output ------------------------------------------------------


def _break_everything(scene: Path) -> Path:
    meta = _meta(scene)
    pose = np.asarray(meta["frames"][6]["transform_matrix"])
    pose[:3, :3] *= 1.2
    meta["frames"][6]["transform_matrix"] = pose.tolist()
    _write_meta(scene, meta)
    name = meta["frames"][4]["file_path"]
    data = (scene / name).read_bytes()
    (scene / name).write_bytes(data[: len(data) // 2])
    doc = _prompts(scene)
    doc["targets"][1]["prompts"][0]["frame"] = 99
    del doc["targets"][3]["prompts"][0]["point_labels"]
    cv2.imwrite(str(scene / "gt" / "masks" / "frame_00005.png"), np.zeros((10, 20), np.uint8))
    return _write_prompts(scene, doc)


def test_all_faults_of_one_broken_dataset_come_together(scene: Path, capsys) -> None:
    prompts = _break_everything(scene)
    before = _tree(scene)
    code = main([str(scene), "--prompts", str(prompts), "--masks-dir", str(scene / "gt" / "masks"), "--json"])
    out = capsys.readouterr().out
    report = json.loads(out)
    assert code == 2 and report["ok"] is False
    wheres = [p["where"] for p in report["problems"] if p["severity"] == "error"]
    for part in ("(frames[4])", "frames[6].transform_matrix", "targets[1].prompts[0].frame",
                 "targets[3].prompts[0].point_labels", "frame_00005.png (frames[5])"):
        assert sum(part in w for w in wheres) == 1, f"{part} not reported once in {wheres}"
    assert all(set(p) == {"severity", "where", "message"} for p in report["problems"])
    assert _tree(scene) == before


def test_text_output_is_one_line_per_problem_and_a_summary(scene: Path, capsys) -> None:
    prompts = _break_everything(scene)
    code = main([str(scene), "--prompts", str(prompts), "--masks-dir", str(scene / "gt" / "masks")])
    lines = capsys.readouterr().out.strip().splitlines()
    problems = check_inputs(scene, prompts, scene / "gt" / "masks")
    assert code == 2
    assert lines[:-1] == [p.line() for p in problems]
    assert lines[-1].startswith(f"ipens-check: {scene}: {len(_errors(problems))} error(s)")


def test_a_missing_dataset_folder_is_an_error_in_json(tmp_path: Path, capsys) -> None:
    code = main([str(tmp_path / "nope"), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 2 and report["problems"][0]["where"] == str(tmp_path / "nope")


def test_a_frame_order_sam2_cannot_track_is_refused_before_training(scene: Path) -> None:
    """For SAM2 (it treats frame order as time) the pre-flight refuses shuffled frames whose names carry no
    numbers; the other segmenters do not care, so without `capture_order` nothing is said."""
    meta = _meta(scene)
    order = np.random.default_rng(0).permutation(len(meta["frames"]))
    frames = []
    for k in order:
        frame = dict(meta["frames"][k])
        new_name = f"images/view_{chr(ord('a') + int(k))}.png"
        (scene / frame["file_path"]).rename(scene / new_name)
        frame["file_path"] = new_name
        frames.append(frame)
    meta["frames"] = frames
    _write_meta(scene, meta)
    refused = [p for p in check_inputs(scene, capture_order=True) if p.severity == "error"]
    assert len(refused) == 1 and refused[0].where.endswith("transforms.json: frames")
    assert "frame order" in refused[0].message and "--pipeline.sam2.frame-order dataset" in refused[0].message
    assert not [p for p in check_inputs(scene) if p.severity == "error"]
