"""Intel RealSense: record a .bag from a connected camera, and play one back as colour + aligned depth."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.frames import ColourIntrinsics, FrameSource, RawFrame


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # pragma: no cover - depends on the platform wheel
        raise RigError(f"pyrealsense2 is not installed ({exc}); it is needed for cameras and .bag files") from exc
    return rs


def connected_devices() -> list:
    """Serial numbers and names of the RealSense devices seen over USB."""
    rs = _rs()
    out = []
    for dev in rs.context().query_devices():
        out.append(f"{dev.get_info(rs.camera_info.name)} ({dev.get_info(rs.camera_info.serial_number)})")
    return out


def record_bag(
    out_path: Path,
    seconds: float,
    fps: int,
    width: int,
    height: int,
    depth: bool,
    serial: Optional[str] = None,
    progress=None,
) -> int:
    """Record colour (and depth) to `out_path` for `seconds`; returns the number of framesets seen.

    Depth is recorded at the colour resolution where the camera allows it, so that playback can
    align it to colour; the D435i supports 1280x720 for both at 30 fps.
    """
    rs = _rs()
    devices = rs.context().query_devices()
    if len(devices) == 0:
        raise RigError("no RealSense camera found: connect one over USB 3 (check `rs-enumerate-devices`)")
    config = rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.color, width, height, rs.format.bgr8, fps)
    if depth:
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    config.enable_record_to_file(str(out_path))
    pipeline = rs.pipeline()
    try:
        pipeline.start(config)
    except RuntimeError as exc:
        raise RigError(
            f"RealSense refused {width}x{height} at {fps} fps{' with depth' if depth else ''}: {exc}"
        ) from exc
    n = 0
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pipeline.wait_for_frames(5000)
            n += 1
            if progress is not None:
                progress()
    finally:
        pipeline.stop()
    return n


def open_bag(path: Path) -> FrameSource:
    """A RealSense .bag as a FrameSource: colour frames (BGR), depth aligned to colour in metres, intrinsics."""
    rs = _rs()
    info = _probe_bag(rs, path)

    def frames() -> Iterator[RawFrame]:
        pipeline, profile = _start_playback(rs, path)
        align = rs.align(rs.stream.color) if info["has_depth"] else None
        playback = profile.get_device().as_playback()
        t0, k, last_ts = None, 0, None
        try:
            while True:
                ok, frameset = pipeline.try_wait_for_frames(2000)
                if not ok:
                    break
                colour = frameset.get_color_frame()
                if not colour:
                    continue
                ts = colour.get_timestamp() / 1000.0
                if last_ts is not None and ts <= last_ts:
                    break  # playback wrapped around or repeated
                last_ts = ts
                t0 = ts if t0 is None else t0
                depth_m = None
                if align is not None:
                    aligned = align.process(frameset)
                    dframe = aligned.get_depth_frame()
                    if dframe:
                        depth_m = np.asanyarray(dframe.get_data()).astype(np.float32) * info["depth_scale"]
                    colour = aligned.get_color_frame() or colour
                bgr = _to_bgr(np.asanyarray(colour.get_data()), info["colour_format"])
                yield RawFrame(index=k, time_s=ts - t0, bgr=bgr, depth_m=depth_m)
                k += 1
                if playback.current_status() == rs.playback_status.stopped:
                    break
        finally:
            pipeline.stop()

    return FrameSource(
        kind="bag",
        path=path,
        fps=info["fps"],
        n_frames=None,
        frames=frames,
        intrinsics=info["intrinsics"],
        has_depth=info["has_depth"],
    )


def _start_playback(rs, path: Path):
    config = rs.config()
    rs.config.enable_device_from_file(config, str(path), repeat_playback=False)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise RigError(f"cannot play back {path} as a RealSense recording: {exc}") from exc
    profile.get_device().as_playback().set_real_time(False)
    return pipeline, profile


def _probe_bag(rs, path: Path) -> dict:
    pipeline, profile = _start_playback(rs, path)
    try:
        colour, depth = None, None
        for stream in profile.get_streams():
            if stream.stream_type() == rs.stream.color:
                colour = stream.as_video_stream_profile()
            elif stream.stream_type() == rs.stream.depth:
                depth = stream
        if colour is None:
            raise RigError(f"{path} has no colour stream")
        intr = colour.get_intrinsics()
        depth_scale = 0.0
        if depth is not None:
            depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        return {
            "fps": float(colour.fps()),
            "colour_format": str(colour.format()),
            "has_depth": depth is not None and depth_scale > 0,
            "depth_scale": depth_scale,
            "intrinsics": ColourIntrinsics(
                fx=float(intr.fx),
                fy=float(intr.fy),
                cx=float(intr.ppx),
                cy=float(intr.ppy),
                width=int(intr.width),
                height=int(intr.height),
                model=str(intr.model),
                coeffs=[float(c) for c in intr.coeffs],
            ),
        }
    finally:
        pipeline.stop()


def _to_bgr(data: np.ndarray, fmt: str) -> np.ndarray:
    """Colour data of a frame to BGR uint8, for the formats a D4xx records."""
    import cv2

    if fmt.endswith("bgr8"):
        return data.copy()
    if fmt.endswith("rgb8"):
        return cv2.cvtColor(data, cv2.COLOR_RGB2BGR)
    if fmt.endswith("bgra8"):
        return cv2.cvtColor(data, cv2.COLOR_BGRA2BGR)
    if fmt.endswith("rgba8"):
        return cv2.cvtColor(data, cv2.COLOR_RGBA2BGR)
    if fmt.endswith("yuyv"):
        return cv2.cvtColor(data, cv2.COLOR_YUV2BGR_YUYV)
    raise RigError(f"unsupported colour format {fmt} in the recording; record bgr8 or rgb8")
