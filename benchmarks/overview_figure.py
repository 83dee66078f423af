"""The README picture: clicks on a key frame, the masks of another frame, the organ point clouds.

    .venv/bin/python benchmarks/overview_figure.py SCENE MASKS CLOUD --output docs/images/overview.png
SCENE: a dataset with prompts.json; MASKS: a folder of label PNGs (a mask cache entry, or a
generated scene's gt/masks); CLOUD: a labelled cloud (an instances.ply, or gt/surface.ply).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from ipens_plugin.formats.palette import instance_colour  # noqa: E402
from ipens_plugin.formats.instances import read_labelled_cloud  # noqa: E402


def overlay(image: np.ndarray, labels: np.ndarray) -> np.ndarray:
    out = image.astype(np.float32) * 0.45
    for tid in np.unique(labels):
        if tid == 0:
            continue
        out[labels == tid] = 0.3 * image[labels == tid] + 0.7 * np.array(instance_colour(int(tid)), np.float32)
    return out.clip(0, 255).astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("scene", type=Path)
    parser.add_argument("masks", type=Path)
    parser.add_argument("cloud", type=Path)
    parser.add_argument("--output", type=Path, default=Path("docs/images/overview.png"))
    args = parser.parse_args()
    meta = json.loads((args.scene / "transforms.json").read_text())
    prompts = json.loads((args.scene / "prompts.json").read_text())
    frames = [f["file_path"] for f in meta["frames"]]
    key = 0
    other = len(frames) // 4
    cloud = read_labelled_cloud(args.cloud)

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    axes[0].imshow(Image.open(args.scene / frames[key]))
    for target in prompts["targets"]:
        for p in target["prompts"]:
            if p.get("frame") != key or "points" not in p:
                continue
            pts = np.asarray(p["points"], float)
            labels = np.asarray(p["point_labels"])
            colour = np.array(instance_colour(target["id"])) / 255
            axes[0].scatter(pts[labels == 1, 0], pts[labels == 1, 1], s=18, color=colour, marker="o", edgecolors="white")
            axes[0].scatter(pts[labels == 0, 0], pts[labels == 0, 1], s=18, color=colour, marker="x")
    axes[0].set_title("clicks on the first key frame (o positive, x negative)")
    image = np.asarray(Image.open(args.scene / frames[other]).convert("RGB"))
    labels = np.asarray(Image.open(args.masks / f"{Path(frames[other]).stem}.png"))
    axes[1].imshow(overlay(image, labels))
    axes[1].set_title(f"organ masks, frame {other}")
    inside = cloud.instance > 0
    colours = np.array([instance_colour(int(i)) for i in cloud.instance[inside]]) / 255
    axes[2].scatter(cloud.points[inside, 0], cloud.points[inside, 2], s=0.3, c=colours)
    axes[2].set_aspect("equal")
    axes[2].set_title(f"{len(np.unique(cloud.instance[inside]))} organ point clouds (side view, cm)")
    for ax in axes[:2]:
        ax.axis("off")
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
