"""Procedural rice and wheat capture scenes with ground truth (docs/formats.md §6).

- `generate_scene(out_dir, species, seed, frames, width, height, overwrite=False, framing="centred") -> Path`
  writes a dataset with ground truth (see `ipens_plugin.synth.generate` for the files).
- `ipens_plugin.synth.organs`: single leaves, grains, spikes, stems with true traits, and
  area-uniform labelled surface sampling (for trait benchmarks without rendering).
- `ipens_plugin.synth.plant.build_plant`, `ipens_plugin.synth.scene.Renderer`: the plant
  and the ray-cast renderer behind `generate_scene`.
- `ipens_plugin.synth.boxscene`: a textured box scene with exact poses and depth (rig tests
  and benchmark); `ipens_plugin.synth.orbit_render`: a fast toy-plant orbit renderer at any
  size (rear-frame tests and benchmark).
"""

from ipens_plugin.synth.generate import SynthError, generate_scene

__all__ = ["SynthError", "generate_scene"]
