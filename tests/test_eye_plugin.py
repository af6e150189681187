"""The eye-process openness detector in the harness's eye loop, on the simulator's eye video."""

from __future__ import annotations

import numpy as np
import pytest

import pupil_host
from pupil_host import EyeHost, SimulatedSession, eye_frame

pupil_host.install()

from pupil_plugin import pupil_datums as datums  # noqa: E402
from pupil_plugin.core.eye_openness import OpennessParams  # noqa: E402
from pupil_plugin.eye_plugin import Gaze_Robot_Eye_Openness  # noqa: E402


@pytest.fixture(scope="module")
def session():
    return SimulatedSession(seed=3, duration_s=4.0, blink_at_s=2.0)


@pytest.fixture
def eye(tmp_path):
    host = EyeHost(tmp_path, 0)
    yield host
    host.close()


def run(host, session, frames):
    results = {}
    for i in frames:
        out = host.step(eye_frame(session.eye_t[i], session.eye_image(i), i), [session.pupil_2d[i], session.pupil_3d[i]])
        results[i] = [r for r in out if r["topic"].startswith(datums.OPENNESS_IPC_PREFIX)]
    return results


def test_openness_drops_during_the_blink_and_is_published_on_its_own_topic(eye, session):
    detector = eye.add(Gaze_Robot_Eye_Openness)  # Pupil adds runtime detectors with no arguments
    results = run(eye, session, range(len(session.eye_t)))
    assert all(len(r) == 1 for r in results.values())
    flat = {i: r[0] for i, r in results.items()}
    assert all(d["topic"] == "gazerobot.eye_openness.0" and pupil_host.is_msgpack_native(d) for d in flat.values())
    closed = [i for i, c in enumerate(session.closure) if c > 0.95]
    open_ = [i for i, c in enumerate(session.closure) if c == 0 and i > 60]
    assert closed and all(flat[i]["valid"] and flat[i]["openness"] < 0.5 for i in closed[len(closed) // 3:])
    assert np.mean([flat[i]["openness"] for i in open_]) > 0.9
    assert detector.order > 0.101 and "2d" not in detector.pupil_detection_method \
        and "3d" not in detector.pupil_detection_method


def test_confidence_zero_holds_the_last_centre_and_eye0_is_not_flipped(eye, session):
    eye.add(Gaze_Robot_Eye_Openness)
    first = run(eye, session, [0])[0][0]
    assert first["centre_px"] == pytest.approx(session.pupil_2d[0]["ellipse"]["center"])  # raw image coordinates
    lost = dict(session.pupil_2d[1], confidence=0.0, ellipse={"center": [0.0, 0.0], "axes": [0, 0], "angle": 0})
    out = eye.step(eye_frame(session.eye_t[1], session.eye_image(1), 1), [lost])
    sample = datums.openness_from_datum(out[-1])
    assert sample and sample.centre_held and sample.centre_px == pytest.approx(first["centre_px"])


class Odd:
    """Something that is not a frame at all."""


@pytest.mark.parametrize("frame, previous", [
    (eye_frame(1.0, np.zeros((192, 192), np.uint8)), [None, 3, {"topic": "pupil.0.2d"}]),
    (eye_frame(float("nan"), np.zeros((192, 192), np.uint8)), []),
    (pupil_host.Frame(1.0, np.zeros((192, 192, 3), np.float32)), []),
    (Odd(), "not a list"),
])
def test_garbage_never_raises_and_never_returns_none(eye, frame, previous):
    detector = eye.add(Gaze_Robot_Eye_Openness)
    result = detector.detect(frame, previous_detection_results=previous)
    assert result["topic"] == "gazerobot.eye_openness.0" and result["valid"] is False and result["reason"]
    assert pupil_host.is_msgpack_native(result)


def test_a_frame_through_the_eye_loop_always_gives_one_result(eye):
    eye.add(Gaze_Robot_Eye_Openness)
    out = eye.step(pupil_host.Frame(2.0, np.zeros((192, 192, 3), np.float32)), [])
    assert len(out) == 1 and out[0]["valid"] is False


def test_properties_notifications_and_switching_off(eye, session):
    detector = eye.add(Gaze_Robot_Eye_Openness)
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.broadcast_properties"})
    eye.step()
    props = [n for n in eye.notifications if n["subject"].startswith("pupil_detector.properties.0.")]
    assert props and props[0]["values"]["shade_threshold"] == OpennessParams().shade_threshold
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.set_properties", "values": {"shade_threshold": 0.3},
                               "detector_plugin_class_name": "Gaze_Robot_Eye_Openness"})
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.set_properties", "values": {"shade_threshold": "high"},
                               "detector_plugin_class_name": "Gaze_Robot_Eye_Openness"})
    eye.g_pool.ipc_pub.notify({"subject": "gazerobot.openness_params", "params": {"nonsense": 1}})
    eye.step()
    assert detector.params.shade_threshold == 0.3
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.set_enabled", "value": False})
    out = run(eye, session, [0])[0]
    assert out == []  # Pupil's switch turns every detector off
    assert Gaze_Robot_Eye_Openness(eye.g_pool, openness_params={"bogus": 1}).params == OpennessParams()
    saved = eye.close()
    assert saved == [["Gaze_Robot_Eye_Openness", {"openness_params": detector.get_init_dict()["openness_params"]}]]
