"""config.yml files written by release 0.1.0 still load: flat lifting/residual settings become nested ones.

tests/data/config_v0.1.0_*.yml were written by `yaml.dump` of the 0.1.0 presets (commit 99e122c),
exactly as ns-train saves a run's config; ns-export, ns-viewer and --load-config read them back
with PyYAML, which is what these tests do before building the pipeline nerfstudio would build.
"""

from pathlib import Path

import pytest
import yaml

from ipens_plugin.fields.plane_field import PlaneField
from ipens_plugin.lifting.lift import LiftingConfig
from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
from ipens_plugin.pipeline import IPENSPipeline, IPENSPipelineConfig
from ipens_plugin.segmenters.residual import ResidualConfig
from ipens_plugin.segmenters.sam2 import SAM2Options
from ipens_plugin.segmenters.weightfree.growth import WeightFreeConfig
from ipens_plugin.synth import generate_scene
from ipens_plugin.trainer import IPENSTrainerConfig
from ipens_plugin.viewer.panel import IPENSViewerPanel

DATA = Path(__file__).parent / "data"


def load(name: str) -> IPENSTrainerConfig:
    return yaml.load((DATA / name).read_text(), Loader=yaml.Loader)


@pytest.mark.parametrize("name", ["config_v0.1.0_ipens_lite.yml", "config_v0.1.0_ipens.yml"])
def test_flat_settings_move_into_nested_configs(name: str) -> None:
    config = load(name)
    assert isinstance(config, IPENSTrainerConfig)
    pipeline = config.pipeline
    assert isinstance(pipeline, IPENSPipelineConfig)
    assert pipeline.lifting == LiftingConfig(method="linear", penalty_lambda=0.3, class_penalty_lambda=(("grain", 0.05),),
                                             sgd_lr=0.1, chunk_rays=1 << 14, grid_bounds=None)
    assert pipeline.residual == ResidualConfig(enabled=True, kernel_size=None)
    assert pipeline.weightfree == WeightFreeConfig()
    assert isinstance(pipeline.sam2, SAM2Options)
    assert pipeline.viewer_panel is IPENSViewerPanel
    for flat in ("lifting_lambda", "lifting_class_lambda", "lifting_lr", "lifting_chunk_rays", "grid_bounds",
                 "residual_kernel"):
        assert flat not in vars(pipeline)


def test_todays_config_round_trips_unchanged() -> None:
    config = ipens_lite_trainer_config()
    config.pipeline.lifting.method = "sgd"
    config.pipeline.residual = ResidualConfig(enabled=False, kernel_size=3)
    loaded = yaml.load(yaml.dump(config), Loader=yaml.Loader)
    assert loaded.pipeline.lifting == config.pipeline.lifting
    assert loaded.pipeline.residual == config.pipeline.residual
    assert loaded.pipeline.viewer_panel is IPENSViewerPanel


def test_old_lite_config_builds_its_pipeline(tmp_path: Path) -> None:
    data = generate_scene(tmp_path / "rice", "rice", 0, 12, 128, 96)
    config = load("config_v0.1.0_ipens_lite.yml")
    config.pipeline.datamanager.data = data
    config.pipeline.prompts = data / "prompts.json"
    config.machine.device_type = "cpu"
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    assert isinstance(pipeline, IPENSPipeline)
    assert isinstance(pipeline.model.field, PlaneField)
    assert isinstance(pipeline.viewer_panel, IPENSViewerPanel)
    assert pipeline.prompts is not None and len(pipeline.prompts.targets) > 0
