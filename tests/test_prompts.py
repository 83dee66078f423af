"""The prompts file (docs/formats.md §2): validation messages name target and field; round trip."""

import json

import numpy as np
import pytest

from ipens_plugin.formats.prompts import PromptError, load_prompts, parse_prompts, save_prompts

FRAMES = ["images/frame_00000.png", "images/frame_00001.png", "images/frame_00002.png"]
SIZES = [(320, 240)] * 3


def _doc(**target_overrides):
    target = {
        "id": 1,
        "label": "leaf",
        "prompts": [
            {"image": "images/frame_00000.png", "points": [[10, 20], [30, 40], [5, 5]], "point_labels": [1, 1, 0]},
            {"frame": 2, "box": [100, 50, 200, 150]},
        ],
    }
    target.update(target_overrides)
    return {"version": 1, "targets": [target, {"id": 2, "label": "grain", "prompts": [{"frame": 0, "points": [[50, 60]], "point_labels": [1]}]}]}


def test_valid_file_parses_with_several_targets_on_one_frame():
    prompts = parse_prompts(_doc(), FRAMES, SIZES)
    assert prompts.ids == [1, 2]
    assert prompts.key_frames() == [0, 2]
    assert {t.id for t, _ in prompts.on_frame(0)} == {1, 2}
    first = prompts.targets[0].prompts[0]
    assert first.frame_index == 0 and first.point_labels.tolist() == [1, 1, 0]
    assert prompts.targets[0].prompts[1].box_px == (100.0, 50.0, 200.0, 150.0)


def test_image_path_with_dot_prefix_is_the_same_frame():
    doc = _doc(prompts=[{"image": "./images/frame_00001.png", "points": [[1, 1]], "point_labels": [1]}])
    assert parse_prompts(doc, FRAMES, SIZES).targets[0].prompts[0].frame_index == 1


@pytest.mark.parametrize(
    "overrides, fragment",
    [
        ({"prompts": [{"image": "images/nope.png", "points": [[1, 1]], "point_labels": [1]}]}, "target 1: field 'prompts[0].image'"),
        ({"prompts": [{"frame": 3, "points": [[1, 1]], "point_labels": [1]}]}, "target 1: field 'prompts[0].frame'"),
        ({"prompts": [{"frame": 0, "points": [[400, 1]], "point_labels": [1]}]}, "target 1: field 'prompts[0].points'"),
        ({"prompts": [{"frame": 0, "points": [[1, 1]]}]}, "target 1: field 'prompts[0].point_labels'"),
        ({"prompts": [{"frame": 0, "points": [[1, 1], [2, 2]], "point_labels": [1]}]}, "target 1: field 'prompts[0].point_labels'"),
        ({"prompts": [{"frame": 0, "points": [[1, 1]], "point_labels": [0]}]}, "at least one positive"),
        ({"prompts": [{"frame": 0, "box": [10, 10, 5, 20]}]}, "target 1: field 'prompts[0].box'"),
        ({"label": ""}, "target 1: field 'label'"),
        ({"id": 0}, "field 'id'"),
        ({"id": 2}, "target 2: field 'id': duplicate"),
    ],
)
def test_bad_input_names_target_and_field(overrides, fragment):
    with pytest.raises(PromptError) as err:
        parse_prompts(_doc(**overrides), FRAMES, SIZES)
    assert fragment in str(err.value)


def test_wrong_version_is_refused():
    doc = _doc()
    doc["version"] = 2
    with pytest.raises(PromptError, match="version"):
        parse_prompts(doc, FRAMES, SIZES)


def test_save_and_load_round_trip(tmp_path):
    prompts = parse_prompts(_doc(), FRAMES, SIZES)
    path = tmp_path / "prompts.json"
    save_prompts(path, prompts)
    again = load_prompts(path, FRAMES, SIZES)
    assert again.ids == prompts.ids
    for a, b in zip(again.targets, prompts.targets):
        for pa, pb in zip(a.prompts, b.prompts):
            assert pa.frame_index == pb.frame_index and pa.box_px == pb.box_px
            np.testing.assert_allclose(pa.points_px, pb.points_px)
    assert json.loads(path.read_text())["version"] == 1


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(PromptError, match="does not exist"):
        load_prompts(tmp_path / "absent.json", FRAMES, SIZES)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PromptError, match="not valid JSON"):
        load_prompts(bad, FRAMES, SIZES)
