"""Simulated CC1100 radio: a discrete-event clock, the shared 250 kbps channel, per-node radios, loss models.

Owns the physics the MAC runs on, not the MAC itself (``mac``), the packet format (``protocol``) nor the nodes'
clocks (``device.clock``). :class:`Simulator` is a heapq event clock that runs far faster than real time or, through
:func:`pace`, at wall-clock speed. :class:`PhyConfig` is the CC1100 packet as sent on air (preamble, sync word,
length byte and our packet, which carries its own CRC-16) and the chip's state-transition times (CC1101 datasheet
Table 34 at 26 MHz, 250 kBaud; ~150 µs crystal start from SLEEP); its airtimes are exact for our encoded sizes.
Loss models keep one state per (sender, receiver) link: :class:`NoLoss`, :class:`Bernoulli`, :class:`GilbertElliott`
(bursty). :class:`Channel`: a packet reaches a radio only if it was in RX and settled from the sync word to the
end, the loss model spares it and no overlapping transmission is within ``capture_db`` of it at that receiver;
``carrier_sense`` is the chip's CCA. :class:`Radio` tracks its time in TX and RX for the duty cycle.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from orient2_core.errors import LinkError, ProtocolError
from orient2_core.link.protocol import Packet, decode, encode, encoded_size

__all__ = [
    "Bernoulli",
    "Channel",
    "ChannelStats",
    "GilbertElliott",
    "NoLoss",
    "PhyConfig",
    "Radio",
    "Simulator",
    "pace",
]


class Simulator:
    """Discrete-event clock: events run in time order (ties in scheduling order); ``now`` is simulated seconds."""

    def __init__(self) -> None:
        self.now = 0.0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._counter = itertools.count()

    def schedule(self, t_s: float, fn: Callable[[], None]) -> None:
        """Run ``fn()`` at simulated time ``t_s`` (not before ``now``)."""
        now = self.now
        heapq.heappush(self._queue, (now if now > t_s else t_s, next(self._counter), fn))

    def run_until(self, t_s: float) -> None:
        """Run every event due at or before ``t_s``, then set ``now = t_s``."""
        queue, pop = self._queue, heapq.heappop
        while queue and queue[0][0] <= t_s:
            t, _, fn = pop(queue)
            self.now = t
            fn()
        self.now = max(self.now, t_s)


def pace(sim: Simulator, duration_s: float, *, speed: float = 1.0, step_s: float = 0.001,
         on_step: Callable[[float], None] | None = None) -> None:
    """Advance ``sim`` by ``duration_s`` in step with the wall clock (``speed`` × real time), calling
    ``on_step(now)`` after each step. What a live emulator does between serial reads."""
    start_wall, start_sim = time.monotonic(), sim.now
    end = start_sim + duration_s
    while sim.now < end:
        target = min(end, start_sim + (time.monotonic() - start_wall) * speed + step_s)
        sim.run_until(target)
        if on_step is not None:
            on_step(sim.now)
        delay = start_wall + (sim.now - start_sim) / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)


@dataclass(frozen=True)
class PhyConfig:
    """CC1100 physical layer: bit rate, the bytes the chip adds around a packet, and its transition times."""

    bitrate_bps: float = 250_000.0
    preamble_bytes: int = 4
    sync_bytes: int = 2
    length_byte: bool = True
    max_packet_bytes: int = 255
    rx_to_tx_s: float = 30.1e-6
    tx_to_rx_s: float = 31.1e-6
    idle_to_active_s: float = 75.2e-6
    xosc_start_s: float = 150e-6

    # (cached: the MAC asks for these several times per packet; the fields are frozen)
    @functools.cached_property
    def byte_s(self) -> float:
        return 8.0 / self.bitrate_bps

    @functools.cached_property
    def wake_s(self) -> float:
        """SLEEP → RX or TX: crystal start plus the IDLE → active transition."""
        return self.xosc_start_s + self.idle_to_active_s

    def overhead_bytes(self) -> int:
        return self.preamble_bytes + self.sync_bytes + int(self.length_byte)

    def air_bytes(self, packet: Packet | int) -> int:
        """Bytes on air for ``packet`` (or for an encoded size in bytes)."""
        n = packet if isinstance(packet, int) else encoded_size(packet)
        if n > self.max_packet_bytes:
            raise ProtocolError(f"a {n}-byte packet exceeds the radio's {self.max_packet_bytes}-byte limit")
        return self.overhead_bytes() + n

    def airtime_s(self, packet: Packet | int) -> float:
        """Seconds from the first preamble bit to the last CRC bit."""
        return self.air_bytes(packet) * self.byte_s


class NoLoss:
    """Every packet survives (collisions and deafness still lose packets)."""

    def lost(self, link: tuple[int, int], rng: np.random.Generator) -> bool:
        return False


@dataclass
class Bernoulli:
    """Each packet is lost independently with probability ``p``."""

    p: float

    def lost(self, link: tuple[int, int], rng: np.random.Generator) -> bool:
        return bool(rng.random() < self.p)


@dataclass
class GilbertElliott:
    """Bursty loss: a good/bad Markov chain per link, stepped once per packet; loss probability ``loss_good`` or
    ``loss_bad`` in each state. Stationary loss = ``(p_bg·loss_good + p_gb·loss_bad) / (p_gb + p_bg)``."""

    p_gb: float
    p_bg: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    _bad: dict[tuple[int, int], bool] = field(default_factory=dict, repr=False)

    @classmethod
    def from_mean(cls, loss: float, burst_len: float) -> GilbertElliott:
        """Chain with mean loss ``loss`` in bursts of ``burst_len`` packets on average (bad state loses all)."""
        if not (0.0 < loss < 1.0 and burst_len >= 1.0):
            raise LinkError(f"need 0 < loss < 1 and burst_len >= 1, got {loss}, {burst_len}")
        p_bg = 1.0 / burst_len
        return cls(p_gb=p_bg * loss / (1.0 - loss), p_bg=p_bg)

    @property
    def mean_loss(self) -> float:
        return (self.p_bg * self.loss_good + self.p_gb * self.loss_bad) / (self.p_gb + self.p_bg)

    def lost(self, link: tuple[int, int], rng: np.random.Generator) -> bool:
        bad = self._bad.get(link, False)
        bad = rng.random() >= self.p_bg if bad else rng.random() < self.p_gb
        self._bad[link] = bad
        return bool(rng.random() < (self.loss_bad if bad else self.loss_good))


LossModel = NoLoss | Bernoulli | GilbertElliott


@dataclass
class ChannelStats:
    """Packet fates, counted once per (transmission, radio that was listening): delivered, lost to the loss model,
    or collided (overlap or interference). ``sent`` and ``airtime_s`` count transmissions."""

    sent: int = 0
    delivered: int = 0
    lost: int = 0
    collided: int = 0
    airtime_s: float = 0.0


@dataclass
class _Transmission:
    sender: Radio
    wire: bytes  # the encoded packet: receivers get decode(wire), so codec quantisation is real
    start_s: float
    end_s: float


class Channel:
    """One radio channel shared by every :class:`Radio` attached to it (all nodes in range of each other)."""

    def __init__(self, sim: Simulator, phy: PhyConfig | None = None, loss: LossModel | None = None, *,
                 seed: int = 0, capture_db: float = 10.0, rssi_dbm: Callable[[int, int], float] | None = None,
                 ) -> None:
        self.sim = sim
        self.phy = phy or PhyConfig()
        self.loss = loss or NoLoss()
        self.rng = np.random.default_rng(seed)
        self.capture_db = capture_db
        self.rssi_dbm = rssi_dbm or (lambda src, dst: -60.0)
        self.radios: list[Radio] = []
        self.stats = ChannelStats()
        self.interference: list[tuple[float, float]] = []
        self._active: list[_Transmission] = []
        # per packet: the sync word's offset, and how long any transmission can last
        self._sync_offset_s = self.phy.preamble_bytes * self.phy.byte_s
        self._longest_s = self.phy.airtime_s(self.phy.max_packet_bytes)

    def attach(self, radio: Radio) -> None:
        self.radios.append(radio)

    def add_interference(self, start_s: float, end_s: float) -> None:
        """A burst of interference: every packet on air during ``[start_s, end_s)`` is lost at every receiver."""
        self.interference.append((start_s, end_s))

    def carrier_sense(self, radio: Radio) -> bool:
        """True when another node's transmission is on air now (the CC1100's clear-channel assessment)."""
        now = self.sim.now
        return any(tx.start_s <= now < tx.end_s and tx.sender is not radio for tx in self._active)

    def _start(self, tx: _Transmission) -> None:
        horizon = tx.start_s - self._longest_s
        self._active = [a for a in self._active if a.end_s > horizon]
        self._active.append(tx)
        self.stats.sent += 1
        self.stats.airtime_s += tx.end_s - tx.start_s
        self.sim.schedule(tx.end_s, lambda: self._finish(tx))

    def _finish(self, tx: _Transmission) -> None:
        sync_start = tx.start_s + self._sync_offset_s
        sender, start, end = tx.sender, tx.start_s, tx.end_s
        src = sender.address
        jammed = bool(self.interference) and any(a < end and b > start for a, b in self.interference)
        # what else was on air meanwhile (a transmission a delivery below starts begins after ``end``)
        overlapping = [o for o in self._active if o is not tx and o.start_s < end and o.end_s > start]
        rssi_of, stats = self.rssi_dbm, self.stats
        received: Packet | None = None
        for rx in self.radios:
            ready = rx.rx_ready_s
            if ready is None or ready > sync_start or rx is sender:
                continue
            rssi = rssi_of(src, rx.address)
            if jammed or (overlapping and any(rssi - rssi_of(o.sender.address, rx.address) < self.capture_db
                                              for o in overlapping if o.sender is not rx)):
                stats.collided += 1
                continue
            if self.loss.lost((src, rx.address), self.rng):
                stats.lost += 1
                continue
            stats.delivered += 1
            if received is None:
                received = decode(tx.wire)
            rx.deliver(received, end, rssi)


class Radio:
    """One node's transceiver. States: ``"sleep"``, ``"rx"``, ``"tx"``. ``rx_ready_s`` is when the current RX
    period became able to receive (``None`` unless in RX)."""

    def __init__(self, channel: Channel, address: int,
                 on_receive: Callable[[Packet, float, float], None] | None = None, *, listening: bool = False,
                 ) -> None:
        self.channel = channel
        self.sim = channel.sim
        self.phy = channel.phy
        self.address = address
        self.on_receive = on_receive
        self.state = "sleep"
        self.rx_ready_s: float | None = None
        self.tx_time_s = 0.0
        self.rx_time_s = 0.0
        self._since_s = 0.0
        self._after_tx = "rx"
        if listening:  # already up and settled when the simulation starts
            self.state, self.rx_ready_s = "rx", self.sim.now
        channel.attach(self)

    def _account(self) -> None:
        now = self.sim.now
        if self.state == "rx":
            self.rx_time_s += now - self._since_s
        elif self.state == "tx":
            self.tx_time_s += now - self._since_s
        self._since_s = now

    def _settle_s(self) -> float:
        state = self.state
        return 0.0 if state == "rx" else self.phy.wake_s if state == "sleep" else self.phy.tx_to_rx_s

    def listen(self) -> None:
        """Enter RX; able to receive after the transition from the current state."""
        if self.state == "tx":
            self._after_tx = "rx"
            return
        if self.state == "rx":
            return
        self._account()
        self.rx_ready_s = self.sim.now + self._settle_s()
        self.state = "rx"

    def sleep(self) -> None:
        """Power down (a transmission in progress still completes, then the radio sleeps)."""
        if self.state == "tx":
            self._after_tx = "sleep"
            return
        self._account()
        self.state = "sleep"
        self.rx_ready_s = None

    @property
    def busy(self) -> bool:
        return self.state == "tx"

    def transmit(self, packet: Packet | bytes, then: str = "rx") -> tuple[float, float]:
        """Send ``packet`` (or its encoded bytes) now; the preamble starts after the RX→TX or wake transition.
        Returns (start, end) in global seconds. Afterwards the radio goes to ``then`` ("rx" or "sleep")."""
        if self.state == "tx":
            raise RuntimeError(f"radio {self.address} is already transmitting")
        wire = packet if type(packet) is bytes else encode(packet)
        start = self.sim.now + (self.phy.rx_to_tx_s if self.state == "rx" else self.phy.wake_s)
        end = start + self.phy.airtime_s(len(wire))
        self._account()
        self.state, self.rx_ready_s, self._after_tx = "tx", None, then
        self.channel._start(_Transmission(self, wire, start, end))
        self.sim.schedule(end, self._tx_done)
        return start, end

    def _tx_done(self) -> None:
        self._account()
        if self._after_tx == "rx":
            self.state = "rx"
            self.rx_ready_s = self.sim.now + self.phy.tx_to_rx_s
        else:
            self.state = "sleep"

    def deliver(self, packet: Packet, t_end_s: float, rssi_dbm: float) -> None:
        if self.state == "rx" and self.on_receive is not None:
            self.on_receive(packet, t_end_s, rssi_dbm)
