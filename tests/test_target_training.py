"""Training that knows the targets' masks (the `masks` and `sam2` segmenters give them before training): the
masks are attached before the first step, part of every batch is drawn on them, each such ray carries the
flag, and the target-opacity loss makes those rays opaque inside the plant's box. A real ipens-lite pipeline
built by nerfstudio's trainer on a generated scene."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ipens_plugin.fields.target_opacity import TARGET_RAYS_KEY
from ipens_plugin.formats.label_images import read_label_png
from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
from ipens_plugin.surface.box_depth import in_box_opacity
from ipens_plugin.synth import generate_scene


@pytest.fixture(scope="module")
def trainer(tmp_path_factory):
    root = tmp_path_factory.mktemp("target_training")
    scene = generate_scene(root / "scene", "rice", seed=1, frames=8, width=128, height=96)
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = scene
    config.pipeline.prompts = scene / "prompts.json"
    config.pipeline.segmenter = "masks"
    config.pipeline.masks_dir = scene / "gt" / "masks"
    config.pipeline.rear_frame_check = False
    config.max_num_iterations = 10
    config.vis = "tensorboard"
    config.output_dir = root / "runs"
    config.set_timestamp()
    config.save_config()
    built = config.setup(local_rank=0, world_size=1)
    built.setup()
    return built, scene


def test_masks_are_attached_before_training_and_flag_their_rays(trainer):
    built, scene = trainer
    pipeline = built.pipeline
    assert pipeline.segment_before_training()
    ids = set(pipeline.prompts.ids)
    frames = pipeline.datamanager.train_frame_indices()
    files = json.loads((scene / "transforms.json").read_text())["frames"]
    truth = [np.isin(read_label_png(scene / "gt" / "masks" / (Path(files[f]["file_path"]).stem + ".png")), list(ids))
             for f in frames]
    _, batch = pipeline.datamanager.next_train(0)
    camera, y, x = batch["indices"].long().unbind(-1)
    on_mask = torch.tensor([bool(truth[c][yy, xx]) for c, yy, xx in zip(camera.tolist(), y.tolist(), x.tolist())])
    assert torch.equal(batch[TARGET_RAYS_KEY].cpu(), on_mask)
    share_of_pixels = float(np.mean([t.mean() for t in truth]))
    # a quarter of the batch is drawn on the masks grown by 2 px, most of which is the ring around thin organs
    assert float(on_mask.float().mean()) > 2 * share_of_pixels


def test_the_target_opacity_loss_makes_masked_rays_opaque_in_the_box(trainer):
    built, _ = trainer
    pipeline = built.pipeline
    pipeline.segment_before_training()
    model = pipeline.model
    model.train()
    torch.manual_seed(0)
    ray_bundle, batch = pipeline.datamanager.next_train(0)
    on_target = batch[TARGET_RAYS_KEY]

    def opacity_on_targets() -> float:
        outputs = model(ray_bundle)
        weights = outputs["weights_list"][-1][..., 0]
        positions = outputs["ray_samples_list"][-1].frustums.get_positions()
        return float(in_box_opacity(weights, positions, model.object_aabb)[on_target].mean())

    with torch.no_grad():
        before = opacity_on_targets()
    optimiser = torch.optim.Adam(model.field.parameters(), lr=5e-2)
    for _ in range(25):
        losses = model.get_loss_dict(model(ray_bundle), batch, {"distortion": torch.zeros(())})
        assert float(losses["target_opacity_loss"]) > 0
        optimiser.zero_grad()
        losses["target_opacity_loss"].backward()
        optimiser.step()
    with torch.no_grad():
        after = opacity_on_targets()
    assert after > before + 0.2
