"""YOLOv11 instance segmentation through onnxruntime alone (no `ultralytics` at run time).

The layout is that of `yolo export model=best.pt format=onnx` for a segmentation model:
- input `images`: [1, 3, S, S] float32 RGB in [0, 1], the image letterboxed to S x S
  (aspect kept, padded with grey 114 on both sides equally);
- `output0`: [1, 4 + nc + 32, A] per anchor: box centre x, centre y, width, height in
  letterboxed pixels, nc class scores (already sigmoid), 32 mask coefficients
  (A = 8400 for S = 640);
- `output1`: [1, 32, S/4, S/4] mask prototypes.
An instance's mask is sigmoid(coefficients @ prototypes), cropped to its box, brought back to
image pixels and thresholded at 0.5.

Pixels are (x right, y down) in the original image; a box is [x0, y0, x1, y1] with x1, y1
exclusive edges (continuous coordinates: pixel (i, j) spans [i, i+1) x [j, j+1)).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

N_MASK_COEFFS = 32
PAD_VALUE = 114
DEFAULT_INPUT_SIZE = 640


class ModelError(ValueError):
    """An ONNX file that is not a YOLOv11-seg export this reader understands."""


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the square network input."""

    scale: float
    """network pixels per image pixel."""
    pad_x: int
    """grey columns left of the image in the network input."""
    pad_y: int
    """grey rows above the image."""
    image_wh: Tuple[int, int]
    input_wh: Tuple[int, int]

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Network-input pixel coordinates [..., 2] -> image pixel coordinates."""
        xy = np.asarray(xy, dtype=np.float64)
        return (xy - np.array([self.pad_x, self.pad_y])) / self.scale


def letterbox(image_rgb: np.ndarray, input_wh: Tuple[int, int] = (DEFAULT_INPUT_SIZE, DEFAULT_INPUT_SIZE)) -> Tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio to fit `input_wh`, centre it on a grey-114 canvas."""
    h, w = image_rgb.shape[:2]
    in_w, in_h = input_wh
    scale = min(in_w / w, in_h / h)
    new_w, new_h = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    resized = cv2.resize(image_rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR) if (new_w, new_h) != (w, h) else image_rgb
    pad_x, pad_y = (in_w - new_w) // 2, (in_h - new_h) // 2
    canvas = np.full((in_h, in_w, 3), PAD_VALUE, dtype=np.uint8)
    canvas[pad_y : pad_y + new_h, pad_x : pad_x + new_w] = resized
    return canvas, Letterbox(scale=scale, pad_x=pad_x, pad_y=pad_y, image_wh=(w, h), input_wh=(in_w, in_h))


@dataclass(frozen=True)
class Detection:
    """One instance in image pixels."""

    box_px: Tuple[float, float, float, float]
    """[x0, y0, x1, y1] clipped to the image."""
    score: float
    class_id: int
    mask: np.ndarray
    """[H, W] bool, True inside the instance, zero outside its box."""


def decode_boxes(
    output0: np.ndarray, n_classes: int, conf: float = 0.25
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Confident anchors of `output0` [1, 4 + nc + 32, A]: (boxes_xyxy [N, 4] in network
    pixels, scores [N], class ids [N], mask coefficients [N, 32]), best class per anchor."""
    pred = np.asarray(output0, dtype=np.float32)
    if pred.ndim != 3 or pred.shape[0] != 1 or pred.shape[1] != 4 + n_classes + N_MASK_COEFFS:
        raise ModelError(f"autoprompt: output0 has shape {list(pred.shape)}, expected [1, {4 + n_classes + N_MASK_COEFFS}, A]")
    pred = pred[0].T
    class_scores = pred[:, 4 : 4 + n_classes]
    class_ids = np.argmax(class_scores, axis=1)
    scores = class_scores[np.arange(len(pred)), class_ids]
    keep = scores > conf
    pred, scores, class_ids = pred[keep], scores[keep], class_ids[keep]
    cx, cy, bw, bh = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    return boxes, scores, class_ids.astype(np.int64), pred[:, 4 + n_classes :]


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one [4] xyxy box with [N, 4] boxes."""
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[2], boxes[:, 2])
    y1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou: float = 0.7, max_det: int = 300) -> np.ndarray:
    """Class-wise greedy non-maximum suppression: indices kept, best score first.

    Boxes of different classes never suppress each other (a leaf box does not remove a
    panicle box that overlaps it).
    """
    order = np.argsort(-scores, kind="stable")
    kept: List[int] = []
    suppressed = np.zeros(len(scores), dtype=bool)
    for pos, i in enumerate(order):
        if suppressed[i]:
            continue
        kept.append(int(i))
        if len(kept) >= max_det:
            break
        rest = order[pos + 1 :]
        same = rest[(class_ids[rest] == class_ids[i]) & ~suppressed[rest]]
        if len(same):
            suppressed[same[box_iou(boxes[i], boxes[same]) > iou]] = True
    return np.asarray(kept, dtype=np.int64)


def instance_masks(
    coeffs: np.ndarray, protos: np.ndarray, boxes_px: np.ndarray, lb: Letterbox
) -> np.ndarray:
    """[N, H, W] bool masks in image pixels from coefficients [N, 32], prototypes [32, ph, pw]
    and boxes [N, 4] in image pixels.

    The mask logits are computed at prototype resolution, the letterbox padding is cut
    away, the rest is resized bilinearly to the image, and a pixel belongs to the instance
    when its centre is inside the box and sigmoid(logit) > 0.5 (logit > 0).
    """
    n_protos, ph, pw = protos.shape
    w, h = lb.image_wh
    in_w, in_h = lb.input_wh
    logits = (coeffs.astype(np.float32) @ protos.reshape(n_protos, -1).astype(np.float32)).reshape(-1, ph, pw)
    sx, sy = pw / in_w, ph / in_h
    # The image occupies [pad, pad + size) of the network input; in prototype pixels:
    x0, x1 = lb.pad_x * sx, (lb.pad_x + w * lb.scale) * sx
    y0, y1 = lb.pad_y * sy, (lb.pad_y + h * lb.scale) * sy
    # Affine map from image pixel centres to prototype coordinates (pixel centres at +0.5).
    ax, ay = (x1 - x0) / w, (y1 - y0) / h
    grid_x = (np.arange(w, dtype=np.float32) + 0.5) * ax + x0 - 0.5
    grid_y = (np.arange(h, dtype=np.float32) + 0.5) * ay + y0 - 0.5
    map_x = np.broadcast_to(grid_x[None, :], (h, w)).astype(np.float32)
    map_y = np.broadcast_to(grid_y[:, None], (h, w)).astype(np.float32)
    centres_x = np.arange(w) + 0.5
    centres_y = np.arange(h) + 0.5
    masks = np.zeros((len(logits), h, w), dtype=bool)
    for k, logit in enumerate(logits):
        up = cv2.remap(logit, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        bx0, by0, bx1, by1 = boxes_px[k]
        inside_x = (centres_x >= bx0) & (centres_x < bx1)
        inside_y = (centres_y >= by0) & (centres_y < by1)
        masks[k] = (up > 0.0) & inside_y[:, None] & inside_x[None, :]
    return masks


def parse_names(value: Optional[str]) -> Optional[Dict[int, str]]:
    """Class names from the `names` metadata an ultralytics export writes ("{0: 'leaf', ...}")."""
    if not value:
        return None
    try:
        parsed = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return None
    if isinstance(parsed, dict):
        return {int(k): str(v) for k, v in parsed.items()}
    if isinstance(parsed, (list, tuple)):
        return {i: str(v) for i, v in enumerate(parsed)}
    return None


class YoloSegModel:
    """A YOLOv11-seg ONNX model run with onnxruntime on the CPU (or given providers)."""

    def __init__(self, path: Path, providers: Optional[Sequence[str]] = None) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"autoprompt: model {path} does not exist")
        options = ort.SessionOptions()
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), options, providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as err:  # onnxruntime raises its own exception types
            raise ModelError(f"autoprompt: cannot load {path} with onnxruntime: {err}") from err
        inputs = self.session.get_inputs()
        outputs = self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 2:
            raise ModelError(f"autoprompt: {path} has {len(inputs)} inputs and {len(outputs)} outputs; a YOLO-seg export has 1 and 2")
        self.input_name = inputs[0].name
        shape = inputs[0].shape
        in_h = shape[2] if isinstance(shape[2], int) else DEFAULT_INPUT_SIZE
        in_w = shape[3] if isinstance(shape[3], int) else DEFAULT_INPUT_SIZE
        self.input_wh = (int(in_w), int(in_h))
        channels = outputs[0].shape[1]
        meta = self.session.get_modelmeta().custom_metadata_map
        self.names = parse_names(meta.get("names"))
        if isinstance(channels, int):
            self.n_classes = channels - 4 - N_MASK_COEFFS
        elif self.names:
            self.n_classes = len(self.names)
        else:
            raise ModelError(f"autoprompt: {path}: output0 has a dynamic channel count and no 'names' metadata")
        if self.n_classes < 1:
            raise ModelError(f"autoprompt: {path}: output0 has {channels} channels, expected 4 + nc + {N_MASK_COEFFS}")

    def predict(
        self, image_rgb: np.ndarray, conf: float = 0.25, iou: float = 0.7, max_det: int = 300
    ) -> List[Detection]:
        """Instances of one [H, W, 3] uint8 RGB image, best score first."""
        canvas, lb = letterbox(image_rgb, self.input_wh)
        blob = (canvas.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        output0, output1 = self.session.run(None, {self.input_name: np.ascontiguousarray(blob)})[:2]
        return decode(output0, output1, lb, self.n_classes, conf=conf, iou=iou, max_det=max_det)


def decode(
    output0: np.ndarray,
    output1: np.ndarray,
    lb: Letterbox,
    n_classes: int,
    conf: float = 0.25,
    iou: float = 0.7,
    max_det: int = 300,
) -> List[Detection]:
    """Raw YOLO-seg outputs -> detections in image pixels (confidence filter, NMS, masks)."""
    protos = np.asarray(output1, dtype=np.float32)
    if protos.ndim != 4 or protos.shape[:2] != (1, N_MASK_COEFFS):
        raise ModelError(f"autoprompt: output1 has shape {list(protos.shape)}, expected [1, {N_MASK_COEFFS}, h, w]")
    boxes, scores, class_ids, coeffs = decode_boxes(output0, n_classes, conf)
    keep = nms(boxes, scores, class_ids, iou=iou, max_det=max_det)
    if len(keep) == 0:
        return []
    w, h = lb.image_wh
    corners = lb.to_image(boxes[keep].reshape(-1, 2)).reshape(-1, 4)
    corners[:, [0, 2]] = np.clip(corners[:, [0, 2]], 0, w)
    corners[:, [1, 3]] = np.clip(corners[:, [1, 3]], 0, h)
    masks = instance_masks(coeffs[keep], protos[0], corners, lb)
    return [
        Detection(box_px=tuple(float(v) for v in corners[k]), score=float(scores[i]), class_id=int(class_ids[i]), mask=masks[k])
        for k, i in enumerate(keep)
    ]
