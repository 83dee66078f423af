"""Finding the rear frames of a 360° orbit by SSIM (paper Algorithm 2), robust to textured walls.

A rear frame looks at the plant from behind the reference frame: its horizontal mirror
resembles the reference more than the frame itself does, so `s_mirror - s_raw` (SSIM of the
mirrored and of the raw frame against the reference) exceeds a threshold. Every frame is
down-scaled and converted first, and the frames are processed in parallel (threads; OpenCV
releases the GIL).

The paper's booth has plain walls, and its whole-frame grey SSIM is `region="full"`. Behind
textured walls (which structure from motion needs) a whole-frame SSIM is dominated by the
background, a different stretch of wall in every frame, and the signal is lost. With
`region="plant"` (the default) only the plant is compared: vegetation pixels by the
normalised excess-green index 2g - r - b above one Otsu threshold over all frames, kept
where they stay green along the orbit, cropped to the plant's box and compared as coarse
soft silhouettes, the score averaged over references around the given one (see
`rear_scores`). docs/autoprompt.md explains the choices.

Otsu's threshold is scikit-image's `threshold_otsu`. SSIM is scikit-image's definition
(`structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False)`),
computed by our own kernel (`ssim_map`, `batch_ssim`) for two measured reasons. It blurs a
whole stack of frames in one OpenCV call: for 120 frames, 6.8 / 2.4 / 0.4 ms of CPU against
scikit-image's 36 / 33 / 27 ms (one call per frame) on 37 x 48 / 25 x 32 / 12 x 16
silhouettes, so 0.17 s against 1.7 s for the 9 references x 2 comparisons of one search, and
230 against 412 ms on region="full"'s 180 x 320 grey frames (best of 7, Intel(R) Xeon(R)
Processor, 2 cores; scores equal within 1e-5). And scikit-image refuses images smaller than
its 11-pixel window, as the 16-pixel silhouettes of a wide plant are (6 and 9 px high on two
of the tests' orbits).

Frame indices are 0-based indices into the `frames` list of transforms.json.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Sequence, Tuple

import cv2
import numpy as np
from skimage.filters import threshold_otsu

from ipens_plugin.formats.prompts import PromptSet

Region = Literal["plant", "full"]

DEFAULT_THRESHOLD = 0.02
"""Default for s_mirror - s_raw; see `find_rear_frames`."""
DEFAULT_MAX_SIDE_PX = 320
"""Long side of the down-scaled images."""
MIN_VEGETATION_EXG = 0.04
"""An Otsu threshold on excess green below this means there is no vegetation to separate."""
MAX_VEGETATION_FRACTION = 0.6
"""A vegetation mask covering more than this of the frames is not a plant in front of walls."""
STABILITY_DEG = 15.0
"""For the plant's region, pixels must stay green this far (orbit angle) before and after."""
STABILITY_REACH = 0.05
"""... within this fraction of the image's long side."""
REGION_MIN_SHARE = 0.03
"""The plant region: pixels that are stable plant in at least this share of the frames."""
SILHOUETTE_SCALES_PX = (16, 32, 48)
"""Long sides of the coarse silhouettes compared in plant mode."""
REFERENCE_SPAN_DEG = 90.0
N_REFERENCES = 9
"""Plant mode averages the rear curve over this many references within +-REFERENCE_SPAN_DEG."""
MAX_CHANNELS = 512
"""OpenCV's filters take at most this many channels."""
DEFAULT_RELATIVE = 0.5
"""Rear frames must also score at least this fraction of the best frame's score."""


@dataclass(frozen=True)
class RearFrames:
    """Rear frames of one orbit relative to a reference frame."""

    reference: int
    frames: Tuple[int, ...]
    """Indices of every rear frame, ascending."""
    first: Optional[int]
    """First rear frame along the orbit, None when there is none. It is min(frames) as in
    Algorithm 2, unless the run wraps past the last frame (reference near the middle of the
    sequence): then first > last."""
    last: Optional[int]
    """Last rear frame along the orbit (max(frames) unless the run wraps), None when none."""
    scores: np.ndarray
    """[F] s_mirror - s_raw of every frame (in plant mode averaged over references, see
    `rear_scores`); the reference's own is <= 0."""
    threshold: float
    region: str
    """"plant" or "full": what was compared (full falls back when no plant is found)."""

    @property
    def best(self) -> Optional[int]:
        """The rear frame with the highest score: the one to prompt first."""
        if not self.frames:
            return None
        return max(self.frames, key=lambda i: float(self.scores[i]))

    def to_json(self) -> Dict[str, object]:
        """{"first", "last", "frames", "reference"}: the `ipens-rear-frames --json` object."""
        return {
            "first": self.first,
            "last": self.last,
            "frames": [int(i) for i in self.frames],
            "reference": int(self.reference),
        }


# --- preprocessing --------------------------------------------------------------------------


def reduced_read_flag(size_wh: Optional[Tuple[int, int]], max_side_px: int) -> int:
    """The cv2.imread flag that decodes at 1/2, 1/4 or 1/8 size when that still leaves
    `max_side_px` (JPEG decoders scale in the DCT domain, which saves most of the decode time)."""
    if size_wh is None:
        return cv2.IMREAD_COLOR
    long_side = max(size_wh)
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if long_side / factor >= max_side_px:
            return flag
    return cv2.IMREAD_COLOR


def downscale(image: np.ndarray, max_side_px: int) -> np.ndarray:
    """Area-average `image` so that its long side is at most `max_side_px`."""
    h, w = image.shape[:2]
    scale = max_side_px / max(h, w)
    if scale >= 1.0:
        return image
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def to_grey(image_bgr: np.ndarray) -> np.ndarray:
    """[H, W] float32 grey in [0, 1] from a uint8 BGR image."""
    return cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) * (1.0 / 255.0)


def excess_green(image_bgr: np.ndarray) -> np.ndarray:
    """[H, W] float32 normalised excess green 2g - r - b (chromaticities), in [-1, 2].

    Chromaticities make it insensitive to brightness, so shaded leaves still score high.
    """
    img = image_bgr.astype(np.float32)
    total = img.sum(axis=2) + 1e-6
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    return (2.0 * g - r - b) / total


@dataclass(frozen=True)
class SmallFrame:
    """One frame after preprocessing."""

    grey: np.ndarray
    """[h, w] float32 in [0, 1], down-scaled."""
    exg: np.ndarray
    """[h, w] float32 excess green, down-scaled."""


def preprocess(image_bgr: np.ndarray, max_side_px: int = DEFAULT_MAX_SIDE_PX) -> SmallFrame:
    """Down-scale once, then grey and excess green of the small image."""
    small = downscale(image_bgr, max_side_px)
    return SmallFrame(grey=to_grey(small), exg=excess_green(small))


def read_small_frame(
    path: Path, max_side_px: int = DEFAULT_MAX_SIDE_PX, size_wh: Optional[Tuple[int, int]] = None
) -> SmallFrame:
    """Read and preprocess one image file (down-scaled while decoding where the format allows)."""
    image = cv2.imread(str(path), reduced_read_flag(size_wh, max_side_px))
    if image is None:
        raise FileNotFoundError(f"rear frames: cannot read image {path}")
    return preprocess(image, max_side_px)


# --- SSIM -----------------------------------------------------------------------------------


def ssim_map(a: np.ndarray, b: np.ndarray, sigma: float = 1.5, data_range: float = 1.0) -> np.ndarray:
    """Per-pixel SSIM (Wang et al. 2004) of float32 images [h, w] or stacks [h, w, C] (C <= 512).

    Gaussian window: sigma 1.5, 11 taps (truncated at 3.5 sigma), reflected borders,
    population (co)variances; the same definition as scikit-image's
    `structural_similarity(gaussian_weights=True, use_sample_covariance=False)`. Stacks ride
    in the channel axis of OpenCV's filter, so one call blurs a whole stack (the speed-up the
    module docstring measures), and images smaller than the window are fine.
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    radius = int(3.5 * sigma + 0.5)
    ksize = (2 * radius + 1, 2 * radius + 1)

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, ksize, sigma, borderType=cv2.BORDER_REFLECT).reshape(x.shape)

    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    mu_a, mu_b = blur(a), blur(b)
    mu_aa, mu_bb, mu_ab = mu_a * mu_a, mu_b * mu_b, mu_a * mu_b
    var_a = blur(a * a) - mu_aa
    var_b = blur(b * b) - mu_bb
    cov = blur(a * b) - mu_ab
    return ((2.0 * mu_ab + c1) * (2.0 * cov + c2)) / ((mu_aa + mu_bb + c1) * (var_a + var_b + c2))


def batch_ssim(ref: np.ndarray, stack: np.ndarray, sigma: float = 1.5, data_range: float = 1.0) -> np.ndarray:
    """[F] SSIM of `ref` [h, w] against every image of `stack` [h, w, F], whole maps averaged
    (the images compared here are small, a border would be most of them)."""
    out = []
    for start in range(0, stack.shape[2], MAX_CHANNELS):
        chunk = stack[:, :, start : start + MAX_CHANNELS]
        refs = np.repeat(ref[:, :, None], chunk.shape[2], axis=2)
        smap = ssim_map(refs, chunk, sigma=sigma, data_range=data_range)
        out.append(smap.reshape(-1, chunk.shape[2]).mean(axis=0))
    return np.concatenate(out).astype(np.float64)


# --- Algorithm 2 ----------------------------------------------------------------------------


def vegetation_masks(frames: Sequence[SmallFrame]) -> Optional[List[np.ndarray]]:
    """Plant mask of every frame: normalised excess green above one Otsu threshold pooled
    over all frames (one threshold, so a frame with little plant is not forced to split).

    Returns None when the frames hold no separable vegetation (threshold too low, or the
    "plant" covers most of every frame), so the caller falls back to whole frames.
    """
    pooled = np.concatenate([f.exg.ravel() for f in frames])
    threshold = max(float(threshold_otsu(pooled)), MIN_VEGETATION_EXG)
    masks = [f.exg > threshold for f in frames]
    fraction = float(np.mean([m.mean() for m in masks]))
    if fraction <= 0.0 or fraction > MAX_VEGETATION_FRACTION:
        return None
    return masks


def stable_masks(masks: Sequence[np.ndarray], stability_deg: float = STABILITY_DEG) -> List[np.ndarray]:
    """Keep the mask pixels that are still near a mask pixel `stability_deg` before and after
    along the orbit (frames in orbit order, the orbit closed).

    The plant stands on the orbit's axis and barely moves in the image; a green patch on a
    wall sweeps across the image with the camera and is dropped.
    """
    n = len(masks)
    step = int(round(n * stability_deg / 360.0))
    if step < 1 or n < 3:
        return list(masks)
    reach = 2 * max(2, int(round(STABILITY_REACH * max(masks[0].shape)))) + 1
    kernel = np.ones((reach, reach), np.uint8)
    near = [cv2.dilate(m.astype(np.uint8), kernel).astype(bool) for m in masks]
    return [masks[i] & near[(i - step) % n] & near[(i + step) % n] for i in range(n)]


def plant_region(masks: Sequence[np.ndarray], min_share: float = REGION_MIN_SHARE) -> np.ndarray:
    """[h, w] bool: pixels that are (stable) plant in at least `min_share` of the frames.

    Over a whole orbit the plant keeps coming back to the same place, while whatever green
    is left of the walls is smeared along its row, so the frequent pixels outline the plant.
    """
    freq = np.mean(np.stack(masks).astype(np.float32), axis=0)
    region = freq >= min_share
    return region if region.any() else freq > 0


def symmetric_box(region: np.ndarray, margin_px: int) -> Tuple[int, int, int, int]:
    """(x0, y0, x1, y1) bounding `region` and its mirror, plus a margin.

    The box is symmetric about the vertical centre line, so cropping a mirrored image equals
    mirroring the cropped one.
    """
    union = region | region[:, ::-1]
    ys, xs = np.nonzero(union)
    h, w = union.shape
    x0 = max(0, int(xs.min()) - margin_px)
    x1 = w - x0
    y0 = max(0, int(ys.min()) - margin_px)
    y1 = min(h, int(ys.max()) + 1 + margin_px)
    return x0, y0, x1, y1


def silhouettes(masks: Sequence[np.ndarray], box: Tuple[int, int, int, int], long_side_px: int) -> np.ndarray:
    """[h, w, F] soft plant silhouettes: each mask cropped to `box` and area-averaged so that
    the crop's long side is `long_side_px` (values = share of plant pixels per cell)."""
    x0, y0, x1, y1 = box
    scale = long_side_px / max(x1 - x0, y1 - y0)
    size = (max(1, int(round((x1 - x0) * scale))), max(1, int(round((y1 - y0) * scale))))
    return np.stack(
        [cv2.resize(m[y0:y1, x0:x1].astype(np.float32), size, interpolation=cv2.INTER_AREA) for m in masks], axis=-1
    )


def reference_offsets(n_frames: int, span_deg: float = REFERENCE_SPAN_DEG, count: int = N_REFERENCES) -> List[int]:
    """Frame offsets of the references averaged around the given one (evenly spaced over +-span)."""
    if count <= 1 or span_deg <= 0:
        return [0]
    offsets = np.round(np.linspace(-span_deg, span_deg, count) * n_frames / 360.0).astype(int)
    return sorted(set(int(k) for k in offsets) | {0})


def rear_scores(
    frames: Sequence[SmallFrame],
    reference: int,
    region: Region = "plant",
    workers: int = 1,
    scales_px: Sequence[int] = SILHOUETTE_SCALES_PX,
    reference_span_deg: float = REFERENCE_SPAN_DEG,
    n_references: int = N_REFERENCES,
) -> Tuple[np.ndarray, str]:
    """s_mirror - s_raw of every frame against `frames[reference]`, and the region used.

    "plant": SSIM of the plant's soft silhouettes (see `silhouettes`), averaged over the
    coarse `scales_px`. Thin leaves seen from the other side line up with the mirrored
    reference only roughly (perspective scales near and far leaves differently), so the
    comparison is made where that holds: the silhouette's layout at a coarse scale. One
    plant's silhouettes still favour one side of the rear arc, so the curve is averaged
    over `n_references` references spread over +-`reference_span_deg` around the given one,
    each shifted by its offset: score[i] = mean_k S(reference + k, i + k). This assumes the
    frames are in orbit order and evenly spaced over a closed 360° orbit.
    "full": the paper's SSIM of the whole down-scaled grey frames against the reference.
    """
    n = len(frames)
    masks = vegetation_masks(frames) if region == "plant" else None
    if masks is None:
        grey = np.stack([f.grey for f in frames], axis=-1)
        ref = frames[reference].grey
        s_raw = batch_ssim(ref, grey)
        s_mirror = batch_ssim(ref, grey[:, ::-1, :])
        return s_mirror - s_raw, "full"

    stable = stable_masks(masks)
    if not any(m.any() for m in stable):
        stable = masks
    box = symmetric_box(plant_region(stable), margin_px=max(2, round(0.02 * max(masks[0].shape))))
    levels = [silhouettes(stable, box, side) for side in scales_px]
    offsets = reference_offsets(n, reference_span_deg, n_references)

    def shifted_curve(k: int) -> np.ndarray:
        r = (reference + k) % n
        curve = np.zeros(n)
        for stack in levels:
            ref = stack[:, :, r]
            curve += batch_ssim(ref, stack[:, ::-1, :]) - batch_ssim(ref, stack)
        # frame i (relative to `reference`) corresponds to frame i + k relative to r.
        return np.roll(curve / len(levels), -k)

    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            curves = list(pool.map(shifted_curve, offsets))
    else:
        curves = [shifted_curve(k) for k in offsets]
    return np.mean(curves, axis=0), "plant"


def default_workers() -> int:
    """Threads for reading and scoring: OpenCV releases the GIL, so threads use every core."""
    return max(1, min(8, os.cpu_count() or 1))


def select_rear_frames(
    scores: np.ndarray, threshold: float = DEFAULT_THRESHOLD, relative: float = DEFAULT_RELATIVE
) -> Tuple[int, ...]:
    """The rear run: frames around the best one, in orbit order, whose score stays above the cut.

    Algorithm 2 keeps every frame with s_mirror - s_raw > threshold. A lopsided plant also
    scores a little in side views, so the cut is raised to `relative` times the best score and
    only the contiguous run of frames (circularly, the orbit closes) around the best frame is
    kept; a stray side view then cannot stretch first..last across the orbit.
    """
    scores = np.asarray(scores, dtype=np.float64)
    n = len(scores)
    best = int(np.argmax(scores))
    if scores[best] <= threshold:
        return ()
    cut = max(threshold, relative * float(scores[best]))
    start = best
    while (start - 1) % n != best and scores[(start - 1) % n] > cut:
        start = (start - 1) % n
    run = [start]
    while (run[-1] + 1) % n != start and scores[(run[-1] + 1) % n] > cut:
        run.append((run[-1] + 1) % n)
    return tuple(run)


def find_rear_frames_in_images(
    frames: Sequence[SmallFrame],
    reference: int = 0,
    threshold: float = DEFAULT_THRESHOLD,
    relative: float = DEFAULT_RELATIVE,
    region: Region = "plant",
    workers: int = 1,
) -> RearFrames:
    """Algorithm 2 on preprocessed frames (see `find_rear_frames`)."""
    if not 0 <= reference < len(frames):
        raise ValueError(f"rear frames: reference {reference} is not a frame index in [0, {len(frames) - 1}]")
    scores, used = rear_scores(frames, reference, region=region, workers=workers)
    run = select_rear_frames(scores, threshold, relative)
    return RearFrames(
        reference=reference,
        frames=tuple(sorted(run)),
        first=run[0] if run else None,
        last=run[-1] if run else None,
        scores=scores,
        threshold=threshold,
        region=used,
    )


def find_rear_frames(
    image_paths: Sequence[Path],
    reference: int = 0,
    threshold: float = DEFAULT_THRESHOLD,
    relative: float = DEFAULT_RELATIVE,
    region: Region = "plant",
    max_side_px: int = DEFAULT_MAX_SIDE_PX,
    sizes_wh: Optional[Sequence[Tuple[int, int]]] = None,
    workers: Optional[int] = None,
    progress: Optional[Callable[[int], None]] = None,
) -> RearFrames:
    """Rear frames of an orbit: frames whose mirror matches `reference` better than themselves.

    Args:
        image_paths: every frame's image, in transforms.json order.
        reference: index of the front reference frame.
        threshold: a frame is a rear frame when s_mirror - s_raw exceeds it. The paper gives
            no value; 0.02 only rules out orbits with no rear view at all.
        relative: and when it scores at least this fraction of the best frame; only the
            contiguous run around the best frame is kept (see `select_rear_frames`).
        region: "plant" compares only the plant (robust to textured walls); "full" is the
            paper's whole-frame SSIM.
        max_side_px: long side of the down-scaled frames.
        sizes_wh: image sizes if known (DatasetFrames.sizes_wh), to decode JPEGs reduced.
        workers: threads; default one per core.
        progress: called with 1 after each image is read (e.g. a tqdm's `update`).
    """
    paths = [Path(p) for p in image_paths]
    if not paths:
        raise ValueError("rear frames: no images")
    n_workers = default_workers() if workers is None else max(1, workers)

    def read(i: int) -> SmallFrame:
        frame = read_small_frame(paths[i], max_side_px, None if sizes_wh is None else sizes_wh[i])
        if progress is not None:
            progress(1)
        return frame

    if n_workers <= 1:
        small = [read(i) for i in range(len(paths))]
    else:
        with ThreadPoolExecutor(max_workers=n_workers) as pool:
            small = list(pool.map(read, range(len(paths))))
    return find_rear_frames_in_images(
        small, reference, threshold=threshold, relative=relative, region=region, workers=n_workers
    )


# --- the training callback's check -----------------------------------------------------------


@dataclass(frozen=True)
class RearFramePromptStatus:
    """Which rear frames and targets still lack prompts."""

    rear: RearFrames
    prompted: Tuple[int, ...]
    """Rear frames that carry at least one prompt."""
    unprompted: Tuple[int, ...]
    """Rear frames that carry no prompt."""
    targets_without_rear_prompt: Tuple[int, ...]
    """Target ids with no prompt on any rear frame."""

    def message(self, file_paths: Optional[Sequence[str]] = None) -> str:
        """One console line (or a few) telling the user what to prompt next."""
        rear = self.rear

        def name(i: int) -> str:
            return f"{i} ({file_paths[i]})" if file_paths is not None else str(i)

        if not rear.frames:
            return (
                f"Rear frames: none found behind reference frame {rear.reference} "
                f"(threshold {rear.threshold:g}); prompts on the front frames only."
            )
        span = f"{rear.first}-{rear.last}" if rear.first != rear.last else f"{rear.first}"
        head = f"Rear frames (seen from behind reference frame {rear.reference}): {span}, {len(rear.frames)} frames."
        if not self.prompted:
            return f"{head} None has a prompt yet: add clicks on frame {name(rear.best)} so occluded organs are corrected."
        if self.targets_without_rear_prompt:
            ids = ", ".join(str(t) for t in self.targets_without_rear_prompt)
            return (
                f"{head} Prompted: {', '.join(str(i) for i in self.prompted)}. "
                f"Targets {ids} have no prompt on a rear frame: add clicks on frame {name(rear.best)}."
            )
        return f"{head} Every target has a prompt on a rear frame ({', '.join(str(i) for i in self.prompted)})."


def rear_frames_without_prompts(rear: RearFrames, prompts: PromptSet) -> RearFramePromptStatus:
    """Compare found rear frames with the prompts: what the console message is built from."""
    rear_set = set(rear.frames)
    keyed = set(prompts.key_frames())
    prompted = tuple(i for i in rear.frames if i in keyed)
    unprompted = tuple(i for i in rear.frames if i not in keyed)
    missing_targets = tuple(
        t.id for t in prompts.targets if not any(p.frame_index in rear_set for p in t.prompts)
    )
    return RearFramePromptStatus(
        rear=rear, prompted=prompted, unprompted=unprompted, targets_without_rear_prompt=missing_targets
    )
