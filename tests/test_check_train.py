"""The checks before training: real `ns-train ipens-lite` refuses bad prompts naming the field and leaves no
output folder; an image that breaks after the checks still fails with its path while caching."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from ipens_plugin.synth import generate_scene

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("train_checks") / "scene", "rice", seed=1, frames=12, width=96, height=72)


def test_ns_train_refuses_bad_prompts_and_writes_nothing(pristine: Path, tmp_path: Path) -> None:
    scene = Path(shutil.copytree(pristine, tmp_path / "scene"))
    doc = json.loads((scene / "prompts.json").read_text())
    doc["targets"][0]["prompts"][0]["frame"] = 99
    del doc["targets"][1]["prompts"][0]["point_labels"]
    prompts = tmp_path / "bad_prompts.json"
    prompts.write_text(json.dumps(doc))
    outputs = tmp_path / "outputs"
    start = time.perf_counter()
    result = subprocess.run(
        [str(BIN / "ns-train"), "ipens-lite", "--data", str(scene), "--pipeline.prompts", str(prompts),
         "--output-dir", str(outputs), "--vis", "tensorboard", "--max-num-iterations", "10"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    print(f"ns-train refused bad prompts after {time.perf_counter() - start:.1f} s")
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert f"{prompts}: targets[0].prompts[0].frame" in result.stderr
    assert f"{prompts}: targets[1].prompts[0].point_labels" in result.stderr
    assert not outputs.exists()
    assert not (scene / ".ipens_cache").exists()


def test_an_image_that_breaks_while_caching_is_named(pristine: Path, tmp_path: Path) -> None:
    from ipens_plugin.datamanager import ImageReadError
    from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config

    scene = Path(shutil.copytree(pristine, tmp_path / "scene"))
    broken = scene / json.loads((scene / "transforms.json").read_text())["frames"][3]["file_path"]
    data = broken.read_bytes()
    broken.write_bytes(data[: len(data) // 2])  # after any check: the datamanager reads it next
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = scene
    with pytest.raises(ImageReadError) as err:
        config.pipeline.datamanager.setup(device="cpu")
    assert str(broken) in str(err.value)


def test_mask_ids_that_are_no_target_are_named_once_before_training(pristine: Path, tmp_path: Path, capsys) -> None:
    from ipens_plugin.pipeline import prompts_file
    from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
    from ipens_plugin.segmenters.choose import make_segmenter
    from ipens_plugin.segmenters.frames import DatasetFrameSource
    from ipens_plugin.segmenters.masks import UnknownMaskIdsWarning
    from ipens_plugin.trainer import refuse_bad_inputs

    scene = Path(shutil.copytree(pristine, tmp_path / "scene"))
    doc = json.loads((scene / "prompts.json").read_text())
    doc["targets"] = doc["targets"][:1]  # the true masks then hold every other organ's id
    (scene / "prompts.json").write_text(json.dumps(doc))
    config = ipens_lite_trainer_config().pipeline
    config.datamanager.data, config.prompts = scene, scene / "prompts.json"
    config.segmenter, config.masks_dir = "masks", scene / "gt" / "masks"
    segmenter = make_segmenter(config.segmenter, config.masks_dir, config.sam2, config.weightfree, None, "cpu")
    frames, prompts = DatasetFrameSource(scene), prompts_file(config.prompts, scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        segmenter.segment(frames, prompts)  # without the checks: the segmenter names them
        assert [w for w in caught if issubclass(w.category, UnknownMaskIdsWarning)]
        caught.clear()
        refuse_bad_inputs(config, "ipens-lite")  # what ns-train runs first
        labels = segmenter.segment(frames, prompts)  # what the pipeline runs after training
    printed = " ".join(capsys.readouterr().out.split())  # the console wraps its lines
    assert printed.count("ids not among the prompt targets") == 1
    assert not [w for w in caught if issubclass(w.category, UnknownMaskIdsWarning)]
    target = doc["targets"][0]["id"]
    assert labels and all(set(np.unique(m)) <= {0, target} for m in labels.values())
