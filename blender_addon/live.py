"""Live capture in Blender: the bpy side of the core's capture engine — connect, drive the rig, list the takes.

Everything between frames and takes (stance window, calibration, marks, link statistics, the take journal,
posing) is :class:`orient2_core.host.capture.Capture`, the same engine ``orient2 record`` drives. This module
keeps what touches ``bpy`` or must not run on Blender's main thread:

- **Connect** (:func:`start`, :func:`start_simulator`) returns at once: a worker thread starts the built-in
  simulator (a subprocess), opens the port, discovers the devices and starts the capture while the panel shows
  "connecting"; the main-thread timer picks the result up. **Disconnect** ends the take at once (the journal closes
  on its own thread) and stops the link and the simulator on a worker thread.
- The ``bpy.app.timers`` callback drains the network's queue without blocking, feeds every frame to the engine
  and writes the newest posed frame to the rig in one ``foreach_set`` (:class:`RigPoser`). Journal writes and
  fsyncs happen on the engine's writer thread, never here. While a session is open, the objects that existed
  when it opened (Blender's, every add-on's) are kept out of the garbage collector's scans (``gc.freeze``): a full
  collection, on whichever thread it falls, holds the GIL and so the main thread for as long as it scans, and
  would otherwise scan the whole process; it then scans only what was made since.
- **Takes are never lost**: a take is listed in the scene's take list when it starts, so whatever ends it (Stop,
  link loss, reconnecting, a write error, loading another file, quitting: each recorded as the take's end
  reason) it is listed and saved with the .blend; the default folder (:func:`default_take_dir`) is persistent.

One session at a time (:func:`current`).
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import json
import os
import queue
import select
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from orient2_core.body import stance
from orient2_core.body.mapping import Mapping
from orient2_core.errors import LinkError, Orient2Error
from orient2_core.host.capture import Capture, EndReason, LinkCounters, TakeSummary, device_filter
from orient2_core.host.network import DeviceInfo, DeviceStatus, Frame
from orient2_core.host.plugins import FramePlugin
from orient2_core.host.source import CaptureSource, open_source
from orient2_core.host.vmc import meters_per_unit
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation, Skeleton

from . import character
from .armature import rig_rest, skeleton_from_armature
from .pose_math import PoseConverter

__all__ = ["CALIBRATION_PROP", "SIM_HOLD_S", "Counters", "LiveSession", "RigPoser", "current", "default_take_dir",
           "list_take", "on_load_pre", "rig_calibration", "rig_mapping", "shutdown", "start", "start_simulator"]

CALIBRATION_PROP = "orient2_calibration"
TIMER_INTERVAL_S = 1.0 / 120.0
#: the built-in simulator's subject holds the clip's first frame (the stance) this long before playing the clip
SIM_HOLD_S = 8.0
_STATS_INTERVAL_S = 0.5
_SIMULATOR_START_S = 60.0  # a clip-driven emulator builds its devices' filters first


def rig_mapping(obj: bpy.types.Object) -> Mapping:
    """The rig's device → bone rows as a core Mapping."""
    return Mapping({row.device: row.bone for row in obj.orient2_mapping})


def rig_calibration(obj: bpy.types.Object, skeleton: Skeleton, mapping: Mapping) -> stance.Calibration | None:
    """The calibration stored on the rig, with the mounting offsets of its mapping rows; None if it does not fit."""
    text = obj.get(CALIBRATION_PROP)
    if not text:
        return None
    cal = stance.Calibration.from_dict(json.loads(text))
    if cal.joint_names != tuple(skeleton.names) or cal.mapping.joints != mapping.joints:
        return None
    offsets = {row.device: tuple(row.offset) for row in obj.orient2_mapping}
    sensor_to_segment = quat.normalize(np.array([offsets[d] for d in cal.device_ids], np.float64))
    return stance.Calibration(cal.mapping, cal.joint_names, sensor_to_segment, cal.heading_rad, cal.stance_rotations,
                              cal.stance_translations, cal.spread_deg, cal.stance_error_deg, cal.n_samples,
                              cal.valid_from_s, cal.extra)


def _store_calibration(obj: bpy.types.Object, cal: stance.Calibration) -> None:
    obj[CALIBRATION_PROP] = json.dumps(cal.to_dict())
    offsets = dict(zip(cal.device_ids, cal.sensor_to_segment, strict=True))
    for row in obj.orient2_mapping:
        if row.device in offsets:
            row.offset = offsets[row.device]


def default_take_dir() -> Path:
    """Where Record writes when the scene names no folder: the extension's user directory (``takes``) when
    installed as an extension, else ``orient2/takes`` in Blender's user data folder; persistent either way (never
    Blender's session temp folder, which is gone after quitting)."""
    package = __package__ or ""
    path = None
    if package.startswith("bl_ext.") and hasattr(bpy.utils, "extension_path_user"):
        with contextlib.suppress(Exception):
            path = bpy.utils.extension_path_user(package, path="takes", create=True)
    if not path:
        path = bpy.utils.user_resource("DATAFILES", path=os.path.join("orient2", "takes"), create=True)
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def list_take(scene: bpy.types.Scene, path: Path) -> None:
    """List ``path`` in ``scene``'s takes (once)."""
    takes = scene.orient2.takes
    if str(path) not in [t.filepath for t in takes]:
        item = takes.add()
        item.name, item.filepath = path.stem, str(path)
        scene.orient2.takes_index = len(takes) - 1


class RigPoser:
    """Writes one frame of joint-local rotations (skeleton order, Y-up) to a rig's pose bones in one call."""

    def __init__(self, obj: bpy.types.Object, skeleton: Skeleton) -> None:
        rest = rig_rest(obj, skeleton.names)
        self.obj = obj
        self.joints = np.flatnonzero(rest.present)
        self.convert = PoseConverter(rest.rotations[self.joints], rest.axes)  # the object as placed now, as a bake
        bones = obj.pose.bones
        self.bones = np.array([bones.find(skeleton.names[j]) for j in self.joints])
        for j in self.joints:
            bones[skeleton.names[j]].rotation_mode = "QUATERNION"
        self.buffer = np.empty(len(bones) * 4, np.float32)
        bones.foreach_get("rotation_quaternion", self.buffer)
        self._rows = self.buffer.reshape(-1, 4)

    def write(self, q_local: np.ndarray) -> None:
        """Pose the rig: ``q_local`` (J, 4) local rotations of the skeleton's joints."""
        self._rows[self.bones] = self.convert.frame(q_local[self.joints])
        self.obj.pose.bones.foreach_set("rotation_quaternion", self.buffer)
        self.obj.update_tag()


@dataclass
class Counters:
    """What the Source panel shows: the engine's stream counters (:class:`LinkCounters`: frames, loss per device)
    and the display's own. ``frames_skipped``: frames not displayed because a newer one was there (all are still
    recorded); ``apply_ms``: main-thread cost of the last pose; ``queue_ms``: how long the newest frame waited
    between arrival and display; ``link_latency_p50_ms``: the host API's device-sample → frame-out latency (median,
    refreshed twice a second); ``tick_ms``: the last timer callback's duration."""

    link: LinkCounters = field(default_factory=lambda: LinkCounters(0))
    frames_applied: int = 0
    frames_skipped: int = 0
    apply_ms: float = 0.0
    queue_ms: float = 0.0
    tick_ms: float = 0.0
    link_latency_p50_ms: float | None = None

    @property
    def frames_in(self) -> int:
        return self.link.frames

    @property
    def frames_lost(self) -> int:
        return self.link.frames_lost

    @property
    def loss_fraction(self) -> float:
        return self.link.loss_fraction

    def loss_per_device(self, addresses: tuple[int, ...]) -> dict[int, float]:
        return self.link.loss_per_device(addresses) if self.link.n_devices else dict.fromkeys(addresses, 0.0)


@dataclass
class _Connection:
    """What the connect worker hands to the main thread."""

    net: CaptureSource
    devices: list[DeviceInfo]
    statuses: dict[int, DeviceStatus]
    device_filter: str | None  # the on-board filter preset every device runs (None: they differ or cannot say)


#: Whether an open session keeps the objects older than it out of the garbage collector's scans (module docstring).
GC_FREEZE = True


class LiveSession:
    """One connection to a basestation, driven by :meth:`tick` on the main thread (module docstring)."""

    def __init__(self, url: str, rate_hz: float, *, simulator: tuple[int, str, float] | None = None,
                 discover_window_ms: int = 200, plugins: Sequence[FramePlugin] = ()) -> None:
        self.url = url
        self.plugins = tuple(plugins)
        self._vmc_target: str | None = None  # Stream VMC's receiver, "vmc:HOST:PORT" (set_vmc)
        self.warnings: list[str] = []  # what the user should know of the rig being driven (e.g. its Character)
        self._vmc_sender = None
        self.rate_hz = float(rate_hz)
        self.net: CaptureSource | None = None
        self.devices: list[DeviceInfo] = []
        self.statuses: dict[int, DeviceStatus] = {}
        self.capture: Capture | None = None
        self.counters = Counters()
        self.status = "connecting"
        self.error: str | None = None
        self.rig: bpy.types.Object | None = None
        self.skeleton: Skeleton | None = None
        self.mapping: Mapping | None = None
        self.writer: RigPoser | None = None
        self.last_frame: Frame | None = None
        self.last_take: TakeSummary | None = None
        self.heading_result: str | None = None  # what the last heading pose gave (or why it could not)
        self.device_filter: str | None = None  # journalled with every take: bake models its acceleration lean
        self.simulator: subprocess.Popen | None = None
        self.sim_clip: Animation | None = None  # the built-in simulator's clip (its first frame is the stance)
        self._pending_rig: bpy.types.Object | None = None
        self._scene: bpy.types.Scene | None = None
        self._next_stats_s = 0.0
        self._result: queue.Queue[_Connection | BaseException] = queue.Queue(maxsize=1)
        self._closed = threading.Event()
        self._cancel = threading.Event()
        self._worker = threading.Thread(target=self._connect, args=(simulator, discover_window_ms),
                                        name="orient2-connect", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------------------------------- connecting

    def _connect(self, simulator: tuple[int, str, float] | None, discover_window_ms: int) -> None:
        """Worker thread: (simulator,) port, discovery, statuses, capture start. No bpy here."""
        net = None
        try:
            url = self.url if simulator is None else self._start_simulator(*simulator)
            net = open_source(url)
            devices = sorted(net.discover(window_ms=discover_window_ms), key=lambda d: d.address)
            if not devices:
                raise LinkError(f"no device answered discovery on {url}")
            statuses = {}
            for d in devices:
                with contextlib.suppress(Orient2Error):
                    statuses[d.address] = net.status(d.address)
            preset = device_filter(net, [d.address for d in devices])
            if self._cancel.is_set():
                raise LinkError("connect cancelled")
            net.start([d.address for d in devices], rate_hz=self.rate_hz)
            self._result.put(_Connection(net, devices, statuses, preset))
        except BaseException as exc:
            if net is not None:
                with contextlib.suppress(Exception):
                    net.close()
            self._stop_simulator()
            self._result.put(exc)

    def _start_simulator(self, n_devices: int, clip: str, hold_s: float) -> str:
        """Start ``orient2 basestation --simulate N [--motion CLIP]`` (a subprocess serving a pty); with a clip,
        its subject holds the clip's first frame for ``hold_s`` before playing it. Returns the pty's path."""
        core_dir = str(Path(sys.modules["orient2_core"].__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [core_dir, os.environ.get("PYTHONPATH")])),
               # its devices' many tiny spline solves: BLAS threads only fight Blender for the cores (start-up 6.3 s
               # against 1.3 s single-threaded beside two busy processes on two cores; bench/README.md)
               "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, "-m", "orient2_core.cli", "basestation", "--simulate", str(int(n_devices))]
        held = None
        if clip:
            from orient2_core.formats.bvh import read_bvh, write_bvh
            from orient2_core.sim.simulation import held_clip

            self.sim_clip = read_bvh(clip)
            fd, held = tempfile.mkstemp(prefix="orient2-sim-", suffix=".bvh")
            os.close(fd)
            write_bvh(held_clip(self.sim_clip, hold_s), held)
            cmd += ["--motion", held]
        try:
            proc = self.simulator = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                                     stderr=subprocess.PIPE, env=env, text=True)
            ready, _, _ = select.select([proc.stdout], [], [], _SIMULATOR_START_S)
            path = proc.stdout.readline().strip() if ready else ""
        finally:
            if held is not None:
                with contextlib.suppress(OSError):
                    os.unlink(held)  # read by the simulator once it printed its port (or it failed)
        if not path:
            proc.kill()
            detail = proc.stderr.read().strip().splitlines()
            raise LinkError(f"the simulator did not start: {detail[-1] if detail else 'no output'}")
        return path

    def _finish_connect(self) -> bool:
        """Main thread: take the worker's result, if there; False if the connection failed."""
        try:
            result = self._result.get_nowait()
        except queue.Empty:
            return True
        if isinstance(result, BaseException):
            self.status = "connect failed"
            self.error = str(result) if isinstance(result, Orient2Error | OSError) else repr(result)
            self._closed.set()
            return False
        self.net, self.devices, self.statuses = result.net, result.devices, result.statuses
        self.device_filter = result.device_filter
        self.capture = Capture(self.addresses, self.rate_hz, live_pose=True, link_stats=self._link_stats,
                               plugins=self._plugins())
        self.counters.link = self.capture.counters
        self.status = "streaming"
        rig, self._pending_rig = self._pending_rig, None
        if rig is not None:
            try:
                self.set_rig(rig)
            except Orient2Error as exc:
                self.error = f"rig not driven: {exc}"
        return True

    @property
    def connecting(self) -> bool:
        return self.status == "connecting"

    def wait_connected(self, timeout_s: float = 60.0) -> None:
        """Block until connected (for scripts and tests; the UI never calls this)."""
        end = time.monotonic() + timeout_s
        while self.connecting:
            if time.monotonic() > end:
                raise LinkError("timed out connecting")
            time.sleep(0.005)
            self._finish_connect()

    # ------------------------------------------------------------------------------------------------ state

    @property
    def addresses(self) -> tuple[int, ...]:
        return tuple(d.address for d in self.devices)

    @property
    def recording(self) -> bool:
        return self.capture is not None and self.capture.recording

    @property
    def take_path(self) -> Path | None:
        return None if self.capture is None else self.capture.take_path

    @property
    def calibration(self) -> stance.Calibration | None:
        return None if self.capture is None else self.capture.calibration

    @property
    def columns(self) -> np.ndarray:
        """The mapped devices' columns in a frame (mapping order)."""
        return self.capture.columns

    @property
    def calibration_state(self) -> str:
        """"", or "countdown 2.4 s" / "hold still 0.7 s" while calibrating (prefixed "heading pose: " for the
        heading pose's window)."""
        state = None if self.capture is None else self.capture.window_state()
        if state is None:
            return ""
        kind, phase, left = state
        text = f"countdown {left:.1f} s" if phase == "countdown" else f"hold still {left:.1f} s"
        return text if kind == "stance" else f"heading pose: {text}"

    @property
    def heading_pending(self) -> bool:
        state = None if self.capture is None else self.capture.window_state()
        return state is not None and state[0] == "heading"

    def _link_stats(self) -> dict:
        return {} if self.net is None else self.net.stats().as_dict()

    # ---------------------------------------------------------------------------------------------- set-up

    def set_rig(self, obj: bpy.types.Object) -> None:
        """Drive ``obj`` with its mapping (and its stored calibration, if it fits); while connecting, once
        connected."""
        if self.capture is None:
            self._pending_rig = obj
            return
        skeleton = skeleton_from_armature(obj)
        mapping = rig_mapping(obj)
        writer = RigPoser(obj, skeleton)
        self.capture.set_body(skeleton, mapping, rig_calibration(obj, skeleton, mapping))
        self.capture.meters_per_unit = meters_per_unit(skeleton)  # what frame plugins (VMC: metres) are told
        sim = self.sim_clip
        same = sim is not None and tuple(sim.skeleton.names) == tuple(skeleton.names)
        self.capture.stance = stance.stance_pose(skeleton, sim, 0) if same else None
        self.rig, self.skeleton, self.mapping, self.writer = obj, skeleton, mapping, writer
        # the scene's Character (retargeted), or a Rigify rig through its FK controls, rides on the same pose
        self.warnings = character.attach(self, bpy.context.scene.orient2)

    def calibrate(self, countdown_s: float, window_s: float) -> None:
        """Capture the stance after ``countdown_s``, averaging ``window_s`` of frames (the subject stands still)."""
        if self.capture is None or self.mapping is None:
            raise LinkError("no rig to calibrate: pick a rig with a mapping first")
        self.capture.begin_stance(window_s, countdown_s)

    def heading_pose(self, countdown_s: float, window_s: float) -> None:
        """After ``countdown_s``, estimate the heading from ``window_s`` of the heading pose (the engine's window:
        every frame of it); the calibration it gives is stored on the rig, or the reason goes to the error line."""
        if self.capture is None or self.mapping is None:
            raise LinkError("no rig to calibrate: pick a rig with a mapping first")
        self.heading_result = None
        self.capture.begin_heading(window_s, countdown_s)

    def start_recording(self, path: Path) -> None:
        """Start a take at ``path`` and list it in the current scene at once."""
        if self.capture is None:
            raise LinkError("not streaming: Connect first")
        meta = {"source": "blender", "blender": bpy.app.version_string,
                **({} if self.device_filter is None else {"device_filter": self.device_filter})}
        self.capture.start_recording(path, meta=meta)
        self._scene = bpy.context.scene
        list_take(self._scene, Path(path))

    def stop_recording(self, reason: EndReason = EndReason.STOP) -> Path | None:
        """End the take (its journal closes on the engine's thread; everything fed is kept); returns its path."""
        if self.capture is None:
            return None
        summary = self.capture.stop(reason)
        if summary is None:
            return None
        self.last_take = summary
        return Path(summary.path)

    # -------------------------------------------------------------------------------------------- main thread

    def set_vmc(self, host: str | None, port: int = 39539) -> None:
        """Stream every posed frame to the VMC receiver ``host:port`` (None: stop) as one more frame plugin, on a
        thread of its own that never holds up the viewport or the take (docs/vmc.md); applied once connected."""
        self._vmc_target = f"vmc:{host}:{int(port)}" if host else None
        if self.capture is not None:
            self.capture.set_plugins(self._plugins())

    def _plugins(self) -> list[FramePlugin]:
        """The session's plugins, with the VMC sender (the running one, or a new one for a new target)."""
        from orient2_core.host.vmc import VmcSender

        sender = self._vmc_sender
        if sender is not None and sender.name != self._vmc_target:
            sender = None
        if sender is None and self._vmc_target is not None:
            host, port = self._vmc_target.removeprefix("vmc:").rsplit(":", 1)
            sender = VmcSender(host, int(port))
        self._vmc_sender = sender
        return [*self.plugins, *([sender] if sender is not None else [])]

    @property
    def vmc_status(self) -> str:
        """"" without Stream VMC, else what the sender did."""
        if self._vmc_sender is None or self.capture is None:
            return ""
        report = self.capture.plugin_report().get(self._vmc_sender.name, {})
        text = f"{self._vmc_sender.name}: {report.get('handled', 0)} sent, {report.get('dropped', 0)} dropped"
        return text + (f"; off: {report['error']}" if "error" in report else "")

    def drain(self) -> list[Frame]:
        """Every frame queued so far, without blocking."""
        frames: list[Frame] = []
        q = self.net.queue
        with contextlib.suppress(queue.Empty):
            while True:
                frames.append(q.get_nowait())
        return frames

    def tick(self) -> bool:
        """Handle what happened since the last call; False once the session is over (link gone, connect failed)."""
        if self.connecting and not self._finish_connect():
            return False
        if self.capture is None:
            return True
        frames = self.drain()
        if frames:
            for event in self.capture.feed(frames):
                self._on_event(event)
            self._apply(frames)
        while not self.net.power_events.empty():  # battery reports: into the take; a low one shows as the error
            line = self.capture.battery(self.net.power_events.get_nowait())
            if line is not None:
                self.error = line
        now = time.monotonic()
        if now >= self._next_stats_s:
            self._next_stats_s = now + _STATS_INTERVAL_S
            self.counters.link_latency_p50_ms = self.net.stats().latency_ms.get("p50")
        if self.net.error is not None and self.net.queue.empty():
            self.error = str(self.net.error)
            self.status = "link lost"
            self.stop_recording(EndReason.LINK_LOST)
            return False
        return True

    def _on_event(self, event) -> None:
        if event.kind in ("heading", "heading_failed"):
            self.heading_result = event.text
        if event.kind in ("calibrated", "heading"):
            _store_calibration(self.rig, event.calibration)
            self.error = None
        elif event.kind in ("calibration_failed", "heading_failed"):
            self.error = event.text
        elif event.kind == "take_ended":
            self.last_take = event.summary
            if event.summary.reason is EndReason.ERROR:
                self.error = f"recording stopped: {event.summary.error}"

    def _apply(self, frames: list[Frame]) -> None:
        c = self.counters
        c.frames_skipped += len(frames) - 1
        posed = self.capture.posed
        if self.writer is None or posed is None:
            return
        t0 = time.perf_counter()
        self.writer.write(posed.local_q)
        self.last_frame = frames[-1]
        c.frames_applied += 1
        c.apply_ms = (time.perf_counter() - t0) * 1e3
        c.queue_ms = (time.monotonic() - frames[-1].host_time_s) * 1e3

    def close(self, reason: EndReason = EndReason.STOP, *, wait: bool = False) -> None:
        """End the take (kept, with ``reason``) at once; stop the link, close the port and end the simulator on a
        worker thread (``wait``: here)."""
        self._cancel.set()
        if self.capture is not None:
            summary = self.capture.close(reason)
            if summary is not None:
                self.last_take = summary
        self.status = "disconnected"
        if wait:
            self._shut()
        else:
            threading.Thread(target=self._shut, name="orient2-disconnect", daemon=True).start()

    def _shut(self) -> None:
        try:
            if self.capture is None:  # still connecting: let the worker finish, then undo what it did
                self._worker.join(timeout=_SIMULATOR_START_S + 10)
                with contextlib.suppress(queue.Empty):
                    result = self._result.get_nowait()
                    if isinstance(result, _Connection):
                        self.net = result.net
            if self.net is not None:
                if self.net.capturing:
                    with contextlib.suppress(Orient2Error):
                        self.net.stop(read_status=False)
                self.net.close()
            if self.capture is not None:
                self.capture.wait(10.0)
            self._stop_simulator()
        finally:
            self._closed.set()

    def _stop_simulator(self) -> None:
        proc = self.simulator
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)
            if proc.poll() is None:
                proc.kill()
        proc.wait()

    def wait_closed(self, timeout_s: float = 15.0) -> bool:
        """Wait until the link, the port and the simulator are closed."""
        return self._closed.wait(timeout_s)


_session: LiveSession | None = None


def current() -> LiveSession | None:
    """The open session, if any (it may have ended on a link error; see its ``status``)."""
    return _session


def _tick() -> float | None:
    session = _session
    if session is None:
        return None
    t0 = time.perf_counter()
    try:
        alive = session.tick()
    except (Orient2Error, OSError) as exc:  # e.g. a take that cannot start: stop recording, keep streaming
        session.error = f"recording stopped: {exc}"
        with contextlib.suppress(Orient2Error, OSError):
            session.stop_recording(EndReason.ERROR)
        alive = True
    except Exception as exc:  # a bug: keep the take, show it, stop the timer (Blender would drop it silently)
        traceback.print_exc()
        session.error = f"live session stopped by an internal error: {exc!r}"
        session.status = "stopped"
        with contextlib.suppress(Exception):
            session.stop_recording(EndReason.ERROR)
        return None
    session.counters.tick_ms = (time.perf_counter() - t0) * 1e3
    _redraw()
    return TIMER_INTERVAL_S if alive else None


def _redraw() -> None:
    wm = bpy.context.window_manager
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def start_simulator(n_devices: int, rate_hz: float, clip: str = "", hold_s: float = SIM_HOLD_S,
                    plugins: Sequence[FramePlugin] = ()) -> LiveSession:
    """Connect to the core's emulated basestation (``orient2 basestation --simulate N [--motion CLIP]``, a
    subprocess serving a pseudo-terminal, POSIX only), like to real hardware (:func:`start`); returns at once.

    Without a clip the devices replay known orientations; a clip drives simulated sensors and on-board filters,
    its subject holding the clip's first frame for ``hold_s`` (calibrate then, the stance being that frame), then
    playing the clip. The subprocess ends with the session. ``plugins`` get every posed frame (:func:`start`)."""
    if os.name != "posix":
        raise LinkError("the built-in simulator needs a POSIX system (it serves a pseudo-terminal)")
    return _open(LiveSession("", rate_hz, simulator=(n_devices, bpy.path.abspath(clip) if clip else "", hold_s),
                             plugins=plugins))


def start(url: str, rate_hz: float, discover_window_ms: int = 200, plugins: Sequence[FramePlugin] = ()) -> LiveSession:
    """Connect to ``url`` (serial path or pyserial URL) and start the capture; returns at once with the session
    "connecting" (the timer finishes it; a failure shows as its ``error``). ``plugins`` (e.g. VMC out) get every
    posed frame once calibrated, on their own threads."""
    return _open(LiveSession(url, rate_hz, discover_window_ms=discover_window_ms, plugins=plugins))


def _open(session: LiveSession) -> LiveSession:
    global _session
    shutdown(EndReason.RECONNECT)
    _session = session
    if GC_FREEZE:
        gc.freeze()  # (module docstring) undone by shutdown
    bpy.app.timers.register(_tick, first_interval=TIMER_INTERVAL_S)
    return session


@bpy.app.handlers.persistent
def on_load_pre(*_args: object) -> None:
    """Before another .blend is loaded: end the session (its rig is about to go away; the take is kept)."""
    shutdown(EndReason.FILE_CHANGE)


def shutdown(reason: EndReason = EndReason.STOP) -> None:
    """Close the session (if any; its take ends with ``reason``) and remove the timer; safe to call at any time,
    e.g. from ``unregister``. Returns at once (the link closes on a worker thread)."""
    global _session
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    session, _session = _session, None
    if session is not None:
        session.close(reason)
        if GC_FREEZE:
            gc.unfreeze()


@atexit.register
def _at_quit() -> None:
    """Blender quits: end the take with reason "quit" and wait until it is on disk."""
    session = _session
    if session is not None:
        with contextlib.suppress(Exception):
            session.close(EndReason.QUIT, wait=True)
