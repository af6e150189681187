"""Eye-process plugin: the thesis's eye openness ("shade") per eye frame, published on the IPC for the world plugin.

A ``PupilDetectorPlugin`` (Pupil runs those in each eye process, on ``frame.gray`` without copying) with ``order``
0.12, after the built-in 2D detector (0.100) and pye3d (0.101), so ``previous_detection_results`` holds their
results for this frame. The openness is measured around the 2D pupil centre (``ellipse.center``, column/row of
the **raw** image — eye0's upside-down picture is flipped for display only, so nothing is flipped here); while the
2D detector reports confidence 0 (a closing lid) the last good centre is held (``EyeOpenness``).

``detect()`` returns a msgpack-native dict on topic ``gazerobot.eye_openness.<eye id>`` (``pupil_datums``):
never ``pupil…`` (the gaze mappers would take it for pupil data), never ``None``, and it never raises — either
kills the eye process. The openness parameters come from the world plugin's blink profile
(notification ``gazerobot.openness_params``) and are kept in the eye process's session.

Pupil adds runtime detectors to the eye processes with no arguments, so ``__init__(g_pool)`` needs nothing else.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, fields

from pupil_detector_plugins.detector_base_plugin import PupilDetectorPlugin
from pyglui import ui

from pupil_plugin.core.eye_events import pupil_sample_from_pupil
from pupil_plugin.core.eye_openness import EyeOpenness, NoOpenness, OpennessParams
from pupil_plugin.pupil_datums import openness_ipc_datum

__all__ = ["Gaze_Robot_Eye_Openness", "OpennessProperties"]

logger = logging.getLogger(__name__)

_OPENNESS_PARAMS_SUBJECT = "gazerobot.openness_params"  # capture_plugin.OPENNESS_PARAMS_SUBJECT


def _params_from(values) -> OpennessParams:
    """Strict: a mapping of ``OpennessParams`` fields (others refused); raises ``ValueError`` / ``TypeError``."""
    if not isinstance(values, dict):
        raise TypeError(f"openness parameters must be a dict, got {type(values).__name__}")
    unknown = set(values) - {f.name for f in fields(OpennessParams)}
    if unknown:
        raise ValueError(f"unknown openness parameters {sorted(unknown)}")
    return OpennessParams(**values)


class OpennessProperties:
    """What Pupil's ``pupil_detector.*_properties`` notifications read and write: the openness parameters."""

    def __init__(self, plugin: "Gaze_Robot_Eye_Openness"):
        self._plugin = plugin

    def get_properties(self) -> dict:
        return asdict(self._plugin.params)

    def update_properties(self, values) -> None:
        self._plugin.set_params(_params_from({**asdict(self._plugin.params), **values}))


class Gaze_Robot_Eye_Openness(PupilDetectorPlugin):
    """Eye openness on every eye frame; see the module docstring."""

    label = "Gaze Robot eye openness"
    pupil_detection_identifier = "gazerobot_openness"
    pupil_detection_method = "gazerobot openness"  # neither "2d" nor "3d": no gazer or blink detector takes it
    order = 0.12
    icon_chr = "O"

    @classmethod
    def parse_pretty_class_name(cls) -> str:
        return "Gaze Robot eye openness"

    def __init__(self, g_pool, openness_params=None):
        super().__init__(g_pool)
        self.eye_id = int(getattr(g_pool, "eye_id", 0))
        self.params = OpennessParams()
        self._problem = ""
        if openness_params is not None:
            try:
                self.params = _params_from(openness_params)
            except (TypeError, ValueError) as exc:
                self._problem = f"saved openness parameters ignored: {exc}"
                logger.warning("eye%d openness: %s", self.eye_id, self._problem)
        self._meter = EyeOpenness(self.params, eye_id=self.eye_id if self.eye_id in (0, 1) else 0)
        self._properties = OpennessProperties(self)
        self._last = "no frame yet"
        self._info = None
        self._faults = 0

    @property
    def pupil_detector(self) -> OpennessProperties:
        return self._properties

    def set_params(self, params: OpennessParams) -> None:
        self.params = params
        self._meter = EyeOpenness(params, eye_id=self._meter.eye_id)

    def get_init_dict(self):
        return {"openness_params": asdict(self.params)}

    def init_ui(self):
        try:
            super().init_ui()
            self.menu.label = "Gaze Robot eye openness"
            self.menu.append(ui.Info_Text("Eye openness around the 2D pupil centre, for the world plugin's blink "
                                          "detection. Parameters come from its blink profile."))
            self._info = ui.Info_Text(self._last)
            self.menu.append(self._info)
        except Exception as exc:
            logger.error("eye%d openness: building the menu failed: %s", self.eye_id, exc)

    def deinit_ui(self):
        try:
            super().deinit_ui()
        except Exception as exc:
            logger.error("eye%d openness: removing the menu failed: %s", self.eye_id, exc)
        self._info = None

    def on_notify(self, notification):
        try:
            if notification.get("subject") == _OPENNESS_PARAMS_SUBJECT:
                try:
                    self.set_params(_params_from(notification.get("params")))
                    self._problem = ""
                except (TypeError, ValueError) as exc:
                    self._problem = f"openness parameters refused: {exc}"
                    logger.error("eye%d openness: %s", self.eye_id, self._problem)
                return
            super().on_notify(notification)
        except Exception as exc:
            logger.error("eye%d openness: notification %r failed: %s", self.eye_id, notification.get("subject"), exc)

    def detect(self, frame, **kwargs):
        t = getattr(frame, "timestamp", math.nan)
        try:
            result = self._detect(frame, kwargs.get("previous_detection_results") or [])
        except Exception as exc:  # never let it out: an exception here kills the eye process
            self._faults += 1
            if self._faults == 1 or self._faults % 1000 == 0:
                logger.error("eye%d openness failed (%d times): %s: %s", self.eye_id, self._faults,
                             type(exc).__name__, exc)
            result = NoOpenness(0.0, self._meter.eye_id, f"openness failed: {type(exc).__name__}: {exc}")
        self._last = (f"openness {result.openness:.2f}" + (" (closed)" if result.is_closed else "")
                      if result else result.reason)
        if self._info is not None:
            self._info.text = f"eye{self.eye_id}: {self._last}" + (f" — {self._problem}" if self._problem else "")
        return openness_ipc_datum(result, eye_id=self._meter.eye_id, t_pupil_s=t)

    def _detect(self, frame, previous):
        t = float(frame.timestamp)
        detection = _pupil_2d(previous, self._meter.eye_id)
        if detection is None:
            return self._meter.update(frame.gray, (math.nan, math.nan), 0.0, t)
        return self._meter.update(frame.gray, detection.centre_px, detection.confidence, t,
                                  axes_px=detection.axes_px)


def _pupil_2d(previous, eye_id: int):
    """This frame's 2D pupil result (pye3d's if there is no 2D one), typed; None when neither is usable."""
    samples = [s for s in map(pupil_sample_from_pupil, previous) if s and s.eye_id == eye_id]
    for s in samples:
        if "2d" in s.topic:
            return s
    return samples[0] if samples else None
