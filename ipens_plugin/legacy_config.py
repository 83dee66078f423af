"""Reading config.yml files written by earlier releases (nerfstudio stores every setting there).

`ns-export`, `ns-viewer` and `ns-train --load-config` rebuild the run's config from its
config.yml with PyYAML, which sets the saved attributes without calling `__init__`. Release
0.1.0 stored the lifting and residual settings flat on the pipeline config; today they are
nested (`lifting.*`, `residual.*`), and settings added since then are absent from old files.
`upgrade_pipeline_state` turns such a saved state into today's, so old runs keep loading;
tests/test_legacy_config.py loads the config.yml files that 0.1.0 wrote.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict

from ipens_plugin.lifting.lift import LiftingConfig
from ipens_plugin.segmenters.residual import ResidualConfig

FLAT_LIFTING = {
    "lifting_lambda": "penalty_lambda",
    "lifting_class_lambda": "class_penalty_lambda",
    "lifting_lr": "sgd_lr",
    "lifting_chunk_rays": "chunk_rays",
    "grid_bounds": "grid_bounds",
}
"""0.1.0's flat pipeline settings -> their LiftingConfig fields (`lifting` itself was the method)."""


def upgrade_pipeline_state(state: Dict[str, Any], config_class: type) -> Dict[str, Any]:
    """A saved IPENSPipelineConfig state in today's layout; a state of today's layout comes back unchanged."""
    state = dict(state)
    if not isinstance(state.get("lifting", LiftingConfig()), LiftingConfig):
        moved = {new: state.pop(old) for old, new in FLAT_LIFTING.items() if old in state}
        state["lifting"] = LiftingConfig(method=state["lifting"], **moved)
    if isinstance(state.get("residual"), bool):
        state["residual"] = ResidualConfig(enabled=state["residual"], kernel_size=state.pop("residual_kernel", None))
    if "viewer_panel" not in state:
        from ipens_plugin.viewer.panel import IPENSViewerPanel

        state["viewer_panel"] = IPENSViewerPanel
    for spec in dataclasses.fields(config_class):
        if spec.name not in state:
            has_factory = spec.default_factory is not dataclasses.MISSING
            state[spec.name] = spec.default_factory() if has_factory else spec.default
    return state
