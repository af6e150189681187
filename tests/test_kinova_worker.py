"""Worker call sequences (KinovaSession over a recording Python fake of the raw layer) and the wire format."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
from kinova_fake.fake_raw import FakeRaw, point_fields

from robot_daemon.arm import ArmInitError, ArmOperationError, ArmTimeout, ArmUnavailable
from robot_daemon.kinova import worker
from robot_daemon.kinova.protocol import FrameDecoder, FrameError, encode_frame, error_from_wire, error_to_wire
from robot_daemon.kinova.worker import FaultSpec, KinovaSession, semaphore_problem

START = ["GetAPIVersion", "InitAPI", "GetDevices", "SetActiveDevice", "GetClientConfigurations",
         "StartControlAPI", "StopControlAPI", "EraseAllTrajectories", "StartControlAPI", "GetQuickStatus"]
GOAL = [0.3, -0.2, 0.4, 1.5, 0.25, -0.75]


def f32(values):
    return tuple(struct.unpack(f"<{len(values)}f", struct.pack(f"<{len(values)}f", *values)))


def started(**kwargs) -> tuple[KinovaSession, FakeRaw]:
    raw = FakeRaw(**kwargs)
    session = KinovaSession(raw, semaphore_path="/nonexistent/sem.KinovaMutex")
    session.handle("start", {"serial_prefix": None})
    raw.calls.clear()
    return session, raw


# --- start-up and shut-down ----------------------------------------------------------------------------------


def test_start_sequence_is_exactly_the_reference_one():
    raw = FakeRaw(retract_type=5)
    info = KinovaSession(raw, semaphore_path="/nonexistent").handle("start")
    assert raw.names() == START
    assert info["api_version"] == [5, 2, 0]
    assert info["serial"] == "PJ00900006509031-0"
    assert info["quick_status"]["RetractType"] == 5
    assert info["client_model"] == "Jaco2"


@pytest.mark.parametrize("code, cls", [(1015, ArmUnavailable), (2002, ArmInitError), (2001, ArmInitError)])
def test_failed_init_is_followed_by_close_api_only(code, cls):
    raw = FakeRaw(codes={"InitAPI": [code]})
    session = KinovaSession(raw, semaphore_path="/nonexistent")
    with pytest.raises(cls) as info:
        session.handle("start")
    assert info.value.code == code
    assert raw.names() == ["GetAPIVersion", "InitAPI", "CloseAPI"]
    with pytest.raises(ArmInitError, match="not initialised"):
        session.handle("read_pose")
    assert raw.names()[-1] == "CloseAPI"  # refused without touching the library


def test_get_devices_error_code_comes_from_its_result_argument():
    raw = FakeRaw(devices_result=1010)
    with pytest.raises(ArmUnavailable) as info:
        KinovaSession(raw, semaphore_path="/nonexistent").handle("start")
    assert (info.value.code, info.value.function) == (1010, "GetDevices")
    assert raw.names()[-3:] == ["EraseAllTrajectories", "StopControlAPI", "CloseAPI"]


def test_zero_devices_is_unavailable():
    raw = FakeRaw(serials=())
    with pytest.raises(ArmUnavailable, match="no Kinova device"):
        KinovaSession(raw, semaphore_path="/nonexistent").handle("start")
    assert "SetActiveDevice" not in raw.names()


def test_device_is_selected_by_serial_prefix():
    raw = FakeRaw(serials=("PJ00900006509031-0", "PJ00900006511111-0"))
    info = KinovaSession(raw, semaphore_path="/nonexistent").handle("start", {"serial_prefix": "PJ009000065111"})
    assert info["serial"] == "PJ00900006511111-0"
    (device,) = raw.payloads("SetActiveDevice")
    assert device[:20].rstrip(b"\0") == b"PJ00900006511111-0"
    assert struct.unpack_from("<i", device, 56)[0] == 101


def test_unmatched_serial_prefix_lists_what_was_found():
    raw = FakeRaw(serials=("PJ001", "PJ002"))
    with pytest.raises(ArmUnavailable, match=r"'XX'.*PJ001.*PJ002"):
        KinovaSession(raw, semaphore_path="/nonexistent").handle("start", {"serial_prefix": "XX"})
    assert "SetActiveDevice" not in raw.names()
    assert raw.names()[-1] == "CloseAPI"


def test_foreign_semaphore_stops_before_init_api(tmp_path, monkeypatch):
    monkeypatch.setattr(worker, "semaphore_problem", lambda path: f"{path} belongs to root")
    raw = FakeRaw()
    with pytest.raises(ArmInitError, match="belongs to root"):
        KinovaSession(raw, semaphore_path=str(tmp_path / "sem")).handle("start")
    assert raw.names() == ["GetAPIVersion"]


def test_semaphore_problem_names_owner_and_mode(tmp_path):
    path = tmp_path / "sem.KinovaMutex"
    assert semaphore_problem(str(path)) is None  # absent: InitAPI creates it
    path.write_bytes(b"")
    path.chmod(0o644)
    assert semaphore_problem(str(path), access=lambda p, mode: True) is None
    problem = semaphore_problem(str(path), access=lambda p, mode: False)
    assert "mode 644" in problem and "owner uid" in problem and "666" in problem


def test_every_op_but_start_and_close_is_refused_before_init():
    raw = FakeRaw()
    session = KinovaSession(raw, semaphore_path="/nonexistent")
    for op, args in [("read_pose", {}), ("halt", {}), ("move_home", {}), ("quick_status", {}),
                     ("send_goal", {"pose": GOAL, "speeds": [0.1, 0.5], "replace": False})]:
        with pytest.raises(ArmInitError):
            session.handle(op, args)
    assert raw.calls == []


def test_close_leaves_the_arm_stopped_and_reports_failures():
    session, raw = started()
    raw.codes["StopControlAPI"] = [1015]
    failures = session.handle("close")
    assert raw.names() == ["EraseAllTrajectories", "StopControlAPI", "CloseAPI"]
    assert len(failures) == 1 and "1015" in failures[0]
    raw.calls.clear()
    assert session.handle("close") == []
    assert raw.calls == []  # nothing left to close


def test_unknown_op_is_a_bug():
    session, _ = started()
    with pytest.raises(ValueError, match="unknown worker op"):
        session.handle("format_disk")


# --- commands -------------------------------------------------------------------------------------------------


def test_goal_is_an_advance_trajectory_with_limitations():
    session, raw = started()
    session.handle("send_goal", {"pose": GOAL, "speeds": [0.08, 0.7], "replace": False})
    assert raw.names() == ["SetCartesianControl", "SendAdvanceTrajectory"]
    fields = point_fields(raw.payloads("SendAdvanceTrajectory")[0])
    assert fields["Type"] == 1 and fields["Delay"] == 0.0
    assert fields["Cartesian"] == f32(GOAL)
    assert fields["Actuators"] == (0.0,) * 7
    assert fields["HandMode"] == 0 and fields["Fingers"] == (0.0, 0.0, 0.0)
    assert fields["LimitationsActive"] == 1 and fields["SynchroType"] == 0
    assert fields["Limitations"][:2] == f32([0.08, 0.7]) and fields["Limitations"][2:] == (0.0,) * 7


def test_replacing_a_goal_erases_the_fifo_first_and_resend_sends_only_the_point():
    session, raw = started()
    session.handle("send_goal", {"pose": GOAL, "speeds": [0.08, 0.7], "replace": True})
    session.handle("resend_goal", {"pose": GOAL, "speeds": [0.08, 0.7]})
    assert raw.names() == ["EraseAllTrajectories", "SetCartesianControl", "SendAdvanceTrajectory", "SendAdvanceTrajectory"]
    first, again = raw.payloads("SendAdvanceTrajectory")
    assert first == again


@pytest.mark.parametrize("pose, speeds", [
    (GOAL, [0.3, 0.5]), (GOAL, [0.02, 0.5]), (GOAL, [0.1, 1.2]), (GOAL, [0.1, float("nan")]),
    ([0.3, float("nan"), 0.4, 0, 0, 0], [0.1, 0.5]), ([0.3, 0.4], [0.1, 0.5]),
])
def test_bad_goal_never_reaches_the_library(pose, speeds):
    session, raw = started()
    with pytest.raises(ValueError):
        session.handle("send_goal", {"pose": pose, "speeds": speeds, "replace": False})
    assert raw.calls == []


def test_fingers_keep_the_commanded_cartesian_pose():
    session, raw = started()
    raw.command = [0.1, 0.2, 0.3, 0.5, -0.5, 1.0]
    session.handle("set_fingers", {"fingers": [6800.0, 3400.0, 0.0]})
    assert raw.names() == ["GetControlType", "EraseAllTrajectories", "GetCartesianCommand", "SendBasicTrajectory"]
    fields = point_fields(raw.payloads("SendBasicTrajectory")[0])
    assert fields["Type"] == 1 and fields["HandMode"] == 1
    assert fields["Cartesian"] == f32(raw.command)
    assert fields["Fingers"] == (6800.0, 3400.0, 0.0)


def test_fingers_in_angular_control_keep_the_commanded_joints():
    session, raw = started(control_type=1)
    session.handle("set_fingers", {"fingers": [0.0, 0.0, 0.0]})
    assert raw.names() == ["GetControlType", "EraseAllTrajectories", "GetAngularCommand", "SendBasicTrajectory"]
    fields = point_fields(raw.payloads("SendBasicTrajectory")[0])
    assert fields["Type"] == 2 and fields["HandMode"] == 1
    assert fields["Actuators"] == f32([275.3, 167.6, 57.4, 240.8, 82.8, 75.8, 0.0])


def test_fingers_out_of_range_are_refused():
    session, raw = started()
    with pytest.raises(ValueError, match="outside"):
        session.handle("set_fingers", {"fingers": [7000.0, 0.0, 0.0]})
    assert raw.calls == []


def test_init_fingers_returns_to_cartesian_control_and_halt_is_stop_erase_start():
    session, raw = started()
    session.handle("init_fingers")
    session.handle("halt")
    assert raw.names() == ["InitFingers", "SetCartesianControl", "StopControlAPI", "EraseAllTrajectories",
                           "StartControlAPI"]


def test_move_home_checks_liveness_stops_settles_and_homes():
    session, raw = started()
    session.handle("move_home", {"settle_s": 0.0})
    assert raw.names() == ["GetQuickStatus", "StopControlAPI", "EraseAllTrajectories", "StartControlAPI", "MoveHome"]
    raw.calls.clear()
    raw.codes["GetQuickStatus"] = [1015]
    with pytest.raises(ArmUnavailable):
        session.handle("move_home", {"settle_s": 0.0})
    assert raw.names() == ["GetQuickStatus"]
    with pytest.raises(ValueError, match="settle_s"):
        session.handle("move_home", {"settle_s": float("nan")})


def test_read_pose_returns_pose_and_fingers():
    session, raw = started()
    raw.pose = [0.5, 0.25, 0.125, 0.5, 1.0, -1.5]
    raw.fingers = [10.0, 20.0, 30.0]
    reading = session.handle("read_pose")
    assert reading == {"pose": list(f32(raw.pose)), "fingers": [10.0, 20.0, 30.0]}
    assert raw.names() == ["GetCartesianPosition"]


def test_ethernet_start_uses_init_ethernet_api_with_network_order_addresses():
    raw = FakeRaw()
    settings = {"local_ip": "10.0.0.2", "subnet_mask": "255.255.0.0", "robot_ip": "10.0.0.11",
                "local_cmd_port": 25000, "local_broadcast_port": 25025, "robot_port": 55000, "rx_timeout_ms": 500}
    KinovaSession(raw, family="ethernet", semaphore_path="/nonexistent").handle("start", {"ethernet": settings})
    assert raw.names()[:2] == ["GetAPIVersion", "InitEthernetAPI"]
    config = raw.payloads("InitEthernetAPI")[0]
    assert config[0:4] == bytes([10, 0, 0, 2]) and config[16:20] == bytes([10, 0, 0, 11])
    assert struct.unpack_from("<Q", config, 32)[0] == 500


# --- fault specification and wire format -----------------------------------------------------------------------


def test_fault_spec_parsing():
    assert FaultSpec.parse("segfault:InitAPI") == FaultSpec("segfault", "InitAPI", 1)
    assert FaultSpec.parse("hang:GetCartesianPosition:3") == FaultSpec("hang", "GetCartesianPosition", 3)
    for bad in ("explode:InitAPI", "segfault", "segfault::2", "hang:MoveHome:0", "hang:MoveHome:x"):
        with pytest.raises(ValueError):
            FaultSpec.parse(bad)


def test_frames_round_trip_in_any_chunking():
    rng = np.random.default_rng(3)
    messages = [{"id": i, "op": "send_goal", "args": {"pose": rng.normal(size=6).tolist()}} for i in range(20)]
    stream = b"".join(encode_frame(m) for m in messages)
    decoder, decoded, i = FrameDecoder(), [], 0
    while i < len(stream):
        n = int(rng.integers(1, 40))
        decoded += decoder.feed(stream[i:i + n])
        i += n
    assert decoded == messages


@pytest.mark.parametrize("data, message", [
    (struct.pack(">I", 1 << 30), "announces"),
    (struct.pack(">I", 1) + b"\xc1", "not msgpack"),
    (struct.pack(">I", 3) + msgpack.packb([1, 2]), "not a map"),
])
def test_corrupt_frames_are_refused(data, message):
    with pytest.raises(FrameError, match=message):
        FrameDecoder().feed(data)


@pytest.mark.parametrize("error", [
    ArmUnavailable("no arm", code=1015, function="InitAPI"),
    ArmInitError("comm layer", code=2002, function="InitAPI"),
    ArmOperationError("nack", code=9999, function="SendAdvanceTrajectory"),
    ArmTimeout("slow"),
])
def test_errors_cross_the_wire_with_type_code_and_function(error):
    wire = msgpack.unpackb(msgpack.packb(error_to_wire(error)), raw=False)
    back = error_from_wire(wire, op="start")
    assert type(back) is type(error)
    assert (str(back), back.code, back.function) == (str(error), error.code, error.function)


def test_a_worker_bug_becomes_an_operation_error_naming_the_op():
    back = error_from_wire(error_to_wire(KeyError("pose")), op="send_goal")
    assert type(back) is ArmOperationError
    assert "send_goal" in str(back) and "KeyError" in str(back)
