"""ipens-lite on the generated rice scene: held-out PSNR, training time, rays/s, point accuracy.

Targets (issue 2): held-out PSNR >= 24 dB within 10 minutes of wall time on 2 cores;
>= 80 % of exported points within 0.5 cm of the true surface (printed before and after the
export's depth refinement). In the same run, stock
nerfacto's torch implementation is timed over the same rays per step, and the ratio of
rays/s is printed (plus the shrunk nerfacto baseline: 8 levels, 2^15 table, 32 hidden).

    .venv/bin/python benchmarks/bench_lite_field.py [--steps 3000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from trained_scene import scene, train_field
from ipens_plugin.surface.refine import DepthRefinement
from ipens_plugin.surface.export import collect_surface_points, refine_surface_points
from ipens_plugin.method_configs.ipens_methods import ipens_lite_trainer_config
from ipens_plugin.synth.generate import read_surface_ply
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.utils.eval_utils import eval_setup

STOCK_NERFACTO = dict(
    field_backend="nerfacto", implementation="torch", num_levels=16, log2_hashmap_size=19, max_res=2048,
    hidden_dim=64, hidden_dim_color=64, appearance_embed_dim=32, num_proposal_iterations=2,
    num_proposal_samples_per_ray=(256, 96), num_nerf_samples_per_ray=48,
    proposal_net_args_list=[
        {"hidden_dim": 16, "log2_hashmap_size": 17, "num_levels": 5, "max_res": 128, "use_linear": False},
        {"hidden_dim": 16, "log2_hashmap_size": 17, "num_levels": 5, "max_res": 256, "use_linear": False},
    ],
)
SHRUNK_NERFACTO = dict(STOCK_NERFACTO, num_levels=8, log2_hashmap_size=15, hidden_dim=32, hidden_dim_color=32)


def rays_per_second(data: Path, steps: int, warmup: int = 3, **model_overrides) -> float:
    """Steady-state training rays/s of a model configuration (same datamanager and batch as ipens-lite)."""
    config = ipens_lite_trainer_config()
    config.pipeline.datamanager.data = data
    for key, value in model_overrides.items():
        setattr(config.pipeline.model, key, value)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    optimizers = Optimizers(config.optimizers, pipeline.get_param_groups())
    start = 0.0
    for step in range(warmup + steps):
        if step == warmup:
            start = time.perf_counter()
        optimizers.zero_grad_all()
        _, losses, _ = pipeline.get_train_loss_dict(step)
        sum(losses.values()).backward()
        optimizers.optimizer_step_all()
    return steps * config.pipeline.datamanager.train_num_rays_per_batch / (time.perf_counter() - start)


def surface_accuracy(pipeline, data: Path, tolerance_cm: float = 0.5) -> Dict[str, Tuple[float, float, int]]:
    """Of the points the export keeps (opaque pixels inside the plant's box, every 2nd pixel of
    every frame, not deduplicated), before and after its depth refinement: the fraction within
    tolerance of the true surface (plant, pot, soil), the same fraction over points whose
    nearest true sample is a plant organ, and the number of points."""
    truth, _, truth_instance = read_surface_ply(data / "gt" / "surface.ply")
    tree = cKDTree(truth)
    views = pipeline.views
    rendered = collect_surface_points(views, pipeline.grid_aabb(), stride=2)
    start = time.perf_counter()
    refined = refine_surface_points(views, rendered, DepthRefinement.in_cm(per_cm=1.0), pipeline.grid_aabb())
    print(f"depth refinement of {sum(len(p) for p in rendered.points)} points: {time.perf_counter() - start:.1f} s")
    out = {}
    for name, surface in (("rendered", rendered), ("refined", refined)):
        distances, nearest = tree.query(np.concatenate(surface.points))
        within, organ = distances <= tolerance_cm, truth_instance[nearest] > 0
        out[name] = (float(within.mean()), float(within[organ].mean()), len(distances))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--config", type=Path, default=None,
                        help="evaluate this earlier training of the scene (its config.yml) instead of training anew")
    args = parser.parse_args()
    data = scene("rice", seed=0, frames=48, width=320, height=240)
    print(f"scene: {data} (48 frames, 240x320)")

    if args.config is None:
        config_path, wall = train_field(data, args.steps)
    else:
        config_path, wall = args.config, float("nan")
    _, pipeline, _, _ = eval_setup(config_path, test_mode="test")
    with torch.no_grad():
        metrics = pipeline.get_average_eval_image_metrics()
    lite_rays = args.steps * 2048 / wall
    accuracy = surface_accuracy(pipeline, data)

    stock = rays_per_second(data, steps=5, **STOCK_NERFACTO)
    shrunk = rays_per_second(data, steps=10, **SHRUNK_NERFACTO)
    lite_steady = rays_per_second(data, steps=60)

    if args.config is None:
        print(f"ipens-lite: {args.steps} steps in {wall:.0f} s wall (target <= 600 s incl. setup)")
    else:
        print(f"ipens-lite: evaluated {args.config} (trained earlier; its wall time is in that run's log)")
    print(f"held-out PSNR: {metrics['psnr']:.2f} dB (target >= 24), SSIM {metrics['ssim']:.3f}")
    for name, (fraction, organ_fraction, n_points) in accuracy.items():
        print(f"{name} points within 0.5 cm of the true surface: {100 * fraction:.1f} % of {n_points}"
              f"{' (the export; target >= 80 %)' if name == 'refined' else ''}; "
              f"of those nearest a plant organ: {100 * organ_fraction:.1f} %")
    print(f"training rays/s: ipens-lite {lite_steady:.0f} steady ({lite_rays:.0f} over the whole training incl. setup)")
    print(f"                 stock nerfacto (torch) {stock:.0f}  -> ratio {lite_steady / stock:.1f}x")
    print(f"                 shrunk nerfacto (8 lv, 2^15, 32 hidden) {shrunk:.0f}  -> ratio {lite_steady / shrunk:.1f}x")


if __name__ == "__main__":
    main()
