"""The capture engine: one non-blocking state machine from network frames to takes, calibrations and posed frames.

``orient2 record``, ``orient2 simulate`` / ``demo`` and the Blender add-on's live timer all drive one
:class:`Capture`: they hand it every frame (:meth:`Capture.feed`, returns :class:`Event` s) and call
:meth:`~Capture.begin_stance`, :meth:`~Capture.start_recording`, :meth:`~Capture.stop`. It owns

- the **stance window** (after an optional countdown, on the take's clock) and the stance calibration
  (:func:`orient2_core.body.stance.calibrate`) with its quality figures; the **heading pose's window** after it
  (:meth:`~Capture.begin_heading`: the subject's heading and every strap's yaw, :func:`~orient2_core.body.bake.
  with_heading`), marked ``heading_start``/``heading_end`` in a take with the calibration it gives;
- the **take** (:class:`Journal`: a :class:`~orient2_core.body.take.TakeWriter` on a writer thread), its marks
  (``stance_start``/``stance_end`` around a stance window, ``capture_start``/``capture_end``), its calibrations and
  the link statistics written when it ends, with the :class:`EndReason`;
- **link statistics** of the stream and of the take (:class:`LinkCounters`);
- **posing**: with a calibration, frames are posed (:class:`~orient2_core.body.stance.Poser`) into
  :class:`~orient2_core.host.plugins.PosedFrame` s for the frame plugins (every frame, through a
  :class:`~orient2_core.host.plugins.PluginRunner`) and for a live view (:attr:`Capture.posed`, the newest frame).

It never blocks and never touches a file itself: journal writes and fsyncs run on the journal's thread, so a
UI thread (Blender's) can drive it. Times are on the take's clock (``Frame.frame_time_s``).

Rules: a window (stance or heading pose) collects the frames with ``start <= t <= end`` and closes at the first
frame past its end; one is pending at a time.
A take started while a stance window is pending or open marks ``capture_start`` when it closes (at
``capture_start_s`` if given, else at that first frame after it), so its stance is left out of the bake; otherwise
at ``capture_start_s`` or the newest frame fed (the instant Record was pressed; the first frame if none yet).
A take with ``seconds`` ends by itself (``complete``) once a frame two frame periods past its end has been
journalled (every device then has a sample at or after it to interpolate from), and marks ``capture_end`` at
exactly ``capture_start + seconds``.

:func:`record` is the command line's blocking loop around a :class:`Capture` (discovery check, stance prompt,
status line, Ctrl-C, link stop), shared by ``orient2 record`` and the simulator. :class:`StatusLine` is the live
one-line status of every long command-line job.
"""

from __future__ import annotations

import atexit
import contextlib
import enum
import itertools
import os
import queue
import sys
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from orient2_core.body.mapping import Mapping
from orient2_core.body.stance import Calibration, Poser, calibrate
from orient2_core.body.take import TakeWriter
from orient2_core.errors import LinkError, MappingError, Orient2Error, OutputError
from orient2_core.files import check_overwrite
from orient2_core.host.network import Frame, PowerEvent
from orient2_core.host.plugins import FramePlugin, PluginRunner, PosedFrame
from orient2_core.host.source import CaptureSource
from orient2_core.model.skeleton import Skeleton

__all__ = ["Capture", "EndReason", "Event", "Journal", "LinkCounters", "StatusLine", "TakeSummary", "record"]


class EndReason(enum.StrEnum):
    """Why a take ended (written into its last link-statistics record as ``end_reason``)."""

    COMPLETE = "complete"  # the planned length was reached
    STOP = "stop"  # asked for: Stop, Disconnect, Ctrl-C
    LINK_LOST = "link lost"
    RECONNECT = "reconnect"
    ERROR = "error"  # the journal could not be written, or a bug
    FILE_CHANGE = "file change"  # another .blend was loaded
    QUIT = "quit"  # the program exited


@dataclass(frozen=True)
class Event:
    """Something that happened during :meth:`Capture.feed` (or a call): ``kind`` is one of ``"stance_started"``,
    ``"calibrated"`` (``calibration`` set), ``"calibration_failed"``, ``"heading_started"``, ``"heading"``
    (``calibration`` set), ``"heading_failed"``, ``"capture_started"``, ``"take_ended"`` (``summary`` set);
    ``time_s`` on the take's clock; ``text`` a line for a person."""

    kind: str
    time_s: float
    text: str
    calibration: Calibration | None = None
    summary: TakeSummary | None = None


class LinkCounters:
    """Frames and device samples seen (``heard`` per device, in capture order). :meth:`add` keeps each frame's
    presence row and sums them a block at a time (and whenever a figure is read): a frame costs a list append."""

    _FOLD = 256  # rows summed at once

    def __init__(self, n_devices: int) -> None:
        self.n_devices = int(n_devices)
        self.frames = 0
        self.frames_lost = 0
        self._heard = np.zeros(self.n_devices, np.int64)
        self._rows: list[NDArray[np.bool_]] = []

    def add(self, frame: Frame, present: NDArray[np.bool_] | None = None) -> None:
        self.frames += 1
        if not frame.received:
            self.frames_lost += 1
        rows = self._rows
        rows.append(frame.present if present is None else present)
        if len(rows) >= self._FOLD:
            self._fold()

    def _fold(self) -> None:
        if self._rows:
            rows, self._rows = self._rows, []
            self._heard += np.count_nonzero(rows, axis=0)

    @property
    def heard(self) -> NDArray[np.int64]:
        """(D,) samples received per device."""
        self._fold()
        return self._heard

    @property
    def loss_fraction(self) -> float:
        """Fraction of expected device samples not received."""
        return 1.0 - float(self.heard.sum()) / (self.frames * self.n_devices) if self.frames else 0.0

    def loss_per_device(self, addresses: Sequence[int]) -> dict[int, float]:
        if not self.frames:
            return dict.fromkeys(addresses, 0.0)
        return {a: 1.0 - float(h) / self.frames for a, h in zip(addresses, self.heard, strict=True)}

    def as_dict(self, addresses: Sequence[int]) -> dict:
        return {"frames": self.frames, "frames_lost": self.frames_lost, "loss_fraction": self.loss_fraction,
                "loss_per_device": {str(a): v for a, v in self.loss_per_device(addresses).items()}}


@dataclass
class TakeSummary:
    """What one take recorded and why it ended."""

    path: str
    frames: int
    stance_frames: int
    capture_s: float
    loss_fraction: float
    reason: EndReason
    link: dict = field(default_factory=dict)
    calibration: Calibration | None = None
    error: str | None = None
    plugins: dict = field(default_factory=dict)  # what each frame plugin handled and dropped (plugin_report)

    @property
    def interrupted(self) -> bool:
        """Stopped on request (Ctrl-C, Stop) rather than by its planned length or a fault."""
        return self.reason is EndReason.STOP

    def describe(self) -> str:
        end = {EndReason.COMPLETE: "", EndReason.STOP: " (stopped by Ctrl-C)"}.get(self.reason, f" ({self.reason})")
        return (f"take {self.path}: {self.frames} frames ({self.stance_frames} in the stance window), "
                f"capture {self.capture_s:.2f} s, sample loss {self.loss_fraction:.2%}{end}")


# ----------------------------------------------------------------------------------------------------- journal

_OPEN_JOURNALS: weakref.WeakSet[Journal] = weakref.WeakSet()
_RECORDING: weakref.WeakSet[Capture] = weakref.WeakSet()


@atexit.register
def _close_at_exit() -> None:
    """At exit (a quit, the end of a script): end every take still recording (reason ``quit``), hand every
    journal's queue to disk and close it."""
    for capture in list(_RECORDING):
        with contextlib.suppress(Exception):
            capture.stop(EndReason.QUIT)
    for journal in list(_OPEN_JOURNALS):
        journal.close()
        journal.wait(5.0)


def wait_written(path: str | os.PathLike[str], timeout_s: float = 10.0) -> bool:
    """Wait until every take of this process that ended on ``path`` is on disk: a take just stopped still has its
    last frames, ``capture_end`` and link statistics queued for its journal's thread (a take still recording is
    read as far as it is written). False on timeout."""
    target = os.path.abspath(path)
    end = time.monotonic() + timeout_s
    return all(journal.wait(max(0.0, end - time.monotonic())) for journal in list(_OPEN_JOURNALS)
               if journal.closing and os.path.abspath(journal.path) == target)


class Journal:
    """A :class:`~orient2_core.body.take.TakeWriter` on a thread of its own: every call queues and returns at once;
    the thread opens the file, takes what is queued (a run of frame blocks is encoded together, one record per
    block), writes it straight to the OS and fsyncs (the writer's interval), so the caller never waits on the disk.
    A write that fails sets :attr:`error` (one line) and the rest is dropped; the file keeps what was written. At
    most ``max_queued`` items wait (beyond that a caller waits: a disk slower than the capture for that long)."""

    _BATCH = 64  # items the thread takes at once: one hand-over per batch, not per item

    def __init__(self, path: str | os.PathLike[str], device_ids: Sequence[int], *, rate_hz: float,
                 skeleton: Skeleton | None = None, mapping: Mapping | None = None, meta: dict | None = None,
                 overwrite: bool = False, max_queued: int = 1024) -> None:
        self.path = Path(path)
        self.error: str | None = None
        self.frames_written = 0
        self._writer: TakeWriter | None = None  # the thread's, once the file is open
        self._max_queued = max(1, int(max_queued))
        self._items: list[tuple[str, Any] | None] = []  # queued for the thread
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)  # the thread waits here for items
        self._room = threading.Condition(self._lock)  # a caller waits here while max_queued items wait
        self._closed = False
        self._done = threading.Event()
        args = dict(rate_hz=rate_hz, skeleton=skeleton, mapping=mapping, meta=meta, overwrite=overwrite)
        self._thread = threading.Thread(target=self._run, args=(tuple(device_ids), args),
                                        name=f"orient2-journal-{self.path.name}", daemon=True)
        _OPEN_JOURNALS.add(self)
        self._thread.start()

    def _take_items(self) -> list[tuple[str, Any] | None]:
        """Wait for items and take up to ``_BATCH`` of them."""
        with self._lock:
            while not self._items:
                self._ready.wait()
            items, self._items = self._items[:self._BATCH], self._items[self._BATCH:]
            self._room.notify_all()
        return items

    def _run(self, device_ids: tuple[int, ...], args: dict) -> None:
        writer = None
        try:
            writer = self._writer = TakeWriter(self.path, device_ids, **args)
            while True:
                items = self._take_items()
                end = None in items
                for frames, run in itertools.groupby(items[:items.index(None)] if end else items,
                                                     key=lambda item: item[0] == "frames"):
                    if frames:  # a run of frame blocks: encoded together, one FRMS record each
                        blocks = [value for _, value in run]
                        writer.append_network_blocks(blocks)
                        self.frames_written += sum(map(len, blocks))
                    else:
                        for method, value in run:
                            getattr(writer, method)(*value)
                if end:
                    break
        except (Orient2Error, OSError) as exc:
            self.error = f"{exc.strerror if isinstance(exc, OSError) and exc.strerror else exc}"
        except Exception as exc:  # a bug: say so, keep what is on disk
            self.error = f"internal error writing the take: {exc!r}"
        finally:
            if writer is not None:
                with contextlib.suppress(OSError):
                    writer.close()
            self._done.set()
            with self._lock:
                self._items = []
                self._room.notify_all()

    def _put(self, item: tuple[str, Any] | None) -> None:
        """Queue ``item``; dropped once the thread has stopped (a full queue waits for it, never for a dead one)."""
        with self._lock:
            while len(self._items) >= self._max_queued:
                if self._done.is_set():
                    return
                self._room.wait(0.1)
            if self._done.is_set():
                return
            self._items.append(item)
            if len(self._items) == 1:  # the thread waits only on an empty queue
                self._ready.notify()

    def append(self, frames: list[Frame]) -> None:
        if frames and not self._closed:
            self._put(("frames", frames))

    def mark(self, name: str, time_s: float) -> None:
        self._call("mark", name, time_s)

    def add_calibration(self, calibration: Calibration) -> None:
        self._call("add_calibration", calibration)

    def add_link_stats(self, stats: dict) -> None:
        self._call("add_link_stats", stats)

    def add_battery(self, event: PowerEvent) -> None:
        self._call("add_battery", event.address, event.kind, event.battery_mv, event.charge, event.time_left_s,
                   event.host_time_s)

    def _call(self, method: str, *args: Any) -> None:
        if not self._closed:
            self._put((method, args))

    def close(self) -> None:
        """Queue the end: the thread writes what is queued, fsyncs and closes the file. Returns at once."""
        if not self._closed:
            self._closed = True
            self._put(None)

    @property
    def closing(self) -> bool:
        """:meth:`close` was called (the thread may still be writing what was queued)."""
        return self._closed

    @property
    def done(self) -> bool:
        """The thread has finished (closed, or stopped by an error)."""
        return self._done.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until the file is closed; False on timeout."""
        return self._done.wait(timeout_s)


# ------------------------------------------------------------------------------------------------------ engine


@dataclass
class _Window:
    """A pending stance or heading-pose window and the frames it has gathered."""

    kind: str  # "stance" | "heading"
    window_s: float
    countdown_s: float
    end_by_s: float | None
    start_s: float | None = None
    end_s: float | None = None
    q: list[NDArray[np.float64]] = field(default_factory=list)
    missing: list[NDArray[np.bool_]] = field(default_factory=list)
    first_s: float | None = None
    last_s: float | None = None

    @property
    def pose(self) -> str:
        """What the subject holds, for the prompts."""
        return "stance pose" if self.kind == "stance" else "heading pose (both arms lowered 60 deg)"


@dataclass
class _Take:
    journal: Journal
    seconds: float | None
    capture_start_s: float | None
    counters: LinkCounters
    after_stance: bool  # started while a stance window was pending: the capture starts when it closes
    block: list[Frame] = field(default_factory=list)
    capture_t0: float | None = None
    stance_frames: int = 0
    calibration: Calibration | None = None


class Capture:
    """The capture engine (module docstring). ``device_ids``: the frames' devices, in capture order.
    ``skeleton``/``mapping`` (set later with :meth:`set_body` if unknown yet): what is calibrated and posed;
    ``calibration``: one to pose with already; ``stance``/``heading_rad``: the stance pose calibrations assume
    (:func:`~orient2_core.body.stance.stance_pose`; default the rest pose). ``plugins`` get every posed frame;
    ``live_pose``: keep :attr:`posed` (the newest frame, posed) for a live view. ``flush_s``: frames are handed to
    the journal in blocks of at most this much host time (a crash loses at most that, plus the queue's ms).
    ``link_stats()``: the link's statistics for a take that ends without being given them (e.g. by its length)."""

    def __init__(self, device_ids: Sequence[int], rate_hz: float, *, skeleton: Skeleton | None = None,
                 mapping: Mapping | None = None, calibration: Calibration | None = None,
                 stance: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None, heading_rad: float = 0.0,
                 plugins: Sequence[FramePlugin] = (), live_pose: bool = False, meters_per_unit: float = 0.01,
                 link_stats: Callable[[], dict] | None = None, flush_s: float = 0.03) -> None:
        self.device_ids = tuple(int(d) for d in device_ids)
        self.rate_hz = float(rate_hz)
        self.stance = stance
        self.heading_rad = float(heading_rad)
        self.live_pose = live_pose
        self.link_stats = link_stats
        self.meters_per_unit = float(meters_per_unit)
        self.flush_s = float(flush_s)
        self.counters = LinkCounters(len(self.device_ids))
        self.last_time_s: float | None = None
        self.last_frame: Frame | None = None
        self.posed: PosedFrame | None = None
        self.plugins = PluginRunner(list(plugins), max_queued=int(self.rate_hz) + 1)  # a second of frames
        self.skeleton: Skeleton | None = None
        self.mapping: Mapping | None = None
        self.calibration: Calibration | None = None
        self._columns = np.zeros(0, np.int64)
        self._poser: Poser | None = None
        self._window: _Window | None = None
        self._take: _Take | None = None
        self._events: list[Event] = []
        self._journals: list[Journal] = []
        if skeleton is not None and mapping is not None:
            self.set_body(skeleton, mapping, calibration)

    # ------------------------------------------------------------------------------------------------ set-up

    def set_body(self, skeleton: Skeleton, mapping: Mapping, calibration: Calibration | None = None) -> None:
        """Calibrate and pose ``skeleton`` through ``mapping`` (every mapped device must be in the capture);
        ``calibration`` (None: calibrate first) must fit them."""
        mapping.validate(skeleton)
        absent = [d for d in mapping.device_ids if d not in self.device_ids]
        if absent:
            raise LinkError(f"mapped device(s) {absent} are not in this capture ({list(self.device_ids)})")
        self.skeleton, self.mapping = skeleton, mapping
        self._columns = np.array([self.device_ids.index(d) for d in mapping.device_ids], np.int64)
        self._window = None  # a pending window was for the old body
        if self._take is not None:
            self._take.after_stance = False
        self._set_calibration(calibration)

    def _set_calibration(self, calibration: Calibration | None) -> None:
        if calibration is not None:
            calibration.check(self.skeleton)
        self.calibration = calibration
        self._poser = None if calibration is None else Poser(self.skeleton, calibration)
        self.posed = None

    # ------------------------------------------------------------------------------------------------- state

    @property
    def recording(self) -> bool:
        return self._take is not None

    @property
    def take_path(self) -> Path | None:
        return None if self._take is None else self._take.journal.path

    @property
    def journal(self) -> Journal | None:
        return None if self._take is None else self._take.journal

    @property
    def columns(self) -> NDArray[np.int64]:
        """Each mapped device's column in a frame, in ``mapping.device_ids`` order."""
        return self._columns

    @property
    def calibrating(self) -> bool:
        """A stance window is pending."""
        return self._window is not None and self._window.kind == "stance"

    def window_state(self) -> tuple[str, str, float] | None:
        """None, or (``"stance"`` | ``"heading"``, ``"countdown"`` | ``"hold"``, seconds left on the take's clock)
        while a window is pending."""
        s = self._window
        if s is None:
            return None
        now = self.last_time_s
        if s.start_s is None or now is None:
            return (s.kind, "countdown", s.countdown_s) if s.countdown_s > 0 else (s.kind, "hold", s.window_s)
        if now < s.start_s:
            return s.kind, "countdown", s.start_s - now
        return s.kind, "hold", max(0.0, s.end_s - now)

    # ---------------------------------------------------------------------------------------------- commands

    def begin_stance(self, window_s: float, countdown_s: float = 0.0, end_by_s: float | None = None) -> None:
        """Calibrate from the frames of a ``window_s`` window starting ``countdown_s`` after the next frame (ending
        at ``end_by_s`` at the latest); the subject holds the stance. Replaces a pending window."""
        if self.mapping is None:
            raise MappingError("nothing to calibrate: no skeleton and mapping (pick a rig with a mapping first)")
        if not window_s > 0 or countdown_s < 0:
            raise MappingError(f"a stance window needs a positive length and no negative countdown, got "
                               f"{window_s} s after {countdown_s} s")
        self._window = _Window("stance", float(window_s), float(countdown_s), end_by_s)

    def begin_heading(self, window_s: float, countdown_s: float = 0.0) -> None:
        """Estimate the subject's heading and every strap's yaw from the frames of a ``window_s`` window starting
        ``countdown_s`` after the next frame, the subject holding the heading pose
        (:func:`~orient2_core.body.stance.second_stance`: the stance with both arms lowered 60°), and the current
        stance calibration. Events ``heading`` (the new calibration) or ``heading_failed`` (why; the calibration
        stays). Replaces a pending heading window; refused while calibrating or uncalibrated."""
        if self.calibration is None or self.calibrating:
            raise MappingError("calibrate in the stance first: the heading pose is judged against it")
        if not window_s > 0 or countdown_s < 0:
            raise MappingError(f"a heading window needs a positive length and no negative countdown, got "
                               f"{window_s} s after {countdown_s} s")
        self._window = _Window("heading", float(window_s), float(countdown_s), None)

    def start_recording(self, path: str | os.PathLike[str], *, seconds: float | None = None,
                        capture_start_s: float | None = None, meta: dict | None = None,
                        overwrite: bool = False) -> None:
        """Open a take at ``path`` (see the module docstring for where its capture starts and ends). The file is
        created on the journal's thread; a failure there ends the take with an ``error`` event."""
        if self._take is not None:
            raise LinkError(f"already recording to {self._take.journal.path}")
        if seconds is not None and not seconds > 0:
            raise MappingError(f"a take's length must be positive, got {seconds} s")
        check_overwrite(path, overwrite)
        journal = Journal(path, self.device_ids, rate_hz=self.rate_hz, skeleton=self.skeleton, mapping=self.mapping,
                          meta=meta, overwrite=overwrite)
        self._journals = [j for j in self._journals if not j.done] + [journal]
        take = self._take = _Take(journal, seconds, capture_start_s, LinkCounters(len(self.device_ids)),
                                  after_stance=self.calibrating)
        if self.calibration is not None:
            journal.add_calibration(self.calibration)
            take.calibration = self.calibration
        _RECORDING.add(self)
        if not take.after_stance and self.last_time_s is not None:
            self._start_capture(capture_start_s if capture_start_s is not None else self.last_time_s)

    def stop(self, reason: EndReason = EndReason.STOP, link_stats: dict | None = None) -> TakeSummary | None:
        """End the take (if any) for ``reason``: its last frames, ``capture_end`` and the link statistics
        (``link_stats``, e.g. the network's, plus this capture's counters and the reason) are queued and the journal
        closed on its thread (:meth:`Journal.wait` to wait for it). The capture goes on. Returns the summary."""
        take, self._take = self._take, None
        if take is None:
            return None
        _RECORDING.discard(self)
        journal = take.journal
        try:
            self._flush(take)
            if link_stats is None and self.link_stats is not None:
                link_stats = self.link_stats()
        except Exception as exc:  # the take must end whatever fails here
            link_stats = {"error": f"{type(exc).__name__}: {exc}"}
        t1 = None
        if take.capture_t0 is not None and self.last_time_s is not None:
            t1 = self.last_time_s
            if reason is EndReason.COMPLETE and take.seconds is not None:
                t1 = take.capture_t0 + take.seconds
            journal.mark("capture_end", t1)
        link = {**(link_stats or {}), "capture": take.counters.as_dict(self.device_ids), "end_reason": str(reason)}
        journal.add_link_stats(link)
        journal.close()
        span = 0.0 if t1 is None else t1 - take.capture_t0
        summary = TakeSummary(str(journal.path), take.counters.frames, take.stance_frames, span,
                              take.counters.loss_fraction, reason, link, take.calibration, journal.error,
                              self.plugin_report())
        self._emit("take_ended", f"take {journal.path.name} ended ({reason})", summary=summary)
        return summary

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until every take this capture ended is closed on disk; False on timeout."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        return all(j.wait(None if end is None else max(0.0, end - time.monotonic())) for j in self._journals
                   if j is not self.journal)

    def close(self, reason: EndReason = EndReason.STOP, link_stats: dict | None = None) -> TakeSummary | None:
        """End the take (:meth:`stop`), drop a pending stance window and close the plugins."""
        summary = self.stop(reason, link_stats)
        self._window = None
        self.plugins.close()
        return summary

    def set_plugins(self, plugins: Sequence[FramePlugin]) -> None:
        """Run ``plugins`` from now on (those no longer listed are closed), e.g. when Stream VMC is switched."""
        self.plugins.replace(plugins)

    def plugin_report(self) -> dict:
        """What each plugin handled and dropped, and the error that switched one off."""
        runner = self.plugins
        errors = runner.errors
        return {name: {"handled": n, "dropped": runner.dropped[name], **({"error": errors[name]} if name in errors
                                                                          else {})}
                for name, n in runner.handled.items()}

    def battery(self, event: PowerEvent) -> str | None:
        """A device's battery report: journalled when recording; the one line to say for a low battery or a
        brown-out (None for a routine reading)."""
        if self._take is not None:
            self._take.journal.add_battery(event)
        return None if event.kind == "reading" else event.describe()

    # ------------------------------------------------------------------------------------------------ frames

    def feed(self, frames: Sequence[Frame]) -> list[Event]:
        """Handle ``frames`` (in order, as the network delivers them); returns what happened. Never blocks."""
        runner = self.plugins if self.plugins else None
        for frame in frames:
            if tuple(frame.devices) != self.device_ids:
                raise LinkError(f"frame devices {list(frame.devices)} are not the capture's {list(self.device_ids)}")
            t = float(frame.frame_time_s)
            present = frame.present
            self.counters.add(frame, present)
            self.last_time_s, self.last_frame = t, frame
            if self._window is not None:
                self._window_frame(frame, t)
            take = self._take
            if take is not None:
                if take.capture_t0 is None and not take.after_stance:
                    self._start_capture(take.capture_start_s if take.capture_start_s is not None else t)
                take.counters.add(frame, present)
                take.block.append(frame)
                if frame.host_time_s - take.block[0].host_time_s >= self.flush_s:
                    self._flush(take)
                if take.seconds is not None and take.capture_t0 is not None \
                        and t >= take.capture_t0 + take.seconds + 2.0 / self.rate_hz:
                    self.stop(EndReason.COMPLETE)
            if runner is not None and self._poser is not None:
                runner.submit(self._pose(frame))
        if self.live_pose and self._poser is not None and frames and runner is None:
            self._pose(frames[-1])
        take = self._take
        if take is not None and take.journal.error is not None:
            self.stop(EndReason.ERROR)
        events, self._events = self._events, []
        return events

    def _pose(self, frame: Frame) -> PosedFrame:
        q = frame.quat[self._columns]
        local, held = self._poser.pose_frame(q, np.isnan(q[:, 0]))
        cal = self.calibration
        flags = {"live"} | ({"recording"} if self._take is not None else set())
        posed = self.posed = PosedFrame(float(frame.frame_time_s), float(frame.host_time_s), self.skeleton, local,
                                        np.asarray(cal.stance_translations[0], np.float64), held,
                                        self.meters_per_unit, frozenset(flags))
        return posed

    def _flush(self, take: _Take) -> None:
        if take.block:
            block, take.block = take.block, []
            take.journal.append(block)

    def _emit(self, kind: str, text: str, **kw: Any) -> None:
        self._events.append(Event(kind, self.last_time_s if self.last_time_s is not None else float("nan"), text,
                                  **kw))

    def _start_capture(self, t0: float) -> None:
        take = self._take
        take.capture_t0 = float(t0)
        take.journal.mark("capture_start", take.capture_t0)
        self._emit("capture_started", f"recording {take.journal.path.name}")

    def _window_frame(self, frame: Frame, t: float) -> None:
        s = self._window
        if s.start_s is None:
            s.start_s = t + s.countdown_s
            s.end_s = s.start_s + s.window_s if s.end_by_s is None else min(s.start_s + s.window_s, s.end_by_s)
            if s.countdown_s == 0:
                self._emit(f"{s.kind}_started", f"stand still in the {s.pose} for {s.end_s - s.start_s:g} s")
        if t > s.end_s:
            self._window = None
            (self._end_stance if s.kind == "stance" else self._end_heading)(s, t)
            return
        if t < s.start_s:
            return
        if s.first_s is None:
            s.first_s = t
            if s.countdown_s > 0:
                self._emit(f"{s.kind}_started", f"stand still in the {s.pose} for {s.end_s - t:.1f} s")
        s.last_s = t
        q = frame.quat[self._columns]
        s.q.append(q)
        s.missing.append(np.isnan(q[:, 0]))
        if self._take is not None and s.kind == "stance":
            self._take.stance_frames += 1

    def _end_heading(self, s: _Window, t: float) -> None:
        from orient2_core.body.bake import with_heading  # once per heading pose: the engine's import stays light

        try:
            if not s.q:
                raise MappingError("no frame arrived during the heading pose's window")
            q = np.array(s.q)
            result = with_heading(self.skeleton, self.calibration, np.nan_to_num(q), np.array(s.missing))
        except Orient2Error as exc:
            self._emit("heading_failed", f"heading pose not usable: {exc}")
            return
        self._adopt(result, s)
        self._emit("heading", f"heading {np.degrees(result.heading_rad):.1f} deg from {len(s.q)} frames (fit residual "
                   f"{result.extra['heading_residual_deg']:.2f} deg)", calibration=result)

    def _adopt(self, calibration: Calibration, s: _Window) -> None:
        """Pose with ``calibration`` from now on; a take recording gets the window's marks (``{kind}_start``,
        ``{kind}_end``) and the calibration."""
        self._set_calibration(calibration)
        take = self._take
        if take is not None:
            take.journal.mark(f"{s.kind}_start", s.first_s)
            take.journal.mark(f"{s.kind}_end", s.last_s)
            take.journal.add_calibration(calibration)
            take.calibration = calibration

    def _end_stance(self, s: _Window, t: float) -> None:
        take = self._take
        try:
            if not s.q:
                raise LinkError("no frame arrived during the stance window")
            result = calibrate(self.skeleton, self.mapping, np.array(s.q), stance=self.stance,
                               heading_rad=self.heading_rad, missing=np.array(s.missing), valid_from_s=s.last_s)
        except Orient2Error as exc:
            self._emit("calibration_failed", f"calibration failed: {exc}")
        else:
            self._adopt(result, s)
            spread = result.spread_deg
            worst = int(np.argmax(spread))
            self._emit("calibrated", f"calibrated {len(result.device_ids)} devices from {len(s.q)} frames: "
                       f"stillness spread median {np.median(spread):.2f} deg, worst {spread[worst]:.2f} deg "
                       f"(device {result.device_ids[worst]})", calibration=result)
        if take is not None and take.capture_t0 is None and take.after_stance:
            self._start_capture(take.capture_start_s if take.capture_start_s is not None else t)


# ---------------------------------------------------------------------------------------- command-line loop


class StatusLine:
    """A live one-line status on a stream, e.g. stderr: on a terminal rewritten in place (``\r``) at most every
    ``every_s``; otherwise (a log file, a pipe) one line every ``log_every_s``."""

    def __init__(self, stream: TextIO | None = None, every_s: float = 0.25, log_every_s: float = 2.0) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s if self.tty else log_every_s
        self._shown = -np.inf
        self._width = 0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._shown < self.every_s:
            return
        self._shown = now
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """End this status (the next one shows at once)."""
        self._shown = -np.inf
        if self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def device_filter(net: CaptureSource, devices: Sequence[int]) -> str | None:
    """The on-board filter preset (``filter_preset``) every device reports, or None when they differ or the source
    cannot say (no configuration requests, or a device does not answer one)."""
    get = getattr(net, "get_config", None)
    if get is None:
        return None
    try:
        presets = {str(get(d, "filter_preset")) for d in devices}
    except Orient2Error:
        return None
    return presets.pop() if len(presets) == 1 else None


def record(net: CaptureSource, capture: Capture, path: str | os.PathLike[str], *, stance_s: float,
           seconds: float | None = None, capture_start: Callable[[Frame], float] | None = None,
           timeout_s: float = 2.0, status: StatusLine | None = None, say: Callable[[str], None] | None = None,
           meta: dict | None = None, overwrite: bool = False) -> TakeSummary:
    """Record one take from ``net`` with ``capture`` (skeleton and mapping set): check that the capture's devices
    answer discovery, start their capture, hold a ``stance_s`` stance window from the first frame, then journal
    ``seconds`` (None: until Ctrl-C or the link ends). ``capture_start(first_frame)``: the instant the capture
    starts at instead (the stance window then ends there at the latest). Ctrl-C ends the take cleanly (reason
    ``stop``); a link failure during the stance, or before a ``seconds`` take is complete, is raised after the take
    is closed. Unless ``meta`` names it, the take's ``meta`` names the devices' on-board filter (``device_filter``,
    their ``filter_preset``, asked over the link) when they all report the same one. Returns once the journal is
    closed on disk."""
    check_overwrite(path, overwrite)
    answered = {d.address for d in net.discover()}
    absent = [d for d in capture.device_ids if d not in answered]
    if absent:
        raise MappingError(f"mapped device(s) {absent} did not answer discovery (heard: {sorted(answered)})")
    say = say or (lambda _line: None)
    if "device_filter" not in (meta or {}):  # bake models this filter's acceleration lean (body.tilt) when named
        preset = device_filter(net, capture.device_ids)
        meta = {**(meta or {}), **({} if preset is None else {"device_filter": preset})}
    summary: TakeSummary | None = None
    journal: Journal | None = None
    failure: LinkError | None = None
    reason = EndReason.STOP
    capturing_since: tuple[float, int] | None = None  # (wall clock, take frames) at capture_start
    try:
        net.start(capture.device_ids, rate_hz=capture.rate_hz)
        frames = net.frames(timeout_s=timeout_s)
        first = next(frames)
        start_s = None if capture_start is None else capture_start(first)
        capture.link_stats = lambda: _stop_network(net)  # a take complete by its length stops the capture
        capture.begin_stance(stance_s, end_by_s=start_s)
        capture.start_recording(path, seconds=seconds, capture_start_s=start_s, meta=meta, overwrite=overwrite)
        journal = capture.journal
        frame = first
        while summary is None:
            for event in capture.feed([frame]):
                if event.kind in ("stance_started", "calibrated", "calibration_failed") and status is not None:
                    status.end()
                if event.kind == "stance_started":
                    say(event.text)
                elif event.kind == "calibrated":
                    say(f"{event.text}; capturing" + (f" {seconds:g} s" if seconds else " (Ctrl-C to stop)"))
                elif event.kind == "calibration_failed":
                    raise LinkError(event.text)
                elif event.kind == "capture_started":
                    capturing_since = (time.monotonic(), capture.counters.frames)
                elif event.kind == "take_ended":
                    summary = event.summary
            _battery_news(net, capture, say)
            if summary is None:
                if status is not None:
                    _show_status(status, capture, capturing_since)
                frame = next(frames)
    except LinkError as exc:
        reason, failure = EndReason.LINK_LOST, exc
    except KeyboardInterrupt:
        reason = EndReason.STOP
    finally:
        if status is not None:
            status.end()
        if summary is None:
            _battery_news(net, capture, say)
            summary = capture.stop(reason, _stop_network(net))
        capture.link_stats = None
        if net.capturing:
            _stop_network(net)
        if journal is not None:
            journal.wait()
    if summary is None:  # ended before the take was opened
        raise failure or KeyboardInterrupt()
    if failure is not None and (seconds is not None or capturing_since is None):
        raise failure
    if journal is not None and journal.error is not None:
        raise OutputError(f"the take {journal.path} could not be written: {journal.error}")
    return summary


def _battery_news(net: CaptureSource, capture: Capture, say: Callable[[str], None]) -> None:
    """The devices' battery reports that arrived go to the take; a low battery or a brown-out is said, one line."""
    while True:
        try:
            event = net.power_events.get_nowait()
        except queue.Empty:
            return
        if (line := capture.battery(event)) is not None:
            say(line)


def _stop_network(net: CaptureSource) -> dict:
    """Stop the network's capture (if running) and return its link statistics."""
    if not net.capturing:
        return net.stats().as_dict()
    try:
        return net.stop().as_dict()
    except LinkError:
        return net.stats().as_dict()


def _show_status(status: StatusLine, capture: Capture, capturing_since: tuple[float, int] | None) -> None:
    c = capture.counters
    state = capture.window_state()
    if state is not None:
        kind, phase, left = state
        what = "hold still" if phase == "hold" else "countdown"
        status.show(f"{kind}: {what} {left:4.1f} s  frames {c.frames}  loss {c.loss_fraction:.1%}")
    elif capturing_since is not None:
        wall0, frames0 = capturing_since
        status.show(f"recording: {c.frames - frames0} frames  loss {c.loss_fraction:.2%}  "
                    f"elapsed {time.monotonic() - wall0:6.1f} s")
