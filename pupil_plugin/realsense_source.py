"""Intel RealSense D400 as Pupil Capture's world camera: colour + metric depth aligned to it, in Pupil time.

``RealSense_Source`` is a Pupil video source (``Base_Source``; exactly one per process, it replaces the UVC world
camera) and ``RealSense_Manager`` lists the connected D400 cameras in the Video Source menu. A thread runs the
librealsense pipeline (``try_wait_for_frames``), aligns depth to colour (``rs.align``), applies the depth unit, and
leaves the newest pair for ``recent_events``, which waits at most about one frame interval for it (the source
paces Pupil's world loop, as every Pupil source does) and never raises: no camera, an unplugged camera or a USB
error show up in the source's menu and the thread retries every ``_RETRY_S``.

What Pupil gets each iteration with a new frame:

``events["frame"]`` (:class:`ColorFrame`)
    ``timestamp`` (Pupil time, s), ``index`` (librealsense frame number), ``width``, ``height``, ``bgr`` = ``img``
    ((H, W, 3) uint8, distorted as delivered), ``gray`` ((H, W) uint8, computed on first use), ``yuv_buffer`` and
    ``jpeg_buffer`` = ``None`` (the Recorder encodes ``img``; ``jpeg_support`` is false).
``events["depth_frame"]`` (:class:`DepthFrame`; absent while the depth sensor drops frames: colour still comes)
    ``timestamp`` (the colour frame's), ``index``, ``depth_m`` ((H, W) float32 metres along the optical axis,
    aligned to the colour image, 0 = no depth), ``depth_units`` ((H, W) uint16 as the sensor measured),
    ``depth_unit_m`` (metres per unit, ``get_units()`` of the frame), ``intrinsics`` (the colour stream's
    ``CameraIntrinsics``: aligned depth shares them). Pupil's world loop deletes this key before the IPC and the
    Recorder skips it.

``g_pool.capture.intrinsics`` is a ``Radial_Dist_Camera`` built from the colour stream's own intrinsics (K and the
Brown–Conrady coefficients), so Pupil's 3D gaze mapping and fixation detector use the real lens instead of the
dummy 1000 px camera; the Recorder saves it as ``world.intrinsics``.

**Timestamps.** Every frame is stamped once, in the capture thread, from librealsense's timestamp (ms) by its
domain: ``system_time`` and ``global_time`` are the host's system clock, mapped with the current offset between
Unix time and Pupil time (``time.time() − g_pool.get_timestamp()``, read beside each frame); ``hardware_clock`` is
the camera's own clock, mapped with the smallest (arrival Pupil time − device time) seen over the last
``_HW_WINDOW`` frames — the transfer latency's floor — so the USB and scheduling jitter stay out. When Pupil time
is set (Pupil Remote ``T``, a Time_Sync jump; a step of the system clock looks the same) the Unix − Pupil offset
moves by more than ``_TIMEBASE_STEP_S``: the mapping starts afresh and the next frame is in the new time, as
Pupil's own UVC source does (Time_Sync's sub-millisecond slews are no restart: the hardware window lags them by at
most their sum). A wrap or restart of the camera's clock (device time lower than the previous frame's) starts the
hardware window afresh. Stamps strictly increase (Capture's Recorder stops on anything else) except where Pupil
time itself went back (the mapping restarts then): within one time base a stamp behind the previous one (jitter, or
the latency estimate dropping as the hardware window learns its floor) becomes the previous + 1 µs.

**Depth recording.** Between ``recording.started`` and ``recording.stopped`` the depth frames go into the
recording folder in the project's lossless format (``depth.pldata`` + ``depth_timestamps.npy``,
``pupil_plugin.recording.DepthWriter``; ``docs/recording.md``), stamped like their colour frames so
``DepthReader.nearest(world_t)`` finds them exactly. Encoding a frame (zstd16, or png16 without the zstandard
package; ``benchmarks/bench_depth_format.py`` prints the cost) runs on a writer thread behind a bounded queue; a
frame that does not fit is dropped and counted in the menu (the timestamps file says which frames exist).

pyrealsense2 is imported only when a camera is opened or listed, so without it the source says so in its menu.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from camera_models import Dummy_Camera, Radial_Dist_Camera
from pyglui import ui
from video_capture.base_backend import Base_Manager, Base_Source, SourceInfo

from pupil_plugin.core.camera import CameraIntrinsics

__all__ = ["RealSense_Source", "RealSense_Manager", "ColorFrame", "DepthFrame", "TimestampMapper",
           "pupil_and_offset_s", "PipelineStream", "COLOR_MODES"]

logger = logging.getLogger(__name__)

#: Colour modes offered in the menu (D400 colour sensor); depth is aligned to the colour image.
COLOR_MODES = ((1280, 720), (848, 480), (640, 480), (1920, 1080))
_DEPTH_SIZE = (848, 480)
_RETRY_S = 2.0
_NO_FRAMES_S = 2.0  # this long without a frameset = the camera stopped delivering (unplugged, USB error)
_HW_WINDOW = 300
#: Unix − Pupil time moving more than this between two frames means Pupil time was set: Time_Sync jumps by ≥ 10 ms
#: and slews by ≤ 0.5 ms per step, Pupil Remote's ``T`` by anything.
_TIMEBASE_STEP_S = 1e-3
_CLOCK_READ_S = 2e-4  # a clock pair read further apart than this was split by a thread switch: read again
_CLOCK_READ_TRIES = 5
_DEPTH_QUEUE = 30
_OPENCV_MODELS = ("brown_conrady", "none")


# --- frames ---------------------------------------------------------------------------------------------------


class ColorFrame:
    """``events["frame"]``: the attributes of Pupil's ``file_backend.Frame`` (module docstring)."""

    def __init__(self, timestamp: float, index: int, bgr: np.ndarray):
        self.timestamp = float(timestamp)
        self.index = int(index)
        self.bgr = self.img = bgr
        self.height, self.width = bgr.shape[:2]
        self.yuv_buffer = None
        self.jpeg_buffer = None
        self._gray = None

    @property
    def gray(self) -> np.ndarray:
        if self._gray is None:
            import cv2

            self._gray = cv2.cvtColor(self.bgr, cv2.COLOR_BGR2GRAY)
        return self._gray


@dataclass(frozen=True)
class DepthFrame:
    """``events["depth_frame"]`` (module docstring)."""

    timestamp: float
    index: int
    depth_m: np.ndarray
    depth_units: np.ndarray
    depth_unit_m: float
    intrinsics: CameraIntrinsics

    @property
    def width(self) -> int:
        return self.depth_m.shape[1]

    @property
    def height(self) -> int:
        return self.depth_m.shape[0]


# --- time -----------------------------------------------------------------------------------------------------


class TimestampMapper:
    """librealsense frame time (ms, by domain) → Pupil time (s) (module docstring).

    Parameters
    ----------
    window : int
        Frames over which the hardware clock's offset is the smallest (arrival − device time).
    """

    def __init__(self, window: int = _HW_WINDOW):
        self._candidates: deque[float] = deque(maxlen=window)
        self.reset()

    def reset(self) -> None:
        """Forget the mapping: the next frame is stamped from its own clocks alone."""
        self._candidates.clear()
        self._last = -math.inf
        self._last_device_s = -math.inf
        self._unix_minus_pupil_s = math.nan

    def pupil_s(self, device_ms: float, domain: str, *, arrival_pupil_s: float, unix_minus_pupil_s: float) -> float:
        device_s = float(device_ms) / 1000.0
        if abs(unix_minus_pupil_s - self._unix_minus_pupil_s) > _TIMEBASE_STEP_S:
            self.reset()  # Pupil time was set: nothing learnt in the old time base holds
        self._unix_minus_pupil_s = unix_minus_pupil_s
        if domain in ("system_time", "global_time"):
            t = device_s - unix_minus_pupil_s
        else:  # hardware_clock: the device's own clock
            if device_s < self._last_device_s:  # its µs counter wrapped (every 2**32 µs) or the camera restarted
                self._candidates.clear()
            self._last_device_s = device_s
            self._candidates.append(arrival_pupil_s - device_s)
            t = device_s + min(self._candidates)
        if not math.isfinite(t):
            t = arrival_pupil_s
        # Never backwards within one time base: Capture's Recorder stops a recording on a non-monotonic stamp. A
        # set Pupil time has reset() the mapping above, so what is left is the latency estimate dropping (a new
        # hardware window: start-up, a clock wrap) or jitter.
        if t <= self._last:
            t = self._last + 1e-6
        self._last = t
        return t


def pupil_and_offset_s(get_timestamp) -> tuple[float, float]:
    """Pupil time now and Unix − Pupil time (s), read close together.

    A thread switch between the two clock reads would shift the offset by its length and look like Pupil time being
    set, so a pair read more than ``_CLOCK_READ_S`` apart is read again (the closest of a few tries is kept).
    """
    best = None
    for _ in range(_CLOCK_READ_TRIES):
        before = time.time()
        pupil = get_timestamp()
        spread = time.time() - before
        if best is None or spread < best[0]:
            best = (spread, pupil, before + 0.5 * spread - pupil)
        if spread <= _CLOCK_READ_S:
            break
    return best[1], best[2]


# --- librealsense ------------------------------------------------------------------------------------------------


def _domain_name(domain) -> str:
    return str(domain).rsplit(".", 1)[-1]


class PipelineStream:
    """A real camera through ``rs.pipeline``: colour ``frame_size`` bgr8 + depth 848×480 z16 at ``frame_rate``."""

    def __init__(self, *, serial: str = "", frame_size=(1280, 720), frame_rate: int = 30):
        self.serial, self.frame_size, self.frame_rate = serial, tuple(frame_size), int(frame_rate)
        self._pipe = None
        self.device_name = "RealSense"

    def start(self) -> None:
        import pyrealsense2 as rs

        pipe, config = rs.pipeline(), rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, *self.frame_size, rs.format.bgr8, self.frame_rate)
        config.enable_stream(rs.stream.depth, *_DEPTH_SIZE, rs.format.z16, self.frame_rate)
        profile = pipe.start(config)
        self.device_name = profile.get_device().get_info(rs.camera_info.name)
        self._pipe = pipe

    def try_wait(self, timeout_ms: int):
        return self._pipe.try_wait_for_frames(timeout_ms)

    def stop(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            finally:
                self._pipe = None


def list_devices() -> list[tuple[str, str]]:
    """``(name, serial)`` of the connected RealSense cameras; ``[]`` without pyrealsense2 or a camera."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        return []
    devices = []
    for device in rs.context().query_devices():
        try:
            devices.append((device.get_info(rs.camera_info.name), device.get_info(rs.camera_info.serial_number)))
        except RuntimeError:
            continue
    return devices


def intrinsics_of(rs_intrinsics) -> tuple[CameraIntrinsics, str]:
    """Our intrinsics from librealsense's, and a note when its distortion model is not OpenCV's."""
    K = np.array([[rs_intrinsics.fx, 0.0, rs_intrinsics.ppx], [0.0, rs_intrinsics.fy, rs_intrinsics.ppy],
                  [0.0, 0.0, 1.0]])
    coeffs = np.asarray(rs_intrinsics.coeffs, dtype=np.float64)[:5]
    model = _domain_name(rs_intrinsics.model)
    note = ""
    if not np.any(coeffs) or model == "none":
        D = np.zeros(5)
    elif model in _OPENCV_MODELS:
        D = coeffs  # librealsense's Brown-Conrady is OpenCV's (k1, k2, p1, p2, k3)
    else:
        D = np.zeros(5)
        note = (f"colour distortion model {model} is not OpenCV's; its coefficients {np.round(coeffs, 4).tolist()} "
                "are ignored (lens assumed ideal)")
    return CameraIntrinsics(int(rs_intrinsics.width), int(rs_intrinsics.height), K, D), note


class _Capture:
    """The capture thread: opens the stream, aligns, stamps, keeps the newest frame pair; retries on errors."""

    def __init__(self, stream_factory, get_timestamp, on_status):
        self._factory = stream_factory
        self._get_timestamp = get_timestamp
        self._on_status = on_status
        self._latest = None
        self._latest_lock = threading.Lock()  # the newest pair and its event change together
        self._new = threading.Event()
        self._stop = threading.Event()
        self._mapper = TimestampMapper()
        self.intrinsics: CameraIntrinsics | None = None
        self.intrinsics_note = ""
        self.device_name = "RealSense"
        self.streaming = False
        self._thread = threading.Thread(target=self._run, name="gaze-robot-realsense", daemon=True)
        self._thread.start()

    def take(self, timeout_s: float):
        if self._new.wait(timeout_s):
            with self._latest_lock:
                self._new.clear()
                latest, self._latest = self._latest, None
            return latest
        return None

    def close(self, timeout_s: float = 3.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stop.is_set():
            stream = None
            try:
                import pyrealsense2 as rs

                stream = self._factory()
                stream.start()
                self.device_name = getattr(stream, "device_name", "RealSense")
                self._mapper.reset()
                self._on_status(f"starting {self.device_name}…")
                self._stream(rs, stream)
            except ImportError:
                self._on_status("pyrealsense2 is not installed (gaze-robot install-plugin --realsense)")
            except Exception as exc:  # no camera, unplugged, USB errors: librealsense raises RuntimeError
                self._on_status(f"RealSense error: {exc}; retrying every {_RETRY_S:.0f} s")
                logger.debug("RealSense capture failed", exc_info=True)
            finally:
                self.streaming = False
                if stream is not None:
                    try:
                        stream.stop()
                    except Exception:
                        pass
            self._stop.wait(_RETRY_S)

    def _stream(self, rs, stream) -> None:
        align = rs.align(rs.stream.color)
        last_frame_t = time.monotonic()
        while not self._stop.is_set():
            ok, frames = stream.try_wait(100)
            arrival, unix_minus_pupil = pupil_and_offset_s(self._get_timestamp)
            if not ok:
                if time.monotonic() - last_frame_t > _NO_FRAMES_S:
                    raise RuntimeError(f"no frames for {_NO_FRAMES_S:.0f} s (unplugged?)")
                continue
            aligned = align.process(frames)
            color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if not color:
                continue  # the syncer's first framesets may hold one stream only
            # Colour without depth (the depth sensor dropped frames) still goes out: the world video and the gaze
            # mapping go on, and the pipeline falls back to the image alone (PnP) until depth is back.
            last_frame_t = time.monotonic()
            if self.intrinsics is None or not self.streaming:
                self.intrinsics, self.intrinsics_note = intrinsics_of(
                    color.get_profile().as_video_stream_profile().get_intrinsics())
            t = self._mapper.pupil_s(color.get_timestamp(), _domain_name(color.get_frame_timestamp_domain()),
                                     arrival_pupil_s=arrival, unix_minus_pupil_s=unix_minus_pupil)
            bgr = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
            index = int(color.get_frame_number())
            depth_frame = None
            if depth:
                units = np.array(np.asanyarray(depth.get_data()), dtype=np.uint16, copy=True)
                unit_m = float(depth.get_units())
                if bgr.ndim != 3 or bgr.shape[:2] != units.shape:
                    raise RuntimeError(f"aligned depth {units.shape} does not match colour {bgr.shape}")
                depth_frame = DepthFrame(t, index, (units * unit_m).astype(np.float32), units, unit_m,
                                         self.intrinsics)
            with self._latest_lock:
                self._latest = (ColorFrame(t, index, bgr), depth_frame)
                self._new.set()
            if not self.streaming:
                self.streaming = True
                depth_note = "no depth yet" if depth_frame is None else \
                    f"depth aligned ({depth_frame.depth_unit_m * 1000:g} mm units)"
                self._on_status(f"{self.device_name}: {bgr.shape[1]}x{bgr.shape[0]} colour, {depth_note}")


class _DepthRecorder:
    """Writes depth frames into a recording folder on its own thread (bounded queue, drops when full)."""

    def __init__(self, rec_path: str):
        self.rec_path = rec_path
        self.written = 0
        self.dropped = 0
        self.error = ""
        self._queue: queue.Queue = queue.Queue(maxsize=_DEPTH_QUEUE)
        self._thread = threading.Thread(target=self._run, name="gaze-robot-depth-writer", daemon=True)
        self._thread.start()

    def add(self, frame: DepthFrame) -> None:
        try:
            self._queue.put_nowait(frame)
        except queue.Full:
            self.dropped += 1

    def finish(self) -> None:
        """Close after the queued frames are written (does not wait)."""
        self._queue.put(None)

    def join(self, timeout_s: float = 5.0) -> None:
        self._thread.join(timeout_s)

    def _run(self) -> None:
        from pupil_plugin.recording import DepthWriter

        writer = None
        try:
            while (frame := self._queue.get()) is not None:
                if writer is None:
                    writer = DepthWriter(self.rec_path, frame_size=(frame.width, frame.height),
                                         depth_unit_m=frame.depth_unit_m)
                writer.write_units(frame.depth_units, frame.timestamp)
                self.written += 1
        except Exception as exc:
            self.error = f"depth recording stopped: {type(exc).__name__}: {exc}"[:300]
            logger.error("RealSense: %s", self.error)
            while self._queue.get() is not None:
                pass
        finally:
            if writer is not None:
                writer.close()


# --- Pupil plugins -------------------------------------------------------------------------------------------


class RealSense_Source(Base_Source):
    """Pupil video source for a RealSense D400 (module docstring).

    Parameters
    ----------
    frame_size : (int, int)
        Colour mode (depth is aligned to it).
    frame_rate : int
    serial : str
        Camera serial number; "" = the first camera found.
    record_depth : bool
        Write ``depth.pldata`` into Pupil's recordings.
    """

    #: Makes the stream; tests replace it with a librealsense software device.
    stream_factory = PipelineStream

    def __init__(self, g_pool, *, frame_size=(1280, 720), frame_rate=30, serial="", record_depth=True, **kwargs):
        super().__init__(g_pool, **kwargs)
        size = tuple(int(v) for v in frame_size) if _is_size(frame_size) else (1280, 720)
        self._frame_size = size
        self._frame_rate = int(frame_rate) if isinstance(frame_rate, (int, float)) and 1 <= frame_rate <= 90 else 30
        self.serial = serial if isinstance(serial, str) else ""
        self.record_depth = bool(record_depth)
        self._status = "starting…"
        self._info = None
        self._recorder: _DepthRecorder | None = None
        self._finished: list[_DepthRecorder] = []
        self._intrinsics = Dummy_Camera(self.name, self._frame_size)  # until the camera tells its own
        self._given_intrinsics = None
        self._capture = None
        try:
            self._capture = _Capture(self._make_stream, g_pool.get_timestamp, self._set_status)
        except Exception as exc:
            self._set_status(f"cannot start the capture thread: {exc}")

    def _make_stream(self):
        return type(self).stream_factory(serial=self.serial, frame_size=self._frame_size,
                                         frame_rate=self._frame_rate)

    def _set_status(self, text: str) -> None:
        if text != self._status:
            logger.info("RealSense: %s", text)
        self._status = text

    @property
    def status(self) -> str:
        parts = [self._status]
        capture = self._capture
        if capture is not None and capture.intrinsics_note:
            parts.append(capture.intrinsics_note)
        recorder = self._recorder
        if recorder is not None:
            parts.append(f"recording depth: {recorder.written} frames" +
                         (f", {recorder.dropped} dropped (encoder too slow)" if recorder.dropped else "") +
                         (f"; {recorder.error}" if recorder.error else ""))
        return " · ".join(parts)

    # --- Base_Source ---

    @property
    def name(self) -> str:
        capture = getattr(self, "_capture", None)
        return capture.device_name if capture is not None else "RealSense"

    @property
    def frame_size(self):
        frame = self._recent_frame
        return (frame.width, frame.height) if frame is not None else self._frame_size

    @property
    def frame_rate(self):
        return self._frame_rate

    @property
    def jpeg_support(self):
        return False

    @property
    def online(self):
        return self._capture is not None and self._capture.streaming

    @property
    def device_name(self) -> str:
        """The camera's name as librealsense reports it ("Intel RealSense D435"), "" before one streams."""
        return self._capture.device_name if self.online else ""

    def get_init_dict(self):
        return {**super().get_init_dict(), "frame_size": list(self._frame_size), "frame_rate": self._frame_rate,
                "serial": self.serial, "record_depth": self.record_depth}

    def recent_events(self, events):
        try:
            self._recent_events(events)
        except Exception as exc:
            self._set_status(f"fault: {type(exc).__name__}: {exc}")
            logger.debug("RealSense recent_events failed", exc_info=True)
        if self._info is not None:
            self._info.text = self.status

    def _recent_events(self, events) -> None:
        if self._capture is None:
            time.sleep(1.0 / self._frame_rate)  # keep pacing the loop like a camera would
            return
        pair = self._capture.take(1.5 / self._frame_rate)
        if pair is None:
            return
        color, depth = pair
        intrinsics = self._capture.intrinsics
        if intrinsics is not None and intrinsics is not self._given_intrinsics:
            self._intrinsics = Radial_Dist_Camera(self.name, intrinsics.size, intrinsics.K.tolist(),
                                                  [intrinsics.D.tolist()])
            self._given_intrinsics = intrinsics
        events["frame"] = color
        self._recent_frame = color
        if depth is None:
            return
        events["depth_frame"] = depth
        if self._recorder is not None:
            self._recorder.add(depth)

    def on_notify(self, notification):
        try:
            subject = notification.get("subject")
            if subject == "recording.started" and self.record_depth and notification.get("rec_path"):
                self._stop_recording()
                self._recorder = _DepthRecorder(notification["rec_path"])
            elif subject == "recording.stopped":
                self._stop_recording()
            super().on_notify(notification)
        except Exception as exc:
            self._set_status(f"fault handling {notification.get('subject')!r}: {exc}")

    def _stop_recording(self) -> None:
        if self._recorder is not None:
            self._recorder.finish()
            self._finished.append(self._recorder)
            self._recorder = None

    def ui_elements(self):
        self._info = ui.Info_Text(self.status)
        elements = [self._info]
        # Another size the camera offers (960x540, 424x240, started by a Pupil Remote client or a session file) joins
        # the list: pyglui's Selector raises for a value outside its selection, and Capture's world process with it.
        modes = COLOR_MODES if self._frame_size in COLOR_MODES else (*COLOR_MODES, self._frame_size)
        elements.append(ui.Selector("frame_size", None, selection=[list(m) for m in modes],
                                    labels=[f"{w}x{h}" for w, h in modes], label="Colour resolution",
                                    getter=lambda: list(self._frame_size), setter=self._restart_with))
        # pyglui's Switch hands its setter the int 1 or 0: kept a bool, as the session file and get_init_dict want it.
        elements.append(ui.Switch("record_depth", self, label="Record depth with Pupil's recordings",
                                  setter=lambda on: setattr(self, "record_depth", bool(on))))
        return elements

    def _restart_with(self, size) -> None:
        try:
            self.notify_all({"subject": "start_plugin", "name": type(self).__name__,
                             "args": {**self.get_init_dict(), "frame_size": list(size)}})
        except Exception as exc:
            self._set_status(f"cannot change the resolution: {exc}")

    def deinit_ui(self):
        self._info = None
        try:
            super().deinit_ui()
        except Exception as exc:
            logger.error("RealSense: removing the menu failed: %s", exc)

    def cleanup(self):
        try:
            self._stop_recording()
            if self._capture is not None:
                self._capture.close()
            for recorder in self._finished:
                recorder.join()
        except Exception as exc:
            logger.error("RealSense: shutting down failed: %s", exc)


class RealSense_Manager(Base_Manager):
    """Lists RealSense cameras in Pupil's Video Source menu (world process only)."""

    def get_devices(self):
        return self._infos()

    def get_cameras(self):
        return self._infos()

    def _infos(self):
        if getattr(self.g_pool, "process", "") != "world":
            return []
        try:
            return [SourceInfo(label=f"{name} ({serial})", manager=self, key=serial) for name, serial in list_devices()]
        except Exception as exc:
            logger.warning("RealSense: listing cameras failed: %s", exc)
            return []

    def activate(self, key):
        try:
            capture = getattr(self.g_pool, "capture", None)
            size = getattr(capture, "frame_size", (1280, 720))
            self.notify_all({"subject": "start_plugin", "name": "RealSense_Source",
                             "args": {"serial": str(key), "frame_size": list(size) if tuple(size) in COLOR_MODES
                                      else [1280, 720], "frame_rate": 30}})
        except Exception as exc:
            logger.error("RealSense: activating %s failed: %s", key, exc)


def _is_size(value) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value))
