"""Medium access for the Orient-2 link: CSMA when idle, TDMA during capture, on the simulated radio (``radio``).

Owns who talks when: the TDMA frame layout (:class:`FrameLayout`), the devices' and the basestation's MAC state
machines (:class:`DeviceMac`, :class:`BaseStationMac`) and :class:`TdmaNetwork`, which wires them to one channel;
the basestation emulator (``basestation``) drives it and turns its events into serial packets. What the MAC needs
of a device is :class:`LinkDevice` (``firmware.Device``, :class:`ReplayDevice`); a device source is always handed
times on its own clock (the MAC models each node's drift, so give firmware devices ``clock_ppm=0``).

TDMA: at each frame start the basestation sends a :class:`~orient2_core.link.protocol.Sync`; device ``k`` (its
index in the capture's device list) samples at the instant it hears it and sends one Orientation packet in slot
``k``, sleeping in between. Its receive window for the next sync widens with the drift both crystals can
accumulate since the last sync heard; riding through a missed sync it sends the sample taken when the sync was
expected, and after more than ``sync_loss_tolerance`` consecutive misses it goes quiet and listens until it hears
one again. A device that does not know its slot (it missed StartCapture, or was power-cycled) learns it from the
syncs, each naming the owner of slot ``frame % slot_count``; a sync with the stop flag ends the capture.
Discovery and configuration use CSMA (carrier sense, binary-exponential random backoff, IEEE 802.15.4 unslotted
style) while no capture runs; the host's calibration uploads and raw captures are reassembled and windowed here.

Power: the MAC tells a device's source what its radio does (``"capture"`` with the duties of its TDMA layout,
:func:`tdma_radio_duty`; ``"raw"`` while a raw capture streams; ``"idle"`` otherwise). A Sleep (Ack'd) puts a
device to sleep, polling the channel every ``wor_interval_ms`` (the CC1100's wake-on-radio): it answers nothing but
a Wake, so a wake takes up to one polling interval. A source's power events (``"low"``, ``"brownout"``) go out as
:class:`~orient2_core.link.protocol.PowerEvent`, in its TDMA slot during a capture, by CSMA otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.device.clock import Clock
from orient2_core.errors import DeviceError, LinkError, Orient2Error
from orient2_core.link import protocol as P
from orient2_core.link.radio import Channel, LossModel, PhyConfig, Radio, Simulator
from orient2_core.model.calibration import DeviceCalibration, RawBlock, decode_calibration

__all__ = [
    "BASE_ADDRESS",
    "BaseStationMac",
    "CsmaSender",
    "DeviceMac",
    "FrameLayout",
    "FrameReport",
    "LinkDevice",
    "Received",
    "ReplayDevice",
    "Sample",
    "TdmaConfig",
    "TdmaNetwork",
    "max_devices",
    "raw_radio_duty",
    "tdma_radio_duty",
]

#: The basestation's radio address.
BASE_ADDRESS = 0x00
_TIME_BITS = 24  # compact Orientation sample time


@dataclass(frozen=True)
class TdmaConfig:
    """MAC parameters shared by the basestation and the devices."""

    guard_s: float = 30e-6  # idle time closing every slot: absorbs sync-detection jitter and drift
    sync_loss_tolerance: int = 8  # consecutive missed syncs a device rides through (still sending)
    window_margin_s: float = 20e-6  # half-width of the sync receive window right after a sync was heard
    max_drift_ppm: float = 40.0  # drift bound the window is sized for (each side's crystal)
    detect_jitter_s: float = 4e-6  # a radio notices the end of a packet up to one bit late
    align_tolerance_s: float = 20e-6  # re-phase a firmware device's sampling when its sample is this far off
    compact: bool = True  # 6-byte smallest-three quaternions (else exact 8-byte int16)
    start_repeats: int = 3
    stop_repeats: int = 3
    csma_unit_s: float = 320e-6
    csma_min_be: int = 3
    csma_max_be: int = 5
    csma_max_attempts: int = 5


def _sync_packet(frame: int = 0, n: int = 0, stop: bool = False, owner: int = 0) -> P.Packet:
    return P.Packet(P.Sync(frame & 0xFFFF, n, stop, owner))


def _data_packet(address: int, q_int16: ArrayLike, sample_time_us: int, compact: bool) -> P.Packet:
    return P.Packet(P.Orientation(tuple(np.asarray(q_int16).tolist()), sample_time_us, compact), src=address)


@dataclass(frozen=True)
class FrameLayout:
    """Timing of one TDMA frame, in seconds from the start of the sync's preamble."""

    period_s: float
    sync_s: float
    first_slot_s: float
    slot_s: float
    n_slots: int

    @classmethod
    def build(cls, rate_hz: float, n_slots: int, phy: PhyConfig, config: TdmaConfig,
              slot_s: float | None = None) -> FrameLayout:
        """The layout for ``n_slots`` devices at ``rate_hz``; the default slot is the data packet's airtime plus
        the guard. Raises :class:`~orient2_core.errors.LinkError` when the slots do not fit the frame."""
        period, sync_s, first, slot = _geometry(rate_hz, phy, config, slot_s)
        layout = cls(period, sync_s, first, slot, n_slots)
        if layout.end_s > period - phy.rx_to_tx_s:
            fit = max_devices(rate_hz, phy, config, slot_s)
            raise LinkError(f"{n_slots} slots of {slot * 1e6:.0f} µs do not fit a {rate_hz:g} Hz frame "
                             f"(at most {fit})")
        return layout

    @property
    def end_s(self) -> float:
        return self.first_slot_s + self.n_slots * self.slot_s

    def slot_start_s(self, k: int) -> float:
        return self.first_slot_s + k * self.slot_s


def _window_half_s(config: TdmaConfig, since_sync_s: float) -> float:
    """Half-width of a device's receive window for a sync expected ``since_sync_s`` after the last one heard:
    the margin plus what both crystals (device and basestation) can drift apart meanwhile."""
    return config.window_margin_s + 2 * config.max_drift_ppm * 1e-6 * since_sync_s


def _geometry(rate_hz: float, phy: PhyConfig, config: TdmaConfig,
              slot_s: float | None) -> tuple[float, float, float, float]:
    """(period, sync airtime, first slot offset, slot length). Slot 0 starts after the basestation's TX→RX turn
    and the guard, and late enough that a device riding through ``sync_loss_tolerance`` missed syncs can still
    declare the sync missed (window closed) and turn RX→TX in time for it."""
    if not rate_hz > 0:
        raise LinkError(f"rate_hz must be positive, got {rate_hz}")
    period = 1.0 / rate_hz
    data_s = phy.airtime_s(_data_packet(1, (32767, 0, 0, 0), 0, config.compact))
    slot = data_s + config.guard_s if slot_s is None else slot_s
    if slot < data_s:
        raise LinkError(f"a {slot * 1e6:.0f} µs slot is shorter than the {data_s * 1e6:.0f} µs data packet")
    sync_s = phy.airtime_s(_sync_packet())
    ride = _window_half_s(config, (config.sync_loss_tolerance + 1) * period) + config.detect_jitter_s
    return period, sync_s, sync_s + max(phy.tx_to_rx_s + config.guard_s, ride + phy.rx_to_tx_s), slot


def max_devices(rate_hz: float, phy: PhyConfig | None = None, config: TdmaConfig | None = None,
                slot_s: float | None = None) -> int:
    """How many device slots fit one frame at ``rate_hz``."""
    phy, config = phy or PhyConfig(), config or TdmaConfig()
    period, _, first, slot = _geometry(rate_hz, phy, config, slot_s)
    return max(0, math.floor((period - phy.rx_to_tx_s - first) / slot + 1e-9))


def tdma_radio_duty(layout: FrameLayout, phy: PhyConfig | None = None,
                    config: TdmaConfig | None = None) -> tuple[float, float]:
    """(RX, TX) fraction of time a capturing device's radio is on under ``layout`` (what :class:`DeviceMac` does
    when every sync is heard): it wakes from SLEEP to open the sync's receive window (half-width margin plus the
    crystals' drift over one frame each side), receives the sync, sleeps until its slot, wakes and sends one data
    packet, sleeps."""
    phy, config = phy or PhyConfig(), config or TdmaConfig()
    half = _window_half_s(config, layout.period_s)
    rx_s = phy.wake_s + half + layout.sync_s
    tx_s = phy.wake_s + phy.airtime_s(_data_packet(1, (32767, 0, 0, 0), 0, config.compact))
    return rx_s / layout.period_s, tx_s / layout.period_s


def raw_radio_duty(sample_rate_hz: float, phy: PhyConfig | None = None) -> tuple[float, float]:
    """(RX, TX) fraction of a device streaming raw samples: full RawSamples blocks (``RAW_SAMPLES_MAX`` samples
    each) at the sample rate, listening the rest of the time."""
    phy = phy or PhyConfig()
    block = P.Packet(P.RawSamples(0, 0, (0,) * P.RAW_SAMPLES_MAX, ((0,) * 9,) * P.RAW_SAMPLES_MAX),
                     src=1, dst=BASE_ADDRESS, seq=0)
    tx = min(1.0, phy.airtime_s(block) * sample_rate_hz / P.RAW_SAMPLES_MAX)
    return 1.0 - tx, tx


#: A capturing device with a fuel gauge sends a battery reading (PowerEvent "reading") in its slot this often.
READING_INTERVAL_S = 60.0

#: Seconds a polling receiver stays in RX per wake-on-radio event (the CC1100 datasheet's WOR example: 1.95 ms RX
#: timeout at 250 kBaud), extended while a packet whose sync word it caught is still arriving.
WOR_RX_S = 1.95e-3


def _wake_packet_s(phy: PhyConfig) -> float:
    return phy.airtime_s(P.Packet(P.Wake(), src=BASE_ADDRESS, dst=1, seq=0))


def _ack_packet_s(phy: PhyConfig) -> float:
    return phy.airtime_s(P.Packet(P.Ack(P.Wake.TYPE, 0), src=1, dst=BASE_ADDRESS, seq=0))


# ------------------------------------------------------------------------------------------------------ devices


@runtime_checkable
class LinkDevice(Protocol):
    """What the MAC needs of a device. Times are the device's own clock; a request the device cannot serve (an
    unknown config key, a bad value, no calibration or raw samples on this kind of device) raises an
    :class:`~orient2_core.errors.Orient2Error`, which the MAC answers with a Nack."""

    @property
    def serial(self) -> int: ...

    @property
    def firmware_version(self) -> int: ...

    @property
    def battery_mv(self) -> int: ...

    @property
    def has_sensors(self) -> bool:
        """False for a device without sensors (a replay device): it takes no calibration, has no raw samples."""
        ...

    def advance_to(self, t_s: float) -> None:
        """Run up to local time ``t_s``."""
        ...

    def sample_at(self, t_s: float, tolerance_s: float) -> tuple[float, NDArray[np.int16]] | None:
        """The sample taken at local time ``t_s`` (a frame's sample instant) as ``(sample_time_s, q_int16)``, the
        sample clock re-phased onto it when no tick lies within ``tolerance_s``; None while starting up."""
        ...

    def config_get(self, key: str) -> Any: ...

    def config_set(self, key: str, value: Any) -> None: ...

    def power_cycle(self, t_s: float | None = None) -> None: ...

    def write_calibration(self, calibration: DeviceCalibration) -> None: ...

    def capture_raw(self, enabled: bool = True) -> None:
        """Start (or stop) keeping the raw ADC counts of every sample."""
        ...

    def raw_samples(self) -> RawBlock:
        """The raw counts sampled since capture started or since the last call."""
        ...


class ReplayDevice:
    """A :class:`LinkDevice` that replays known int16 orientations: the sample taken at device time ``t`` is
    ``q_int16[(t_us · rate_hz) // 1e6 % len]`` with ``t_us = int(t·1e6)``, so a receiver can check every sample
    exactly (:meth:`expected`). Holds a config dict and a battery voltage; it has no sensors (no calibration, no
    raw samples)."""

    firmware_version = 0x0100
    has_sensors = False

    def __init__(self, q_int16: ArrayLike, rate_hz: float = 1000.0, *, serial: int = 0, battery_mv: int = 3700,
                 config: dict[str, Any] | None = None) -> None:
        self.table = np.asarray(q_int16, dtype=np.int16).reshape(-1, 4)
        self.rate_hz = rate_hz
        self.serial = serial
        self.battery_mv = battery_mv
        self.config: dict[str, Any] = dict(config or {"rate_hz": 64})
        self._t_s: float | None = None

    def expected(self, sample_time_us: int) -> NDArray[np.int16]:
        return self.table[int(sample_time_us * self.rate_hz // 1_000_000) % len(self.table)]

    def advance_to(self, t_s: float) -> None:
        self._t_s = t_s

    def latest_output(self) -> tuple[float, NDArray[np.int16]] | None:
        if self._t_s is None:
            return None
        t_us = int(self._t_s * 1e6)
        return t_us / 1e6, self.expected(t_us)

    def sample_at(self, t_s: float, tolerance_s: float = 0.0) -> tuple[float, NDArray[np.int16]] | None:
        self.advance_to(t_s)
        return self.latest_output()

    def config_get(self, key: str) -> Any:
        if key not in self.config:
            raise DeviceError(f"unknown config key {key!r}")
        return self.config[key]

    def config_set(self, key: str, value: Any) -> None:
        self.config[key] = value

    def power_cycle(self, t_s: float | None = None) -> None:
        self._t_s = None

    def write_calibration(self, calibration: DeviceCalibration) -> None:
        raise DeviceError("device takes no calibration")

    def capture_raw(self, enabled: bool = True) -> None:
        raise DeviceError("device has no raw samples")

    def raw_samples(self) -> RawBlock:
        raise DeviceError("device has no raw samples")


class CsmaSender:
    """Sends queued packets on ``radio`` by CSMA: wait a random ``[0, 2**be)`` backoff units, sense the carrier,
    send if clear, else retry with ``be + 1`` (up to ``csma_max_be``); drop after ``csma_max_attempts``.
    ``then`` is the radio state after each send. ``dropped`` counts packets given up on."""

    def __init__(self, radio: Radio, rng: np.random.Generator, config: TdmaConfig, then: str = "rx") -> None:
        self.radio, self.rng, self.config, self.then = radio, rng, config, then
        self.queue: list[P.Packet] = []
        self.dropped = 0
        self.sent = 0
        self._busy = False
        self._token = 0
        self.on_sent: Callable[[P.Packet, float], None] | None = None

    def send(self, packet: P.Packet, delay_s: float = 0.0) -> None:
        self.queue.append(packet)
        if not self._busy:
            self._busy = True
            self._attempt(0, delay_s)

    def cancel(self) -> None:
        """Forget everything queued (a capture is starting, or the node powered off)."""
        self.queue.clear()
        self._busy = False
        self._token += 1

    def _attempt(self, tries: int, extra_s: float = 0.0) -> None:
        be = min(self.config.csma_min_be + tries, self.config.csma_max_be)
        wait = extra_s + int(self.rng.integers(0, 2**be)) * self.config.csma_unit_s
        token = self._token
        self.radio.sim.schedule(self.radio.sim.now + wait, lambda: self._try(tries, token))

    def _try(self, tries: int, token: int) -> None:
        if token != self._token or not self.queue:
            return
        if self.radio.busy:
            self._attempt(tries)
            return
        if self.radio.channel.carrier_sense(self.radio):
            if tries + 1 >= self.config.csma_max_attempts:
                self.queue.pop(0)
                self.dropped += 1
                self._next()
            else:
                self._attempt(tries + 1)
            return
        packet = self.queue.pop(0)
        _, end = self.radio.transmit(packet, then=self.then)
        self.sent += 1
        if self.on_sent is not None:
            self.on_sent(packet, end)
        self.radio.sim.schedule(end, self._next)

    def _next(self) -> None:
        if self.queue:
            self._attempt(0)
        else:
            self._busy = False


class _Upload:
    """A calibration block arriving in chunks: :meth:`add` returns the whole block once its last chunk arrived."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.got = 0

    def add(self, offset: int, total: int, chunk: bytes) -> bytes | None:
        if offset == 0 or len(self.data) != total:
            self.data, self.got = bytearray(total), 0
        if offset < 0 or offset + len(chunk) > total:
            raise DeviceError(f"calibration chunk {offset}+{len(chunk)} outside {total} bytes")
        self.data[offset:offset + len(chunk)] = chunk
        self.got += len(chunk)
        if self.got < total:
            return None
        block, self.data, self.got = bytes(self.data), bytearray(), 0
        return block


class _RawCapture:
    """A raw capture of ``want`` samples for the host, read in windows: samples before ``first`` are released."""

    def __init__(self, want: int) -> None:
        self.want = max(int(want), 0)
        self.first = 0
        self.kept: RawBlock | None = None
        self.capturing = self.want > 0

    def read(self, source: LinkDevice, first: int, max_samples: int) -> tuple[int, RawBlock]:
        """(samples captured so far, samples ``first ..``, at most ``max_samples``); stops capturing once
        ``want`` were recorded."""
        new = source.raw_samples() if self.capturing else None
        parts = [b for b in (self.kept, new) if b is not None]
        rate = parts[0].rate_hz if parts else 0.0
        kept = RawBlock.concatenate(parts, rate)
        captured = min(self.first + len(kept.t_s), self.want)
        if captured >= self.want and self.capturing:
            source.capture_raw(False)
            self.capturing = False
        lo = min(max(first - self.first, 0), len(kept.t_s))
        self.kept = kept[lo:captured - self.first]
        self.first += lo
        n = min(max_samples, len(self.kept.t_s))
        return captured, self.kept[:n]


@dataclass
class DeviceStats:
    sync_misses: int = 0
    went_quiet: int = 0
    resyncs: int = 0
    sent: int = 0
    power_cycles: int = 0


class DeviceMac:
    """One device's MAC. Modes: ``"off"``, ``"idle"`` (radio listening: answers commands by CSMA; a sync makes it
    join the capture once it knows its slot), ``"capture"`` (TDMA, radio duty-cycled)."""

    def __init__(self, sim: Simulator, channel: Channel, address: int, source: LinkDevice, clock: Clock,
                 config: TdmaConfig, rng: np.random.Generator) -> None:
        self.sim, self.address, self.source, self.clock, self.config, self.rng = (
            sim, address, source, clock, config, rng)
        self.radio = Radio(channel, address, self._on_receive, listening=True)
        self.csma = CsmaSender(self.radio, rng, config)
        self.stats = DeviceStats()
        self.mode = "idle"
        self.slot: int | None = None
        self.layout: FrameLayout | None = None
        self.misses = 0
        self._frame_start_local = 0.0
        self._last_sync_local = 0.0
        self._capture_rate_hz: float | None = None
        self._capture_slot_s: float | None = None
        self._probe: tuple[int, float] | None = None
        self._token = 0
        self._wor_interval_s = 0.5
        self._sleep_after: P.Packet | None = None
        self._power_packet: P.Packet | None = None
        self._next_reading_local = math.inf
        self._dead = False
        self.csma.on_sent = self._on_csma_sent
        self._upload = _Upload()
        self._raw: _RawCapture | None = None
        self._sync_tolerance: int | None = None  # the device's, read once until its config changes
        listen = getattr(source, "set_power_listener", None)
        if listen is not None:
            listen(self._on_power_event)

    # -- power
    def _power_mode(self, mode: str, rx: float | None = None, tx: float | None = None) -> None:
        set_mode = getattr(self.source, "set_power_mode", None)
        if set_mode is not None:
            set_mode(mode, self.clock.local(self.sim.now), rx_duty=rx, tx_duty=tx)

    def _power_packet_of(self, kind: str) -> P.Packet:
        src = self.source
        left = float(getattr(src, "time_left_s", 0.0))
        return P.Packet(P.PowerEvent(kind, int(getattr(src, "battery_mv", 0)),
                                     int(getattr(src, "charge_permille", 0)), left), src=self.address)

    def _on_power_event(self, kind: str, local_s: float) -> None:
        """The source's cell ran low or out: tell the basestation (in our slot during a capture, else by CSMA)."""
        packet = self._power_packet_of(kind)
        if kind == "brownout":
            self._dead = True
        if self.mode == "capture":
            self._power_packet = packet
            return
        if self.mode in ("idle", "sleep"):
            self.radio.listen()
            self.csma.send(packet)
        if self._dead:
            self.sim.schedule(self.sim.now + 0.1, self._shut_down)

    def _shut_down(self) -> None:
        """Browned out: nothing runs until the cell is recharged (a power cycle)."""
        self._token += 1
        self.csma.cancel()
        self.mode, self.slot, self.layout = "off", None, None
        self.radio.sleep()

    def _on_csma_sent(self, packet: P.Packet, end_s: float) -> None:
        if packet is self._sleep_after:
            self._sleep_after = None
            self.sim.schedule(end_s, self._enter_sleep)

    def _enter_sleep(self) -> None:
        if self.mode != "idle":
            return
        self._token += 1
        self.mode = "sleep"
        self.radio.sleep()
        sleep = getattr(self.source, "sleep", None)
        if sleep is not None:
            sleep(self.clock.local(self.sim.now))
        self._schedule_poll(self.clock.local(self.sim.now) + self._wor_interval_s)

    def _schedule_poll(self, local_s: float) -> None:
        """Wake-on-radio: every interval the receiver listens for ``WOR_RX_S`` (+ one Wake packet's airtime, so a
        packet whose sync word it caught completes), then sleeps again."""
        def poll() -> None:
            if self.mode != "sleep":
                return
            power_to = getattr(self.source, "power_to", None)
            if power_to is not None:
                power_to(self.clock.local(self.sim.now))
            if self.mode != "sleep":  # browned out meanwhile
                return
            self.radio.listen()
            close = self.clock.local(self.sim.now) + self.radio.phy.wake_s + WOR_RX_S + _wake_packet_s(self.radio.phy)
            self._at_local(close, lambda: self.radio.sleep() if self.mode == "sleep" else None)
            self._schedule_poll(self.clock.local(self.sim.now) + self._wor_interval_s)

        self._at_local(local_s, poll)

    def _on_wake(self, packet: P.Packet) -> None:
        """A Wake for us: Ack at once (the basestation listens right after each copy), wake if asleep."""
        if self.mode == "sleep":
            self._token += 1
            self.mode = "idle"
            wake = getattr(self.source, "wake", None)
            if wake is not None:
                wake(self.clock.local(self.sim.now))
        self.radio.listen()
        if not self.radio.busy:
            self.radio.transmit(P.Packet(P.Ack(P.Wake.TYPE, packet.seq or 0), src=self.address, dst=packet.src,
                                         seq=packet.seq), then="rx")

    # -- helpers
    def _at_local(self, local_s: float, fn: Callable[[], None]) -> None:
        token = self._token
        self.sim.schedule(self.clock.global_time(local_s), lambda: fn() if token == self._token else None)

    def _reply(self, packet: P.Packet, payload: P.Payload) -> P.Packet:
        reply = P.Packet(payload, src=self.address, dst=packet.src, seq=packet.seq)
        try:
            self.radio.phy.air_bytes(reply)
        except P.ProtocolError as exc:
            reply = P.Packet(P.Nack(packet.type_byte, packet.seq or 0, str(exc)[:255]), src=self.address,
                             dst=packet.src, seq=packet.seq)
        self.csma.send(reply)
        return reply

    # -- reception
    def _on_receive(self, packet: P.Packet, t_end_s: float, rssi_dbm: float) -> None:
        if self.mode == "off":
            return
        payload = packet.payload
        if isinstance(payload, P.Wake):
            if packet.dst in (self.address, P.BROADCAST) and self.mode in ("idle", "sleep"):
                self._on_wake(packet)
            return
        if self.mode == "sleep":
            return
        if isinstance(payload, P.Sync):
            self._on_sync(payload, self.clock.local(t_end_s) + self.rng.random() * self.config.detect_jitter_s)
        elif self.mode == "idle" and packet.dst in (self.address, P.BROADCAST):
            self._on_command(packet, rssi_dbm)

    def _on_command(self, packet: P.Packet, rssi_dbm: float) -> None:
        payload = packet.payload
        if isinstance(payload, P.StartCapture):
            self.layout = None
            self.slot = payload.devices.index(self.address) if self.address in payload.devices else None
            self._capture_rate_hz = payload.rate_hz
            self._capture_slot_s = payload.slot_us / 1e6 or None
        elif isinstance(payload, P.Discover):
            delay = self.rng.random() * payload.window_ms / 1000.0
            self.csma.send(P.Packet(P.Announce(self.source.serial, self.source.firmware_version), src=self.address),
                           delay_s=delay)
        elif isinstance(payload, P.ConfigGet):  # several keys: as many values as fit one packet, in order
            items = []
            for key in payload.keys:
                try:
                    items.append((key, self.source.config_get(key)))
                except Orient2Error as exc:
                    self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, f"cannot read {key}: {exc}"[:255]))
                    return
                reply = P.Packet(P.ConfigValue.of(items), src=self.address, dst=packet.src, seq=packet.seq)
                if len(items) > 1 and P.encoded_size(reply) > self.radio.phy.max_packet_bytes:
                    items.pop()
                    break
            self._reply(packet, P.ConfigValue.of(items))
        elif isinstance(payload, P.ConfigSet):
            try:
                self.source.config_set(payload.key, payload.value)
                self._sync_tolerance = None
                self._reply(packet, P.Ack(payload.TYPE, packet.seq or 0))
            except Orient2Error as exc:
                self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, f"cannot set {payload.key}: {exc}"[:255]))
        elif isinstance(payload, P.GetStatus):
            lqi = int(np.clip((rssi_dbm + 100.0) * 255.0 / 70.0, 0, 255))
            src = self.source
            power_to = getattr(src, "power_to", None)
            if power_to is not None:
                power_to(self.clock.local(self.sim.now))
            gauge: tuple[int | None, ...] = (None, None, None)
            if hasattr(src, "charge_permille"):
                gauge = (int(src.charge_permille), round(src.time_left_s), round(src.capture_time_left_s))
            self._reply(packet, P.Status(int(src.battery_mv), round(float(rssi_dbm)), lqi,
                                         self.stats.sync_misses, *gauge))
        elif isinstance(payload, P.Sleep):
            self._wor_interval_s = payload.wor_interval_ms / 1e3
            self._sleep_after = self._reply(packet, P.Ack(payload.TYPE, packet.seq or 0))
        elif isinstance(payload, P.CalibrationUpload):
            if not self.source.has_sensors:
                self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, "device takes no calibration"))
                return
            try:
                block = self._upload.add(payload.offset, payload.total, payload.data)
                if block is not None:
                    self.source.write_calibration(decode_calibration(block))
                self._reply(packet, P.Ack(payload.TYPE, packet.seq or 0))
            except Orient2Error as exc:
                self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, f"calibration refused: {exc}"[:255]))
        elif isinstance(payload, (P.RawCapture, P.RawRead)):
            self._on_raw(packet)

    def _on_raw(self, packet: P.Packet) -> None:
        """Raw ADC samples for the host's calibration: RawCapture starts keeping the next ``samples`` samples,
        RawRead answers samples ``first ..`` of them (releasing those before ``first``)."""
        payload = packet.payload
        if not self.source.has_sensors:
            self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, "device has no raw samples"))
            return
        self.source.advance_to(self.clock.local(self.sim.now))  # the samples up to now
        try:
            if isinstance(payload, P.RawCapture):
                if self._raw is not None and self._raw.capturing:
                    self.source.capture_raw(False)
                self._raw = _RawCapture(payload.samples)  # 0: stop and discard
                if self._raw.capturing:
                    self.source.capture_raw(True)
                self._raw_power(payload.samples)
                self._reply(packet, P.Ack(payload.TYPE, packet.seq or 0))
                return
            if self._raw is None:
                raise DeviceError(f"device {self.address}: no raw capture was started")
            captured, block = self._raw.read(self.source, payload.first, P.RAW_SAMPLES_MAX)
        except Orient2Error as exc:
            self._reply(packet, P.Nack(payload.TYPE, packet.seq or 0, str(exc)[:255]))
            return
        counts = np.concatenate([block.gyro, block.accel, block.mag], axis=1)
        times = np.round(block.t_s * 1e6).astype(np.int64) & 0xFFFFFFFF
        self._reply(packet, P.RawSamples(payload.first, captured, tuple(times.tolist()),
                                         tuple(map(tuple, counts.tolist()))))

    def _raw_power(self, samples: int) -> None:
        """Raw streaming keeps the receiver on and sends a full RawSamples block per ``RAW_SAMPLES_MAX`` samples."""
        if samples <= 0:
            self._power_mode("idle")
            return
        try:
            rate = float(self.source.config_get("sample_rate_hz"))
        except (AttributeError, KeyError):
            rate = 256.0
        self._power_mode("raw", *raw_radio_duty(rate, self.radio.phy))

    def _on_sync(self, sync: P.Sync, heard_local: float) -> None:
        if sync.stop:
            if self.mode == "capture":
                self._to_idle()
            self.slot, self.layout, self._capture_rate_hz, self._capture_slot_s = None, None, None, None
            return
        if self.slot is None and sync.slot_count and sync.slot_owner == self.address:
            self.slot = sync.frame % sync.slot_count
        if self.layout is None or self.layout.n_slots != sync.slot_count:
            self.layout = self._learn_layout(sync, heard_local)
        if self.slot is None or self.slot >= sync.slot_count or self.layout is None:
            return
        if self.mode != "capture":
            self.csma.cancel()
            if self.misses > self._tolerance():
                self.stats.resyncs += 1
            self.mode = "capture"
            self._power_mode("capture", *tdma_radio_duty(self.layout, self.radio.phy, self.config))
            if hasattr(self.source, "charge_permille"):  # a battery reading in our slot once a minute
                self._next_reading_local = heard_local + READING_INTERVAL_S
        self._token += 1
        self.misses = 0
        self._last_sync_local = heard_local
        self._frame(heard_local - self.layout.sync_s, heard_local)

    def _learn_layout(self, sync: P.Sync, heard_local: float) -> FrameLayout | None:
        """The frame layout: from StartCapture's rate, or (a device that missed it) from the frame period
        measured between two syncs."""
        rate = self._capture_rate_hz
        if rate is None and self._probe is not None:
            frames = (sync.frame - self._probe[0]) & 0xFFFF
            if frames and heard_local > self._probe[1]:
                rate = frames / (heard_local - self._probe[1])
        self._probe = (sync.frame, heard_local)
        if rate is None:
            return None
        try:
            return FrameLayout.build(rate, sync.slot_count, self.radio.phy, self.config, self._capture_slot_s)
        except LinkError:
            return None

    def _frame(self, frame_start_local: float, sample_local: float) -> None:
        """Sample now, send in our slot, then open the window for the next sync."""
        layout, slot = self.layout, self.slot
        self._frame_start_local = frame_start_local
        # the device's tick on the sync (a firmware device re-phases only once drift moved it off)
        out = self.source.sample_at(sample_local, self.config.align_tolerance_s)
        phy, now_local = self.radio.phy, self.clock.local(self.sim.now)
        slot_local = frame_start_local + layout.slot_start_s(slot)
        if slot_local - now_local >= phy.wake_s:
            self.radio.sleep()  # wake just in time for the slot
            lead_s = phy.wake_s
        else:
            self.radio.listen()  # too close to sleep (slot 0): stay up, turn around RX→TX
            lead_s = phy.rx_to_tx_s
        if self._power_packet is None and now_local >= self._next_reading_local:
            self._next_reading_local += READING_INTERVAL_S
            self._power_packet = self._power_packet_of("reading")
        if self._power_packet is not None and slot_local - lead_s >= now_local:
            packet, self._power_packet = self._power_packet, None  # the cell's news take this frame's slot
            self._at_local(slot_local - lead_s, lambda: self._send_slot(packet))
            if self._dead:
                self._at_local(slot_local + layout.slot_s, self._shut_down)
                return
        elif out is not None and slot_local - lead_s >= now_local:
            # (riding through more missed syncs than the layout planned for, slot 0 may be too close: skip it,
            # never send late)
            t_s, q = out
            wire = P.encode_orientation(self.address, q, round(float(t_s) * 1e6), self.config.compact)
            self._at_local(slot_local - lead_s, lambda: self._send_slot(wire))
        elif self._dead:
            self._shut_down()
            return
        expected = frame_start_local + layout.period_s
        half = _window_half_s(self.config, expected - self._last_sync_local)
        self._at_local(expected - half - self.radio.phy.wake_s, self.radio.listen)
        self._at_local(expected + layout.sync_s + half + self.config.detect_jitter_s, self._missed_sync)

    def _send_slot(self, packet: P.Packet | bytes) -> None:
        self.radio.transmit(packet, then="sleep")
        self.stats.sent += 1

    def _tolerance(self) -> int:
        """The device's own programmed sync-loss tolerance (config key ``sync_loss_tolerance_frames``), else the
        network's default."""
        if self._sync_tolerance is None:
            try:
                self._sync_tolerance = int(self.source.config_get("sync_loss_tolerance_frames"))
            except Orient2Error:
                self._sync_tolerance = self.config.sync_loss_tolerance
        return self._sync_tolerance

    def _missed_sync(self) -> None:
        self.misses += 1
        self.stats.sync_misses += 1
        if self.misses > self._tolerance():
            self.stats.went_quiet += 1
            self._to_idle()
            return
        # ride through: extrapolate the frame from our own clock and keep sampling and sending; the sample is the
        # one taken when the sync would have been heard (the sample clock ran on, aligned to the last sync heard)
        frame_start = self._frame_start_local + self.layout.period_s
        self._frame(frame_start, frame_start + self.layout.sync_s)

    def _to_idle(self) -> None:
        self._token += 1
        self._next_reading_local = math.inf
        self.mode = "idle"
        self.radio.listen()
        self._power_mode("idle")

    def power_cycle(self, off_s: float = 0.0) -> None:
        """Lose all state (slot, timing, queued replies) and reboot after ``off_s`` seconds."""
        self._token += 1
        self.csma.cancel()
        self.stats.power_cycles += 1
        self.mode, self.slot, self.layout, self.misses = "off", None, None, 0
        self._capture_rate_hz, self._capture_slot_s, self._probe = None, None, None
        self.radio.sleep()
        self._upload, self._raw, self._sync_tolerance = _Upload(), None, None
        self.source.power_cycle(self.clock.local(self.sim.now))

        def boot() -> None:
            if getattr(self.source, "browned_out", False):
                self.mode = "off"  # an empty cell does not boot
                return
            self._dead = False
            self.mode = "idle"
            self.radio.listen()
            self._power_mode("idle")

        self.sim.schedule(self.sim.now + off_s, boot)


# -------------------------------------------------------------------------------------------------- basestation


@dataclass(frozen=True)
class Sample:
    """One device's sample in a frame, as the basestation received it."""

    sample_time_us: int
    q_int16: tuple[int, int, int, int]
    arrival_s: float
    rssi_dbm: float


@dataclass(frozen=True)
class FrameReport:
    """A finished TDMA frame: number (unwrapped), basestation time of its sync, samples by address, missing."""

    frame: int
    frame_time_s: float
    samples: dict[int, Sample]
    missing: tuple[int, ...]
    stop: bool = False


@dataclass(frozen=True)
class Received:
    """A packet the basestation heard outside a capture, at basestation time ``time_s``."""

    time_s: float
    packet: P.Packet
    rssi_dbm: float


@dataclass
class BaseStats:
    frames: int = 0
    received: dict[int, int] = field(default_factory=dict)
    missing: dict[int, int] = field(default_factory=dict)
    duplicates: int = 0
    unexpected: int = 0


class BaseStationMac:
    """The basestation's MAC: always listening when not sending; CSMA for commands; TDMA master in capture."""

    def __init__(self, sim: Simulator, channel: Channel, clock: Clock, config: TdmaConfig,
                 rng: np.random.Generator) -> None:
        self.sim, self.clock, self.config = sim, clock, config
        self.radio = Radio(channel, BASE_ADDRESS, self._on_receive, listening=True)
        self.csma = CsmaSender(self.radio, rng, config)
        self.events: list[Received | FrameReport] = []
        self.stats = BaseStats()
        self.capturing = False
        self.devices: tuple[int, ...] = ()
        self.layout: FrameLayout | None = None
        self._held: list[P.Packet] = []
        self._frame = 0
        self._frame_start_local = 0.0
        self._samples: dict[int, Sample] = {}
        self._last_time_us: dict[int, tuple[int, float]] = {}  # device -> (last sample time µs, its arrival)
        self._stops_left = 0
        self._open = False
        self._burst: tuple[P.Packet, float] | None = None  # (Wake packet, basestation time it ends)

    @property
    def now_local(self) -> float:
        return self.clock.local(self.sim.now)

    def wake_burst(self, packet: P.Packet, burst_s: float) -> None:
        """Send ``packet`` (a Wake) again and again for ``burst_s``, listening after each copy for the device's
        immediate Ack; the burst ends early when that Ack is heard. Held while a capture runs."""
        if self.capturing:
            self._held.append(packet)
            return
        self._burst = (packet, self.sim.now + burst_s)
        self._burst_step()

    def _burst_step(self) -> None:
        if self._burst is None or self.capturing:
            return
        packet, end = self._burst
        if self.sim.now >= end:
            self._burst = None
            return
        if self.radio.busy or self.radio.channel.carrier_sense(self.radio):
            self.sim.schedule(self.sim.now + self.config.csma_unit_s, self._burst_step)
            return
        _, tx_end = self.radio.transmit(packet, then="rx")
        phy = self.radio.phy
        gap = phy.tx_to_rx_s + phy.rx_to_tx_s + _ack_packet_s(phy) + self.config.detect_jitter_s + self.config.guard_s
        self.sim.schedule(tx_end + gap, self._burst_step)

    def send(self, packet: P.Packet) -> None:
        if self.capturing:
            self._held.append(packet)
        else:
            self.csma.send(packet)

    def start_capture(self, devices: Sequence[int], rate_hz: float, slot_s: float | None = None) -> FrameLayout:
        if self.capturing:
            raise LinkError("a capture is already running; stop it first")
        if not devices:
            raise LinkError("a capture needs at least one device")
        self.layout = FrameLayout.build(rate_hz, len(devices), self.radio.phy, self.config, slot_s)
        self.devices = tuple(devices)
        slot_us = round(self.layout.slot_s * 1e6) if slot_s is not None else 0
        start = P.Packet(P.StartCapture(self.devices, rate_hz, slot_us), src=BASE_ADDRESS, dst=P.BROADCAST)
        for _ in range(self.config.start_repeats):
            self.csma.send(start)
        self.capturing = True
        self._stops_left = 0
        self._samples = {}
        lead_s = self.config.start_repeats * 4e-3 + 5e-3
        self._frame = 0
        self._schedule_sync(self.now_local + lead_s)
        return self.layout

    def _schedule_sync(self, frame_start_local: float) -> None:
        # the radio turns around RX→TX first, so the preamble starts exactly at the frame start
        t = self.clock.global_time(frame_start_local) - self.radio.phy.rx_to_tx_s
        self.sim.schedule(t, lambda: self._send_sync(frame_start_local))

    def stop_capture(self) -> None:
        if self.capturing and self._stops_left == 0:
            self._stops_left = self.config.stop_repeats

    def _send_sync(self, frame_start_local: float) -> None:
        layout, n = self.layout, len(self.devices)
        if self._frame == 0:
            self.csma.cancel()
            if self.radio.busy:  # a StartCapture is still on air: begin one frame later
                self._schedule_sync(frame_start_local + layout.period_s)
                return
        stop = self._stops_left > 0
        self._frame_start_local = frame_start_local
        self._samples = {}
        self._open = True
        self.radio.transmit(_sync_packet(self._frame, n, stop, self.devices[(self._frame & 0xFFFF) % n]))
        close = frame_start_local + layout.end_s + self.config.detect_jitter_s
        self.sim.schedule(self.clock.global_time(close), lambda: self._close_frame(frame_start_local, stop))

    def _close_frame(self, frame_start_local: float, stop: bool) -> None:
        self._open = False
        missing = tuple(a for a in self.devices if a not in self._samples)
        for a in self.devices:
            if a in self._samples:
                self.stats.received[a] = self.stats.received.get(a, 0) + 1
            else:
                self.stats.missing[a] = self.stats.missing.get(a, 0) + 1
        self.stats.frames += 1
        self.events.append(FrameReport(self._frame, frame_start_local, dict(self._samples), missing, stop))
        self._frame += 1
        if stop:
            self._stops_left -= 1
            if self._stops_left == 0:
                self.capturing = False
                held, self._held = self._held, []
                for packet in held:
                    self.csma.send(packet)
                return
        self._schedule_sync(frame_start_local + self.layout.period_s)

    def _on_receive(self, packet: P.Packet, t_end_s: float, rssi_dbm: float) -> None:
        arrival = self.clock.local(t_end_s)
        payload = packet.payload
        if self.capturing and isinstance(payload, P.Orientation):
            src = packet.src
            if src not in self.devices or not self._open:
                self.stats.unexpected += 1
                return
            if src in self._samples:
                self.stats.duplicates += 1
                return
            t_us = payload.sample_time_us
            if payload.compact:  # nearest where the device clock is now: its last sample plus our time since
                last = self._last_time_us.get(src)
                ref = int(arrival * 1e6) if last is None else last[0] + round((arrival - last[1]) * 1e6)
                t_us = P.unwrap(t_us, _TIME_BITS, ref)
            self._last_time_us[src] = (t_us, arrival)
            self._samples[src] = Sample(t_us, payload.q_int16, arrival, rssi_dbm)
        elif not self.capturing:
            if (isinstance(payload, P.Ack) and payload.of_type == P.Wake.TYPE and self._burst is not None
                    and self._burst[0].dst == packet.src):
                self._burst = None  # the device is awake
            self.events.append(Received(arrival, packet, rssi_dbm))
        elif isinstance(payload, P.PowerEvent):
            self.events.append(Received(arrival, packet, rssi_dbm))  # a device's cell: sent in its slot
        else:
            self.stats.unexpected += 1


class TdmaNetwork:
    """A basestation and devices on one simulated channel (see the module docstring for the API)."""

    def __init__(self, devices: Sequence[LinkDevice], *, addresses: Sequence[int] | None = None,
                 phy: PhyConfig | None = None, loss: LossModel | None = None,
                 drift_ppm: float | Sequence[float] = 40.0, base_ppm: float = 0.0, seed: int = 0,
                 config: TdmaConfig | None = None, capture_db: float = 10.0) -> None:
        self.config = config or TdmaConfig()
        self.sim = Simulator()
        self.rng = np.random.default_rng(seed)
        self.channel = Channel(self.sim, phy, loss, seed=seed + 1, capture_db=capture_db)
        addresses = list(addresses) if addresses is not None else list(range(1, len(devices) + 1))
        if len(addresses) != len(devices) or len(set(addresses)) != len(addresses):
            raise LinkError("need one distinct address per device")
        if any(not 0 < a < P.BROADCAST for a in addresses):
            raise LinkError(f"device addresses are 1..{P.BROADCAST - 1}")
        if isinstance(drift_ppm, int | float):
            ppm = self.rng.uniform(-drift_ppm, drift_ppm, len(devices))
        else:
            ppm = np.asarray(drift_ppm, dtype=np.float64)
        self.base = BaseStationMac(self.sim, self.channel, Clock(base_ppm), self.config, self.rng)
        self.devices = {a: DeviceMac(self.sim, self.channel, a, src, Clock(float(p)), self.config, self.rng)
                        for a, src, p in zip(addresses, devices, ppm, strict=True)}

    @property
    def now(self) -> float:
        return self.sim.now

    def run_until(self, t_s: float) -> list[Received | FrameReport]:
        self.sim.run_until(t_s)
        events, self.base.events = self.base.events, []
        return events

    def send(self, packet: P.Packet) -> None:
        self.base.send(packet)

    def discover(self, window_ms: int = 100) -> None:
        self.send(P.Packet(P.Discover(window_ms), src=BASE_ADDRESS, dst=P.BROADCAST))

    def start_capture(self, rate_hz: float, devices: Sequence[int] | None = None,
                      slot_s: float | None = None) -> FrameLayout:
        return self.base.start_capture(list(self.devices) if devices is None else devices, rate_hz, slot_s)

    def stop_capture(self) -> None:
        self.base.stop_capture()

    def power_cycle(self, address: int, off_s: float = 0.0) -> None:
        self.devices[address].power_cycle(off_s)

    def wake(self, packet: P.Packet, burst_s: float) -> None:
        self.base.wake_burst(packet, burst_s)

    def stats(self) -> dict[str, Any]:
        ch = self.channel.stats
        return {
            "frames": self.base.stats.frames,
            "channel": {"sent": ch.sent, "delivered": ch.delivered, "lost": ch.lost, "collided": ch.collided},
            "duplicates": self.base.stats.duplicates,
            "unexpected": self.base.stats.unexpected,
            "devices": {a: {"sync_misses": d.stats.sync_misses, "went_quiet": d.stats.went_quiet,
                            "resyncs": d.stats.resyncs, "sent": d.stats.sent,
                            "received": self.base.stats.received.get(a, 0),
                            "missing": self.base.stats.missing.get(a, 0),
                            "drift_ppm": d.clock.ppm,
                            "radio_duty": (d.radio.rx_time_s + d.radio.tx_time_s) / max(self.sim.now, 1e-9)}
                        for a, d in self.devices.items()},
        }
