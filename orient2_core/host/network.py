"""The host network API: control an Orient-2 network and receive its frames through any basestation on a serial port.

Everything goes through pyserial (a device path such as ``/dev/ttyUSB0`` or ``/dev/pts/7``, or any
``serial_for_url`` URL) and the wire protocol of :mod:`orient2_core.link.protocol`; this module never imports the
simulator, so real hardware and ``orient2 basestation --simulate N`` look the same to it.

Use::

    with Network.open("/dev/pts/7") as net:
        devices = net.discover()                       # [DeviceInfo(address, serial, firmware_version)]
        net.set_config(3, "rate_hz", 64)               # any key the firmware knows
        net.start([d.address for d in devices], rate_hz=64.0)
        for frame in net.frames(seconds=10):           # or net.queue / net.add_callback(fn) for UIs
            frame.quat, frame.missing                  # (D, 4) float64 (w, x, y, z), NaN rows where missing
        net.stop()
        print(net.stats().as_dict())

Threads: one background reader thread decodes the serial stream. Frames go, in order, to ``net.queue`` (a
thread-safe :class:`queue.Queue`, unbounded so no frame is dropped; a UI thread drains it, e.g. Blender's main-thread
timer; :meth:`Network.start` empties it, so it holds one capture's frames) and to the callbacks registered with
:meth:`Network.add_callback` (called on the reader thread, so keep them short). Command answers are matched to
requests by the packet sequence number; commands from several threads are serialised, and :meth:`Network.stats` may
be read from any thread.

Frames: the basestation sends one :class:`protocol.FrameSamples` per TDMA frame. A frame number that never arrives (a
serial packet destroyed by line noise) is delivered as a frame with every device missing, so consumers see every
frame number once, in order, and never wrong data.

Latency, measured as *device sample instant → frame out of this API*: the basestation stamps time relative to the
capture start (its acknowledgement of :class:`protocol.StartCapture` carries its clock in the ``time_us`` header
field, 0 at the capture start, and each frame carries its start, ``frame_time_us``, on that clock). Every device
samples when it hears the frame's sync, i.e. within the sync's airtime (~0.5 ms) after the frame start, so the
frame start is used as the sample instant (a conservative bound: latencies are overstated by at most that airtime;
the devices' own sample timestamps are on their drifting clocks and are passed through, not used for this). The
host maps the capture clock onto ``time.monotonic()``: offset = midpoint of (request sent, answer read) − the
capture time it carried, from the start's acknowledgement and then every keep-alive's (below), keeping the exchange
with the shortest round trip and rejecting implausible ones (negative or over :data:`MAX_SYNC_RTT_S`), so the mapping
error is at most half that round trip (tens of µs on a pty, under a millisecond on USB serial). Latency figures
are computed from it when asked for, so a late better exchange corrects earlier frames too. A frame's latency is
the instant it is handed out (queued and called back) minus the host time of its start. Over long captures the two
clocks drift apart (±40 ppm ≈ 2.4 ms per minute at worst on real hardware; zero for the emulator, which runs on the
host's clock).

Clocks wrap: every time on the wire is a u32 µs count (71.6 minutes) and frame numbers are u32; the host unwraps
each to an ever-increasing value (a large backwards step is a wrap: :class:`protocol.Unwrapper`), so
``Frame.number``, ``Frame.frame_time_s`` and ``Frame.sample_time_s`` keep increasing through a capture of any
length, and so do the takes and latency figures made of them.

Robustness (docs/protocol.md, "Host loss, repeats and retries"): the port is opened exclusively, so a second
program on it is refused at once; while capturing, the reader thread sends a :class:`protocol.KeepAlive` every
``protocol.KEEPALIVE_S`` (the basestation stops a capture whose host has fallen silent); every command is re-sent
with the same sequence number when its answer is lost or line noise may have destroyed it, within its timeout; a
capture an earlier host left running is stopped by :meth:`Network.discover` and :meth:`Network.start`.

Power: :meth:`Network.status` carries each device's fuel gauge (charge, time left at its present mode and in a
capture) when its firmware has one; :meth:`Network.sleep` puts devices to sleep (they poll their receiver every
``wor_interval_ms`` and answer nothing else, discovery included) and :meth:`Network.wake` wakes them, returning
each one's wake latency (request sent → its Ack read: up to one polling interval). Devices report a low battery
and a brown-out themselves (:class:`protocol.PowerEvent`, in their TDMA slot during a capture): these arrive as
:class:`PowerEvent` records in :attr:`Network.power_events` (a queue) and to :meth:`Network.add_power_callback`
callbacks, and :meth:`Network.stats` lists them, so a device whose cell ran out is a reported event, not a
mystery of lost samples.

Link errors: a port that cannot be opened, a port closed or unplugged under the host, or an unanswered or refused
command raise :class:`LinkError`. Frames already received stay in ``net.queue`` and in the iterator, which raises
the error only after yielding them.
"""

from __future__ import annotations

import abc
import contextlib
import itertools
import math
import queue
import threading
import time
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Self

import numpy as np
import serial
from numpy.typing import NDArray

from orient2_core.errors import LinkError, ProtocolError
from orient2_core.host.port import BAUDRATE, open_port
from orient2_core.link import protocol
from orient2_core.model import quat

__all__ = ["CONFIG_KEYS", "DeviceInfo", "DeviceStatus", "Frame", "LinkStats", "Network", "PowerEvent",
           "percentiles_ms"]

#: Config key whose value is the comma-separated list of a device's configuration keys.
CONFIG_KEYS = "keys"
#: Bytes per calibration upload packet (well inside the radio's 255-byte packet limit).
CALIBRATION_CHUNK_BYTES = 96
#: A request whose answer has not come this long after it was sent is sent again (same ``seq``: idempotent).
RETRY_S = 0.3
_NOISE_RETRY_GAP_S = 0.02  # a request is re-sent at most this often when line noise hits while it waits
#: Clock-sync round trips longer than this are not used (a delayed answer maps the capture clock wrongly).
MAX_SYNC_RTT_S = 0.02
#: Requests in flight at once when a batch is sent (:meth:`Network.configs`, :meth:`Network.statuses`). The protocol
#: allows several (each has its own ``seq``; the basestation keeps each by device and ``seq``), but the devices'
#: half-duplex CSMA radio does not gain from it: the basestation's next request collides with the last one's answer
#: (15 devices' configurations: 0.73 s one at a time, 0.83 s two and 0.86 s four in flight, 1.4 s sixteen, with
#: retries; bench/README.md). One at a time, so a batch only shares the retry loop; raise it for a link that queues.
MAX_OUTSTANDING = 1


@dataclass(frozen=True)
class DeviceInfo:
    """A device that answered discovery."""

    address: int
    serial: int
    firmware_version: int


@dataclass(frozen=True)
class DeviceStatus:
    """A device's :class:`protocol.Status`; ``charge`` (0..1), ``time_left_s`` (at its present mode) and
    ``capture_left_s`` (in a TDMA capture) are None for a device without a fuel gauge."""

    address: int
    battery_mv: int
    rssi_dbm: int
    link_quality: int
    sync_misses: int
    charge: float | None = None
    time_left_s: float | None = None
    capture_left_s: float | None = None


@dataclass(frozen=True)
class PowerEvent:
    """A device reported its cell: ``kind`` "low" (under 10 minutes or 10 % left), "brownout" (empty: it shut
    down) or "reading" (once a minute while capturing), with its voltage, charge and time left at its present mode,
    and the host time it arrived."""

    address: int
    kind: str
    battery_mv: int
    charge: float
    time_left_s: float
    host_time_s: float

    def describe(self) -> str:
        if self.kind == "reading":
            return (f"device {self.address}: battery {self.charge:.0%} ({self.battery_mv / 1e3:.2f} V), "
                    f"{self.time_left_s / 60:.0f} min left")
        if self.kind == "brownout":
            return (f"device {self.address}: battery empty ({self.battery_mv / 1e3:.2f} V), it shut down; its samples "
                    "are missing from here on")
        return (f"device {self.address}: battery low, {self.charge:.0%} ({self.battery_mv / 1e3:.2f} V), about "
                f"{self.time_left_s / 60:.0f} min left")


@dataclass(frozen=True)
class Frame:
    """One TDMA frame as the host sees it.

    ``devices`` are the capture's addresses in slot order; ``sample_time_s`` (D,) each device's own timestamp of
    its sample (its clock, seconds; NaN where missing); ``quat`` (D, 4) float64 (w, x, y, z) device-to-global
    quaternions (NaN rows where missing); ``missing`` the addresses not heard;
    ``host_time_s`` ``time.monotonic()`` when the frame's bytes arrived; ``frame_time_s`` the frame's start on the
    capture clock (``frame_time_s`` and ``sample_time_s`` are unwrapped through the u32 µs wrap: they keep
    increasing however long the capture); ``received`` is False for a frame whose serial packet never arrived (all
    devices missing; its start is counted back from the next frame received)."""

    number: int
    host_time_s: float
    frame_time_s: float
    devices: tuple[int, ...]
    sample_time_s: NDArray[np.float64]
    quat: NDArray[np.float64]
    missing: tuple[int, ...]
    received: bool = True

    @property
    def present(self) -> NDArray[np.bool_]:
        """(D,) True where the device's sample arrived."""
        return ~np.isnan(self.sample_time_s)


def percentiles_ms(values_s: Iterable[float]) -> dict[str, float | None]:
    """p50, p99 and max of durations in seconds, as milliseconds (rounded to µs); None for no values."""
    v = np.asarray(values_s, dtype=np.float64)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": round(float(p50) * 1e3, 3), "p99": round(float(p99) * 1e3, 3), "max": round(float(v.max()) * 1e3, 3)}


@dataclass
class LinkStats:
    """Link statistics of the current (or last) capture.

    ``frames_expected`` counts frame numbers from 0 to the newest seen; ``frames_received`` the frames whose packet
    arrived; ``loss_fraction`` the fraction of expected device samples not received; ``loss_per_device`` the same per
    address; ``sync_misses`` the syncs the devices report missing (summed; read from their status after
    :meth:`Network.stop`, None before); ``latency_ms`` p50/p99/max of the per-frame latency (module docstring),
    whose clock mapping is good to half of ``clock_sync_rtt_ms`` (None, and no latency figures, until one
    exchange with a plausible round trip has been made);
    ``serial`` the stream decoder's counters (CRC errors, malformed packets, discarded bytes)."""

    devices: tuple[int, ...] = ()
    rate_hz: float = 0.0
    duration_s: float = 0.0
    frames_expected: int = 0
    frames_received: int = 0
    loss_fraction: float = 0.0
    loss_per_device: dict[int, float] = field(default_factory=dict)
    sync_misses: int | None = None
    sync_misses_per_device: dict[int, int] = field(default_factory=dict)
    latency_ms: dict[str, float | None] = field(default_factory=dict)
    clock_sync_rtt_ms: float | None = None
    serial: dict[str, int] = field(default_factory=dict)
    power_events: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        """A JSON-ready dict (device-keyed maps get string keys)."""
        return {
            "devices": list(self.devices),
            "rate_hz": self.rate_hz,
            "duration_s": round(self.duration_s, 3),
            "frames_expected": self.frames_expected,
            "frames_received": self.frames_received,
            "loss_fraction": self.loss_fraction,
            "loss_per_device": {str(k): v for k, v in self.loss_per_device.items()},
            "sync_misses": self.sync_misses,
            "sync_misses_per_device": {str(k): v for k, v in self.sync_misses_per_device.items()},
            "latency_ms": self.latency_ms,
            "clock_sync_rtt_ms": self.clock_sync_rtt_ms,
            "serial": self.serial,
            "power_events": self.power_events,
        }


class QueuedSource(abc.ABC):
    """What every capture source shares (:class:`Network`, ``vmc.VmcSource``): a reader thread (``_reader``) fills
    :attr:`queue` with frames, and a failure it meets is kept in ``_error``; :meth:`frames` hands them out in order.
    A source names itself in ``_closed_text`` and says what silence means in :meth:`_idle_text`."""

    queue: queue.Queue[Frame]
    timeout_s: float
    callback_error: Exception | None  # the last exception a frame callback raised
    _callbacks: list[Callable[[Frame], None]]
    _error: LinkError | None
    _reader: threading.Thread
    _closing: threading.Event
    _closed_text = "the capture source is closed"

    def add_callback(self, callback: Callable[[Frame], None]) -> None:
        """Call ``callback(frame)`` for every frame, on the reader thread (an exception it raises is kept in
        :attr:`callback_error` and does not stop the link)."""
        self._callbacks.append(callback)

    def _hand_out(self, frame: Frame, capture: _Capture) -> None:
        """Reader thread: ``frame`` into :attr:`queue` and to the callbacks, its hand-out time into the statistics."""
        self.queue.put(frame)
        for callback in self._callbacks:
            try:
                callback(frame)
            except Exception as exc:  # a consumer's bug must not take the link down: kept for it to see
                self.callback_error = exc
        capture.record_out(frame, time.monotonic())

    def _idle_text(self, wait_s: float) -> str:
        return f"no frame for {wait_s:g} s"

    def _check(self) -> None:
        """Before a request or a capture step: raise the failure the reader met, or that the source is closed."""
        if self._error is not None:
            raise self._error
        if self._closing.is_set():
            raise LinkError(self._closed_text)

    def frames(self, seconds: float | None = None, *, timeout_s: float | None = None) -> Iterator[Frame]:
        """Frames from :attr:`queue` in order, for ``seconds`` of wall time (forever when None), then what is
        already queued. Raises :class:`LinkError` after the frames already received when the link fails, or when
        no frame arrives for ``timeout_s`` (default: the source's ``timeout_s``)."""
        wait_s = self.timeout_s if timeout_s is None else timeout_s
        end = None if seconds is None else time.monotonic() + seconds
        while end is None or time.monotonic() < end:
            left = wait_s if end is None else min(wait_s, max(0.0, end - time.monotonic()))
            try:
                yield self.queue.get(timeout=max(left, 1e-3))
                continue
            except queue.Empty:
                pass
            error = self._failure()
            if error is not None:
                raise error
            if end is None or time.monotonic() + 1e-3 < end:
                raise LinkError(self._idle_text(wait_s))
        while True:  # hand out what is already queued
            try:
                yield self.queue.get_nowait()
            except queue.Empty:
                return

    def _failure(self) -> LinkError | None:
        if self._error is not None or not self._reader.is_alive():
            return self._error or LinkError(self._closed_text)
        return None

    @property
    def error(self) -> LinkError | None:
        """The link failure, once the reader thread has seen one."""
        return self._error

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the reader thread and let go of the port or socket (frames already queued stay)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Capture:
    """Book-keeping of one capture: frame numbering, gap filling, counters, latencies."""

    def __init__(self, devices: tuple[int, ...], rate_hz: float, host_offset_s: float) -> None:
        self.devices = devices
        self.rate_hz = rate_hz
        self.host_offset_s = host_offset_s  # host monotonic time of basestation capture time 0
        self.clock_sync_rtt_s = math.inf  # round trip of the best clock-sync exchange: the offset is good to half
        self.clock_sync_rejected = 0  # exchanges whose round trip was implausible (negative or > MAX_SYNC_RTT_S)
        self.index = {a: i for i, a in enumerate(devices)}
        self.last_sample_us: dict[int, int] = {}  # each device's last sample time, unwrapped
        # the u32 capture clock and frame count, unwrapped to ever-increasing values (a large backwards step is a
        # wrap): the clock is anchored on the start's Ack (:meth:`anchor`) so frames and clock sync agree on it
        self.frame_clock = protocol.Unwrapper(32)
        self.frame_count = protocol.Unwrapper(32)
        self.next_number = 0
        self.received = 0
        self.heard = np.zeros(len(devices), dtype=np.int64)
        self.out_minus_frame_s = array("d")  # host out time − capture-clock frame start, per frame (raw latency)
        self.lock = threading.Lock()
        self.started_host_s = time.monotonic()
        self.last_host_s = self.started_host_s

    def anchor(self, start_clock_us: int) -> None:
        """The capture clock at the start (its Ack's ``time_us``): the first frame time is unwrapped nearest it."""
        with self.lock:
            if self.frame_clock.last is None:
                self.frame_clock.last = start_clock_us

    def frames_from(self, packet: protocol.FrameSamples, host_time_s: float) -> list[Frame]:
        """The host frames this packet completes: gap fillers for lost frame numbers, then the frame itself."""
        with self.lock:
            number = self.frame_count(packet.frame)
            frame_time_s = self.frame_clock(packet.frame_time_us) * 1e-6
        if number < self.next_number:
            return []  # a duplicate or a frame from before the capture started
        d = len(self.devices)
        out = [self._lost(n, host_time_s, frame_time_s - (number - n) / self.rate_hz)
               for n in range(self.next_number, number)]
        sample_s = np.full(d, np.nan)
        raw = np.zeros((d, 4), dtype=np.int16)
        for e in packet.entries:
            i = self.index.get(e.address)
            if i is None:
                continue
            last = self.last_sample_us.get(e.address)
            t_us = e.sample_time_us if last is None else protocol.unwrap(e.sample_time_us, 32, last)
            self.last_sample_us[e.address] = t_us
            sample_s[i] = t_us * 1e-6
            raw[i] = e.q_int16
        present = ~np.isnan(sample_s)
        q = np.full((d, 4), np.nan)
        q[present] = quat.decode_int16(raw[present])
        with self.lock:
            self.heard += present
            self.received += 1
            self.next_number = number + 1
        missing = tuple(a for a, p in zip(self.devices, present, strict=True) if not p)
        out.append(Frame(number, host_time_s, frame_time_s, self.devices, sample_s, q, missing))
        return out

    def _lost(self, number: int, host_time_s: float, frame_time_s: float) -> Frame:
        """A frame whose packet never arrived: every device missing, its start counted back from the next one's."""
        d = len(self.devices)
        return Frame(number, host_time_s, frame_time_s, self.devices, np.full(d, np.nan),
                     np.full((d, 4), np.nan), self.devices, received=False)

    def record_out(self, frame: Frame, out_host_s: float) -> None:
        with self.lock:
            self.last_host_s = out_host_s
            if frame.received and frame.missing != self.devices:
                self.out_minus_frame_s.append(out_host_s - frame.frame_time_s)

    def clock_sample(self, sent_s: float, arrival_s: float, capture_clock_us: int) -> bool:
        """One clock-sync exchange (request sent, answer read, the capture clock it carried): kept when its round
        trip is plausible and the shortest so far (NTP's clock filter), since the mapping is good to half of it."""
        rtt_s = arrival_s - sent_s
        if not 0.0 <= rtt_s <= MAX_SYNC_RTT_S:
            with self.lock:
                self.clock_sync_rejected += 1
            return False
        if rtt_s >= self.clock_sync_rtt_s:
            return False
        reference_us = round((0.5 * (sent_s + arrival_s) - self.host_offset_s) * 1e6)
        clock_s = protocol.unwrap(capture_clock_us, 32, reference_us) * 1e-6
        with self.lock:
            self.host_offset_s = 0.5 * (sent_s + arrival_s) - clock_s
            self.clock_sync_rtt_s = rtt_s
        return True

    def stats(self, serial_stats: dict[str, int], sync_misses: dict[int, int] | None) -> LinkStats:
        with self.lock:  # a consistent snapshot while the reader thread keeps counting
            expected, received, heard = self.next_number, self.received, self.heard.copy()
            synced = math.isfinite(self.clock_sync_rtt_s)
            latency_s = np.array(self.out_minus_frame_s) - self.host_offset_s if synced else np.zeros(0)
            duration_s = self.last_host_s - self.started_host_s
        if expected:
            loss = 1.0 - heard / expected
            loss_per_device = {a: round(float(v), 6) for a, v in zip(self.devices, loss, strict=True)}
            loss_fraction = round(float(1.0 - heard.sum() / (expected * len(self.devices))), 6)
        else:
            loss_per_device, loss_fraction = {a: 0.0 for a in self.devices}, 0.0
        return LinkStats(
            devices=self.devices,
            rate_hz=self.rate_hz,
            duration_s=duration_s,
            frames_expected=expected,
            frames_received=received,
            loss_fraction=loss_fraction,
            loss_per_device=loss_per_device,
            sync_misses=None if sync_misses is None else sum(sync_misses.values()),
            sync_misses_per_device=dict(sync_misses or {}),
            latency_ms=percentiles_ms(latency_s),
            clock_sync_rtt_ms=round(self.clock_sync_rtt_s * 1e3, 3) if synced else None,
            serial=serial_stats,
        )


_CONFIG_REQUEST_KEY_BYTES = 160  # keys asked in one ConfigGet, at most (the request must fit a radio packet)


def _key_batch(keys: list[str]) -> list[str]:
    """The first keys of ``keys`` that one :class:`protocol.ConfigGet` asks for (at least one)."""
    size, n = 0, 0
    for key in keys:
        size += 1 + len(key.encode("utf-8"))
        if n and size > _CONFIG_REQUEST_KEY_BYTES:
            break
        n += 1
    return keys[:n]


@dataclass
class _InFlight:
    """A request sent and not yet answered (:meth:`Network._requests`)."""

    index: int
    payload: protocol.Payload
    dst: int | None
    want: type[protocol.Payload]
    sent_s: float
    deadline_s: float
    tries: int = 1
    noise: bool = False  # line noise destroyed a packet since the last try

    @property
    def target(self) -> str:
        return "basestation" if self.dst is None else f"device {self.dst}"


class Network(QueuedSource):
    """A connection to one basestation (see the module docstring). Open with :meth:`open` or wrap an open
    ``serial.Serial``; use as a context manager or call :meth:`close`."""

    def __init__(self, port: serial.SerialBase, *, timeout_s: float = 2.0) -> None:
        self._serial = port
        self.timeout_s = timeout_s
        self.queue: queue.Queue[Frame] = queue.Queue()
        self._callbacks: list[Callable[[Frame], None]] = []
        self._decoder = protocol.StreamDecoder()
        self._answers: queue.Queue[tuple[protocol.Packet, float]] = queue.Queue()
        self._write_lock = threading.Lock()
        self._command_lock = threading.RLock()  # one command and its answers at a time, whichever thread asks
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._pings: dict[int, float] = {}  # KeepAlive seq -> host time sent (clock-sync exchanges in flight)
        self._next_keepalive_s = 0.0
        self._capture: _Capture | None = None
        self._last: _Capture | None = None
        self._sync_misses: dict[int, int] | None = None
        self._error: LinkError | None = None
        self.callback_error: Exception | None = None  # the last exception a frame callback raised
        self.power_events: queue.Queue[PowerEvent] = queue.Queue()
        self._power_log: list[PowerEvent] = []
        self._power_callbacks: list[Callable[[PowerEvent], None]] = []
        self._wor_ms: dict[int, int] = {}
        self.stale_capture_stopped = False  # discovery found and stopped a capture an earlier host left running
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="orient2-network-reader", daemon=True)
        self._reader.start()

    @classmethod
    def open(cls, url: str, *, baudrate: int = BAUDRATE, timeout_s: float = 2.0) -> Network:
        """Open a serial device path or pyserial URL, exclusively (:func:`~orient2_core.host.port.open_port`): a
        port another program (another ``orient2`` command, the Blender add-on) holds is refused at once, so no second
        reader steals a capture's bytes (raises :class:`LinkError` when it cannot be opened)."""
        return cls(open_port(url, baudrate=baudrate), timeout_s=timeout_s)

    # ------------------------------------------------------------------------------------------- reader thread

    def _read_loop(self) -> None:
        try:
            while not self._closing.is_set():
                try:
                    data = self._serial.read(max(1, self._serial.in_waiting))
                except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                    if not self._closing.is_set():  # pyserial raises TypeError/AttributeError when closed mid-read
                        self._error = LinkError(f"serial link to {self._serial.port} lost: {exc}")
                    return
                if data:
                    arrival_s = time.monotonic()
                    for packet in self._decoder.feed(data):
                        self._dispatch(packet, arrival_s)
                self._keepalive()
        except Exception as exc:  # a bug here must surface as a link failure, not as frames that stop coming
            self._error = LinkError(f"host reader for {self._serial.port} failed: {exc!r}")
            raise
        finally:
            self._answers.put((protocol.Packet(protocol.Nack(0, 0, "link closed")), time.monotonic()))

    def _keepalive(self) -> None:
        """While capturing, tell the basestation the host is alive every ``protocol.KEEPALIVE_S`` (its watchdog
        stops a capture whose host fell silent); each answer is also a clock-sync exchange."""
        now = time.monotonic()
        if self._capture is None or now < self._next_keepalive_s:
            return
        self._next_keepalive_s = now + protocol.KEEPALIVE_S
        for seq in [k for k, sent in self._pings.items() if now - sent > 2.0]:
            self._pings.pop(seq, None)
        with contextlib.suppress(LinkError):  # a write failure shows up as a lost link on the next read
            seq, sent_s = self._send(protocol.KeepAlive())
            self._pings[seq] = sent_s

    def _dispatch(self, packet: protocol.Packet, arrival_s: float) -> None:
        capture = self._capture
        if isinstance(packet.payload, protocol.PowerEvent) and packet.src is not None:
            p = packet.payload
            event = PowerEvent(packet.src, p.kind, p.battery_mv, p.charge_permille / 1e3, float(p.time_left_s),
                               arrival_s)
            self._power_log.append(event)
            self.power_events.put(event)
            for callback in self._power_callbacks:
                try:
                    callback(event)
                except Exception as exc:  # as for frame callbacks: kept, the link stays up
                    self.callback_error = exc
            return
        payload = packet.payload
        if isinstance(payload, protocol.Ack) and payload.of_type == protocol.KeepAlive.TYPE:
            sent_s = self._pings.pop(packet.seq or 0, None)
            if capture is not None and sent_s is not None and packet.time_us is not None:
                capture.clock_sample(sent_s, arrival_s, packet.time_us)
            return
        if isinstance(payload, protocol.FrameSamples):
            if capture is None:
                return
            for frame in capture.frames_from(packet.payload, arrival_s):
                self._hand_out(frame, capture)
        else:
            self._answers.put((packet, arrival_s))

    # ---------------------------------------------------------------------------------------------- commands

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq = self._seq % 255 + 1  # 1..255: 0 is what an Ack of a packet without seq carries
            return self._seq

    def _send(self, payload: protocol.Payload, dst: int | None = None, seq: int | None = None) -> tuple[int, float]:
        self._check()
        seq = self._next_seq() if seq is None else seq
        data = protocol.encode_frame(protocol.Packet(payload, dst=dst, seq=seq))
        with self._write_lock:
            sent_s = time.monotonic()
            try:
                self._serial.write(data)
            except (serial.SerialException, OSError) as exc:
                raise LinkError(f"cannot write to {self._serial.port}: {exc}") from exc
        return seq, sent_s

    def _line_errors(self) -> int:
        """Serial packets destroyed so far (bad CRC, bad COBS, overflow): one may have been an answer."""
        s = self._decoder.stats
        return s.crc_errors + s.malformed + s.overflows

    def _answers_to(self, seq: int, until_s: float,
                    noise_after_s: float | None = None) -> Iterator[tuple[protocol.Packet, float]]:
        """Answers carrying sequence number ``seq`` until host time ``until_s`` (stale answers are dropped); with
        ``noise_after_s``, also ends as soon as line noise destroys a packet after that host time (the answer may
        have been in it: the caller asks again rather than wait out the timeout)."""
        errors = self._line_errors()
        while (left := until_s - time.monotonic()) > 0:
            try:
                packet, arrival_s = self._answers.get(timeout=min(left, 0.01))
            except queue.Empty:
                if noise_after_s is not None and self._line_errors() != errors:
                    if time.monotonic() >= noise_after_s:
                        return
                    errors = self._line_errors()
                continue
            self._check()
            if packet.seq == seq:
                yield packet, arrival_s

    def _request(self, payload: protocol.Payload, dst: int | None, want: type[protocol.Payload],
                 timeout_s: float | None = None) -> tuple[protocol.Packet, float, float, int]:
        """Send and wait for the answer of type ``want``; returns (packet, sent_s, arrival_s, tries) (one
        :meth:`_requests` exchange)."""
        return self._requests([(payload, dst, want)], timeout_s)[0]

    def _requests(self, requests: Sequence[tuple[protocol.Payload, int | None, type[protocol.Payload]]],
                  timeout_s: float | None = None) -> list[tuple[protocol.Packet, float, float, int]]:
        """Send ``requests`` (payload, destination, answer type wanted) pipelined, up to :data:`MAX_OUTSTANDING`
        in flight at once, each with its own ``seq``; returns, in request order, (answer packet, host time its last
        try was sent, host time the answer was read, tries).

        Lost or corrupted answers: a request is sent again with the same ``seq`` (every request is idempotent,
        docs/protocol.md) :data:`RETRY_S` after its last try, or as soon as line noise destroys a packet while it
        waits (at most every ``_NOISE_RETRY_GAP_S``), until its answer comes or ``timeout_s`` (default the
        network's) has passed since its first try. A Nack or a request out of time raises :class:`LinkError`."""
        wait_s = self.timeout_s if timeout_s is None else timeout_s
        results: list[tuple[protocol.Packet, float, float, int] | None] = [None] * len(requests)
        todo = iter(range(len(requests)))
        active: dict[int, _InFlight] = {}  # seq -> request in flight
        with self._command_lock:
            errors = self._line_errors()
            for i in itertools.islice(todo, MAX_OUTSTANDING):
                self._launch(i, requests[i], wait_s, active)
            while active:
                now = time.monotonic()
                if self._line_errors() != errors:  # a packet destroyed: any answer waited for may have been it
                    errors = self._line_errors()
                    for fl in active.values():
                        fl.noise = True
                for seq, fl in active.items():
                    if now >= fl.deadline_s:
                        raise LinkError(f"no answer from {fl.target} to {type(fl.payload).__name__} within "
                                        f"{wait_s:g} s")
                    if now >= fl.sent_s + RETRY_S or (fl.noise and now >= fl.sent_s + _NOISE_RETRY_GAP_S):
                        _, fl.sent_s = self._send(fl.payload, fl.dst, seq)
                        fl.tries += 1
                        fl.noise = False
                next_s = min(min(fl.sent_s + (_NOISE_RETRY_GAP_S if fl.noise else RETRY_S), fl.deadline_s)
                             for fl in active.values())
                try:
                    packet, arrival_s = self._answers.get(timeout=min(max(next_s - now, 1e-3), 0.01))
                except queue.Empty:
                    self._check()
                    continue
                self._check()
                fl = active.get(packet.seq)  # type: ignore[arg-type]
                if fl is None:
                    continue  # an answer to an earlier try of a request already answered, or to nothing of ours
                if isinstance(packet.payload, protocol.Nack):
                    raise LinkError(f"{fl.target} refused {type(fl.payload).__name__}: {packet.payload.reason}")
                if isinstance(packet.payload, fl.want):
                    del active[packet.seq]  # type: ignore[arg-type]
                    results[fl.index] = (packet, fl.sent_s, arrival_s, fl.tries)
                    for i in itertools.islice(todo, 1):
                        self._launch(i, requests[i], wait_s, active)
        return results  # type: ignore[return-value]

    def _launch(self, index: int, request: tuple[protocol.Payload, int | None, type[protocol.Payload]],
                wait_s: float, active: dict[int, _InFlight]) -> None:
        payload, dst, want = request
        seq, sent_s = self._send(payload, dst)
        active[seq] = _InFlight(index, payload, dst, want, sent_s, sent_s + wait_s)

    def discover(self, window_ms: int = 200, rounds: int = 2) -> list[DeviceInfo]:
        """Devices that answer a discovery broadcast within ``window_ms`` (sorted by address).

        ``rounds`` discoveries are made and what they heard merged: two devices whose Announces collide on the
        radio are both lost to that round (CSMA cannot tell), and each round draws new random answer instants.
        Within a round, the basestation's closing Ack counts the Announces it forwarded; while fewer arrived (line
        noise) or the Ack was lost, the round is repeated, for at most ``window_ms`` + the network's ``timeout_s``.
        A discovery refused because a capture runs that this host did not start (an earlier host was killed)
        stops that capture and tries again: the port is ours alone (:meth:`open`)."""
        if rounds < 1:
            raise ValueError(f"rounds must be at least 1, got {rounds}")
        found: dict[int, DeviceInfo] = {}
        with self._command_lock:
            for _ in range(rounds):
                self._discover_round(window_ms, found)
        return [found[a] for a in sorted(found)]

    def _discover_round(self, window_ms: int, found: dict[int, DeviceInfo]) -> None:
        budget_s = window_ms / 1e3 + self.timeout_s
        stopped_stale = False
        deadline = time.monotonic() + budget_s
        while time.monotonic() < deadline:
            seq, sent_s = self._send(protocol.Discover(window_ms))
            heard: set[int] = set()
            window_end_s = sent_s + window_ms / 1e3
            for packet, _arrival in self._answers_to(seq, min(deadline, window_end_s + RETRY_S),
                                                     noise_after_s=window_end_s):
                p = packet.payload
                if isinstance(p, protocol.Announce) and packet.src is not None:
                    found[packet.src] = DeviceInfo(packet.src, p.serial, p.firmware_version)
                    heard.add(packet.src)
                elif isinstance(p, protocol.Ack):
                    if p.count is None or len(found) >= p.count:
                        return
                    break  # an Announce was destroyed on the line: ask again
                elif isinstance(p, protocol.Nack):
                    if self._capture is not None or stopped_stale:
                        raise LinkError(f"basestation refused discovery: {p.reason}")
                    self._request(protocol.StopCapture(), None, protocol.Ack)
                    stopped_stale = True
                    self.stale_capture_stopped = True
                    deadline = time.monotonic() + budget_s
                    break
            self._check()
        raise LinkError(f"basestation did not finish discovery within {budget_s:g} s")

    def get_config(self, device: int, key: str) -> int | float | str | bytes:
        """One configuration value of ``device``."""
        packet, *_ = self._request(protocol.ConfigGet(key), device, protocol.ConfigValue)
        return packet.payload.value

    def config(self, device: int) -> dict[str, int | float | str | bytes]:
        """Every configuration value of ``device`` (the keys listed under :data:`CONFIG_KEYS`)."""
        return self.configs([device])[device]

    def configs(self, devices: Iterable[int]) -> dict[int, dict[str, int | float | str | bytes]]:
        """Every configuration value of each of ``devices``: their key lists, then the values, several keys per
        :class:`protocol.ConfigGet` (a device answers as many as fit one radio packet; the rest are asked again)
        and the requests to all devices pipelined (:meth:`_requests`), so the listing costs a few radio exchanges
        per device instead of one serial and radio round trip per value."""
        devices = [int(d) for d in devices]
        answers = self._requests([(protocol.ConfigGet(CONFIG_KEYS), d, protocol.ConfigValue) for d in devices])
        left = {d: [k for k in str(a[0].payload.value).split(",") if k] for d, a in zip(devices, answers, strict=True)}
        out: dict[int, dict[str, int | float | str | bytes]] = {d: {} for d in devices}
        while asking := [(d, _key_batch(keys)) for d, keys in left.items() if keys]:
            answers = self._requests([(protocol.ConfigGet(ks[0], tuple(ks[1:])), d, protocol.ConfigValue)
                                      for d, ks in asking])
            for (d, asked), (packet, *_) in zip(asking, answers, strict=True):
                items = packet.payload.items
                if [k for k, _ in items] != asked[: len(items)]:
                    raise LinkError(f"device {d} answered keys {[k for k, _ in items]} to a request for {asked}")
                out[d].update(items)
                del left[d][: len(items)]
        return out

    def set_config(self, device: int, key: str, value: int | float | str | bytes) -> None:
        """Set one configuration value (the device acknowledges it; refusals raise :class:`LinkError`)."""
        self._request(protocol.ConfigSet(key, value), device, protocol.Ack)

    def status(self, device: int) -> DeviceStatus:
        """The device's battery, link quality and sync-miss count."""
        return self.statuses([device])[device]

    def statuses(self, devices: Iterable[int]) -> dict[int, DeviceStatus]:
        """:meth:`status` of each of ``devices``, the requests pipelined as in :meth:`configs`."""
        devices = [int(d) for d in devices]
        out = {}
        for device, (packet, *_) in zip(devices, self._requests(
                [(protocol.GetStatus(), d, protocol.Status) for d in devices]), strict=True):
            s = packet.payload
            gauge = (None, None, None) if s.charge_permille is None else (
                s.charge_permille / 1e3, float(s.time_left_s), float(s.capture_left_s))
            out[device] = DeviceStatus(device, s.battery_mv, s.rssi_dbm, s.link_quality, s.sync_misses, *gauge)
        return out

    def sleep(self, devices: Iterable[int], wor_interval_ms: int = 500) -> None:
        """Put ``devices`` to sleep (each Acks first); they then poll for a wake every ``wor_interval_ms``."""
        if self._capture is not None:
            raise LinkError("devices are put to sleep while idle; stop the capture first")
        if not 0 < wor_interval_ms <= 0xFFFF:
            raise LinkError(f"wor_interval_ms must be 1..65535, got {wor_interval_ms}")
        for device in devices:
            self._request(protocol.Sleep(int(wor_interval_ms)), int(device), protocol.Ack)
            self._wor_ms[int(device)] = int(wor_interval_ms)

    def wake(self, devices: Iterable[int]) -> dict[int, float]:
        """Wake ``devices`` over the radio (an awake one just Acks); returns each one's wake latency in seconds,
        request sent → Ack read (up to its polling interval, plus the round trip)."""
        if self._capture is not None:
            raise LinkError("devices are woken while idle; stop the capture first")
        latency = {}
        for device in devices:
            device = int(device)
            wait_s = self.timeout_s + 2.0 * self._wor_ms.get(device, protocol.Sleep().wor_interval_ms) / 1e3
            asked_s = time.monotonic()  # the first try's instant: a retried Wake (same seq) keeps the burst going
            _, _, arrival_s, _ = self._request(protocol.Wake(), device, protocol.Ack, timeout_s=wait_s)
            latency[device] = arrival_s - asked_s
        return latency

    def capture_left_s(self, device: int, status: DeviceStatus | None = None) -> float | None:
        """Seconds of TDMA capture ``device`` has left now: its latest battery report (a capturing device sends one
        a minute) less the time since it arrived, else ``status.capture_left_s``; None when neither says."""
        for event in reversed(self._power_log):
            if event.address == device:
                if event.kind == "brownout":
                    return 0.0
                return max(0.0, event.time_left_s - (time.monotonic() - event.host_time_s))
        return None if status is None else status.capture_left_s

    def add_power_callback(self, callback: Callable[[PowerEvent], None]) -> None:
        """Call ``callback(event)`` for every :class:`PowerEvent`, on the reader thread."""
        self._power_callbacks.append(callback)

    def upload_calibration(self, device: int, blob: bytes) -> None:
        """Send a calibration blob in acknowledged chunks (the device stores it in its EEPROM)."""
        blob = bytes(blob)
        if not blob:
            raise LinkError("calibration blob is empty")
        for offset in range(0, len(blob), CALIBRATION_CHUNK_BYTES):
            chunk = blob[offset : offset + CALIBRATION_CHUNK_BYTES]
            self._request(protocol.CalibrationUpload(offset, len(blob), chunk), device, protocol.Ack)

    def read_raw(self, device: int, seconds: float, *,
                 progress: Callable[[int, int], None] | None = None) -> tuple[NDArray[np.float64], NDArray[np.uint16]]:
        """The raw ADC counts of ``device`` over the next ``seconds`` (for sensor calibration): device-clock sample
        times (N,) in seconds and counts (N, 9) (gyro x y z, accel x y z, mag x y z). The device records
        ``seconds × sample_rate_hz`` samples while the host reads them out in :class:`protocol.RawSamples` packets
        (by CSMA, idle only); ``progress(read, total)`` is called after each packet."""
        if self._capture is not None:
            raise LinkError("raw samples are read while idle; stop the capture first")
        if not seconds > 0:
            raise LinkError(f"seconds must be positive, got {seconds}")
        total = max(1, round(seconds * float(self.get_config(device, "sample_rate_hz"))))
        self._request(protocol.RawCapture(total), device, protocol.Ack)
        times: list[int] = []
        counts: list[tuple[int, ...]] = []
        deadline = time.monotonic() + seconds + 10 * self.timeout_s
        try:
            while len(times) < total:
                packet, *_ = self._request(protocol.RawRead(len(times)), device, protocol.RawSamples)
                block: protocol.RawSamples = packet.payload  # type: ignore[assignment]
                if block.first == len(times):  # a late duplicate of an earlier answer carries an older index
                    times.extend(block.time_us)
                    counts.extend(block.counts)
                if progress is not None:
                    progress(len(times), total)
                if len(block.time_us) < protocol.RAW_SAMPLES_MAX and len(times) < total:
                    if time.monotonic() > deadline:
                        raise LinkError(f"device {device} sent {len(times)} of {total} raw samples before the "
                                        f"timeout")
                    # caught up with the device: wait for about a packet's worth of new samples
                    time.sleep(min(0.05, seconds / 4))
        finally:
            with contextlib.suppress(LinkError):
                self._request(protocol.RawCapture(0), device, protocol.Ack)
        unwrap = protocol.Unwrapper(32)  # the u32 device clock wraps every 71.6 minutes
        t_us = np.array([unwrap(t) for t in times], dtype=np.int64)
        return t_us * 1e-6, np.array(counts, dtype=np.uint16).reshape(-1, 9)

    def simulate_operator(self, device: int, kind: str, down_axis: int, down_sign: int, duration_s: float,
                          seed: int = 0) -> None:
        """Emulator only: have its scripted operator perform one calibration step on ``device``
        (:class:`protocol.SimOperator`; real hardware refuses it with :class:`LinkError`)."""
        self._request(protocol.SimOperator(kind, down_axis, down_sign, round(duration_s * 1e3), seed), device,
                      protocol.Ack)

    # ----------------------------------------------------------------------------------------------- capture

    def start(self, devices: Iterable[int], rate_hz: float = 64.0, slot_us: int = 0) -> None:
        """Start a TDMA capture of ``devices`` (in slot order) at ``rate_hz``; frames then flow to the queue.

        The queue starts empty: frames of an earlier capture still in it are discarded, so what :meth:`frames` and
        :attr:`queue` hand out next is this capture, from its frame 0 (the tail of a capture that arrived after its
        consumer stopped reading is still there after :meth:`stop`: read it before starting the next one)."""
        devices = tuple(int(d) for d in devices)
        if not devices or len(set(devices)) != len(devices):
            raise LinkError(f"a capture needs distinct device addresses, got {devices}")
        if not rate_hz > 0:
            raise LinkError(f"rate_hz must be positive, got {rate_hz}")
        if self._capture is not None:
            raise LinkError("a capture is already running; stop it first")
        # whatever an earlier host left running (killed before its stop) ends first; a no-op when idle
        self._request(protocol.StopCapture(), None, protocol.Ack)
        # nothing adds frames while no capture is set, and the basestation sent every frame of the last one
        # before its stop's Ack, so what is queued now belongs to an earlier capture
        with contextlib.suppress(queue.Empty):
            while True:
                self.queue.get_nowait()
        capture = _Capture(devices, float(rate_hz), 0.0)
        self._capture = capture  # before the request, so no early frame is dropped
        self._sync_misses = None
        try:
            packet, sent_s, arrival_s, tries = self._request(protocol.StartCapture(devices, rate_hz, slot_us), None,
                                                             protocol.Ack)
        except (LinkError, ProtocolError):
            self._capture = None
            raise
        capture.anchor(packet.time_us or 0)
        capture.host_offset_s = 0.5 * (sent_s + arrival_s) - (packet.time_us or 0) * 1e-6  # first estimate
        if tries == 1:  # a repeated start's Ack may answer an earlier try: only the keep-alive exchanges sync then
            capture.clock_sample(sent_s, arrival_s, packet.time_us or 0)

    @property
    def capturing(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._capture is not None

    def stop(self, *, read_status: bool = True) -> LinkStats:
        """Stop the capture and return its statistics; with ``read_status`` also read each device's sync-miss
        count (devices that do not answer are left out). Safe to call when no capture runs here: the basestation is
        told to stop anyway, which ends a capture an earlier host left running."""
        capture = self._capture
        try:
            self._request(protocol.StopCapture(), None, protocol.Ack)
        finally:
            self._capture = None
            self._last = capture or self._last
        if capture is None:
            return self.stats()
        if read_status:
            misses = {}
            for a in capture.devices:
                with contextlib.suppress(LinkError):
                    misses[a] = self.status(a).sync_misses
            self._sync_misses = misses
        return self.stats()

    def stats(self) -> LinkStats:
        """Statistics of the running capture, or of the last one (safe to call from any thread)."""
        capture = self._capture or self._last
        events = [vars(e).copy() for e in self._power_log]
        if capture is None:
            return LinkStats(serial=vars(self._decoder.stats).copy(), power_events=events)
        stats = capture.stats(vars(self._decoder.stats).copy(), self._sync_misses)
        stats.power_events = [e for e in events if e["host_time_s"] >= capture.started_host_s]
        return stats

    _closed_text = "network is closed"

    def _idle_text(self, wait_s: float) -> str:
        return f"no frame from the basestation for {wait_s:g} s"

    def close(self) -> None:
        """Stop the reader thread and close the port (frames already queued stay in :attr:`queue`)."""
        if self._closing.is_set():
            return
        if self._capture is not None and self._error is None:  # a capture left running: tell the basestation
            with contextlib.suppress(LinkError):
                self._send(protocol.StopCapture())
        self._closing.set()
        with contextlib.suppress(Exception):
            self._serial.cancel_read()
        self._reader.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self._serial.close()
