"""IPENSTrainer: nerfstudio's trainer, plus "segment and lift once the field is trained".

A fresh run trains the field for `max_num_iterations` and then lifts, before the final
checkpoint is written, so the grid is saved with it. With `--load-dir` of a run whose
field is already trained, it only segments and lifts, then saves.

Before any of it, `ns-train` asks the config to save itself, the first thing it does after
parsing: the inputs are checked there (`ipens_plugin.checks`, the checks of `ipens-check`), so
a bad prompts file or image is refused in seconds, before the output folder exists.
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Sequence, Tuple, Type

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils import writer
from nerfstudio.utils.rich_utils import CONSOLE
from rich.markup import escape

from ipens_plugin.checks.preflight import check_inputs
from ipens_plugin.checks.problems import errors_of
from ipens_plugin.compat import allow_nerfstudio_checkpoints, flush_denormals
from ipens_plugin.pipeline import IPENSPipeline, IPENSPipelineConfig
from ipens_plugin.segmenters.masks import UnknownMaskIdsWarning

# ns-train imports this module through the method entry point, and every IPENS config.yml
# names it, so ns-train --load-dir, ns-viewer and ns-export import it too: before torch.load
# reads a checkpoint, and before torch starts its worker threads, which inherit the
# flush-to-zero mode only if it is set first.
allow_nerfstudio_checkpoints()
flush_denormals()


@dataclass
class IPENSTrainerConfig(TrainerConfig):
    """TrainerConfig whose trainer lifts the masks when the field is trained."""

    _target: Type = field(default_factory=lambda: IPENSTrainer)
    schedules_follow_iterations: Tuple[str, ...] = ()
    """Optimizer groups whose learning-rate decay is stretched to a `max_num_iterations` longer than
    the preset's, so that a longer run is a longer schedule instead of extra steps at the final rate."""

    def save_config(self) -> None:
        """Check the inputs first: ns-train makes the output folder and writes config.yml here, and a
        refused run must leave neither behind."""
        refuse_bad_inputs(self.pipeline, self.method_name or "ipens")
        super().save_config()


def refuse_bad_inputs(pipeline: IPENSPipelineConfig, method_name: str) -> None:
    """Run `ipens-check`'s checks on the pipeline's dataset, prompts and masks folder: print the warnings,
    and on any error print every problem and exit with code 2."""
    data = Path(pipeline.datamanager.data or pipeline.datamanager.dataparser.data)
    masks_dir = pipeline.masks_dir if pipeline.segmenter == "masks" else None
    sam2_order = pipeline.segmenter == "sam2" and pipeline.sam2.frame_order == "capture"
    problems = check_inputs(data, pipeline.prompts, masks_dir, rear_frames=pipeline.rear_frame_check,
                            capture_order=sam2_order)
    errors = errors_of(problems)
    for problem in problems:
        if problem.severity == "warning":
            CONSOLE.print(f"[bold]IPENS[/bold]: {escape(problem.line())}")
    if masks_dir is not None:
        # the checks above read the same mask files and named any ids that are no target; the segmenter would
        # name them again minutes later
        warnings.filterwarnings("ignore", category=UnknownMaskIdsWarning)
    if errors:
        for problem in errors:
            print(f"ns-train {method_name}: {problem.line()}", file=sys.stderr)
        print(f"ns-train {method_name}: refused: {len(errors)} error(s) in the inputs (docs/checks.md); "
              "nothing was written", file=sys.stderr)
        raise SystemExit(2)


def extend_schedules_to(optimizers: Dict[str, dict], groups: Sequence[str], steps: int) -> None:
    """Make the scheduler of each named optimizer group end its decay at `steps` if that is later (in place).

    Never earlier: a short run (a preview, a test) keeps the preset's rates instead of decaying
    100x in a few hundred steps, before the field has formed. Only schedulers with a `max_steps`
    can follow; naming another is a configuration error.
    """
    for group in groups:
        if group not in optimizers:
            raise ValueError(f"IPENS: schedules_follow_iterations names {group!r}, not an optimizer group "
                             f"({sorted(optimizers)})")
        scheduler = optimizers[group]["scheduler"]
        if scheduler is None or not hasattr(scheduler, "max_steps"):
            raise ValueError(f"IPENS: the {group!r} optimizer's scheduler has no max_steps to follow the run's length")
        scheduler.max_steps = max(scheduler.max_steps, steps)


class IPENSTrainer(Trainer):
    """Trains the radiance field, then runs the IPENS stage once."""

    config: IPENSTrainerConfig
    pipeline: IPENSPipeline

    def setup(self, test_mode: str = "val") -> None:
        extend_schedules_to(
            self.config.optimizers, self.config.schedules_follow_iterations, self.config.max_num_iterations
        )
        super().setup(test_mode=test_mode)
        self.callbacks.append(
            TrainingCallback(
                where_to_run=[TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                func=self._lift_when_trained,
            )
        )

    @property
    def field_is_trained(self) -> bool:
        return self._start_step >= self.config.max_num_iterations

    def _lift_when_trained(self, step: int) -> None:
        """Runs inside the training loop, which already holds `train_lock`."""
        if step + 1 >= self.config.max_num_iterations:
            self._segment_and_lift()
            self.stop_training = True

    def _segment_and_lift(self) -> None:
        if self.pipeline.prompts is None:
            CONSOLE.print("[bold]IPENS[/bold]: no --pipeline.prompts given: radiance field only, nothing to lift")
            return
        self.pipeline.segment_and_lift()

    def train(self) -> None:
        if not self.field_is_trained:
            if self._start_step == 0:
                self.pipeline.start_field_from_photos()
            if self.pipeline.segment_before_training():
                CONSOLE.print("[bold]IPENS[/bold]: training draws part of its rays on the targets' masks")
            super().train()
            return
        CONSOLE.print(f"[bold]IPENS[/bold]: loaded a trained field (step {self._start_step - 1}); lifting only")
        self.pipeline.datamanager.train_dataparser_outputs.save_dataparser_transform(
            self.base_dir / "dataparser_transforms.json"
        )
        self._init_viewer_state()
        self.step = self._start_step - 1
        start = time.perf_counter()
        with self.train_lock:
            self._segment_and_lift()
        writer.put_time(name="IPENS segment and lift (s)", duration=time.perf_counter() - start, step=self.step)
        self._after_train()
