"""The checks before training: real `ns-train ipens-lite` refuses bad prompts naming the field and leaves no
output folder; an image that breaks after the checks still fails with its path while caching."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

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
