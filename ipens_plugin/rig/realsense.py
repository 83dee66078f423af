"""Intel RealSense: record from a connected camera, and play a recording back as colour + aligned depth.

librealsense 2.56+ (the installed pyrealsense2 2.59) records ROS2 bags, one `.db3` file; it
still plays back the older ROS1 `.bag` files. Both are "bags" here.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence, TypeVar

import numpy as np

from ipens_plugin.rig.errors import RigError
from ipens_plugin.rig.sources import CaptureSource, ColourIntrinsics, RawFrame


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
    """Record colour (and depth) to `out_path` (.db3, or .bag with an older librealsense) for `seconds`.

    Returns the number of framesets seen.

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


def open_bag(path: Path) -> CaptureSource:
    """A RealSense recording as a CaptureSource: colour frames (BGR), depth aligned to colour in metres, intrinsics.

    The file is opened as a playback device with real-time playback off *before* its sensors
    start (a pipeline starts in real time and loses the first frames). With real time off the
    file reader waits for each sensor callback to return, so our callback's blocking put into a
    small queue holds playback back to the pace of whoever reads the frames: nothing is dropped
    however slow the consumer. (librealsense's syncer is not used: its output queue drops the
    oldest framesets once the consumer falls 16 behind.) Colour and depth are paired by
    timestamp (`pair_by_timestamp`) and aligned to colour by librealsense's `align`; a colour
    frame without a partner simply has no depth.
    """
    rs = _rs()
    info = _probe_bag(rs, path)

    def frames() -> Iterator[RawFrame]:
        align = rs.align(rs.stream.color) if info["has_depth"] else None
        period_ms = 1000.0 / info["fps"]
        t0, k, last_ts = None, 0, None
        with _played_frames(rs, path) as stream:
            pairs = pair_by_timestamp(
                stream, tolerance_ms=0.5 * period_ms, max_waiting=MAX_WAITING_FRAMES, has_depth=info["has_depth"]
            )
            for colour, depth in pairs:
                ts = colour.get_timestamp() / 1000.0
                if last_ts is not None and ts <= last_ts:
                    continue  # a repeated frame
                last_ts = ts
                t0 = ts if t0 is None else t0
                depth_m = None
                if align is not None and depth is not None:
                    aligned = align.process(_frameset(rs, colour, depth))
                    dframe = aligned.get_depth_frame()
                    if dframe:
                        depth_m = np.asanyarray(dframe.get_data()).astype(np.float32) * info["depth_scale"]
                    colour = aligned.get_color_frame() or colour
                bgr = _to_bgr(np.asanyarray(colour.get_data()), info["colour_format"])
                yield RawFrame(index=k, time_s=ts - t0, bgr=bgr, depth_m=depth_m)
                k += 1

    return CaptureSource(
        kind="bag",
        path=path,
        fps=info["fps"],
        n_frames=None,
        frames=frames,
        intrinsics=info["intrinsics"],
        has_depth=info["has_depth"],
    )


T = TypeVar("T")

MAX_WAITING_FRAMES = 64
"""How many frames of one stream may wait for a partner. Playback hands each stream to its own
librealsense dispatcher thread (a 10-frame queue each), so one stream can be read a dozen frames
ahead of the other; this bound is far above that and only caps memory when a stream stops."""


def pair_by_timestamp(
    frames: Iterable[tuple[bool, float, T]],
    tolerance_ms: float,
    max_waiting: int,
    has_depth: bool,
) -> Iterator[tuple[T, Optional[T]]]:
    """(is_colour, timestamp_ms, frame) as the streams deliver them -> (colour, depth or None), in colour order.

    Each stream arrives in time order, but the two streams are not in step with each other. A
    colour frame takes the depth frame within `tolerance_ms` of it; it goes without one once a
    newer depth frame has arrived (its partner was lost), once more than `max_waiting` frames of
    either stream wait, or at the end. Depth frames older than every waiting colour frame are dropped.
    """
    colours: deque = deque()
    depths: deque = deque()

    def ready(final: bool) -> Iterator[tuple[T, Optional[T]]]:
        while colours:
            colour_ms, colour = colours[0]
            while depths and depths[0][0] < colour_ms - tolerance_ms:
                depths.popleft()
            if depths and depths[0][0] <= colour_ms + tolerance_ms:
                colours.popleft()
                yield colour, depths.popleft()[1]
            elif not has_depth or final or depths or len(colours) > max_waiting:
                colours.popleft()
                yield colour, None
            else:
                return
        while len(depths) > max_waiting:
            depths.popleft()

    for is_colour, stamp_ms, frame in frames:
        (colours if is_colour else depths).append((stamp_ms, frame))
        yield from ready(final=False)
    yield from ready(final=True)


@contextmanager
def _played_frames(rs, path: Path) -> Iterator[Iterator[tuple[bool, float, object]]]:
    """The recording's colour and depth frames as (is_colour, timestamp_ms, frame), played as fast as they are read.

    Two races of librealsense's playback are closed here. The file is read from the moment the
    first sensor starts, and a frame of a sensor not started yet is dropped: playback is paused
    while the sensors start, then rewound and resumed. At the end of the file the playback
    reports "stopped" while each stream's dispatcher may still hold frames for the callback:
    the sensors are then closed on a helper thread (closing waits for those callbacks) while the
    frames keep being read, and the stream ends once they all have been.
    """
    device = _load(rs, path)
    playback = device.as_playback()
    playback.set_real_time(False)
    handed: queue.Queue = queue.Queue(maxsize=4)
    closing = threading.Event()
    released = threading.Event()
    sensors = []

    def on_frame(frame) -> None:
        frame.keep()
        item = (frame.get_profile().stream_type() == rs.stream.color, frame.get_timestamp(), frame)
        while not closing.is_set():
            try:
                handed.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def release() -> None:
        for sensor in sensors:
            sensor.stop()
            sensor.close()
        released.set()

    releaser = threading.Thread(target=release, daemon=True)

    def read() -> Iterator[tuple[bool, float, object]]:
        idle_s = 0.0
        while idle_s < 5.0:
            try:
                yield handed.get(timeout=0.2)
                idle_s = 0.0
            except queue.Empty:
                if released.is_set():
                    if handed.empty():
                        return
                elif playback.current_status() == rs.playback_status.stopped:
                    if releaser.ident is None:
                        releaser.start()
                else:
                    idle_s += 0.2

    playback.pause()
    for sensor in device.query_sensors():
        profiles = _wanted_profiles(rs, sensor)
        if profiles:
            sensor.open(profiles)
            sensor.start(on_frame)
            sensors.append(sensor)
    playback.seek(timedelta(0))
    playback.resume()
    try:
        yield read()
    finally:
        closing.set()  # a callback still waiting returns without handing its frame over
        if releaser.ident is not None:
            releaser.join()
        else:
            release()


def _frameset(rs, colour, depth):
    """One librealsense frameset of a colour and a depth frame, which is what `align` takes."""
    block = rs.processing_block(lambda _, source: source.frame_ready(source.allocate_composite_frame([colour, depth])))
    out = rs.frame_queue(1, True)
    block.start(out)
    block.invoke(colour)
    return out.wait_for_frame().as_frameset()


def _load(rs, path: Path):
    try:
        return rs.context().load_device(str(path))
    except RuntimeError as exc:
        raise RigError(f"cannot open {path} as a RealSense recording: {exc}") from exc


def _wanted_profiles(rs, sensor) -> list:
    return [p for p in sensor.get_stream_profiles() if p.stream_type() in (rs.stream.color, rs.stream.depth)]


def _probe_bag(rs, path: Path) -> dict:
    device = _load(rs, path)
    colour, depth, depth_scale = None, None, 0.0
    for sensor in device.query_sensors():
        for profile in _wanted_profiles(rs, sensor):
            if profile.stream_type() == rs.stream.color and colour is None:
                colour = profile.as_video_stream_profile()
            elif profile.stream_type() == rs.stream.depth and depth is None:
                depth = profile
                if sensor.is_depth_sensor():
                    depth_scale = float(sensor.as_depth_sensor().get_depth_scale())
    if colour is None:
        raise RigError(f"{path} has no colour stream")
    intr = colour.get_intrinsics()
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


def write_recording(
    out_path: Path,
    frames_bgr: Sequence[np.ndarray],
    depths_m: Optional[Sequence[np.ndarray]],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    fps: int = 30,
    depth_units_m: float = 0.001,
) -> None:
    """Write colour (and depth, aligned to colour) frames as a RealSense recording through a software device.

    The file is what `record_bag` would produce from a camera whose depth and colour share one
    pinhole model (identity extrinsics), so `open_bag` and the whole `process` path can be run
    without hardware. The suffix must be one the installed librealsense records (.db3 for 2.56+).
    """
    rs = _rs()
    h, w = frames_bgr[0].shape[:2]
    dev = rs.software_device()
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, fx, fy, cx, cy
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5

    def stream(sensor, kind, uid, fmt, bpp):
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt, v.intrinsics = kind, 0, uid, w, h, fps, bpp, fmt, intr
        return sensor.add_video_stream(v)

    sensors = []
    colour_sensor = dev.add_sensor("Color")
    colour_profile = stream(colour_sensor, rs.stream.color, 1, rs.format.bgr8, 3)
    sensors.append((colour_sensor, colour_profile, 3, [np.ascontiguousarray(f) for f in frames_bgr]))
    if depths_m is not None:
        depth_sensor = dev.add_sensor("Depth")
        depth_profile = stream(depth_sensor, rs.stream.depth, 0, rs.format.z16, 2)
        depth_sensor.add_read_only_option(rs.option.depth_units, depth_units_m)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        depth_profile.register_extrinsics_to(colour_profile, identity)
        raw = [np.clip(np.round(d / depth_units_m), 0, 65535).astype(np.uint16) for d in depths_m]
        sensors.insert(0, (depth_sensor, depth_profile, 2, raw))
    try:
        recorder = rs.recorder(str(out_path), dev)
    except RuntimeError as exc:
        raise RigError(f"cannot record to {out_path}: {exc}") from exc
    for sensor, profile, _, _ in sensors:
        sensor.open(profile)
        sensor.start(lambda f: None)
    for k in range(len(frames_bgr)):
        for sensor, profile, bpp, data in sensors:
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride = data[k], bpp, w * bpp
            frame.timestamp, frame.frame_number = k * 1000.0 / fps, k
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.profile = profile.as_video_stream_profile()
            if bpp == 2:
                frame.depth_units = depth_units_m
            sensor.on_video_frame(frame)
    for sensor, _, _, _ in sensors:
        sensor.stop()
        sensor.close()
    del recorder
