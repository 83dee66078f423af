"""The `ipens` and `ipens-lite` methods, registered through the `nerfstudio.method_configs` entry point.

- `ipens`: the paper's settings — nerfacto radiance field, 30k steps, for a GPU.
- `ipens-lite`: the same model and pipeline configured for 2 CPU cores: feature planes
  with a fine log-density grid over the plant's box instead of hash grids (so it sets no
  hash-grid settings), one proposal network, fewer samples per ray, no per-step
  evaluation. See docs/cpu.md for the figures behind each choice.

Both compose the pipeline with the viewer's IPENS panel here: the pipeline itself never
imports the viewer.

Both pick the device automatically (an explicit `--machine.device-type` still wins) and
bind the viewer to 127.0.0.1 (`--viewer.websocket-host 0.0.0.0` exposes it).
"""

from __future__ import annotations

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.plugins.types import MethodSpecification

from ipens_plugin.compat import default_device_type, fast_external_method_stubs
from ipens_plugin.datamanager import IPENSDataManagerConfig
from ipens_plugin.fused_adam import FusedAdamOptimizerConfig
from ipens_plugin.model import IPENSModelConfig
from ipens_plugin.pipeline import IPENSPipelineConfig
from ipens_plugin.trainer import IPENSTrainerConfig
from ipens_plugin.viewer.panel import IPENSViewerPanel

LOCAL_VIEWER_HOST = "127.0.0.1"

fast_external_method_stubs()  # nerfstudio loads this module just before it builds those stubs


def _optimizers(max_steps: int, field_lr: float = 1e-2) -> dict:
    return {
        "proposal_networks": {
            "optimizer": FusedAdamOptimizerConfig(lr=field_lr, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=field_lr / 100, max_steps=max_steps),
        },
        "fields": {
            "optimizer": FusedAdamOptimizerConfig(lr=field_lr, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=field_lr / 100, max_steps=max_steps),
        },
        "camera_opt": {
            "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=5000),
        },
    }


def ipens_trainer_config() -> IPENSTrainerConfig:
    """The paper's settings: nerfacto, 30k steps, mixed precision on a GPU."""
    return IPENSTrainerConfig(
        method_name="ipens",
        steps_per_eval_batch=500,
        steps_per_save=2000,
        max_num_iterations=30000,
        mixed_precision=True,
        machine=MachineConfig(device_type=default_device_type()),
        pipeline=IPENSPipelineConfig(
            datamanager=IPENSDataManagerConfig(train_num_rays_per_batch=4096, eval_num_rays_per_batch=4096),
            viewer_panel=IPENSViewerPanel,
            model=IPENSModelConfig(
                eval_num_rays_per_chunk=1 << 15,
                average_init_density=0.01,
                camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
            ),
        ),
        optimizers=_optimizers(max_steps=200000),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15, websocket_host=LOCAL_VIEWER_HOST),
        vis="viewer",
    )


LITE_STEPS = 3000


def ipens_lite_trainer_config() -> IPENSTrainerConfig:
    """A CPU-practical preset of the same model: plane fields, few samples, no eval during training."""
    return IPENSTrainerConfig(
        method_name="ipens-lite",
        steps_per_eval_batch=1_000_000,
        steps_per_eval_image=1_000_000,
        steps_per_eval_all_images=1_000_000,
        steps_per_save=1000,
        max_num_iterations=LITE_STEPS,
        schedules_follow_iterations=("fields", "proposal_networks"),
        mixed_precision=False,
        machine=MachineConfig(device_type=default_device_type()),
        pipeline=IPENSPipelineConfig(
            datamanager=IPENSDataManagerConfig(train_num_rays_per_batch=2048, eval_num_rays_per_batch=2048),
            viewer_panel=IPENSViewerPanel,
            model=IPENSModelConfig(
                field_backend="planes",
                plane_resolutions=(64, 128, 256),
                plane_object_resolutions=(128,),
                plane_density_grid_resolution=192,
                plane_direction_sh_levels=2,
                proposal_plane_resolutions=(32, 64),
                proposal_density_grid_resolution=96,
                hidden_dim=32,
                hidden_dim_color=32,
                num_proposal_iterations=1,
                num_proposal_samples_per_ray=(64,),
                num_nerf_samples_per_ray=24,
                num_box_samples_per_ray=8,
                target_opacity_loss_mult=0.001,
                proposal_warmup=1000,
                proposal_weights_anneal_max_num_iters=500,
                eval_num_rays_per_chunk=1 << 13,
                average_init_density=0.01,
                mask_grid_resolution=128,
                camera_optimizer=CameraOptimizerConfig(mode="off"),
            ),
        ),
        optimizers=_optimizers(max_steps=LITE_STEPS),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 13, websocket_host=LOCAL_VIEWER_HOST),
        vis="viewer",
    )


ipens_method = MethodSpecification(
    config=ipens_trainer_config(),
    description="IPENS (paper settings): nerfacto + SAM2-prompted multi-target mask lifting; for a GPU.",
)

ipens_lite_method = MethodSpecification(
    config=ipens_lite_trainer_config(),
    description="IPENS on a CPU: nerfacto with plane fields that trains in minutes on 2 cores, same pipeline.",
)
