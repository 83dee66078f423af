"""YOLOv11-seg auto-prompts through onnxruntime (positive-negative-positive points)."""
