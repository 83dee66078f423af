"""Shared by the benchmarks: a generated scene and an ipens-lite field trained on it, reused across runs.

The field is trained by nerfstudio's own Trainer (what `ns-train ipens-lite` runs) and loaded
back with `eval_setup`, so benchmarks measure the product, not a shortcut. Outputs live
under benchmarks/.cache/ (ignored by git); delete it to retrain.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Optional, Tuple

from nerfstudio.utils.eval_utils import eval_setup

from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
from ipens_plugin.pipeline import IPENSPipeline
from ipens_plugin.synth import generate_scene

CACHE = Path(__file__).parent / ".cache"


def scene(species: str, seed: int = 0, frames: int = 48, width: int = 320, height: int = 240,
          framing: str = "centred") -> Path:
    """A generated scene under benchmarks/.cache, made once."""
    path = CACHE / (f"{species}-s{seed}-f{frames}-{width}x{height}" + ("" if framing == "centred" else f"-{framing}"))
    if not (path / "transforms.json").is_file():
        generate_scene(path, species, seed=seed, frames=frames, width=width, height=height, framing=framing)
    return path


def train_field(data: Path, steps: int, masks_prompts: Optional[Path] = None, **model_overrides) -> Tuple[Path, float]:
    """Train ipens-lite with nerfstudio's Trainer; returns config.yml and wall seconds.

    Without `masks_prompts` no prompts are given (the field alone). With a prompts file, the scene's
    ground-truth masks are the `masks` segmenter's, attached before training as `ns-train ipens-lite
    --pipeline.segmenter masks` does, so training draws part of its rays on the targets."""
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = data
    if masks_prompts is not None:
        config.pipeline.prompts = masks_prompts
        config.pipeline.segmenter = "masks"
        config.pipeline.masks_dir = data / "gt" / "masks"
    config.max_num_iterations = steps
    for key, value in model_overrides.items():
        setattr(config.pipeline.model, key, value)
    config.vis = "tensorboard"
    config.output_dir = CACHE / "runs"
    config.viewer.quit_on_train_completion = True
    config.set_timestamp()
    config.save_config()
    start = time.perf_counter()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    return config.get_base_dir() / "config.yml", time.perf_counter() - start


def lite_config_digest() -> str:
    """Short digest of the ipens-lite model settings: a cached field trained with others is not reused."""
    return hashlib.sha256(repr(ipens_lite_trainer_config().pipeline.model).encode()).hexdigest()[:10]


def trained_pipeline(species: str, steps: int = 3000, masks_prompts: Optional[Path] = None,
                     **scene_args) -> Tuple[IPENSPipeline, Path]:
    """The pipeline of a field trained on the scene (trained on first use, then loaded).

    `masks_prompts` (a prompts file, or None) as in `train_field`: a field trained with the
    ground-truth masks is cached apart from one trained without. Lifting settings (lambda, mask
    grid resolution) are those of today's ipens-lite preset, not those saved with the cached
    run: they do not change the field.
    """
    data = scene(species, **scene_args)
    kind = "" if masks_prompts is None else "-masks-" + hashlib.sha256(masks_prompts.read_bytes()).hexdigest()[:8]
    marker = data / f".trained-{steps}-{lite_config_digest()}{kind}"
    if marker.is_file() and Path(marker.read_text()).is_file():
        config_path = Path(marker.read_text())
    else:
        config_path, _ = train_field(data, steps, masks_prompts)
        marker.write_text(str(config_path))
    _, pipeline, _, _ = eval_setup(config_path, test_mode="test")
    preset = ipens_lite_trainer_config().pipeline
    pipeline.config.lifting = preset.lifting
    pipeline.config.model.mask_grid_resolution = preset.model.mask_grid_resolution
    return pipeline, data
