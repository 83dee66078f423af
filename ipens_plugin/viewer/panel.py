"""The IPENS panel of nerfstudio's viser viewer: click prompts on a key frame, segment, save, export.

How it attaches: the method presets set `--pipeline.viewer-panel` to this class, and
`IPENSPipeline` holds one `IPENSViewerPanel` as its public `viewer_panel` attribute (the
pipeline never imports the viewer; the panel sees it through `PanelHost`). The
viewer scans the pipeline for `ViewerElement`s (installed under "Custom Elements" of the
Control tab) and for `ViewerControl`s (handed the viewer itself); the panel is both, so it
builds its GUI in `install` and gets the viewer, its viser server and the train lock in
`_setup`. Without a viewer (ns-export, tests) the panel is an idle object.

Every edit goes to a `PromptEditor`; the geometry (click ray -> surface point -> key-frame
pixel, nearest camera) is in `geometry/cameras.py`, viser poses in `viser_poses.py`. Long
steps (Segment, Export,
rear-frame search) run in a worker thread, holding the viewer's train lock while they use
the model, and report progress and errors in the panel; a failed step leaves the previous
masks, prompts and files as they were.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, List, Optional, Protocol, Tuple

import numpy as np
import torch
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import ViewerClick, ViewerControl, ViewerElement

from ipens_plugin.geometry.frames import training_to_dataset_points
from ipens_plugin.formats.palette import instance_colour
from ipens_plugin.prompting.editor import PromptEditor
from ipens_plugin.geometry.cameras import nearest_camera, pixel_in_image, point_on_ray, project_points, vertical_fov
from ipens_plugin.viewer.viser_poses import VISER_SCALE, c2w_from_viser_pose, viser_pose_from_c2w
from ipens_plugin.formats.prompts import KNOWN_LABELS, PromptSet, save_prompts
from ipens_plugin.surface.export import ExportSettings, export_instances
from ipens_plugin.surface.views import FieldViews
from ipens_plugin.traits.table import write_trait_table

if TYPE_CHECKING:
    from nerfstudio.viewer.viewer import Viewer
    from viser import ViserServer

    from ipens_plugin.model import IPENSModel


class PanelHost(Protocol):
    """What the panel needs of the pipeline that holds it (IPENSPipeline is one)."""

    prompts: Optional[PromptSet]
    model: "IPENSModel"

    @property
    def views(self) -> FieldViews: ...

    def segment_and_lift(
        self, prompts: Optional[PromptSet] = None, progress: Optional[Callable[[str, float], None]] = None
    ) -> None: ...

CUSTOM_LABEL = "custom"
CLICK_BUTTONS = {"positive": "Positive clicks", "negative": "Negative clicks", "off": "Stop clicking"}
"""Click mode -> its button (a viser button group reports no click on the option already chosen)."""
NEGATIVE_RGB = (20, 20, 20)
MIN_CLICK_OPACITY = 0.5
"""A click whose ray renders less opacity than this hit no surface."""
LOCK_WAIT_S = 60.0
"""How long a click waits for the model (a full-resolution render on a CPU takes seconds)."""


class IPENSViewerPanel(ViewerElement, ViewerControl):
    """The IPENS folder of the viewer's Control tab, and the click handler of the 3D view."""

    def __init__(self, pipeline: PanelHost) -> None:
        super().__init__(name="IPENS")
        self._pipeline = pipeline
        self.editor = PromptEditor.from_prompt_set(pipeline.prompts)
        self.key_frame = pipeline.prompts.key_frames()[0] if pipeline.prompts is not None else 0
        self.click_mode = "off"
        self.message = ""
        """Last outcome shown in the panel (also read by tests)."""
        self.job: Optional[threading.Thread] = None
        self.job_error: Optional[str] = None
        self._state_lock = threading.RLock()
        self._saved_path: Optional[Path] = None
        self._markers: List[Any] = []
        self._hid_train_cams = False
        self._server: Optional["ViserServer"] = None
        self._viewer: Optional["Viewer"] = None

    # --- attaching to the viewer ---------------------------------------------------------

    def _guard(self, action: Callable[..., None]) -> Callable[..., None]:
        """A GUI callback whose error is shown in the panel (viser's threads would swallow it)."""

        def guarded(*args: Any) -> None:
            try:
                action(*args)
            except Exception as err:
                CONSOLE.print(f"[bold red]IPENS[/bold red]: {traceback.format_exc()}")
                self._say(f"**Error**: {type(err).__name__}: {err}")

        return guarded

    def _create_gui_handle(self, viser_server: "ViserServer") -> None:
        gui = viser_server.gui
        self._server = viser_server
        frames = self._pipeline.views.frames
        self.gui_handle = gui.add_folder("IPENS")
        with self.gui_handle:
            self._status = gui.add_markdown("")
            self._frame_dropdown = gui.add_dropdown(
                "Key frame", self._frame_options(), self._frame_option(self.key_frame),
                hint="Clicks are stored as pixels of this frame; choosing one moves the view to its camera.",
            )
            self._frame_dropdown.on_update(self._guard(self._on_frame_chosen))
            gui.add_button("Go to key frame").on_click(self._guard(lambda _: self.set_key_frame(self.key_frame, snap=True)))
            gui.add_button("Snap to nearest camera").on_click(self._guard(lambda event: self._snap_nearest(event.client)))
            rear_hint = "Find the key frame's rear view (SSIM) and make it the key frame."
            gui.add_button("Add rear frame", hint=rear_hint).on_click(
                self._guard(lambda _: self._start_job("Rear frame", self._find_rear_frame))
            )
            self._target_dropdown = gui.add_dropdown("Target", self._target_options(), self._target_option())
            self._target_dropdown.on_update(self._guard(self._on_target_chosen))
            self._label_dropdown = gui.add_dropdown("Label", list(KNOWN_LABELS) + [CUSTOM_LABEL], KNOWN_LABELS[0])
            self._custom_label = gui.add_text("Custom label", "", hint="Used when Label is 'custom'.")
            gui.add_button("Add target").on_click(self._guard(lambda _: self._add_target()))
            for mode, button in CLICK_BUTTONS.items():
                gui.add_button(button).on_click(self._guard(lambda _, mode=mode: self._set_click_mode(mode)))
            self._click_dropdown = gui.add_dropdown("Click", self._click_options(), self._click_options()[0])
            gui.add_button("Remove click").on_click(self._guard(lambda _: self._remove_click()))
            self._segment_button = gui.add_button("Segment", hint="Segment every frame from the clicks and lift the masks.")
            self._segment_button.on_click(self._guard(lambda _: self._start_segment()))
            self._progress = gui.add_progress_bar(0.0, visible=False)
            self._prompts_path = gui.add_text("Prompts file", "")
            gui.add_button("Save prompts").on_click(self._guard(lambda _: self._save_prompts()))
            self._export_path = gui.add_text("Export folder", "")
            self._export_replace = gui.add_checkbox("Replace existing export", False)
            self._export_button = gui.add_button("Export", hint="Write instances (PLY, JSON) and traits.csv.")
            self._export_button.on_click(self._guard(lambda _: self._start_job("Export", self._export)))
        self._prompts_path.value = str(Path(frames.root) / "prompts.json")
        self._refresh()

    def install(self, viser_server: "ViserServer") -> None:
        self._create_gui_handle(viser_server)

    def _setup(self, viewer: "Viewer") -> None:
        super()._setup(viewer)
        self._viewer = viewer
        run_dir = Path(viewer.log_filename).parent
        self._prompts_path.value = str(run_dir / "prompts.json")
        self._export_path.value = str(run_dir / "ipens_export")

    @property
    def attached(self) -> bool:
        return self._viewer is not None

    # --- the model, one lock ---------------------------------------------------------------

    @contextlib.contextmanager
    def _model_lock(self, timeout: Optional[float] = None) -> Iterator[None]:
        """The viewer's train lock (the trainer's, or ns-viewer's render lock), if there is one."""
        lock = None if self._viewer is None else self._viewer.train_lock
        if lock is None:
            yield
            return
        acquired = lock.acquire(blocking=False) if timeout == 0 else lock.acquire(timeout=-1 if timeout is None else timeout)
        if not acquired:
            raise TimeoutError("the model is busy (training step or another IPENS step); try again")
        try:
            yield
        finally:
            lock.release()

    @torch.no_grad()
    def _render_rays(self, bundle: RayBundle) -> Tuple[np.ndarray, np.ndarray]:
        """Median depth [N] and opacity [N] of a flat ray bundle (training frame), in eval mode."""
        model = self._pipeline.model
        was_training = model.training
        model.eval()
        try:
            outputs = model.get_outputs_for_camera_ray_bundle(bundle.reshape((1, len(bundle))).to(model.device))
        finally:
            model.train(was_training)
        return outputs["depth"].reshape(-1).cpu().numpy(), outputs["accumulation"].reshape(-1).cpu().numpy()

    def _render_click_ray(self, origin: np.ndarray, direction: np.ndarray) -> Tuple[float, float]:
        direction = direction / np.linalg.norm(direction)
        bundle = RayBundle(
            origins=torch.tensor(origin, dtype=torch.float32).view(1, 3),
            directions=torch.tensor(direction, dtype=torch.float32).view(1, 3),
            pixel_area=torch.full((1, 1), 1e-6),
            camera_indices=torch.zeros((1, 1), dtype=torch.long),
            metadata={"directions_norm": torch.ones((1, 1))},
        )
        with self._model_lock(LOCK_WAIT_S):
            depth, opacity = self._render_rays(bundle)
        return float(depth[0]), float(opacity[0])

    def _points_under_pixels(self, frame_index: int, pixels: np.ndarray) -> np.ndarray:
        """[N, 3] training-frame surface points under key-frame pixels (markers of loaded prompts).

        Never waits for the model: a busy model raises TimeoutError at once and the markers wait.
        """
        views = self._pipeline.views
        camera = views.cameras[frame_index : frame_index + 1]
        coords = torch.tensor(np.asarray(pixels)[:, ::-1].copy(), dtype=torch.float32)
        bundle = camera.generate_rays(camera_indices=0, coords=coords)
        with self._model_lock(timeout=0):
            depth, _ = self._render_rays(bundle)
        return (bundle.origins + bundle.directions * torch.from_numpy(depth)[:, None]).numpy()

    # --- clicks ----------------------------------------------------------------------------

    def _set_click_mode(self, mode: str) -> None:
        if self._viewer is None:
            return
        with self._state_lock:
            was_on = self.click_mode != "off"
            self.click_mode = mode
            if mode != "off" and not was_on:
                self._set_train_cams_visible(False)
                self.register_pointer_cb("click", self._on_click)
            elif mode == "off" and was_on:
                self.unregister_pointer_cb()
                self._set_train_cams_visible(True)
            self._refresh()

    def _set_train_cams_visible(self, visible: bool) -> None:
        """Hide the viewer's camera frustums while clicking (the key frame's own frustum covers the view
        and would take the click), and show them again afterwards if they were shown before."""
        viewer = self._viewer
        if viewer is None or not hasattr(viewer, "camera_handles"):
            return
        if not visible and viewer.hide_images.visible:
            viewer.set_camera_visibility(False)
            viewer.toggle_cameravis_button()
            self._hid_train_cams = True
        elif visible and self._hid_train_cams:
            viewer.set_camera_visibility(True)
            viewer.toggle_cameravis_button()
            self._hid_train_cams = False

    def _on_click(self, click: ViewerClick) -> None:
        try:
            self.add_click_from_ray(np.asarray(click.origin), np.asarray(click.direction), self.click_mode == "positive")
        except Exception as err:  # shown in the panel: a bad click must not kill the viewer
            self._say(f"Click refused: {err}")

    def add_click_from_ray(self, origin: np.ndarray, direction: np.ndarray, positive: bool) -> None:
        """A click ray (training frame) -> surface point -> pixel of the key frame -> a click of the active target."""
        if self.editor.active_id is None:
            raise ValueError("add a target first")
        self._say("Click: rendering its depth…")
        depth, opacity = self._render_click_ray(origin, direction)
        if not np.isfinite(depth) or opacity < MIN_CLICK_OPACITY:
            raise ValueError(f"no surface under the click (opacity {opacity:.2f})")
        point = point_on_ray(origin, direction, depth)
        views = self._pipeline.views
        point_dataset = training_to_dataset_points(
            torch.from_numpy(point)[None], views.transform_3x4, views.scale
        ).numpy()
        frames = views.frames
        pixels, in_front = project_points(point_dataset, frames.c2w[self.key_frame], frames.intrinsics[self.key_frame])
        if in_front[0] <= 0 or not pixel_in_image(pixels[0], frames.sizes_wh[self.key_frame]):
            raise ValueError(f"that point is not in view of key frame {self.key_frame}; snap to a camera that sees it")
        with self._state_lock:
            click = self.editor.add_click(self.key_frame, tuple(pixels[0]), positive, point)
            sign = "+" if positive else "-"
            self._say(f"{sign} click at ({click.pixel[0]:.1f}, {click.pixel[1]:.1f}) px of frame {self.key_frame}")

    def _remove_click(self) -> None:
        with self._state_lock:
            choice = self._click_dropdown.value
            if not choice.startswith("#"):
                self._say("No click to remove")
                return
            removed = self.editor.remove_click(int(choice[1:].split(" ")[0]))
            self._say(f"Removed the click at ({removed.pixel[0]:.1f}, {removed.pixel[1]:.1f}) px of frame {removed.frame_index}")

    # --- targets and frames ----------------------------------------------------------------

    def _add_target(self) -> None:
        label = self._label_dropdown.value
        if label == CUSTOM_LABEL:
            label = self._custom_label.value.strip()
            if not label:
                self._say("Type a custom label first")
                return
        with self._state_lock:
            new_id = self.editor.add_target(label)
            self._say(f"Target {new_id} ({label}) added; choose positive or negative clicks and click the plant")

    def _on_target_chosen(self, event) -> None:
        if event.client is None or not self._target_dropdown.value[:1].isdigit():
            return
        with self._state_lock:
            self.editor.set_active(int(self._target_dropdown.value.split(":")[0]))
            self._refresh()

    def _on_frame_chosen(self, event) -> None:
        if event.client is None:
            return
        self.set_key_frame(int(self._frame_dropdown.value.split(":")[0]), snap=True)

    def set_key_frame(self, frame_index: int, snap: bool) -> None:
        with self._state_lock:
            self.key_frame = int(frame_index)
            if snap:
                self._snap_all_clients()
            self._refresh()

    def _snap_all_clients(self) -> None:
        if self._server is None:
            return
        views = self._pipeline.views
        c2w = views.cameras.camera_to_worlds[self.key_frame].numpy()
        wxyz, position = viser_pose_from_c2w(c2w)
        width, height = views.frames.sizes_wh[self.key_frame]
        fov = vertical_fov(float(views.frames.intrinsics[self.key_frame, 1]), height)
        for client in self._server.get_clients().values():
            with client.atomic():
                client.camera.position = position
                client.camera.wxyz = wxyz
                client.camera.fov = fov

    def _snap_nearest(self, client) -> None:
        if client is None:
            return
        c2w = c2w_from_viser_pose(client.camera.wxyz, client.camera.position)
        index = nearest_camera(c2w, self._pipeline.views.cameras.camera_to_worlds.numpy())
        self.set_key_frame(index, snap=True)
        self._say(f"Key frame {index}: {self._pipeline.views.frames.file_paths[index]}")

    def _find_rear_frame(self) -> None:
        from ipens_plugin.prompting.rear_frames import find_rear_frames

        frames = self._pipeline.views.frames
        paths = [frames.image_path(i) for i in range(len(frames))]
        rear = find_rear_frames(paths, reference=self.key_frame, sizes_wh=frames.sizes_wh, workers=1)
        if rear.best is None:
            raise ValueError(f"no rear view of frame {self.key_frame} found")
        self.set_key_frame(rear.best, snap=True)
        self._say(f"Rear frame of the last key frame: {rear.best}; clicks now go to frame {rear.best}")

    # --- long steps ------------------------------------------------------------------------

    def _start_job(self, name: str, work: Callable[[], None]) -> bool:
        """Run `work` in a worker thread unless another step is running; progress and errors go to the panel."""
        with self._state_lock:
            if self.job is not None and self.job.is_alive():
                self._say(f"{name}: wait, another step is running")
                return False
            self.job_error = None
            self.job = threading.Thread(target=self._run_job, args=(name, work), name=f"ipens-{name}", daemon=True)
            self._show_progress(f"{name}…", 0.0)
            self.job.start()
            return True

    def _run_job(self, name: str, work: Callable[[], None]) -> None:
        start = time.perf_counter()
        try:
            work()
        except Exception as err:
            self.job_error = f"{type(err).__name__}: {err}"
            CONSOLE.print(f"[bold red]IPENS[/bold red]: {name} failed\n{traceback.format_exc()}")
            self._say(f"**{name} failed**: {self.job_error}")
        else:
            if not self.message.startswith(name):
                self._say(f"{name} done in {time.perf_counter() - start:.1f} s")
        finally:
            self._progress.visible = False

    def _show_progress(self, step: str, fraction: float) -> None:
        self._progress.visible = True
        self._progress.value = float(np.clip(100.0 * fraction, 0.0, 100.0))
        self._say(f"{step} {100.0 * fraction:.0f}%")

    def _start_segment(self) -> None:
        frames = self._pipeline.views.frames
        try:
            prompts = self.editor.validated(frames.file_paths, frames.sizes_wh)
        except ValueError as err:
            self._say(f"**Segment refused**: {err}")
            return
        self._start_job("Segment", lambda: self.segment(prompts))

    def segment(self, prompts) -> None:
        """Segment and lift `prompts` (holding the model), then show the instances."""
        start = time.perf_counter()
        with self._model_lock():
            self._pipeline.segment_and_lift(prompts, progress=self._show_progress)
        self._say(
            f"Segment done in {time.perf_counter() - start:.1f} s: "
            f"{len(prompts.targets)} targets lifted; the render shows ipens_instances"
        )
        self._show_instances()

    def _show_instances(self) -> None:
        """Switch the viewer's output to `ipens_instances` once a render has offered it."""
        viewer = self._viewer
        if viewer is None or not viewer.viser_server.get_clients():
            return
        viewer._trigger_rerender()
        dropdown = viewer.control_panel._output_render
        deadline = time.time() + 60.0
        while "ipens_instances" not in dropdown.options and time.time() < deadline:
            time.sleep(0.1)
        if "ipens_instances" in dropdown.options:
            dropdown.value = "ipens_instances"
            viewer._trigger_rerender()

    def _save_prompts(self) -> None:
        frames = self._pipeline.views.frames
        path = Path(self._prompts_path.value).expanduser()
        try:
            prompts = self.editor.validated(frames.file_paths, frames.sizes_wh)
            if path.exists() and path != self._saved_path:
                self._saved_path = path
                self._say(f"{path} exists: press Save prompts again to replace it")
                return
            save_prompts(path, prompts)
        except (ValueError, OSError) as err:
            self._say(f"**Save failed**: {err}")
            return
        self._saved_path = path
        self._say(f"Saved {len(prompts.targets)} targets to {path}")

    def _export(self) -> None:
        out = Path(self._export_path.value).expanduser()
        grid = self._pipeline.model.mask_grid
        if grid.is_empty:
            raise ValueError("nothing to export yet: press Segment first")
        overwrite = bool(self._export_replace.value)
        if out.exists() and any(out.iterdir()) and not overwrite:
            raise FileExistsError(f"{out} holds files; tick 'Replace existing export' to replace it")
        self._show_progress("Export: rendering frames, refining depths, writing instances", 0.1)
        with self._model_lock():
            instances = export_instances(self._pipeline.views, grid, ExportSettings(), out, overwrite=overwrite,
                                         view_masks=self._pipeline.view_masks())
        self._show_progress("Export: traits", 0.8)
        write_trait_table(out / "instances.ply", out / "traits.csv", overwrite=True, progress=False)
        self._say(f"Export done: {instances.summary()}; instances and traits.csv in {out}")

    # --- what the panel shows ------------------------------------------------------------

    def _say(self, message: str) -> None:
        with self._state_lock:
            self.message = message
            self._refresh()

    def _frame_option(self, index: int) -> str:
        return f"{index}: {self._pipeline.views.frames.file_paths[index]}"

    def _frame_options(self) -> List[str]:
        return [self._frame_option(i) for i in range(len(self._pipeline.views.frames))]

    def _target_option(self) -> str:
        if self.editor.active_id is None:
            return "(no targets)"
        return f"{self.editor.active_id}: {self.editor.target(self.editor.active_id).label}"

    def _target_options(self) -> List[str]:
        return [f"{t.id}: {t.label}" for t in self.editor.targets] or ["(no targets)"]

    def _click_options(self) -> List[str]:
        options = [
            f"#{k} {'+' if c.positive else '-'} ({c.pixel[0]:.0f}, {c.pixel[1]:.0f}) frame {c.frame_index}"
            for k, c in self.editor.clicks_of(self.editor.active_id)
        ]
        return options[::-1] or ["(no clicks)"]

    def _refresh(self) -> None:
        """Bring every widget and the click markers in line with the editor."""
        if self._server is None:
            return
        with self._state_lock:
            active = self.editor.active_id
            n_clicks = len(self.editor.clicks_of(active))
            grid = self._pipeline.model.mask_grid
            lifted = "none yet" if grid.is_empty else ", ".join(f"{i} {l}" for i, l in zip(grid.target_ids, grid.labels))
            lines = [
                f"**Key frame** {self.key_frame} · **target** {self._target_option()} ({n_clicks} clicks) · "
                f"**clicks add** {self.click_mode}",
                f"**Lifted**: {lifted}",
            ]
            if self.message:
                lines.append(self.message)
            self._status.content = "  \n".join(lines)
            self._target_dropdown.options = self._target_options()
            self._target_dropdown.value = self._target_option()
            self._click_dropdown.options = self._click_options()
            self._click_dropdown.value = self._click_options()[0]
            self._frame_dropdown.value = self._frame_option(self.key_frame)
            self._draw_markers()

    def _draw_markers(self) -> None:
        """A sphere per positive click (its target's colour), a dark cube per negative one."""
        assert self._server is not None
        for handle in self._markers:
            handle.remove()
        self._markers = []
        self._fill_marker_points()
        extent = float((self._pipeline.model.object_aabb[1] - self._pipeline.model.object_aabb[0]).max())
        size = 0.02 * extent * VISER_SCALE
        for k, click in enumerate(self.editor.clicks):
            if click.point_training is None:
                continue
            name = f"/ipens_clicks/{k}"
            position = np.asarray(click.point_training) * VISER_SCALE
            grow = 1.5 if click.target_id == self.editor.active_id else 1.0
            if click.positive:
                handle = self._server.scene.add_icosphere(
                    name, radius=size * grow, color=instance_colour(click.target_id), position=position, subdivisions=2
                )
            else:
                handle = self._server.scene.add_box(
                    name, color=NEGATIVE_RGB, dimensions=(1.6 * size * grow,) * 3, position=position
                )
            self._markers.append(handle)

    def _fill_marker_points(self) -> None:
        """3D points of clicks that came from a prompts file, from the field's depth under their pixels.

        Only once the field is trained (ns-viewer, or training completed): an untrained field's
        depth would put the markers anywhere.
        """
        viewer = self._viewer
        if viewer is None or (viewer.trainer is not None and viewer.trainer.training_state != "completed"):
            return
        missing = [c for c in self.editor.clicks if c.point_training is None]
        for frame in sorted({c.frame_index for c in missing}):
            here = [c for c in missing if c.frame_index == frame]
            try:
                points = self._points_under_pixels(frame, np.asarray([c.pixel for c in here]))
            except TimeoutError:
                return
            for click, point in zip(here, points):
                click.point_training = point
