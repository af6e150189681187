"""The RealSense world source on librealsense's software device: simulator frames through the real syncer + align."""

from __future__ import annotations

import functools
import math
import threading
import time

import numpy as np
import pytest

try:
    import pyrealsense2 as rs
except ImportError as exc:  # the wheel needs the system's libusb-1.0 (Debian: apt-get install libusb-1.0-0)
    pytest.skip(f"pyrealsense2 unavailable: {exc}", allow_module_level=True)

import pupil_host
from pupil_host import CaptureHost, SimulatedSession, wait_until

pupil_host.install()

from pupil_plugin.capture_plugin import Gaze_Robot_Control  # noqa: E402
from pupil_plugin.realsense_source import (  # noqa: E402
    COLOR_MODES,
    ColorFrame,
    DepthFrame,
    RealSense_Manager,
    RealSense_Source,
    TimestampMapper,
    pupil_and_offset_s,
)
from pupil_plugin.recording import DepthReader  # noqa: E402

UNIT_M = 0.001


@pytest.fixture(scope="module")
def session():
    return SimulatedSession(seed=5, duration_s=1.0, blink_at_s=None)


class SoftwareStream:
    """A D400 stand-in: librealsense's software device fed with the simulator's colour and aligned depth."""

    session = None
    fail = threading.Event()  # set: the next wait raises, as librealsense does when the camera is unplugged
    drop_depth = threading.Event()  # set: the depth sensor delivers nothing, colour goes on
    frames_sent = 0

    def __init__(self, *, serial="", frame_size=(848, 480), frame_rate=30):
        s = type(self).session
        self.device_name = "Simulated D435"
        self.size = s.intrinsics.size
        c = s.intrinsics
        self.sd = rs.software_device()
        self.depth_sensor, self.color_sensor = self.sd.add_sensor("Depth"), self.sd.add_sensor("Color")
        self.depth_profile = self.depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, rs.format.z16, 2, c))
        self.color_profile = self.color_sensor.add_video_stream(self._stream(rs.stream.color, 1, rs.format.bgr8, 3, c))
        self.depth_sensor.add_read_only_option(rs.option.depth_units, UNIT_M)
        e = rs.extrinsics()
        e.rotation, e.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, e)
        self.sd.create_matcher(rs.matchers.default)
        self.syncer = rs.syncer()
        units = np.rint(s.depth_m / UNIT_M).astype(np.uint16)
        self.pixels = {"depth": units, "color": np.ascontiguousarray(s.bgr)}
        self.n = 0

    def _stream(self, kind, uid, fmt, bpp, c):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, c.width, c.height, 30, \
            bpp, fmt
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = c.width, c.height, c.fx, c.fy, c.cx, c.cy
        i.model, i.coeffs = rs.distortion.brown_conrady, [float(v) for v in c.D[:5]]
        vs.intrinsics = i
        return vs

    def start(self):
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(self.syncer)
        self.color_sensor.start(self.syncer)

    def try_wait(self, timeout_ms):
        if type(self).fail.is_set():
            raise RuntimeError("Frame didn't arrive within 100 (simulated unplug)")
        self.n += 1
        for sensor, profile, key, bpp in ((self.depth_sensor, self.depth_profile, "depth", 2),
                                          (self.color_sensor, self.color_profile, "color", 3)):
            if key == "depth" and type(self).drop_depth.is_set():
                continue
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = self.pixels[key], bpp, self.size[0] * bpp
            f.timestamp, f.domain, f.frame_number = self.n * 1000.0 / 30, rs.timestamp_domain.hardware_clock, self.n
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        type(self).frames_sent += 1
        return self.syncer.try_wait_for_frames(timeout_ms)

    def stop(self):
        for sensor in (self.depth_sensor, self.color_sensor):
            sensor.stop()
            sensor.close()


class Simulated_RealSense_Source(RealSense_Source):
    stream_factory = SoftwareStream


@pytest.fixture
def host(tmp_path, session):
    SoftwareStream.session = session
    SoftwareStream.fail.clear()
    SoftwareStream.drop_depth.clear()
    h = CaptureHost(tmp_path)
    h.register(Simulated_RealSense_Source)
    yield h
    h.close()


def frames_and_depth(host, n, timeout_s=20, *, with_depth=False):
    """The next ``n`` colour frames with their depth frame (None where the source delivered none), or with
    ``with_depth`` the next ``n`` that came with depth."""
    got = []
    source = host.g_pool.capture
    original = source.recent_events

    def spy(events):
        original(events)
        if "frame" in events and (not with_depth or "depth_frame" in events):
            got.append((events["frame"], events.get("depth_frame")))
    source.recent_events = spy
    try:
        assert wait_until(lambda: len(got) >= n, timeout_s, step=host.step), source.status
    finally:
        source.recent_events = original
    return got


def frames(host, n, timeout_s=20):
    return frames_and_depth(host, n, timeout_s, with_depth=True)


def test_frames_depth_and_intrinsics_reach_pupil(host, session):
    source = host.add(Simulated_RealSense_Source)
    assert host.g_pool.capture is source and source.frame_size == (1280, 720)
    got = frames(host, 5)
    color, depth = got[-1]
    assert isinstance(color, ColorFrame) and isinstance(depth, DepthFrame)
    assert color.bgr.dtype == np.uint8 and color.bgr.shape == session.bgr.shape and color.img is color.bgr
    assert color.yuv_buffer is None and color.jpeg_buffer is None and color.gray.shape == session.bgr.shape[:2]
    assert np.array_equal(color.bgr, session.bgr)
    assert depth.timestamp == color.timestamp and depth.depth_m.dtype == np.float32
    valid = session.depth_m > 0
    both = valid & (depth.depth_m > 0)  # rs.align leaves a few holes where pixels re-project onto each other
    assert both.sum() > 0.95 * valid.sum()
    error = np.abs(depth.depth_m[both] - session.depth_m[both])
    assert np.mean(error <= 0.5 * UNIT_M + 1e-6) > 0.97  # exact to the unit, but for pixels at depth edges
    assert math.isclose(depth.depth_unit_m, UNIT_M, rel_tol=1e-6)
    model = source.intrinsics
    assert model.cam_type == "radial" and tuple(model.resolution) == session.intrinsics.size
    assert np.allclose(model.K, session.intrinsics.K) and np.allclose(np.ravel(model.D), session.intrinsics.D, atol=1e-6)
    times = [c.timestamp for c, _ in got]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert source.online and "Simulated D435" in source.status and source.name == "Simulated D435"


def test_the_world_plugin_localises_on_the_sources_frames(host, session):
    host.add(Simulated_RealSense_Source)
    plugin = host.add(Gaze_Robot_Control, {"worker_thread": False})
    assert wait_until(lambda: plugin._status.pose_valid, 30, step=host.step), plugin.status_lines()
    assert plugin._status.markers_used >= 8


def test_depth_is_recorded_in_the_projects_format_while_pupil_records(host, session, tmp_path):
    source = host.add(Simulated_RealSense_Source)
    frames(host, 2)
    rec = tmp_path / "rec"
    host.start_recording(rec)
    got = frames(host, 6)
    host.stop_recording()
    host.step()
    for recorder in source._finished:
        recorder.join()
    with DepthReader(rec) as reader:
        assert len(reader) >= 4
        delivered = {d.timestamp: d for _, d in got}
        matched = [i for i, t in enumerate(reader.timestamps) if float(t) in delivered]
        assert len(matched) >= 4
        for i in matched:  # lossless: what Pupil got is what the recording holds
            assert np.array_equal(reader.units(i), delivered[float(reader.timestamps[i])].depth_units)
        assert reader.depth_unit_m == pytest.approx(UNIT_M)


def test_unplugging_is_shown_and_frames_come_back(host):
    source = host.add(Simulated_RealSense_Source)
    frames(host, 2)
    SoftwareStream.fail.set()
    assert wait_until(lambda: "RealSense error" in source.status, 10, step=host.step), source.status
    assert not source.online
    SoftwareStream.fail.clear()
    frames(host, 2, timeout_s=30)
    assert source.online


def test_colour_goes_on_while_depth_drops_out_and_depth_comes_back(host):
    source = host.add(Simulated_RealSense_Source)
    # The syncer's first framesets may hold colour alone: those now reach Pupil too.
    assert wait_until(lambda: frames_and_depth(host, 1)[-1][1] is not None, 20), "no depth at all"
    SoftwareStream.drop_depth.set()
    try:
        got = frames_and_depth(host, 6)
    finally:
        SoftwareStream.drop_depth.clear()
    assert any(depth is None for _frame, depth in got[2:])  # colour without depth reached Pupil
    assert all(frame.bgr.shape[2] == 3 for frame, _depth in got)
    assert source.online
    assert wait_until(lambda: frames_and_depth(host, 1)[-1][1] is not None, 20), "depth did not come back"


def test_no_camera_keeps_capture_running_with_a_message(tmp_path):
    class NoCamera:
        def __init__(self, **kwargs):
            pass

        def start(self):
            raise RuntimeError("No device connected")

        def stop(self):
            pass

    class Missing_RealSense_Source(RealSense_Source):
        stream_factory = NoCamera

    host = CaptureHost(tmp_path)
    try:
        source = host.add(Missing_RealSense_Source)
        assert wait_until(lambda: "No device connected" in source.status, 10, step=host.step), source.status
        assert source.frame_size == (1280, 720) and source.name and source.frame_rate == 30
        assert source.intrinsics.cam_type == "dummy" and not source.online
        assert any("No device connected" in getattr(e, "text", "") for e in source.menu.walk())
    finally:
        host.close()


def test_settings_round_trip_and_manager(host):
    source = host.add(Simulated_RealSense_Source, {"frame_size": [848, 480], "serial": "123", "record_depth": False})
    saved = source.get_init_dict()
    assert saved["frame_size"] == [848, 480] and saved["serial"] == "123" and saved["record_depth"] is False
    assert Simulated_RealSense_Source(host.g_pool, **saved).get_init_dict() == saved
    manager = host.add(RealSense_Manager)
    assert manager in host.g_pool.source_managers
    assert manager.get_devices() == []  # no real camera on this machine
    manager.activate("987")
    start = [n for n in host.notifications if n["subject"] == "start_plugin" and n["name"] == "RealSense_Source"]
    assert start and start[-1]["args"]["serial"] == "987"


def test_a_colour_size_outside_the_menu_list_joins_it_instead_of_crashing_the_menu(host):
    source = host.add(Simulated_RealSense_Source, {"frame_size": [960, 540]})
    selector = next(e for e in source.ui_elements() if getattr(e, "label", "") == "Colour resolution")
    assert [960, 540] in selector.selection and selector.value == [960, 540]
    standard = host.add(Simulated_RealSense_Source, {"frame_size": [848, 480]})
    selector = next(e for e in standard.ui_elements() if getattr(e, "label", "") == "Colour resolution")
    assert selector.selection == [list(m) for m in COLOR_MODES]


def test_the_record_depth_switch_keeps_a_bool(host):
    source = host.add(Simulated_RealSense_Source, {"record_depth": True})
    switch = next(e for e in source.ui_elements() if getattr(e, "label", "").startswith("Record depth"))
    switch.click()
    assert source.record_depth is False and source.get_init_dict()["record_depth"] is False
    switch.click()
    assert source.record_depth is True


def test_timestamp_mapping_follows_the_device_clock_without_jitter():
    rng = np.random.default_rng(0)
    mapper = TimestampMapper(window=100)
    device_ms = np.arange(200) * 1000.0 / 30
    true_pupil = 50.0 + device_ms / 1000.0
    arrival = true_pupil + 0.008 + rng.uniform(0, 0.03, len(device_ms))  # USB + scheduling latency
    mapped = np.array([mapper.pupil_s(d, "hardware_clock", arrival_pupil_s=a, unix_minus_pupil_s=0.0)
                       for d, a in zip(device_ms, arrival)])
    assert np.all(np.diff(mapped) > 0)
    assert np.max(np.abs(mapped[100:] - true_pupil[100:] - 0.008)) < 0.002  # the latency floor, not its jitter
    system = TimestampMapper()
    assert system.pupil_s(1_700_000_000_500.0, "system_time", arrival_pupil_s=0.0,
                          unix_minus_pupil_s=1_700_000_000.0) == pytest.approx(0.5)


def test_stamps_never_go_backwards_within_one_time_base():
    # Capture's Recorder stops a recording on a non-monotonic stamp. Within one time base (Pupil time not set) a
    # stamp behind the last is jitter or a dropping latency estimate, however far: it is set just after the last.
    mapper = TimestampMapper()
    stamp = functools.partial(mapper.pupil_s, domain="global_time", arrival_pupil_s=0.0,
                              unix_minus_pupil_s=1_700_000_000.0)
    assert stamp(1_700_000_000_500.0) == pytest.approx(0.5)
    assert stamp(1_700_000_000_490.0) == 0.5 + 1e-6  # 10 ms back
    assert stamp(1_700_000_000_400.0) == pytest.approx(0.5 + 2e-6, abs=1e-9)  # 100 ms back, the same time base
    assert stamp(1_700_000_000_600.0) == pytest.approx(0.6)


def test_hardware_clock_latency_drops_at_start_up_never_step_back():
    # The latency floor is learnt over the window: a later frame can arrive faster than all before it.
    mapper = TimestampMapper()
    latencies = [0.090, 0.080, 0.004, 0.030, 0.003]  # s from capture to arrival: a drop of 76 ms, over 2 frames
    stamps = [mapper.pupil_s(1000.0 * i / 30, "hardware_clock", arrival_pupil_s=10.0 + i / 30 + latency,
                             unix_minus_pupil_s=1_700_000_000.0) for i, latency in enumerate(latencies)]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


UNIX_0 = 1_700_000_000.0


def clocks_with_pupil_time_set(pupil_after_s, *, n=120, jump_at=30, rng=None):
    """Frame i: (Unix time, Pupil time at capture, Pupil arrival time, Unix − Pupil); Pupil time set at jump_at."""
    rng = rng or np.random.default_rng(1)
    i = np.arange(n)
    unix = UNIX_0 + i / 30
    pupil = np.where(i < jump_at, 5000.0 + i / 30, pupil_after_s + (i - jump_at) / 30)
    arrival = pupil + 0.008 + rng.uniform(0, 0.03, n)  # USB + scheduling latency
    return unix, pupil, arrival, unix - pupil


@pytest.mark.parametrize("pupil_after_s", [0.0, 9000.0], ids=["set-back", "set-forward"])
def test_system_clock_stamps_follow_pupil_time_when_it_is_set(pupil_after_s):
    # Pupil Remote "T 0.0" or Time_Sync jumping: the frames after it must carry the new time, else no gaze pairs them
    unix, pupil, arrival, unix_minus_pupil = clocks_with_pupil_time_set(pupil_after_s)
    mapper = TimestampMapper()
    stamps = np.array([mapper.pupil_s(u * 1000.0, "global_time", arrival_pupil_s=a, unix_minus_pupil_s=o)
                       for u, a, o in zip(unix, arrival, unix_minus_pupil)])
    assert np.allclose(stamps, pupil, atol=1e-5, rtol=0)
    assert np.all(np.diff(stamps[:30]) > 0) and np.all(np.diff(stamps[30:]) > 0)


@pytest.mark.parametrize("pupil_after_s", [0.0, 9000.0], ids=["set-back", "set-forward"])
def test_hardware_clock_stamps_follow_pupil_time_when_it_is_set(pupil_after_s):
    unix, pupil, arrival, unix_minus_pupil = clocks_with_pupil_time_set(pupil_after_s)
    device_ms = 123_456.0 + np.arange(len(unix)) * 1000.0 / 30
    mapper = TimestampMapper(window=300)
    stamps = np.array([mapper.pupil_s(d, "hardware_clock", arrival_pupil_s=a, unix_minus_pupil_s=o)
                       for d, a, o in zip(device_ms, arrival, unix_minus_pupil)])
    error = stamps - pupil - 0.008
    assert np.all(np.abs(error) < 0.031)  # from the first frame after the change: at worst one frame's latency
    assert np.max(np.abs(error[60:])) < 0.002  # and the latency floor again once the window has refilled
    assert np.all(np.diff(stamps[30:]) > 0)


def test_time_sync_slews_do_not_restart_the_hardware_window():
    # Time_Sync slews Pupil time by up to 0.5 ms per step (every 0.1 s): not a new time base, the latency floor
    # learnt so far stays (a restart would let the next frames carry up to 30 ms of jitter)
    rng = np.random.default_rng(2)
    n = 200
    true_s = np.arange(n) / 30
    slew = np.where(np.isin(np.arange(n), [120, 123, 126]), 0.0005, 0.0)
    pupil = 50.0 + true_s + np.cumsum(slew)
    arrival = pupil + 0.008 + rng.uniform(0, 0.03, n)
    unix_minus_pupil = (UNIX_0 + true_s) - pupil
    mapper = TimestampMapper(window=100)
    stamps = np.array([mapper.pupil_s(t * 1000.0, "hardware_clock", arrival_pupil_s=a, unix_minus_pupil_s=o)
                       for t, a, o in zip(true_s, arrival, unix_minus_pupil)])
    assert np.max(np.abs(stamps[100:] - pupil[100:] - 0.008)) < 0.002 + slew.sum()  # lags the slew at most


def test_hardware_clock_wraparound_keeps_stamps_on_time():
    # A D400's hardware timestamp is a uint32 of microseconds: it wraps every 2**32 µs (71.6 min)
    rng = np.random.default_rng(3)
    n = 500
    pupil = 100.0 + np.arange(n) / 30
    device_s = (4290.0 + np.arange(n) / 30) % (2**32 / 1e6)
    assert np.any(np.diff(device_s) < 0)
    arrival = pupil + 0.008 + rng.uniform(0, 0.03, n)
    mapper = TimestampMapper(window=300)
    stamps = np.array([mapper.pupil_s(d * 1000.0, "hardware_clock", arrival_pupil_s=a, unix_minus_pupil_s=0.0)
                       for d, a in zip(device_s, arrival)])
    assert np.all(np.abs(stamps - pupil - 0.008) < 0.031)
    assert np.all(np.diff(stamps) > 0)  # Pupil time went on: the Recorder must not see a step back


def test_clock_pair_is_read_again_after_a_thread_switch():
    calls = []

    def get_timestamp():  # the first read is delayed as if the thread was switched out between the two clocks
        calls.append(None)
        if len(calls) == 1:
            time.sleep(0.005)
        return time.monotonic() - 100.0

    pupil, unix_minus_pupil = pupil_and_offset_s(get_timestamp)
    truth = time.time() - (time.monotonic() - 100.0)
    assert len(calls) >= 2
    assert abs(unix_minus_pupil - truth) < 0.001
    assert abs(pupil - (time.monotonic() - 100.0)) < 1.0


def test_source_follows_pupil_time_set_back_mid_stream(tmp_path, session):
    timebase = [0.0]
    t0 = time.monotonic()

    def get_timestamp():
        return time.monotonic() - t0 + 1000.0 - timebase[0]

    SoftwareStream.session = session
    SoftwareStream.fail.clear()
    host = CaptureHost(tmp_path, get_timestamp=get_timestamp)
    host.register(Simulated_RealSense_Source)
    try:
        host.add(Simulated_RealSense_Source)
        assert frames(host, 5)[-1][0].timestamp > 999.0
        timebase[0] = 1000.0  # Pupil Remote "T" / Time_Sync: Pupil time goes back by 1000 s
        got = frames(host, 15)
        now = get_timestamp()
        after = [c.timestamp for c, _ in got if c.timestamp < 500.0]
        assert len(after) >= 10  # at most the frame pairs already stamped carry the old time
        assert 0.0 <= after[-1] <= now and now - after[-1] < 1.0
        assert all(b > a for a, b in zip(after, after[1:]))
    finally:
        host.close()
