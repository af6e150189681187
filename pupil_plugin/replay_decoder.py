"""The replay's decoding in a child process: world video, depth and eye video decode beside the pipeline.

Why a process, not threads: the decoders release the GIL while they decode, but the pipeline is Python-heavy and
holds it for most of each frame, so a decoder back from C waits for it. On the 60 s pick-and-place recording,
threads reached 4.4–4.8× real time with the pipeline measured at 5.4–6.4 ms per frame beside them against 3.9 ms
alone (``benchmarks/bench_replay.py``). A child process has a GIL of its own.

The child is a fresh interpreter (``python -m pupil_plugin.replay_decoder FD``) holding one end of a socket pair.
What crosses over (the socket, and a file of ``SLOTS`` frame slots mapped by both processes — in ``/dev/shm`` where
there is one, so it never touches a disk):

- parent → child, first: the file, the number of slots and the :class:`DecodeSpec`;
- child → parent, per world frame: ``("frames", events, world)``: the eye-openness events since the previous frame
  (small, pickled) and ``world = (t, slot, has_depth, arrays)``: the frame's gray image and depth are in ``slot``,
  or in ``arrays`` when they do not fit one; then ``("end", events, notes, times)`` or ``("error", exception)``.
- parent → child: the numbers of slots the parent is done with.

The parent yields each frame as read-only views into its slot. A slot goes back to the child only when the last
view of it is gone (a finalizer on the slot's array, which numpy keeps as the base of every view), so a consumer
that keeps frames never sees them overwritten; one that keeps more than ``SLOTS - 1`` gets copies from then on, so
the child never waits for slots that will not come back.

The child opens the recording itself (:func:`pupil_plugin.replay.open_for_decoding`) and runs the replay's own
decoding code, on one thread, so the frames, the openness samples and their order are the same; what it notes about
the recording comes back with ``"end"``. If the child dies, the parent says so in a note and the replay ends there.
"""

from __future__ import annotations

import collections
import mmap
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from pupil_plugin.core.pipeline import WorldFrame

__all__ = ["SLOTS", "DecodeSpec", "DecodeProcess"]

#: Frame slots in the shared file: how far the child may run ahead, plus the frames the pipeline still holds.
SLOTS = 6
_ALIGN = 64
#: Eye events the child gathers at most before it sends them without a world frame.
_MAX_PENDING = 256
#: How often the parent, waiting for a frame, hands back freed slots and checks that the child is alive.
_POLL_S = 0.05
#: Freed slots the parent gathers before it hands them back while frames keep coming.
_HAND_BACK_BATCH = 3
#: A child that sends nothing for this long is taken for hung (one frame takes milliseconds).
_SILENCE_TIMEOUT_S = 120.0
_SHM_DIR = Path("/dev/shm")


@dataclass(frozen=True)
class DecodeSpec:
    """What the child decodes (picklable: the parent sends it over).

    ``frame_size`` is the world video's (width, height) as its header says; ``eye_ids`` the eye videos to turn into
    openness (empty: none, e.g. the openness is recorded); ``openness_params`` an ``OpennessParams``.
    """

    recording: str
    world: bool
    frame_size: tuple[int, int]
    eye_ids: tuple[int, ...]
    openness_params: object
    max_depth_offset_s: float


def _slot_layout(frame_size: tuple[int, int]) -> tuple[int, int]:
    """(offset of the depth image, bytes per slot): the gray image first, the float32 depth after it."""
    width, height = frame_size
    depth_offset = -(-width * height // _ALIGN) * _ALIGN
    return depth_offset, depth_offset + 4 * width * height


def _ring_file(size: int) -> tuple[str, mmap.mmap]:
    """A new file of ``size`` bytes, with its space reserved (so a full tmpfs fails here, not as SIGBUS later)."""
    directory = _SHM_DIR if _SHM_DIR.is_dir() and os.access(_SHM_DIR, os.W_OK) else None
    fd, path = tempfile.mkstemp(prefix="gaze-robot-replay-", suffix=".frames", dir=directory)
    try:
        if hasattr(os, "posix_fallocate"):
            os.posix_fallocate(fd, 0, size)
        else:
            os.ftruncate(fd, size)
        return path, mmap.mmap(fd, size)
    except BaseException:
        os.unlink(path)
        raise
    finally:
        os.close(fd)


class DecodeProcess:
    """A child process decoding one recording's world video + depth and eye videos, and the parent's end of it.

    Parameters
    ----------
    spec : DecodeSpec
    note : callable(str)
        Receives what the child noted about the recording, and a note if the child dies.
    timer : StageTimes
        The child's stage times are added to it (``"decoding process start"``: until the first frame;
        ``"waiting for decoded frames"``: the parent waiting on the child, per world frame).
    intrinsics_for : callable(width, height) -> CameraIntrinsics or None
        The world camera model for a frame size (the parent's; the child checks it too, and stops the world stream
        if there is none).

    Raises
    ------
    OSError
        No room for the frame slots, or the process cannot start. Nothing is left behind.
    """

    def __init__(self, spec: DecodeSpec, *, note: Callable[[str], None], timer, intrinsics_for):
        self._spec, self._note, self._timer, self._intrinsics_for = spec, note, timer, intrinsics_for
        self._depth_offset, self._slot_bytes = _slot_layout(spec.frame_size)
        #: The file of frame slots (removed by close(); frames handed out stay readable).
        self.frame_file, self._ring = _ring_file(max(SLOTS * self._slot_bytes, _ALIGN))
        # A fresh interpreter, not a fork (the parent may run OpenCV or Zenoh threads) and not multiprocessing's
        # spawn (which re-imports the caller's main script: a script without a __main__ guard would start over).
        ours, theirs = socket.socketpair()
        self._conn = Connection(ours.detach())
        package_root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (package_root, os.environ.get("PYTHONPATH")))))
        try:
            self._process = subprocess.Popen([sys.executable, "-m", __name__, str(theirs.fileno())],
                                             pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
            self._conn.send((self.frame_file, SLOTS, spec))
        except BaseException:
            self._conn.close()
            self._forget_file()
            raise
        finally:
            theirs.close()
        #: The decoding process's id.
        self.pid = self._process.pid
        self._buffer = memoryview(self._ring)
        self._views_out: set[int] = set()
        self._freed: list[int] = []  # appended by finalizers, on whatever thread drops a frame
        self._to_send: list[int] = []  # freed, not yet handed back
        self._child_done = False  # its end of the pipe is closed: nothing more is sent to it
        self._frames = 0

    def events(self) -> Iterator[tuple[float, int, object]]:
        """``(t_pupil_s, kind, item)`` of the world frames and eye-openness samples, in time order."""
        from pupil_plugin.replay import WORLD  # not at the top: pupil_plugin.replay imports this module

        intrinsics: dict = {}
        tick = time.perf_counter()
        stage = "decoding process start"
        try:
            while True:
                message = self._receive()
                tick = self._timer.add(stage, tick)
                stage = "waiting for decoded frames"
                if message is None:
                    return
                kind = message[0]
                if kind == "error":
                    raise message[1]
                yield from message[1]
                if kind == "end":
                    self._end(*message[2:])
                    return
                world = message[2]
                if world is None:
                    continue
                t, slot, has_depth, arrays = world
                gray, depth_m = arrays if slot is None else self._arrays(slot, has_depth)
                size = (gray.shape[1], gray.shape[0])
                if size not in intrinsics:
                    intrinsics[size] = self._intrinsics_for(*size)
                self._frames += 1
                yield t, WORLD, WorldFrame(t, gray, depth_m, intrinsics[size])
                tick = time.perf_counter()
        finally:
            self.close()

    # --- the parent's side of the protocol --------------------------------------------------------------------

    def _receive(self):
        """The child's next message, or None when it died or went silent (noted)."""
        waited_s = 0.0
        self._collect_freed()
        batch_full = len(self._to_send) >= _HAND_BACK_BATCH
        while True:
            # Each hand-back wakes the child: slots go back in batches while its frames keep coming, and all at once
            # when none is waiting (it may be waiting for them).
            if batch_full or not self._conn.poll(0):
                self._send_freed()
            batch_full = True
            try:
                if self._conn.poll(_POLL_S):
                    return self._conn.recv()  # EOFError once it has closed its end and everything it sent is read
                if self._process.poll() is not None and not self._conn.poll(0):  # its last words may be in flight
                    break
            except (EOFError, OSError):
                break
            waited_s += _POLL_S
            if waited_s > _SILENCE_TIMEOUT_S:
                self._note(f"the decoding process sent nothing for {_SILENCE_TIMEOUT_S:.0f} s after "
                           f"{self._frames} world frames: the replay ends there")
                return None
        self._note(f"the decoding process stopped unexpectedly ({_exit_status(self._process)}) after "
                   f"{self._frames} world frames: world.mp4, the depth and the eye videos were not decoded past "
                   f"that point, and the replay ends there")
        return None

    def _collect_freed(self) -> None:
        while self._freed:
            slot = self._freed.pop()
            self._views_out.discard(slot)
            self._to_send.append(slot)

    def _send_freed(self) -> None:
        self._collect_freed()
        if self._to_send and not self._child_done:
            try:
                self._conn.send(self._to_send)
            except OSError:
                # Its end is closed: it has finished (its last message is still to be read) or died (reading
                # finds that out). Either way it needs no slots.
                self._child_done = True
            self._to_send = []

    def _arrays(self, slot: int, has_depth: bool):
        """Read-only views of ``slot`` (or copies, when the consumer keeps too many frames)."""
        width, height = self._spec.frame_size
        flat = np.frombuffer(self._buffer, np.uint8, count=self._slot_bytes, offset=slot * self._slot_bytes)
        gray = flat[:width * height].reshape(height, width)
        depth_m = None
        if has_depth:
            depth_m = flat[self._depth_offset:self._depth_offset + 4 * width * height].view(np.float32)
            depth_m = depth_m.reshape(height, width)
        self._collect_freed()
        if len(self._views_out) >= SLOTS - 1:
            gray, depth_m = gray.copy(), None if depth_m is None else depth_m.copy()
            self._freed.append(slot)
        else:
            self._views_out.add(slot)
            weakref.finalize(flat, self._freed.append, slot)
        for image in (gray, depth_m):
            if image is not None:
                image.flags.writeable = False
        return gray, depth_m

    def _end(self, notes, times) -> None:
        for text in notes:
            self._note(text)
        self._timer.merge(times)

    def close(self) -> None:
        """Stop the child (if it still runs) and remove the frame file; frames already handed out stay valid."""
        if self._conn.closed:
            return
        try:
            self._conn.close()  # the child sees the end of its pipe and stops
            try:
                self._process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        finally:
            self._forget_file()

    def _forget_file(self) -> None:
        try:
            os.unlink(self.frame_file)
        except FileNotFoundError:
            pass
        # The mapping itself goes when the last frame view does (closing it under live views would be an error).


def _exit_status(process: subprocess.Popen) -> str:
    try:
        process.wait(timeout=1.0)
    except subprocess.TimeoutExpired:
        return "still running"
    code = process.returncode
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


# --- the child ----------------------------------------------------------------------------------------------------


def _child_main(fd: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops us by closing the pipe
    conn = Connection(fd)
    try:
        path, slots, spec = conn.recv()
        with open(path, "r+b") as f:
            ring = mmap.mmap(f.fileno(), 0)
        _serve(conn, memoryview(ring), slots, spec)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass  # the parent stopped listening: nothing to say, nobody to say it to
    except BaseException as exc:  # handed to the parent, which raises it
        try:
            conn.send(("error", exc))
        except Exception:
            text = "".join(traceback.format_exception(exc))
            conn.send(("error", RuntimeError(f"the decoding process failed:\n{text}")))
    finally:
        conn.close()


class _ChildSlots:
    """The child's view of the frame slots: which are free (the parent hands them back through the pipe) and which
    one each world frame went into. The child decodes on one thread, which reads the pipe when it needs a slot."""

    def __init__(self, conn, ring: memoryview, count: int, frame_size: tuple[int, int]):
        self._conn, self._ring, self._width, self._height = conn, ring, *frame_size
        self._depth_offset, self._slot_bytes = _slot_layout(frame_size)
        self._free = list(range(count))
        self._with_depth: collections.deque = collections.deque()  # (t, slot) the depth decoder took, in order

    def _take(self) -> int:
        """A free slot; waits for the parent to hand one back (EOFError when the parent is gone)."""
        while self._conn.poll():
            self._free.extend(self._conn.recv())
        while not self._free:
            self._free.extend(self._conn.recv())
        return self._free.pop()

    def depth_buffer(self, t: float) -> np.ndarray:
        """A free slot's depth image, for the world frame at ``t``: the depth decoder asks for one per world frame, in
        the order of the frames, whether or not the frame has depth."""
        slot = self._take()
        self._with_depth.append((t, slot))
        return self._image(slot, np.float32, self._depth_offset)

    def depth_slot(self, t: float) -> int | None:
        """The slot the depth decoder took for the world frame at ``t`` (None when it is not decoding depth)."""
        if not self._with_depth:
            return None
        t_depth, slot = self._with_depth.popleft()
        if t_depth != t:
            raise RuntimeError(f"the depth decoder is at the world frame of {t_depth!r} s, the video at {t!r} s")
        return slot

    def for_frame(self, t: float, gray: np.ndarray) -> int:
        """The slot of the world frame at ``t`` (its depth's, or a new one), with ``gray`` written into it."""
        slot = self.depth_slot(t)
        if slot is None:
            slot = self._take()
        self._image(slot, np.uint8, 0)[:] = gray
        return slot

    def release(self, slot: int) -> None:
        self._free.append(slot)

    def _image(self, slot: int, dtype, offset: int) -> np.ndarray:
        return np.frombuffer(self._ring, dtype, count=self._width * self._height,
                             offset=slot * self._slot_bytes + offset).reshape(self._height, self._width)


def _serve(conn, ring: memoryview, count: int, spec: DecodeSpec) -> None:
    import cv2

    from pupil_plugin.replay import WORLD, open_for_decoding

    # One thread: the child has about half a core of work and the pipeline's process needs a whole one, so decoder
    # threads here (FFmpeg's, OpenCV's, our prefetching) only compete with it (bench_replay: 5.8-5.9x with them,
    # other jobs paused; 6.05x without, with one other job running).
    cv2.setNumThreads(1)
    inputs = open_for_decoding(spec.recording, world=spec.world, eye_ids=spec.eye_ids,
                               openness_params=spec.openness_params, max_depth_offset_s=spec.max_depth_offset_s)
    slots = _ChildSlots(conn, ring, count, spec.frame_size)
    width, height = spec.frame_size
    depth_size = inputs.depth.frame_size if inputs.depth is not None else None
    if depth_size == spec.frame_size:  # depth of another size is not used: the world stream says so
        inputs.depth_buffer = slots.depth_buffer
    pending: list = []
    try:
        for t, kind, item in inputs.events():
            if kind != WORLD:
                pending.append((t, kind, item))
                if len(pending) >= _MAX_PENDING:  # e.g. no world video: eye events only
                    conn.send(("frames", pending, None))
                    pending = []
                continue
            gray, depth_m = item.bgr, item.depth_m
            if gray.shape == (height, width):
                slot = slots.for_frame(t, gray)  # the depth, if any, is in it already
                conn.send(("frames", pending, (t, slot, depth_m is not None, None)))
            else:  # a frame of another size than the video said: through the pipe
                slot = slots.depth_slot(t)
                conn.send(("frames", pending, (t, None, depth_m is not None,
                                               (gray, None if depth_m is None else depth_m.copy()))))
                if slot is not None:
                    slots.release(slot)
            pending = []
        conn.send(("end", pending, list(inputs.notes), inputs.timer.state()))
    finally:
        inputs.close()


if __name__ == "__main__":
    _child_main(int(sys.argv[1]))
