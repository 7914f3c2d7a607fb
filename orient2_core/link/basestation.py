"""The basestation emulator: a pseudo-terminal that serves the Orient-2 protocol as the hardware would, in front of
simulated devices on the simulated radio (``mac.TdmaNetwork``), paced to the wall clock (``orient2 basestation``)
or un-paced for simulations and benches (see Pacing below).

The host side (``network``, or anything speaking ``docs/protocol.md``) opens the pty's device path with pyserial like
any serial port. Serial traffic is COBS-framed packets (``protocol.encode_frame``); the emulator answers:

- :class:`~protocol.Discover` → broadcast on the radio (devices answer by CSMA); every
  :class:`~protocol.Announce` heard is forwarded (``src`` = the device, ``seq`` = the request's), then an
  :class:`~protocol.Ack` when the window has passed, whose ``count`` is the number of Announces forwarded. A
  repeated Discover restarts the window.
- A packet with ``dst`` = a device (ConfigGet/ConfigSet/GetStatus/CalibrationUpload/RawCapture/RawRead) → sent to
  the device by CSMA and retried up to ``retries`` times every ``retry_s`` until the device answers; the answer
  (ConfigValue, Status, RawSamples, Ack, Nack, carrying the request's ``seq``) is forwarded. Refused with a Nack
  during a capture (the air is TDMA);
  after StopCapture, requests and discovery are accepted and held until the stop syncs are out.
- :class:`~protocol.StartCapture` (no ``dst``) → TDMA capture of the listed devices at the rate; Ack'd at once,
  its ``time_us`` header field = 0 marks the capture clock's origin (``clock_start_us`` instead, a test aid that
  starts the clock just before its u32 wrap). Then one :class:`~protocol.FrameSamples` per TDMA
  frame, sent as soon as the frame's last slot has closed: frame number, ``frame_time_us`` (frame start on the
  capture clock), each sample heard (device address, the device's own 32-bit sample timestamp, int16 quaternion)
  and the addresses not heard. A StartCapture repeated with the running capture's ``seq`` (its Ack was lost) is
  Ack'd again with ``time_us`` = the capture clock now; any other is Nack'd while a capture runs.
  :class:`~protocol.StopCapture` → stop flags in the next syncs, Ack'd at once (also when nothing runs, so a stop
  always works and may be repeated).
- :class:`~protocol.KeepAlive` → Ack'd at once, ``time_us`` = the capture clock while capturing. Watchdog: a
  capture during which no packet at all has come from the host for ``host_timeout_s`` (wall time, default
  ``protocol.HOST_TIMEOUT_S``) is stopped as by a StopCapture (``stats["host_timeouts"]``), so a killed or
  crashed host leaves the devices idle for the next one.
- :class:`~protocol.Sleep` with ``dst`` → forwarded like the requests above (the device Acks, then sleeps);
  :class:`~protocol.Wake` with ``dst`` → a wake burst on the radio for one wake-on-radio interval (the one the
  device was put to sleep with, :data:`WAKE_BURST_MARGIN` more), repeated ``retries`` times until the device's Ack,
  which is forwarded. Unsolicited :class:`~protocol.PowerEvent` packets from devices (low battery, brown-out; sent in
  the device's slot during a capture) are forwarded at once with ``src`` = the device.
- :class:`~protocol.SimOperator` (emulator only) → a scripted operator moves firmware device ``dst`` through one
  calibration step (``sensor_calibration.SimulatedOperator``); Ack'd at once.
- Anything else is Nack'd; garbage on the line is skipped by the stream decoder.

Simulated devices (:func:`simulated_network`): without a motion clip, :class:`mac.ReplayDevice` sources that replay
a known per-device orientation sequence (:func:`replay_table`, so tests can check every value exactly); with a clip,
``firmware.Device`` instances driven by the clip's segments (motion → sensors → on-board filter; made by
:func:`subject_devices`, as the simulated subject of ``orient2 simulate`` is: mid-segment, random mounting,
factory-calibrated when the EEPROM holds no calibration, widest sensor ranges), device ``k`` on
``joints[(k - 1) % len(joints)]``. ``orient2 basestation --motion`` passes the auto-suggested 15-device layout
(``mapping.suggest_mapping``, host layer, so the CLI supplies it), in device-id order; for a skeleton it cannot lay
out, and when no joints are given, the joints are the root and then every rotating joint by decreasing range of
rotation over the clip (deterministic). Every device also answers the config key ``"keys"`` (comma-separated names
of its config keys), which the host uses to list a device's configuration.

Pacing: the serve loop runs the discrete-event simulation up to the wall clock (``time.monotonic`` since the
emulator started) at least every millisecond, so the same MAC code that runs far faster than real time in
benches runs here in real time. When the machine cannot keep up, the loop catches up in steps of at most 20 ms of
simulated time, serving the host between steps; ``stats["max_lag_ms"]`` says how far behind it fell. Output to
the pty is non-blocking: with no host reading, bytes beyond
``max_backlog_bytes`` are dropped (as a UART with nobody listening), counted in ``stats["dropped_bytes"]``.

Un-paced (``Basestation(net, paced=False)``: simulations, benches): the same serve loop, but simulated time
advances as fast as the host keeps up instead of with the wall clock. Each loop turn runs the simulation
``_UNPACED_STEP_S`` (50 ms) further only while something the host waits on is under way (a capture, a device
request, a discovery window) *and* everything produced so far has been written to the pty (the serial output
buffer is drained); otherwise simulated time stands still. A host that reads slowly (or not at all) therefore
holds the simulation back rather than falling behind it: nothing is ever dropped, and the host's own pauses cost
no simulated time. Host-side latency figures mean nothing in this mode; ``stats["max_lag_ms"]`` stays 0.
``stats["link_s"]``: wall seconds the loop spent running the simulated link (radio, MAC, device firmware), in
either mode.

Threads: :meth:`Basestation.serve_forever` runs the loop in the calling thread until :meth:`shutdown`; or use
:meth:`start` (a background thread) and :meth:`close`. Fault hooks for tests and demos (``power_cycle``,
``jam``, ``inject_garbage``) run inside the loop via :meth:`call_soon`, so the simulation stays single-threaded.

Process (:class:`ForkedStation`, POSIX): the emulator serving a network in a child process of its own, forked from
this one (the devices built here are the child's as they are: nothing is rebuilt, pickled or re-imported), so the
simulated link and a host in this process run on different cores and never share an interpreter lock, as with
hardware; the host opens the pty like any port. On close the child stops serving and sends back its ``stats`` and
whatever ``final(net)`` makes of the network's end state (the devices' state lives in the child). The child also
ends when this process dies, and ignores Ctrl-C (its parent's close ends it).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import multiprocessing
import multiprocessing.connection
import os
import queue
import select
import signal
import threading
import time
import tty
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from orient2_core.errors import LinkError
from orient2_core.link import protocol as P
from orient2_core.link.mac import BASE_ADDRESS, FrameReport, Received, ReplayDevice, TdmaConfig, TdmaNetwork
from orient2_core.link.radio import Bernoulli, GilbertElliott, LossModel, NoLoss
from orient2_core.model import quat

__all__ = ["Basestation", "ForkedStation", "open_pty", "replay_table", "simulated_network", "subject_devices"]

#: Config key answering the comma-separated list of a device's config keys.
KEYS_KEY = "keys"
_POLL_S = 0.001
_MAX_STEP_S = 0.02  # simulated time per loop turn at most, so the host is served even when the loop runs late
_UNPACED_STEP_S = 0.05  # un-paced: how far the simulation may run ahead per loop turn while the output is drained
_IDLE_RUN_S = 0.25  # idle devices are advanced this often (their firmware samples whether or not a capture runs)
_REPLAY_TABLE_HZ = 1000.0
_REPLAY_TABLE_LEN = 8192
_DEFAULT_WOR_S = P.Sleep().wor_interval_ms / 1e3


def open_pty() -> tuple[int, int, str]:
    """A raw pseudo-terminal: (master fd, non-blocking; slave fd, kept open so the pty survives host reconnects;
    slave device path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
    return master, slave, os.ttyname(slave)


def replay_table(address: int, n: int = _REPLAY_TABLE_LEN) -> NDArray[np.int16]:
    """The int16 orientations replay device ``address`` plays (1 kHz table): a steady rotation about an axis and at
    a rate that differ per device, so every sample's value says which device and instant it came from."""
    rng = np.random.default_rng(address)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rate_rad_s = 0.5 + 0.25 * (address % 7)
    t_s = np.arange(n) / _REPLAY_TABLE_HZ
    q0 = quat.from_rotvec(rng.normal(size=3))
    return quat.encode_int16(quat.multiply(quat.from_rotvec(np.outer(t_s * rate_rad_s, axis)), q0))


class _Keyed:
    """Wraps a device source so it also answers the ``"keys"`` config key; everything else passes through."""

    def __init__(self, source: Any, keys: Sequence[str]) -> None:
        self._source = source
        self._keys = ",".join(keys)

    def config_get(self, key: str) -> Any:
        return self._keys if key == KEYS_KEY else self._source.config_get(key)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._source, name)


class _ClockStart:
    """Wraps a device source so its clock reads ``offset_s`` more (a test aid, ``clock_start_us``): every sample
    time it returns is shifted; its simulation (and its cell) still runs on the network's time."""

    def __init__(self, source: Any, offset_s: float) -> None:
        self._source = source
        self._offset_s = offset_s

    def _shift(self, out: Any) -> Any:
        return None if out is None else (out[0] + self._offset_s, out[1])

    def sample_at(self, t_s: float, tolerance_s: float) -> Any:
        return self._shift(self._source.sample_at(t_s, tolerance_s))

    def latest_output(self) -> Any:
        return self._shift(self._source.latest_output())

    def raw_samples(self) -> Any:
        block = self._source.raw_samples()
        return replace(block, t_s=block.t_s + self._offset_s)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._source, name)


def _powered(source: Any, charge: float | None, path: Path | None, address: int) -> Any:
    """A replay device with a cell (``power.PowerSupply``, the firmware's current model) and the firmware's power
    interface: it drains with the device clock, sleeps and wakes, and goes silent once browned out."""
    from orient2_core.device.power import PowerSupply, SupplyMixin  # device side, only for simulated devices

    class Powered(SupplyMixin):
        def __init__(self) -> None:
            self._source = source
            self.supply = PowerSupply(charge=charge, path=path, label=f"device {address}")
            self.asleep = False

        def advance_to(self, t_s: float) -> None:
            self.supply.power_to(t_s)
            self._source.advance_to(t_s)

        def latest_output(self) -> Any:
            return None if self.asleep or self.supply.browned_out else self._source.latest_output()

        def sample_at(self, t_s: float, tolerance_s: float) -> Any:
            self.supply.power_to(t_s)
            return None if self.asleep or self.supply.browned_out else self._source.sample_at(t_s, tolerance_s)

        def set_power_mode(self, mode: str, t_s: float, *, rx_duty: float | None = None,
                           tx_duty: float | None = None) -> None:
            self.supply.set_mode(mode, t_s, rx_duty, tx_duty)

        def sleep(self, t_s: float) -> None:
            self.asleep = True
            self.supply.set_mode("sleep", t_s)

        def wake(self, t_s: float) -> None:
            self.asleep = False
            self.supply.set_mode("idle", t_s)

        def __getattr__(self, name: str) -> Any:
            return getattr(self._source, name)

    return Powered()


def _charge_of(charge: float | Mapping[int, float] | None, address: int) -> float | None:
    """A device's starting charge: one value for all, or per address (key 0: every device not listed)."""
    if isinstance(charge, Mapping):
        return charge.get(address, charge.get(0))
    return charge


def _replay_devices(n: int, charge: float | Mapping[int, float] | None = None,
                    state_dir: Path | None = None) -> list[Any]:
    devices = []
    for address in range(1, n + 1):
        device = ReplayDevice(replay_table(address), _REPLAY_TABLE_HZ, serial=0x0E000000 + address,
                              config={"rate_hz": 64, "device_id": address})
        path = None if state_dir is None else state_dir / f"device{address:03d}.battery.json"
        devices.append(_Keyed(_powered(device, _charge_of(charge, address), path, address), list(device.config)))
    return devices


def _mid_segment(skeleton: Any, joint: int) -> NDArray[np.float64]:
    """Half-way along the segment: half the offset of the joint's farthest child (or End Site) in its local axes."""
    tips = [skeleton.offsets[c] for c in skeleton.children(joint)]
    if joint in skeleton.end_sites:
        tips.append(skeleton.end_sites[joint])
    if not tips:
        return np.zeros(3)
    return 0.5 * max(tips, key=lambda v: float(np.linalg.norm(v)))


def subject_devices(animation: Any, joints: Mapping[int, str | int], *, seed: int = 0, mount_deg: float = 180.0,
                    gyro_range_dps: int = 1200, accel_range_g: float = 6.0, raw: bool = False,
                    eeprom_dir: str | os.PathLike[str] | None = None,
                    charge: float | Mapping[int, float] | None = None) -> list[Any]:
    """The simulated subject's devices: one ``firmware.Device`` per entry of ``joints`` (device address → joint
    of ``animation``, a :class:`~orient2_core.model.skeleton.Animation`), in address order, strapped half-way along its
    segment with a random mounting rotation of up to ``mount_deg`` (seeded), its sensors synthesised from the
    segment's motion (orientation and position: the body's accelerations reach the accelerometer), on the widest
    ranges (limbs turn at over 1000 °/s and feet hit several g; the 300 °/s, 1.5 g defaults saturate).

    EEPROM: in memory, or ``eeprom_dir/deviceNNN.eeprom`` (an existing image keeps its configuration and
    calibration; a new one gets these ranges). A device whose EEPROM holds no calibration is factory-calibrated
    (``Device.factory_calibrate``: with the datasheet calibration alone its null offsets make the orientation
    useless). ``charge`` (0..1, or per address with key 0 for the rest) starts the devices' cells there (default:
    the state kept beside its EEPROM file, else full). ``raw`` also keeps every raw sensor sample
    (``device.raw_samples()``). Each device has sampled once (the filter kernel is compiled) when this returns."""
    from orient2_core.device import eeprom, firmware
    from orient2_core.device.motion import MotionTrack  # device side, only needed with a clip

    folder = Path(eeprom_dir) if eeprom_dir is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    devices = []
    kinematics = animation.forward_kinematics()  # once for every device
    for address in sorted(joints):
        joint = animation.skeleton.index(joints[address])
        axis = rng.normal(size=3)
        mount = quat.from_rotvec(axis / np.linalg.norm(axis) * np.radians(mount_deg) * rng.random())
        track = MotionTrack.from_animation(animation, joint, offset=_mid_segment(animation.skeleton, joint),
                                           mount=mount, kinematics=kinematics)
        image: Any = eeprom.EepromImage(eeprom.DeviceConfig(device_id=address, gyro_range_dps=gyro_range_dps,
                                                            accel_range_g=accel_range_g))
        if folder is not None:
            path = folder / f"device{address:03d}.eeprom"
            if not path.exists():
                eeprom.save(image, path)
            image = path
        device = firmware.Device(address, image, track, seed=seed * 1000 + address,
                                 charge=_charge_of(charge, address))
        if not device.status()["calibrated"]:
            device.factory_calibrate()
        if raw:
            device.capture_raw(True)
        device.advance_to(0.0)  # boot: the first samples compile the filter kernel before anything is served
        devices.append(device)
    return devices


def _motion_devices(n: int, clip: str | os.PathLike[str], joints: Sequence[str] | None, seed: int,
                    eeprom_dir: Path | None, charge: float | Mapping[int, float] | None) -> list[Any]:
    from orient2_core.device.eeprom import DeviceConfig
    from orient2_core.formats.bvh import read_bvh

    animation = read_bvh(clip)
    names = list(joints) if joints else [animation.skeleton.names[j] for j in _moving_joints(animation)]
    keys = [*DeviceConfig.__dataclass_fields__, "rate_hz"]
    layout = {address: names[(address - 1) % len(names)] for address in range(1, n + 1)}
    return [_Keyed(d, keys) for d in subject_devices(animation, layout, seed=seed, eeprom_dir=eeprom_dir,
                                                      charge=charge)]


def _moving_joints(animation: Any) -> list[int]:
    """Joints whose segment rotates in the clip, root first then by decreasing rotation range (a deterministic
    fallback when no device→joint layout is given)."""
    _, world = animation.forward_kinematics()
    spread = quat.angle_between(world, world[:1]).max(axis=0)
    order = sorted(range(len(spread)), key=lambda j: (j != 0, -float(spread[j]), j))
    return [j for j in order if j == 0 or spread[j] > 1e-6]


def _loss_model(loss: float, burst_len: float) -> LossModel:
    if not 0.0 <= loss < 1.0:
        raise LinkError(f"loss must be in [0, 1), got {loss}")
    if loss == 0.0:
        return NoLoss()
    return Bernoulli(loss) if burst_len <= 1.0 else GilbertElliott.from_mean(loss, burst_len)


def simulated_network(n_devices: int, *, motion: str | os.PathLike[str] | None = None,
                      joints: Sequence[str] | None = None, loss: float = 0.0, burst_len: float = 1.0,
                      seed: int = 0, drift_ppm: float = 40.0,
                      eeprom_dir: str | os.PathLike[str] | None = None,
                      config: TdmaConfig | None = None,
                      charge: float | Mapping[int, float] | None = None, clock_start_us: int = 0) -> TdmaNetwork:
    """A :class:`mac.TdmaNetwork` of ``n_devices`` at addresses 1..N: replay devices, or firmware devices driven by
    the ``motion`` clip, device ``k`` on ``joints[(k - 1) % len(joints)]`` (module docstring); ``loss`` per packet,
    in bursts of ``burst_len`` packets when > 1. Every device drains a cell (``device.power``); ``charge`` (0..1, or
    ``{address: charge}`` with key 0 for every device not listed) starts them there, else they resume the state
    kept in ``eeprom_dir`` (``deviceNNN[.eeprom].battery.json``), else full. ``clock_start_us`` (a test aid, e.g.
    a few seconds before 2**32 to cross the u32 wrap of the device clocks at once) is what every device's clock
    reads at time 0, so every sample time it sends is that much later."""
    if not 1 <= n_devices < P.BROADCAST:
        raise LinkError(f"--simulate needs 1..{P.BROADCAST - 1} devices, got {n_devices}")
    values = charge.values() if isinstance(charge, Mapping) else [] if charge is None else [charge]
    for value in values:
        if not 0.0 <= value <= 1.0:
            raise LinkError(f"--charge must be in [0, 1], got {value}")
    folder = Path(eeprom_dir) if eeprom_dir else None
    if motion is None:
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)
        devices = _replay_devices(n_devices, charge, folder)
    else:
        devices = _motion_devices(n_devices, motion, joints, seed, folder, charge)
    if clock_start_us:
        devices = [_ClockStart(d, clock_start_us * 1e-6) for d in devices]
    return TdmaNetwork(devices, loss=_loss_model(loss, burst_len), drift_ppm=drift_ppm, seed=seed, config=config)


#: A wake burst lasts the device's wake-on-radio interval plus this much (its poll window and a copy's airtime).
WAKE_BURST_MARGIN_S = 0.01


@dataclass
class _Pending:
    """A device request in flight: resent until answered or out of retries (``burst_s``: a Wake, resent as a
    burst of that length)."""

    packet: P.Packet
    due_s: float
    tries_left: int
    burst_s: float = 0.0


class Basestation:
    """Serves the protocol on a pty in front of a simulated network (module docstring)."""

    def __init__(self, net: TdmaNetwork, *, paced: bool = True, retry_s: float = 0.06, retries: int = 4,
                 max_backlog_bytes: int = 65536, host_timeout_s: float = P.HOST_TIMEOUT_S,
                 clock_start_us: int = 0) -> None:
        self.net = net
        self.clock_start_us = int(clock_start_us)  # what the capture clock reads at a capture's start (test aid)
        self.host_timeout_s = host_timeout_s
        self.paced = paced
        self.retry_s = retry_s
        self.retries = retries
        self.max_backlog_bytes = max_backlog_bytes
        self.master_fd, self._slave_fd, self.path = open_pty()
        self._wake_r, self._wake_w = os.pipe()
        self._decoder = P.StreamDecoder()
        self._out = bytearray()
        self._noise = b""  # fault hook: bytes to splice into the next frame sent
        self.noised_frames: list[int] = []  # the frame numbers (FrameSamples.frame) that hook spliced bytes into
        self._calls: queue.Queue[Callable[[], None]] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._wall0 = time.monotonic() - net.now
        self._capture_t0: float | None = None
        self._start_seq: int | None = None  # seq of the StartCapture that began the running capture
        self._host_seen_s = time.monotonic()  # wall clock of the last packet from the host (the watchdog)
        self._announced = 0  # Announces forwarded in the current discovery
        self._stopping = False  # StopCapture received; the stop syncs are still going out
        self._deferred_start: P.Packet | None = None  # a StartCapture that came while stopping
        self._discover: tuple[int, float, float] | None = None  # (seq, deadline, window_s)
        self._pending: dict[tuple[int, int], _Pending] = {}  # (device, seq) -> request
        self._idle_due_s = 0.0
        self._operators: dict[tuple[int, int], Any] = {}  # SimOperator: (device, seed) -> SimulatedOperator
        self._wor_s: dict[int, float] = {}  # the wake-on-radio interval each device was put to sleep with
        self.stats = {"host_packets": 0, "frames_sent": 0, "dropped_bytes": 0, "nacks": 0, "max_lag_ms": 0.0,
                      "host_timeouts": 0, "link_s": 0.0}

    # ------------------------------------------------------------------------------------------ life cycle

    def __enter__(self) -> Basestation:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> Basestation:
        """Serve on a background thread."""
        self._thread = threading.Thread(target=self.serve_forever, name="orient2-basestation", daemon=True)
        self._thread.start()
        return self

    def shutdown(self) -> None:
        """Ask the serve loop to end (safe from any thread and from a signal handler)."""
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def close(self) -> None:
        """Stop serving and close the pty (a host reading it then sees the port vanish)."""
        self.shutdown()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if not self._closed:
            self._closed = True
            for fd in (self.master_fd, self._slave_fd, self._wake_r, self._wake_w):
                with contextlib.suppress(OSError):
                    os.close(fd)

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn()`` inside the serve loop (the simulation is single-threaded)."""
        self._calls.put(fn)
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def sim_now(self) -> float:
        """Where simulated time should be now: paced, the wall clock as simulated seconds; un-paced, one step
        ahead of the simulation while it is busy and the serial output is drained, else where it is (module
        docstring)."""
        if self.paced:
            return time.monotonic() - self._wall0
        return self.net.now + _UNPACED_STEP_S if self._busy() and not self._out else self.net.now

    def _busy(self) -> bool:
        """Something the host waits on is under way: a capture, a device request or a discovery window."""
        return bool(self.net.base.capturing or self._pending or self._discover is not None)

    # ----------------------------------------------------------------------------------------- fault hooks

    def power_cycle(self, address: int, off_s: float = 0.05) -> None:
        """Power-cycle device ``address`` now (it reboots after ``off_s``)."""
        self.call_soon(lambda: self.net.power_cycle(address, off_s))

    def jam(self, duration_s: float) -> None:
        """Jam the radio channel for ``duration_s`` from now (every packet on air is lost)."""
        self.call_soon(lambda: self.net.channel.add_interference(self.net.now, self.net.now + duration_s))

    def inject_garbage(self, data: bytes, *, into_packet: bool = False) -> None:
        """Write raw bytes on the serial line toward the host: between two packets, or (``into_packet``) into the
        middle of the next frame sent (FrameSamples: the packet whose loss the host counts), as line noise hitting it
        would (its number then goes to :attr:`noised_frames`; bytes given again before that frame went out replace
        the earlier ones). (Not whichever packet comes next: that may be the Ack of a keep-alive the host happened to
        send.)"""
        if into_packet:
            self.call_soon(lambda: setattr(self, "_noise", bytes(data)))
        else:
            self.call_soon(lambda: self._write(bytes(data)))

    # ------------------------------------------------------------------------------------------- the loop

    def serve_forever(self) -> None:
        """Serve until :meth:`shutdown`; stops a running capture on the way out."""
        try:
            while not self._stop.is_set():
                self._step()
        finally:
            if self.net.base.capturing:
                self.net.stop_capture()
            self._save_batteries()

    def _step(self) -> None:
        lag_s = self.sim_now() - self.net.now
        if self.paced:
            self.stats["max_lag_ms"] = max(self.stats["max_lag_ms"], round(lag_s * 1e3, 1))
        wait_s = 0.0 if lag_s > _MAX_STEP_S else _POLL_S if self._busy() else 0.01
        readable = [self.master_fd, self._wake_r]
        writable = [self.master_fd] if self._out else []
        r, _, _ = select.select(readable, writable, [], wait_s)
        if self._wake_r in r:
            os.read(self._wake_r, 4096)
        while True:
            try:
                self._calls.get_nowait()()
            except queue.Empty:
                break
        self._advance()  # first, so host commands act at the current instant
        if self.master_fd in r:
            self._read_host()
            self._advance()
        self._watchdog()
        self._timers()
        if self._out:
            self._flush()

    def _advance(self) -> None:
        t0 = time.perf_counter()
        events = self.net.run_until(min(self.sim_now(), self.net.now + _MAX_STEP_S))
        self.stats["link_s"] += time.perf_counter() - t0
        for event in events:
            self._on_event(event)

    def _read_host(self) -> None:
        try:
            data = os.read(self.master_fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: no process holds the slave open (cannot happen while we hold it)
            if exc.errno != errno.EIO:
                raise
            return
        for packet in self._decoder.feed(data):
            self.stats["host_packets"] += 1
            self._host_seen_s = time.monotonic()
            self._on_host(packet)

    def _watchdog(self) -> None:
        """End a capture whose host has been silent for ``host_timeout_s`` of wall time (killed, crashed, port
        closed): the devices return to idle and the next host finds them (docs/protocol.md, Host loss)."""
        if (self.net.base.capturing and not self._stopping and self._capture_t0 is not None
                and time.monotonic() - self._host_seen_s > self.host_timeout_s):
            self.stats["host_timeouts"] += 1
            self._stop_capture()

    def _stop_capture(self) -> None:
        if self.net.base.capturing:
            self.net.stop_capture()
            self._stopping = True
        self._capture_t0 = None
        self._start_seq = None

    def _capture_clock_us(self) -> int | None:
        """The capture clock now (µs since the capture start, plus ``clock_start_us``; sent modulo 2**32), None
        when no capture runs."""
        if self._capture_t0 is None:
            return None
        return self.clock_start_us + round((self.net.now - self._capture_t0) * 1e6)

    def _write(self, data: bytes) -> None:
        """Queue ``data`` for the pty; the loop writes what is queued once per turn (one system call for the
        frames a turn produced)."""
        if len(self._out) + len(data) > self.max_backlog_bytes:
            self.stats["dropped_bytes"] += len(data)
            return
        self._out += data

    def _flush(self) -> None:
        try:
            n = os.write(self.master_fd, self._out)
        except BlockingIOError:
            return
        del self._out[:n]

    def _send(self, payload: P.Payload, seq: int | None, src: int | None = None, time_us: int | None = None) -> None:
        self._send_framed(P.encode_frame(P.Packet(payload, src=src, seq=seq, time_us=time_us)),
                          payload.frame if isinstance(payload, P.FrameSamples) else None)

    def _send_framed(self, data: bytes, frame: int | None) -> None:
        """Queue a framed packet; ``frame``: its number when it is a FrameSamples (line noise may hit it)."""
        if self._noise and frame is not None:
            data, self._noise = data[: len(data) // 2] + self._noise + data[len(data) // 2 :], b""
            self.noised_frames.append(frame)
        self._write(data)

    def _nack(self, packet: P.Packet, reason: str) -> None:
        self.stats["nacks"] += 1
        self._send(P.Nack(packet.type_byte, packet.seq or 0, reason[:255]), packet.seq)

    # ------------------------------------------------------------------------------------- host commands

    def _on_host(self, packet: P.Packet) -> None:
        payload, capturing = packet.payload, self.net.base.capturing
        if isinstance(payload, P.SimOperator):
            self._sim_operator(packet)
            return
        if packet.dst is not None and packet.dst != BASE_ADDRESS:
            if capturing and not self._stopping:  # while stopping, the MAC holds it until the air is free
                self._nack(packet, "a capture is running; stop it first")
            elif packet.dst not in self.net.devices:
                self._nack(packet, f"no device {packet.dst} on this network")
            else:
                request = P.Packet(payload, src=BASE_ADDRESS, dst=packet.dst, seq=packet.seq)
                if isinstance(payload, P.Sleep):
                    self._wor_s[packet.dst] = payload.wor_interval_ms / 1e3
                if isinstance(payload, P.Wake):
                    burst = self._wor_s.get(packet.dst, _DEFAULT_WOR_S) + WAKE_BURST_MARGIN_S
                    self._pending[(packet.dst, packet.seq or 0)] = _Pending(request, self.net.now + burst,
                                                                            self.retries, burst)
                    self.net.wake(request, burst)
                    return
                self._pending[(packet.dst, packet.seq or 0)] = _Pending(request, self.net.now + self.retry_s,
                                                                        self.retries)
                self.net.send(request)
        elif isinstance(payload, P.Discover):
            if capturing and not self._stopping:
                self._nack(packet, "a capture is running; stop it first")
                return
            window_s = payload.window_ms / 1e3 + 0.02
            self._discover = (packet.seq or 0, self.net.now + window_s, window_s)  # a repeat restarts the window
            self._announced = 0
            self.net.discover(payload.window_ms)  # held by the MAC while the stop syncs go out
        elif isinstance(payload, P.StartCapture):
            self._start_capture(packet)
        elif isinstance(payload, P.StopCapture):  # idempotent: a repeat (or a stop with nothing running) is Ack'd
            self._stop_capture()
            self._send(P.Ack(payload.TYPE, packet.seq or 0), packet.seq)
        elif isinstance(payload, P.KeepAlive):
            self._send(P.Ack(payload.TYPE, packet.seq or 0), packet.seq, time_us=self._capture_clock_us())
        else:
            self._nack(packet, f"the basestation does not take {type(payload).__name__} packets")

    def _start_capture(self, packet: P.Packet) -> None:
        payload: P.StartCapture = packet.payload  # type: ignore[assignment]
        if self.net.base.capturing:
            if self._stopping:
                self._deferred_start = packet
            elif packet.seq is not None and packet.seq == self._start_seq:
                # the host repeats a start whose Ack it lost: Ack again, stamped with the capture clock now
                self._send(P.Ack(payload.TYPE, packet.seq), packet.seq, time_us=self._capture_clock_us())
            else:
                self._nack(packet, "a capture is already running")
            return
        if not payload.devices:
            self._nack(packet, "StartCapture lists no devices")
            return
        self._pending.clear()
        self._discover = None
        try:
            self.net.start_capture(payload.rate_hz, payload.devices, payload.slot_us / 1e6 or None)
        except LinkError as exc:
            self._nack(packet, str(exc))
            return
        self._capture_t0 = self.net.now
        self._start_seq = packet.seq
        self._host_seen_s = time.monotonic()
        self._send(P.Ack(payload.TYPE, packet.seq or 0), packet.seq, time_us=self.clock_start_us)

    def _sim_operator(self, packet: P.Packet) -> None:
        """Emulator only: a scripted operator (``sensor_calibration.SimulatedOperator``, one per device and seed)
        performs a calibration step on device ``dst`` by giving its firmware the step's motion from now on."""
        from orient2_core.device.sensor_calibration import SimulatedOperator  # device side, only for this packet
        from orient2_core.model.calibration_fit import Step

        payload: P.SimOperator = packet.payload  # type: ignore[assignment]
        mac = self.net.devices.get(packet.dst)  # type: ignore[arg-type]
        if mac is None or not hasattr(mac.source, "set_motion"):
            self._nack(packet, f"no firmware device {packet.dst} to move on this emulator")
            return
        key = (packet.dst, payload.seed)
        operators = self._operators
        if key not in operators:
            operators[key] = SimulatedOperator(mac.source, seed=payload.seed)
        mac.source.advance_to(mac.clock.local(self.net.now))  # the step starts now
        step = Step(payload.kind, payload.down_axis, payload.down_sign, payload.duration_ms / 1e3)
        operators[key].perform(step, 0, 1)
        self._send(P.Ack(payload.TYPE, packet.seq or 0), packet.seq)

    def _timers(self) -> None:
        now = self.net.now
        if self.net.base.capturing:
            return  # requests held by the MAC wait for the stop; their retry clocks start after it
        if self._stopping:
            self._stopping = False
            for pending in self._pending.values():
                pending.due_s = now + self.retry_s
            if self._discover is not None:
                self._discover = (self._discover[0], now + self._discover[2], self._discover[2])
            if self._deferred_start is not None:
                packet, self._deferred_start = self._deferred_start, None
                self._start_capture(packet)
                return
        self._run_idle_devices(now)
        if self._discover is not None and now >= self._discover[1]:
            seq = self._discover[0]
            self._discover = None
            self._send(P.Ack(P.Discover.TYPE, seq, min(self._announced, 255)), seq)
        for key, pending in list(self._pending.items()):
            if now < pending.due_s:
                continue
            if pending.tries_left <= 0:
                del self._pending[key]  # the host times out and reports the device as not answering
                continue
            pending.tries_left -= 1
            if pending.burst_s:
                pending.due_s = now + pending.burst_s
                self.net.wake(pending.packet, pending.burst_s)
                continue
            pending.due_s = now + self.retry_s
            self.net.send(pending.packet)

    def _save_batteries(self) -> None:
        """Drain every simulated cell up to now and keep its state (a later emulator run resumes it)."""
        for mac in self.net.devices.values():
            supply = getattr(mac.source, "supply", None)
            if supply is not None:
                supply.power_to(mac.clock.local(self.net.now))
                supply.save()

    def _run_idle_devices(self, now: float) -> None:
        """Keep idle devices' firmware running with the clock (the MAC advances them only in a capture), so a
        capture start does not stall on the backlog of samples an idle minute leaves."""
        if now < self._idle_due_s:
            return
        self._idle_due_s = now + _IDLE_RUN_S
        t0 = time.perf_counter()
        for device in self.net.devices.values():
            if device.mode == "idle":
                device.source.advance_to(device.clock.local(now))
        self.stats["link_s"] += time.perf_counter() - t0

    # -------------------------------------------------------------------------------------- radio events

    def _on_event(self, event: Received | FrameReport) -> None:
        if isinstance(event, FrameReport):
            if event.stop or self._capture_t0 is None:
                return  # frames carrying the stop flag hold no data
            entries = [(a, s.sample_time_us & 0xFFFFFFFF, s.q_int16) for a, s in sorted(event.samples.items())]
            t_us = self.clock_start_us + round((event.frame_time_s - self._capture_t0) * 1e6)
            self._send_framed(P.encode_frame_samples(event.frame, t_us, entries, event.missing), event.frame)
            self.stats["frames_sent"] += 1
            return
        packet, payload = event.packet, event.packet.payload
        if isinstance(payload, P.PowerEvent):
            self._send(payload, None, src=packet.src)
            return
        if isinstance(payload, P.Announce):
            if self._discover is not None:
                self._announced += 1
                self._send(payload, self._discover[0], src=packet.src)
            return
        if packet.dst not in (BASE_ADDRESS, None) or packet.src is None:
            return
        if self._pending.pop((packet.src, packet.seq or 0), None) is not None:
            self._send(payload, packet.seq, src=packet.src)


#: A forked emulator has this long to open its pty, and to send back its end state once asked to stop (s).
_FORK_START_S = 30.0
_FORK_FINISH_S = 60.0


class ForkedStation:
    """A :class:`Basestation` (``paced`` and ``station_kw`` as there) serving ``net`` in a forked child process
    (module docstring, Process). :attr:`path` is the pty to open; :meth:`close` (or leaving the ``with`` block)
    stops the child and fills :attr:`stats` (the emulator's) and :attr:`final` (``final(net)`` in the child, which
    must be picklable; None without ``final``). :class:`~orient2_core.errors.LinkError` if the child fails."""

    def __init__(self, net: TdmaNetwork, *, paced: bool = True, final: Callable[[TdmaNetwork], Any] | None = None,
                 **station_kw: Any) -> None:
        self.stats: dict[str, Any] = {}
        self.final: Any = None
        ctx = multiprocessing.get_context("fork")
        self._conn, child_end = ctx.Pipe()
        self._proc = ctx.Process(target=_serve_forked, args=(net, paced, final, station_kw, child_end, self._conn),
                                 name="orient2-basestation", daemon=True)
        self._proc.start()
        child_end.close()
        try:
            self.path: str = self._receive("path", _FORK_START_S)
        except BaseException:
            self._kill()
            raise

    def __enter__(self) -> ForkedStation:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        else:  # the host failed: end the child without waiting for its state
            self._kill()

    def close(self) -> None:
        """Stop the child (a running capture is stopped, as by :meth:`Basestation.serve_forever`), take its end
        state and wait for it to exit."""
        if self._conn.closed:
            return
        try:
            with contextlib.suppress(OSError):
                self._conn.send("stop")
            self.stats, self.final = self._receive("done", _FORK_FINISH_S)
            self._proc.join(timeout=5.0)
        finally:
            self._kill()

    def _receive(self, kind: str, timeout_s: float) -> Any:
        try:
            if not self._conn.poll(timeout_s):
                raise LinkError(f"the basestation process sent nothing for {timeout_s:g} s")
            got, *value = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(timeout=1.0)
            raise LinkError(f"the basestation process ended (exit status {self._proc.exitcode})") from None
        if got == "error":
            raise LinkError(f"the basestation process failed: {value[0]}")
        if got != kind:
            raise LinkError(f"the basestation process sent {got!r}, expected {kind!r}")
        return value[0] if len(value) == 1 else tuple(value)

    def _kill(self) -> None:
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(timeout=5.0)
        self._conn.close()


def _serve_forked(net: TdmaNetwork, paced: bool, final: Callable[[TdmaNetwork], Any] | None,
                  station_kw: dict[str, Any], conn: multiprocessing.connection.Connection,
                  parent_end: multiprocessing.connection.Connection) -> None:
    """The forked child of :class:`ForkedStation`: serve until told to stop or the parent is gone, then send the
    end state."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the parent, whose close ends this process
    parent_end.close()
    parent = multiprocessing.parent_process()
    try:
        station = Basestation(net, paced=paced, **station_kw)
    except Exception as exc:  # reported to the parent, which raises it as a LinkError
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return

    def watch() -> None:  # a stop request, or the parent gone (its sentinel turns readable when it exits)
        multiprocessing.connection.wait([conn, *([parent.sentinel] if parent is not None else [])])
        station.shutdown()

    conn.send(("path", station.path))
    threading.Thread(target=watch, name="orient2-basestation-watch", daemon=True).start()
    try:
        station.serve_forever()
        end = final(net) if final is not None else None
    except Exception as exc:  # reported to the parent, which raises it as a LinkError
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    finally:
        station.close()
    with contextlib.suppress(OSError):
        conn.send(("done", station.stats, end))
