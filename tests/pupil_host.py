"""A stand-in for Pupil Capture / Player 3.6, enough to run our plugins in tests without Pupil.

``install()`` puts stand-ins of the Pupil modules our plugins import into ``sys.modules`` — ``plugin``,
``pyglui`` (``ui``, ``cygl.utils``), ``pupil_detector_plugins.detector_base_plugin``, ``video_capture``
(``base_backend``), ``camera_models`` and ``zmq_tools`` — written from the real modules' signatures and
behaviour (pupil-labs/pupil v3.6, pyglui 1.31), not copied. Where Pupil is strict, the stand-ins are as strict:

- ``Plugin_List.add`` builds ``cls(g_pool, **args)``, calls ``init_ui`` in Capture/Player/eye processes, honours
  ``uniqueness`` and ``is_available_within_context``; an exception anywhere propagates (in Pupil it kills the
  process, here it fails the test);
- the world loop (:meth:`CaptureHost.step`) deletes ``pupil``, ``gaze``, ``frame``, ``depth_frame``, ``dt`` and
  then asserts every other ``events`` key is a list or tuple whose elements are dicts with ``topic`` that
  msgpack can pack; while recording, each becomes ``<key>.pldata`` through our own ``PldataWriter`` (which also
  refuses numpy values and missing timestamps, as Capture's Recorder would choke on them);
- the eye loop (:meth:`EyeHost.step`) sends every ``detect()`` result with the same checks (``None`` or a dict
  without topic would kill the eye process);
- pyglui's ``Switch`` hands its setter the C ints 1/0; ``Slider`` keeps float32 limits and step, snaps typed
  and dragged values like pyglui and refuses a non-number value; ``Selector`` refuses a value outside its
  selection, ``Growing_Menu`` anything that is not a UI element;
- ``PupilDetectorPlugin.enabled``'s setter walks ``self.menu``; ``pupil_detector.set_properties`` without
  ``detector_plugin_class_name`` is logged as malformed and ignored;
- Player's ``Bisector`` and ``enclosing_window`` (``player_methods``) for ``g_pool.gaze_positions`` and the gaze
  producer's per-frame window.

The IPC backbone is real ZMQ on loopback: an XPUB socket at ``g_pool.ipc_sub_url`` (what plugins subscribe to
with ``zmq_tools.Msg_Receiver``); eye hosts publish their results through it to the world host's plugins.
"""

from __future__ import annotations

import enum
import importlib
import logging
import os
import sys
import time
import types
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import zmq

log = logging.getLogger("pupil_host")

PUPIL_VERSION = "3.6.14"
#: Every draw call made through the pyglui.cygl.utils stand-in: (function name, args, kwargs).
DRAWN: list[tuple[str, tuple, dict]] = []


# ============================================================================================= pyglui ====


class UI_element:
    _read_only = False

    @property
    def read_only(self):
        return self._read_only

    @read_only.setter
    def read_only(self, value):
        self._read_only = bool(value)


class _Synced(UI_element):
    """pyglui's Synced_Value semantics: a getter, or the attribute of a dict / object."""

    def __init__(self, attribute_name, attribute_context=None, *, label=None, setter=None, getter=None):
        if attribute_context is None and getter is None:
            raise AssertionError("pyglui: an element needs an attribute context or a getter")
        self.attribute_name = attribute_name
        self.attribute_context = attribute_context
        self.getter, self.setter = getter, setter
        self.label = label or attribute_name
        self.value  # pyglui syncs once at construction: a missing attribute fails here

    @property
    def value(self):
        if self.getter is not None:
            return self.getter()
        if isinstance(self.attribute_context, dict):
            return self.attribute_context[self.attribute_name]
        return getattr(self.attribute_context, self.attribute_name)

    def set(self, value):
        """What a user's edit does."""
        if self.read_only:
            raise AssertionError(f"pyglui: {self.label!r} is read only")
        if self.setter is not None:
            self.setter(value)
        elif isinstance(self.attribute_context, dict):
            self.attribute_context[self.attribute_name] = value
        else:
            setattr(self.attribute_context, self.attribute_name, value)


class Switch(_Synced):
    """pyglui keeps ``on_val``/``off_val`` as C ints (``cdef int on_val,off_val``): a click calls the setter with
    the Python int 1 or 0 (for the default True/False), never a bool."""

    def __init__(self, attribute_name, attribute_context=None, label=None, on_val=True, off_val=False, setter=None,
                 getter=None):
        super().__init__(attribute_name, attribute_context, label=label, setter=setter, getter=getter)
        self.on_val, self.off_val = int(on_val), int(off_val)

    def set(self, value):
        """Switch to the state ``value`` stands for (on if it equals ``on_val``), as a click into it does."""
        super().set(self.on_val if value == self.on_val else self.off_val)

    def click(self):
        """What a click does: on -> off_val, off -> on_val (pyglui compares the synced value with both)."""
        if self.value == self.on_val:
            super().set(self.off_val)
        elif self.value == self.off_val:
            super().set(self.on_val)


class Slider(_Synced):
    """pyglui's Slider: ``minimum``, ``maximum``, ``step`` are C floats (float32; the maximum rounded down to a
    whole number of steps), and values are snapped in double precision from those float32 limits."""

    def __init__(self, attribute_name, attribute_context=None, label=None, min=0, max=100, step=1, setter=None,
                 getter=None):
        super().__init__(attribute_name, attribute_context, label=label, setter=setter, getter=getter)
        self.step = float(np.float32(abs(step)))
        self.minimum = float(np.float32(min))
        top = ((max - min + 0.0000001) // self.step) * self.step + min if self.step else max
        self.maximum = float(np.float32(top))
        if not isinstance(self.value, (float, int)):
            raise Exception(f"Slider values should be float or int type. {self.value!r} is of type "
                            f"{type(self.value)}")
        self.data_type = type(self.value)

    def _snap(self, value: float) -> float:
        """pyglui's ``step()`` (helpers.pxi): round to the nearest step counted from the minimum."""
        if self.step:
            value -= self.minimum
            rest = value % self.step
            value = value - rest if rest < self.step / 2.0 else value + self.step - rest
            value += self.minimum
        return value

    def set(self, value):
        """What typing ``value`` into the slider's field does: ``data_type(step(clamp(value)))``."""
        super().set(self.data_type(self._snap(_clamp(value, self.minimum, self.maximum))))

    def drag_to(self, fraction: float):
        """What dragging the handle to ``fraction`` (0 = left end, 1 = right end) of the track does."""
        value = _clamp(self.minimum + (self.maximum - self.minimum) * fraction, self.minimum, self.maximum)
        super().set(int(self._snap(value)) if isinstance(self.value, int) else self._snap(value))


def _clamp(value, low, high):
    return low if value < low else high if value > high else value


class Text_Input(_Synced):
    def __init__(self, attribute_name, attribute_context=None, label=None, setter=None, getter=None):
        super().__init__(attribute_name, attribute_context, label=label, setter=setter, getter=getter)
        self.data_type = type(self.value)

    def set(self, value):
        super().set(self.data_type(value))  # pyglui converts typed text to the value's type


class Selector(_Synced):
    def __init__(self, attribute_name, attribute_context=None, selection=(), labels=None, label=None, setter=None,
                 getter=None, selection_getter=None):
        self._selection = list(selection)
        self._labels = labels
        self.selection_getter = selection_getter or (
            lambda: (self._selection, self._labels or [str(s) for s in self._selection]))
        super().__init__(attribute_name, attribute_context, label=label, setter=setter, getter=getter)
        self._check(self.value)

    def _check(self, value):
        selection, _labels = self.selection_getter()
        if value not in list(selection):
            raise ValueError(f"Synced value '{value}' is not part of selection.")

    @property
    def selection(self):
        return list(self.selection_getter()[0])

    def set(self, value):
        super().set(value)
        self._check(self.value)


class Button(UI_element):
    def __init__(self, label, function, outer_label=""):
        self.label, self.function, self.outer_label = label, function, outer_label

    def press(self):
        if self.read_only:
            raise AssertionError(f"pyglui: button {self.label!r} is read only")
        self.function()


class Info_Text(UI_element):
    def __init__(self, text):
        if not isinstance(text, str):
            raise TypeError(f"Info_Text needs a str, got {type(text).__name__}")
        self._text = text

    @property
    def text(self):
        return self._text

    @text.setter
    def text(self, value):
        if not isinstance(value, str):
            raise TypeError(f"Info_Text.text needs a str, got {type(value).__name__}")
        self._text = value


class Separator(UI_element):
    pass


class Icon(UI_element):
    def __init__(self, attribute_name, attribute_context=None, label=None, setter=None, getter=None, **kwargs):
        self.attribute_name, self.attribute_context, self.label, self.setter = (attribute_name, attribute_context,
                                                                                label, setter)
        self.order, self.tooltip = 0.5, ""


class _Menu(UI_element):
    def __init__(self, label, pos=(0, 0), size=(0, 0), header_pos="top"):
        self.label, self.elements, self.collapsed = label, [], False

    def _check(self, obj):
        if not isinstance(obj, UI_element):
            raise Exception(f"Can only append UI elements, not: '{obj}'")

    def append(self, obj):
        self._check(obj)
        self.elements.append(obj)

    def insert(self, idx, obj):
        self._check(obj)
        self.elements.insert(idx, obj)

    def extend(self, objs):
        for obj in objs:
            self._check(obj)
        self.elements.extend(objs)

    def remove(self, obj):
        del self.elements[self.elements.index(obj)]

    def __len__(self):
        return len(self.elements)

    def __getitem__(self, x):
        return self.elements[x]

    def __delitem__(self, x):
        del self.elements[x]

    def __contains__(self, obj):
        return obj in self.elements

    def __iter__(self):
        return iter(self.elements)

    def walk(self):
        """Every element, nested menus included."""
        for e in self.elements:
            yield e
            if isinstance(e, _Menu):
                yield from e.walk()


class Growing_Menu(_Menu):
    pass


class Scrolling_Menu(_Menu):
    pass


class RGBA:
    def __init__(self, r=1.0, g=1.0, b=1.0, a=1.0):
        self.r, self.g, self.b, self.a = r, g, b, a


def _recorder(name):
    def draw(*args, **kwargs):
        DRAWN.append((name, args, kwargs))
    draw.__name__ = name
    return draw


# ============================================================================================= plugin =====


class Plugin:
    uniqueness = "by_class"
    order = 0.5
    alive = True
    icon_font = "roboto"
    icon_chr = "?"
    icon_pos_delta = (0, 0)
    icon_size_delta = 0
    icon_line_height = 1.0

    def __init__(self, g_pool):
        self.g_pool = g_pool

    def init_ui(self):
        pass

    def recent_events(self, events):
        pass

    def gl_display(self):
        pass

    def on_click(self, pos, button, action):
        return False

    def on_pos(self, pos):
        pass

    def on_key(self, key, scancode, action, mods):
        return False

    def on_char(self, character):
        return False

    def on_drop(self, paths):
        return False

    def on_window_resize(self, window, w, h):
        pass

    def on_notify(self, notification):
        pass

    def get_init_dict(self):
        return {}

    def deinit_ui(self):
        pass

    def cleanup(self):
        pass

    def notify_all(self, notification):
        self.g_pool.ipc_pub.notify(notification)

    @property
    def this_class(self):
        return self.__class__

    @property
    def class_name(self):
        return self.__class__.__name__

    @classmethod
    def base_class(cls):
        return cls.__bases__[-1]

    @classmethod
    def base_class_name(cls):
        return cls.base_class().__name__

    @property
    def pretty_class_name(self):
        return self.__class__.parse_pretty_class_name()

    @classmethod
    def parse_pretty_class_name(cls) -> str:
        return cls.__name__.replace("_", " ")

    @classmethod
    def is_available_within_context(cls, g_pool) -> bool:
        return True

    def add_menu(self):
        def toggle_menu(collapsed):
            self.g_pool.menubar.collapsed = collapsed
            for m in self.g_pool.menubar.elements:
                m.collapsed = True
            self.menu.collapsed = collapsed

        def close():
            toggle_menu(True)
            self.alive = False

        self.menu = Growing_Menu("Unnamed Menu", header_pos="headline")
        if self.uniqueness == "not_unique":
            self.menu.append(Button("Close", close))
        self.menu_icon = Icon("collapsed", self.menu, label=self.icon_chr, setter=toggle_menu)
        self.menu_icon.tooltip = self.pretty_class_name
        self.g_pool.menubar.append(self.menu)
        self.g_pool.iconbar.append(self.menu_icon)
        toggle_menu(False)

    def remove_menu(self):
        if not self.menu.collapsed:
            self.g_pool.menubar.collapsed = True
        self.g_pool.menubar.remove(self.menu)
        self.g_pool.iconbar.remove(self.menu_icon)
        self.menu = None
        self.menu_icon = None

    @property
    def ui_available(self):
        return getattr(self, "menu", None) is not None


class System_Plugin_Base(Plugin):
    pass


class Plugin_List:
    def __init__(self, g_pool, plugin_initializers=()):
        self._plugins = []
        self.g_pool = g_pool
        g_pool.plugins = self
        for name, args in plugin_initializers:
            self.add(g_pool.plugin_by_name[name], args)

    def __iter__(self):
        yield from list(self._plugins)

    def add(self, new_plugin_cls, args={}):
        if not new_plugin_cls.is_available_within_context(self.g_pool):
            return None
        for old in list(self._plugins):
            same_base = (new_plugin_cls.uniqueness == "by_base_class"
                         and old.base_class() == new_plugin_cls.base_class())
            same_class = new_plugin_cls.uniqueness == "by_class" and old.this_class == new_plugin_cls
            if same_base or same_class:
                old.alive = False
                self.clean()
        instance = new_plugin_cls(self.g_pool, **args)
        if not instance.alive:
            log.warning("Plugin %s failed to initialize", new_plugin_cls.__name__)
            return None
        self._plugins.append(instance)
        self._plugins.sort(key=lambda p: p.order)
        if self.g_pool.app in ("capture", "player") or "eye" in self.g_pool.process:
            instance.init_ui()
        return instance

    def clean(self):
        for p in self._plugins[::-1]:
            if not p.alive:
                if self.g_pool.app in ("capture", "player") or self.g_pool.process in ("eye0", "eye1"):
                    p.deinit_ui()
                p.cleanup()
                self._plugins.remove(p)

    def get_initializers(self):
        out = []
        for p in self._plugins:
            try:
                out.append((p.class_name, p.get_init_dict()))
            except NotImplementedError:
                pass
        return out


def import_runtime_plugins(plugin_dir):
    """Pupil's loader: the folder goes first on sys.path; every .py/.so/.dylib file and every folder is imported;
    Plugin subclasses found in the module's namespace are returned; failures are logged, not raised."""
    found = []
    if not os.path.isdir(plugin_dir):
        return found
    sys.path.insert(0, plugin_dir)
    plugin_module = sys.modules["plugin"]
    for d in os.listdir(plugin_dir):
        try:
            if os.path.isfile(os.path.join(plugin_dir, d)):
                d, ext = d.rsplit(".", 1)
                if ext not in ("py", "so", "dylib"):
                    continue
            module = importlib.import_module(d)
            for name in dir(module):
                member = getattr(module, name)
                if isinstance(member, type) and issubclass(member, plugin_module.Plugin) and \
                        member.__name__ != "Plugin":
                    found.append(member)
        except Exception as e:
            log.warning("Failed to load '%s'. Reason: '%s'", d, e)
    return found


# =============================================================================== pupil_detector_plugins ====

EVENT_KEY = "pupil_detection_results"


class DetectorPropertyProxy:
    def __init__(self, detector):
        self.__dict__["detector"] = detector

    def __getattr__(self, key):
        return self.detector.get_properties()[key]

    def __setattr__(self, key, value):
        self.detector.update_properties({key: value})


class PupilDetectorPlugin(Plugin):
    label = "Unnamed"
    pupil_detection_identifier = "unnamed"
    pupil_detection_method = "undefined"
    uniqueness = "by_class"
    order = 0.1

    @property
    def pupil_detector(self):
        return None

    def detect(self, frame, **kwargs):
        return None

    def create_pupil_datum(self, norm_pos, diameter, confidence, timestamp) -> dict:
        eye_id = self.g_pool.eye_id
        return {"id": eye_id, "topic": f"pupil.{eye_id}.{self.pupil_detection_identifier}",
                "method": self.pupil_detection_method, "norm_pos": norm_pos, "diameter": diameter,
                "confidence": confidence, "timestamp": timestamp}

    @property
    def enabled(self):
        return self._enabled

    @enabled.setter
    def enabled(self, is_on):
        self._enabled = is_on
        for elem in self.menu:  # Pupil walks the menu: a detector without one crashes here
            elem.read_only = not self.enabled

    def __init__(self, g_pool):
        super().__init__(g_pool)
        g_pool.pupil_detector = self
        self._recent_detection_result = None
        self._enabled = True

    def init_ui(self):
        self.add_menu()

    def deinit_ui(self):
        self.remove_menu()

    def recent_events(self, event):
        frame = event.get("frame", None)
        if not frame or not self.enabled:
            self._recent_detection_result = None
            return
        previous = event.get(EVENT_KEY, [])
        result = self.detect(frame=frame, previous_detection_results=previous)
        event[EVENT_KEY] = previous + [result]
        self._recent_detection_result = result

    def on_notify(self, notification):
        subject = notification["subject"]
        if not subject.startswith("pupil_detector."):
            return
        action = subject.split(".", 1)[1]
        if "eye_id" in notification and notification["eye_id"] != self.g_pool.eye_id:
            return
        name = notification.get("detector_plugin_class_name", type(self).__name__)
        if name != type(self).__name__:
            return
        if action == "set_enabled" and isinstance(notification.get("value"), bool):
            self.enabled = notification["value"]
        elif action == "set_properties":
            # Unlike the other actions (a missing class name matches every detector), set_properties needs it.
            if "detector_plugin_class_name" not in notification:
                log.error("Malformed notification: missing 'detector_plugin_class_name' key")
            elif not isinstance(notification.get("values"), dict):
                log.error("Invalid value: %s", notification.get("values"))
            else:
                try:
                    self.pupil_detector.update_properties(notification["values"])
                except (ValueError, TypeError):
                    log.error("Invalid value: %s", notification["values"])
        elif action == "broadcast_properties":
            self.notify_all({"subject": f"pupil_detector.properties.{self.g_pool.eye_id}.{type(self).__name__}",
                             "values": self.pupil_detector.get_properties()})


# ============================================================================================ video_capture ==


class SourceMode(enum.IntEnum):
    AUTO = 1
    MANUAL = 2


class Base_Source(Plugin):
    uniqueness = "by_base_class"
    order = 0.0
    icon_chr = chr(0xE412)
    icon_font = "pupil_icons"

    @property
    def pretty_class_name(self):
        return "Video Source"

    def __init__(self, g_pool, *, source_mode=None, **kwargs):
        super().__init__(g_pool)
        self.g_pool.capture = self
        self._recent_frame = None
        self._intrinsics = None
        if not hasattr(self.g_pool, "source_mode"):
            self.g_pool.source_mode = source_mode or SourceMode.AUTO
        if not hasattr(self.g_pool, "source_managers"):
            self.g_pool.source_managers = []

    def init_ui(self):
        self.add_menu()
        self.menu.label = "Video Source"
        self.update_menu()

    def deinit_ui(self):
        self.remove_menu()

    def update_menu(self):
        del self.menu[:]
        self.menu.append(Info_Text("Select a camera"))
        source_settings = self.ui_elements()
        if source_settings:
            settings_menu = Growing_Menu("Settings")
            settings_menu.extend(source_settings)
            self.menu.append(settings_menu)

    def ui_elements(self):
        return []

    def recent_events(self, events):
        raise NotImplementedError()

    @property
    def name(self):
        raise NotImplementedError()

    def get_init_dict(self):
        return {"source_mode": self.g_pool.source_mode}

    @property
    def frame_size(self):
        raise NotImplementedError()

    @property
    def frame_rate(self):
        raise NotImplementedError()

    @property
    def jpeg_support(self):
        raise NotImplementedError()

    @property
    def online(self):
        return True

    @property
    def intrinsics(self):
        return self._intrinsics

    @intrinsics.setter
    def intrinsics(self, model):
        self._intrinsics = model


class Base_Manager(Plugin):
    order = -1

    def __init__(self, g_pool):
        super().__init__(g_pool)
        if not hasattr(g_pool, "source_managers"):
            g_pool.source_managers = []
        if self not in g_pool.source_managers:
            g_pool.source_managers.append(self)

    def get_devices(self):
        return []

    def get_cameras(self):
        return []

    def activate(self, key):
        pass


class SourceInfo:
    def __init__(self, label, manager, key):
        self.label, self.manager, self.key = label, manager, key

    def activate(self):
        self.manager.activate(self.key)


# ============================================================================================ camera_models ==


class Camera_Model:
    cam_type = "abstract"

    def __init__(self, name, resolution, K, D):
        self.name = name
        self.resolution = resolution
        self.K = np.array(K)
        self.D = np.array(D)

    @property
    def focal_length(self):
        return (self.K[0, 0] + self.K[1, 1]) / 2

    def save(self, directory, custom_name=None):
        from pupil_plugin.core.camera import CameraIntrinsics
        from pupil_plugin.recording.intrinsics import save_intrinsics

        width, height = self.resolution
        save_intrinsics(directory, custom_name or self.name,
                        CameraIntrinsics(int(width), int(height), self.K, np.asarray(self.D).reshape(-1)))


class Radial_Dist_Camera(Camera_Model):
    cam_type = "radial"


class Dummy_Camera(Radial_Dist_Camera):
    cam_type = "dummy"

    def __init__(self, name, resolution, K=None, D=None):
        if K is None:
            K = [[1000, 0, resolution[0] / 2.0], [0, 1000, resolution[1] / 2.0], [0, 0, 1]]
        if D is None:
            D = [[0.0, 0.0, 0.0, 0.0, 0.0]]
        super().__init__(name, resolution, K, D)


class Fisheye_Dist_Camera(Camera_Model):
    cam_type = "fisheye"


# ================================================================================================ zmq_tools ==


def _check_and_pack(payload) -> bytes:
    assert "topic" in payload, f"`topic` field required in {payload}"
    return msgpack.packb(payload, use_bin_type=True)


class Msg_Receiver:
    def __init__(self, ctx, url, topics=(), block_until_connected=True, hwm=None):
        assert type(topics) != str
        self.socket = zmq.Socket(ctx, zmq.SUB)
        if hwm is not None:
            self.socket.set_hwm(hwm)
        self.socket.connect(url)
        for t in topics:
            self.socket.subscribe(t)

    def recv(self):
        topic = self.socket.recv_string()
        frames = []
        while self.socket.get(zmq.RCVMORE):
            frames.append(self.socket.recv())
        payload = msgpack.loads(frames[0])
        if len(frames) > 1:
            payload["__raw_data__"] = frames[1:]
        return topic, payload

    @property
    def new_data(self):
        return bool(self.socket.get(zmq.EVENTS) & zmq.POLLIN)

    def __del__(self):
        try:
            self.socket.close(linger=0)
        except Exception:
            pass


class Msg_Streamer:
    """Records what is sent (``sent``); with a backbone also publishes it there."""

    def __init__(self, ctx=None, url=None, hwm=None, backbone=None):
        self.sent: list[dict] = []
        self.backbone = backbone

    def send(self, payload, deprecated=()):
        _check_and_pack(payload)
        self.sent.append(payload)
        if self.backbone is not None:
            self.backbone.publish(payload)


class Msg_Dispatcher(Msg_Streamer):
    def __init__(self, ctx=None, url=None, backbone=None, on_notify=None):
        super().__init__(backbone=backbone)
        self.notifications: list[dict] = []
        self._on_notify = on_notify

    def notify(self, notification):
        prefix = "remote_notify." if notification.get("remote_notify") else (
            "delayed_notify." if notification.get("delay", 0) else "notify.")
        notification["topic"] = prefix + notification["subject"]
        _check_and_pack(notification)
        self.notifications.append(notification)
        if self._on_notify is not None:
            self._on_notify(notification)


# ================================================================================================== install ==


def _module(name: str, **members) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(members)
    module.__file__ = f"<pupil_host stand-in for {name}>"
    return module


def install() -> None:
    """Put the Pupil stand-ins into ``sys.modules`` (idempotent)."""
    if getattr(sys.modules.get("plugin"), "__pupil_host__", False):
        return
    ui = _module("pyglui.ui", UI_element=UI_element, Switch=Switch, Slider=Slider, Text_Input=Text_Input,
                 Selector=Selector, Button=Button, Info_Text=Info_Text, Separator=Separator, Icon=Icon,
                 Growing_Menu=Growing_Menu, Scrolling_Menu=Scrolling_Menu)
    utils = _module("pyglui.cygl.utils", RGBA=RGBA, draw_points=_recorder("draw_points"),
                    draw_polyline=_recorder("draw_polyline"), draw_circle=_recorder("draw_circle"))
    cygl = _module("pyglui.cygl", utils=utils)
    pyglui = _module("pyglui", ui=ui, cygl=cygl, __version__="1.31.1")
    pyglui.__path__ = []
    cygl.__path__ = []
    plugin = _module("plugin", Plugin=Plugin, Plugin_List=Plugin_List, System_Plugin_Base=System_Plugin_Base,
                     import_runtime_plugins=import_runtime_plugins, __pupil_host__=True)
    base_plugin = _module("pupil_detector_plugins.detector_base_plugin", PupilDetectorPlugin=PupilDetectorPlugin,
                          DetectorPropertyProxy=DetectorPropertyProxy, EVENT_KEY=EVENT_KEY)
    detectors = _module("pupil_detector_plugins", detector_base_plugin=base_plugin, EVENT_KEY=EVENT_KEY,
                        PupilDetectorPlugin=PupilDetectorPlugin)
    detectors.__path__ = []
    backend = _module("video_capture.base_backend", Base_Source=Base_Source, Base_Manager=Base_Manager,
                      SourceInfo=SourceInfo, SourceMode=SourceMode)
    video_capture = _module("video_capture", base_backend=backend, Base_Source=Base_Source,
                            Base_Manager=Base_Manager)
    video_capture.__path__ = []
    camera_models = _module("camera_models", Camera_Model=Camera_Model, Radial_Dist_Camera=Radial_Dist_Camera,
                            Dummy_Camera=Dummy_Camera, Fisheye_Dist_Camera=Fisheye_Dist_Camera)
    zmq_tools = _module("zmq_tools", Msg_Receiver=Msg_Receiver, Msg_Streamer=Msg_Streamer,
                        Msg_Dispatcher=Msg_Dispatcher)
    for module in (ui, utils, cygl, pyglui, plugin, base_plugin, detectors, backend, video_capture, camera_models,
                   zmq_tools):
        sys.modules[module.__name__] = module


# ================================================================================================= hosts ====


class Backbone:
    """The IPC's subscriber side: an XPUB socket on loopback that plugins subscribe to."""

    def __init__(self):
        self.ctx = zmq.Context()
        self.xpub = self.ctx.socket(zmq.XPUB)
        port = self.xpub.bind_to_random_port("tcp://127.0.0.1")
        self.sub_url = f"tcp://127.0.0.1:{port}"
        self.subscriptions: set[bytes] = set()

    def publish(self, payload: dict) -> None:
        self.poll_subscriptions()
        packed = _check_and_pack(payload)
        self.xpub.send_string(payload["topic"], zmq.SNDMORE)
        self.xpub.send(packed)

    def poll_subscriptions(self) -> None:
        while self.xpub.poll(0):
            message = self.xpub.recv()
            if message[:1] == b"\x01":
                self.subscriptions.add(message[1:])
            elif message[:1] == b"\x00":
                self.subscriptions.discard(message[1:])

    def wait_for_subscription(self, prefix: str, timeout_s: float = 5.0) -> bool:
        """Block until someone subscribed to ``prefix`` (ZMQ's slow joiner), on the subscription message."""
        deadline = time.monotonic() + timeout_s
        while prefix.encode() not in self.subscriptions:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if self.xpub.poll(int(remaining * 1000) + 1):
                self.poll_subscriptions()
        return True

    def close(self) -> None:
        self.xpub.close(linger=0)
        self.ctx.term()


class _Host:
    def __init__(self, *, app: str, process: str, user_dir, backbone: Backbone | None = None,
                 get_timestamp=None):
        install()
        self.backbone = backbone or Backbone()
        self._own_backbone = backbone is None
        self.pending: list[dict] = []
        self.g_pool = SimpleNamespace(
            app=app, process=process, user_dir=str(user_dir), version=PUPIL_VERSION, debug=False,
            zmq_ctx=self.backbone.ctx, ipc_sub_url=self.backbone.sub_url, ipc_pub_url="tcp://127.0.0.1:1",
            ipc_push_url="tcp://127.0.0.1:2", min_data_confidence=0.6, capture=None,
            menubar=Scrolling_Menu("menubar"), iconbar=Scrolling_Menu("iconbar"), quickbar=Scrolling_Menu("quick"),
        )
        self.peers: list[_Host] = [self]  # hosts (processes) that receive this one's notifications
        self.g_pool.ipc_pub = Msg_Dispatcher(backbone=self.backbone, on_notify=self._deliver)
        start = time.monotonic()
        self.g_pool.get_timestamp = get_timestamp or (lambda: time.monotonic() - start + 1000.0)
        self.g_pool.get_now = time.monotonic
        self.g_pool.plugin_by_name = {}
        self.plugins = Plugin_List(self.g_pool)

    def _deliver(self, notification: dict) -> None:
        for host in self.peers:
            host.pending.append(dict(notification))

    @property
    def notifications(self) -> list[dict]:
        return self.g_pool.ipc_pub.notifications

    def register(self, *classes) -> None:
        for cls in classes:
            self.g_pool.plugin_by_name[cls.__name__] = cls

    def add(self, cls, args=None):
        self.register(cls)
        return self.plugins.add(cls, args or {})

    def instance(self, cls):
        return next((p for p in self.plugins if type(p) is cls), None)

    def _handle_notifications(self) -> None:
        pending, self.pending[:] = list(self.pending), []
        for n in pending:
            subject = n["subject"]
            if subject in ("start_plugin", "start_eye_plugin") and self._targets_me(n):
                self.plugins.add(self.g_pool.plugin_by_name[n["name"]], n.get("args", {}))
            elif subject in ("stop_plugin", "stop_eye_plugin") and self._targets_me(n):
                for p in self.plugins:
                    if p.class_name == n["name"]:
                        p.alive = False
                self.plugins.clean()
            for p in self.plugins:
                p.on_notify(n)

    def _targets_me(self, n) -> bool:
        return n["subject"] in ("start_plugin", "stop_plugin") or n.get("target") == self.g_pool.process

    def saved_session(self) -> list:
        """``loaded_plugins`` as Pupil saves it at exit (msgpack round trip, as ``file_methods.save_object``)."""
        initializers = self.plugins.get_initializers()
        return msgpack.unpackb(msgpack.packb(initializers, use_bin_type=True), raw=False, use_list=True)

    def close(self) -> list:
        """Shut down like the app: save the session, then every plugin is cleaned up. Returns the session."""
        session = self.saved_session()
        for p in self.plugins:
            p.alive = False
        self.plugins.clean()
        if self._own_backbone:
            self.backbone.close()
        return session


class CaptureHost(_Host):
    """Pupil Capture's world process (or Player with ``app="player"``), one loop iteration per :meth:`step`."""

    def __init__(self, user_dir, *, app: str = "capture", backbone: Backbone | None = None, get_timestamp=None,
                 rec_dir=None):
        super().__init__(app=app, process="world" if app == "capture" else "player", user_dir=user_dir,
                         backbone=backbone, get_timestamp=get_timestamp)
        self.sent: dict[str, list[dict]] = {}
        self._writers: dict = {}
        self.rec_path: Path | None = None
        if app == "player":
            self.g_pool.get_timestamp = lambda: 0.0
            self.g_pool.rec_dir = str(rec_dir)
        self._last_step = time.monotonic()

    def set_capture(self, frame_size=(1280, 720), intrinsics=None, name="Fake World Camera"):
        """A world source that is not a plugin (frames are handed to :meth:`step`)."""
        self.g_pool.capture = SimpleNamespace(frame_size=frame_size, name=name, frame_rate=30, intrinsics=intrinsics,
                                              online=True, jpeg_support=False)

    def step(self, *, frame=None, depth_frame=None, gaze=(), pupil=(), extra=None) -> dict:
        """One world-loop iteration; returns the custom events sent on the IPC this iteration (by key)."""
        self._handle_notifications()
        now = time.monotonic()
        events = {"dt": now - self._last_step}
        self._last_step = now
        if frame is not None:
            events["frame"] = frame
        if depth_frame is not None:
            events["depth_frame"] = depth_frame
        events["pupil"] = pupil if not isinstance(pupil, tuple) else list(pupil)
        events["gaze"] = gaze if not isinstance(gaze, tuple) else list(gaze)
        events.update(extra or {})
        for p in self.plugins:
            p.recent_events(events)
        self.plugins.clean()
        self._record(events)
        if self.g_pool.app == "player":
            out = {k: v for k, v in events.items() if k not in ("dt", "pupil", "gaze", "frame", "depth_frame")}
        else:
            del events["pupil"]
            del events["gaze"]
            events.pop("annotation", None)
            for key in ("frame", "depth_frame", "audio_packets"):
                events.pop(key, None)
            del events["dt"]
            out = {}
            for key, data in events.items():
                assert isinstance(data, (list, tuple)), f"events[{key!r}] is a {type(data).__name__}, not a list"
                for d in data:
                    assert isinstance(d, dict), f"events[{key!r}] holds a {type(d).__name__}, not a dict"
                    self.g_pool.ipc_pub.send(d)
                out[key] = list(data)
                self.sent.setdefault(key, []).extend(data)
        for p in self.plugins:
            p.gl_display()
        return out

    # --- Capture's Recorder -----------------------------------------------------------------------------

    def start_recording(self, rec_path) -> None:
        self.rec_path = Path(rec_path)
        self.rec_path.mkdir(parents=True, exist_ok=True)
        self.g_pool.ipc_pub.notify({"subject": "recording.started", "rec_path": str(self.rec_path),
                                    "session_name": "test", "record_eye": False, "compression": False,
                                    "start_time_synced": float(self.g_pool.get_timestamp())})

    def stop_recording(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()
        self.g_pool.ipc_pub.notify({"subject": "recording.stopped", "rec_path": str(self.rec_path)})
        self.rec_path = None

    def _record(self, events) -> None:
        if self.rec_path is None:
            return
        from pupil_plugin.recording.pldata import PldataWriter

        for key, data in events.items():
            if key in ("dt", "depth_frame") or key.startswith("frame"):
                continue
            if key not in self._writers:
                self._writers[key] = PldataWriter(self.rec_path, key)
            for datum in data:
                self._writers[key].append(datum)


class EyeHost(_Host):
    """An eye process: ``step(frame, detections)`` runs the detectors after the built-in 2D and pye3d ones."""

    def __init__(self, user_dir, eye_id: int, *, backbone: Backbone | None = None, get_timestamp=None):
        super().__init__(app="capture", process=f"eye{eye_id}", user_dir=user_dir, backbone=backbone,
                         get_timestamp=get_timestamp)
        self.g_pool.eye_id = eye_id
        self.g_pool.flip = eye_id == 0
        self.pupil_socket = Msg_Streamer(backbone=self.backbone)

    def step(self, frame=None, detections=()) -> list[dict]:
        """One eye-loop iteration; ``detections`` are the 2D / pye3d results that ran before (order 0.1, 0.101).
        Returns the results sent on the IPC."""
        self._handle_notifications()
        event = {}
        if frame is not None:
            event["frame"] = frame
            event[EVENT_KEY] = list(detections)
        for p in self.plugins:
            p.recent_events(event)
        self.plugins.clean()
        results = list(event.get(EVENT_KEY, ())) if frame is not None else []
        for result in results:
            self.pupil_socket.send(result)  # None or a topic-less dict fails here, as it kills Pupil's eye process
        for p in self.plugins:
            p.gl_display()
        return results


class SerializedDict:
    """Pupil Player's ``file_methods.Serialized_Dict``: msgpack bytes read lazily; item access and ``get`` only
    (no ``in``, no iteration, no ``len``), nested dicts read-only mapping proxies, lists tuples."""

    __slots__ = ("_ser_data", "_data")

    def __init__(self, python_dict):
        self._ser_data = msgpack.packb(python_dict, use_bin_type=True)
        self._data = None

    @property
    def serialized(self) -> bytes:
        return self._ser_data

    def _deser(self):
        if self._data is None:
            self._data = msgpack.unpackb(self._ser_data, use_list=False, strict_map_key=False,
                                         object_hook=types.MappingProxyType)

    def __getitem__(self, key):
        self._deser()
        return self._data[key]

    def get(self, key, default):
        try:
            return self[key]
        except KeyError:
            return default

    __iter__ = None  # numpy and ``in`` must not treat it as a container


class Bisector:
    """Player's ``player_methods.Bisector`` (``g_pool.gaze_positions``): data sorted by timestamp;
    ``by_ts_window((start, stop))`` is the data with ``start <= t < stop`` (``np.searchsorted``, left)."""

    def __init__(self, data=(), data_ts=()):
        if len(data) != len(data_ts):
            raise ValueError("Each element in `data` requires a corresponding timestamp in `data_ts`")
        order = np.argsort(np.asarray(data_ts, dtype=float), kind="stable")
        self.data_ts = np.asarray(data_ts, dtype=float)[order]
        self.data = np.empty(len(data), dtype=object)
        self.data[:] = [data[i] for i in order]

    def by_ts_window(self, ts_window):
        start, stop = np.searchsorted(self.data_ts, ts_window)
        return self.data[start:stop]

    @property
    def timestamps(self):
        return self.data_ts

    def __getitem__(self, key):
        return self.data[key]

    def __len__(self):
        return len(self.data)

    def __iter__(self):
        return iter(self.data)

    def __bool__(self):
        return bool(len(self.data))


def enclosing_window(timestamps, idx) -> tuple[float, float]:
    """``player_methods.enclosing_window``: frame ``idx``'s window, half-way to each neighbour; Player's gaze
    producer puts ``g_pool.gaze_positions.by_ts_window`` of it into ``events["gaze"]`` (only that frame's)."""
    before = timestamps[idx - 1] if idx > 0 else -np.inf
    now = timestamps[idx]
    after = timestamps[idx + 1] if idx < len(timestamps) - 1 else np.inf
    return (now + before) / 2.0, (after + now) / 2.0


def player_window(datums_) -> np.ndarray:
    """What Player's producers put into ``events["gaze"]``: a numpy object array of Serialized_Dicts."""
    out = np.empty(len(datums_), dtype=object)
    for i, d in enumerate(datums_):
        out[i] = SerializedDict(d)
    return out


def link_hosts(*hosts) -> None:
    """Let the hosts (processes of one Capture) share one backbone's notifications, as Pupil's IPC does."""
    for host in hosts:
        host.peers = list(hosts)


class Frame:
    """A world or eye frame as Pupil sources hand it out (``file_backend.Frame``'s attributes)."""

    def __init__(self, timestamp, img, index=0):
        self.timestamp = float(timestamp)
        self.index = index
        self.img = self.bgr = img if img is None or img.ndim == 3 else None
        self._gray = img if img is not None and img.ndim == 2 else None
        self.height, self.width = (img.shape[:2] if img is not None else (0, 0))
        self.yuv_buffer = None
        self.jpeg_buffer = None
        self.is_fake = False

    @property
    def gray(self):
        if self._gray is None:
            import cv2

            self._gray = cv2.cvtColor(self.bgr, cv2.COLOR_BGR2GRAY)
        return self._gray

    def __bool__(self):
        return True


def eye_frame(timestamp, gray, index=0) -> Frame:
    f = Frame(timestamp, gray, index)
    f.bgr = f.img = np.dstack([gray] * 3)
    return f


def wait_until(predicate, timeout_s: float = 5.0, step=None) -> bool:
    """Poll ``predicate`` (calling ``step()`` between tries, e.g. a host loop iteration) until true."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return False
        if step is not None:
            step()
        else:
            time.sleep(0.005)


def is_msgpack_native(value) -> bool:
    """True when ``value`` holds only what Pupil can send and record (no numpy, no tuples as keys…)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and is_msgpack_native(v) for k, v in value.items())
    if isinstance(value, list):
        return all(is_msgpack_native(v) for v in value)
    if isinstance(value, float):
        return type(value) is float
    return value is None or type(value) in (bool, int, str, bytes)


__all__ = ["install", "Backbone", "CaptureHost", "EyeHost", "Frame", "eye_frame", "wait_until", "DRAWN",
           "is_msgpack_native", "PUPIL_VERSION", "SimulatedSession", "link_hosts", "SerializedDict",
           "player_window", "Bisector", "enclosing_window"]


# ======================================================================================= simulated session ==


class SimulatedSession:
    """Simulator data for the hosts: a user fixates marker #7 from the thesis position and double blinks.

    World frames are one rendered RGB-D view (the head is still) stamped at ``world_fps``; eye0 runs at 120 Hz
    with the simulator's eye video, 2D/3D pupil datums and monocular gaze datums. ``blink_at_s`` (relative) is the
    start of the commanded double blink; ``None`` for no blink at all.
    """

    def __init__(self, *, seed: int = 1, duration_s: float = 4.5, blink_at_s: float | None = 3.0,
                 color_size=(848, 480), world_fps: float = 30.0, t0_s: float = 1000.0, target_marker: int = 7):
        from pupil_plugin.core.workspace import default_workspace_path, load_workspace
        from pupil_plugin.simulator.blinks import closure_at, commanded_double_blink
        from pupil_plugin.simulator.eye_camera import EyeCamera
        from pupil_plugin.simulator.gaze import (Fixation, GazeNoise, gaze_datums, gaze_trace, observe_pupil,
                                                 pupil_datums)
        from pupil_plugin.simulator.head_motion import EYE_CENTER_CAMERA_M, default_head_pose
        from pupil_plugin.simulator.render_world import WorldRenderer
        from pupil_plugin.simulator.scene import default_scene_path, load_scene
        from pupil_plugin.simulator.world_camera import d435

        rng = np.random.default_rng(seed)
        self.workspace = load_workspace(default_workspace_path())
        self.T_world_camera = default_head_pose()
        rendered = WorldRenderer(load_scene(default_scene_path()), d435(color_size).color,
                                 rng=np.random.default_rng(seed)).render(self.T_world_camera)
        self.bgr, self.depth_m, self.intrinsics = rendered.bgr, rendered.depth_m, rendered.intrinsics
        self.t0_s = t0_s
        self.world_t = t0_s + np.arange(0.0, duration_s, 1.0 / world_fps)
        self.eye_t = t0_s + np.arange(0.0, duration_s, 1.0 / 120.0)
        self.eye_camera = EyeCamera(0)
        target = self.workspace.static_marker(target_marker).center_world_m
        fixations = [Fixation(t0_s, t0_s + duration_s + 1.0, target, f"marker:{target_marker}")]
        trace = gaze_trace(self.eye_t, np.repeat(self.T_world_camera[None], len(self.eye_t), 0), fixations,
                           eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=GazeNoise(), rng=rng)
        self.blinks = [] if blink_at_s is None else commanded_double_blink(t0_s + blink_at_s, rng=rng)
        self.closure = closure_at(self.eye_t, self.blinks)
        obs = observe_pupil(self.eye_camera, trace, self.closure, rng=rng)
        self.pupil_2d, self.pupil_3d = pupil_datums(self.eye_camera, obs, self.eye_t)
        self.gaze = gaze_datums(self.eye_camera, self.pupil_3d, self.intrinsics)
        self._obs = obs

    def eye_image(self, i: int) -> np.ndarray:
        return self.eye_camera.render(self._obs.projection, self.closure, i, noise_index=i)

    def world_frame(self, i: int) -> tuple[Frame, SimpleNamespace]:
        t = float(self.world_t[i])
        return Frame(t, self.bgr, index=i), SimpleNamespace(timestamp=t, depth_m=self.depth_m, index=i)

    def pupil_intrinsics(self):
        """The world camera as Pupil's camera model (``g_pool.capture.intrinsics``)."""
        c = self.intrinsics
        return Radial_Dist_Camera("Sim World", (c.width, c.height), c.K.tolist(), [c.D.tolist()])

    def run(self, world: "CaptureHost", eye: "EyeHost | None" = None, *, frames=True, depth=True) -> dict:
        """Interleave the eye and world loops in time order; returns the custom datums the world host sent, by
        events key."""
        sent: dict[str, list] = {}
        e = g = 0
        for i, tw in enumerate(self.world_t):
            while eye is not None and e < len(self.eye_t) and self.eye_t[e] <= tw:
                eye.step(eye_frame(self.eye_t[e], self.eye_image(e), e), [self.pupil_2d[e], self.pupil_3d[e]])
                e += 1
            gaze = []
            while g < len(self.gaze) and self.gaze[g]["timestamp"] <= tw:
                gaze.append(self.gaze[g])
                g += 1
            frame, depth_frame = self.world_frame(i) if frames else (None, None)
            out = world.step(frame=frame, depth_frame=depth_frame if depth else None, gaze=gaze,
                             pupil=[self.pupil_2d[min(e, len(self.pupil_2d)) - 1]] if e else [])
            for key, data in out.items():
                sent.setdefault(key, []).extend(data)
        return sent
