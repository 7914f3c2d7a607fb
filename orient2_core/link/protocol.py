"""The Orient-2 packet format: bytes ⇄ typed packets, CRC, and serial framing. Knows nothing of radios or ports.

One format serves the radio (devices ⇄ basestation) and the serial line (basestation ⇄ host). A packet is::

    flags u8 | type u8 | [src u8] [dst u8] [seq u8] [time_us u32] [len u8] | payload | crc16 (big-endian)

``flags`` says which optional header fields follow, in that order (bit 0 src, 1 dst, 2 seq, 3 time_us, 4 len;
bits 5-7 must be zero). Multi-byte fields are little-endian; the CRC is CRC-16/CCITT-FALSE (poly 0x1021, init
0xFFFF, check value 0x29B1 for ``b"123456789"``) over every preceding byte, sent most significant byte first
(as the CC1100 sends its own CRC, which the radio leaves disabled because ours covers the packet). ``len``, when
present, must equal the payload length; the radio's length byte and the serial framing already delimit packets,
so it is off by default. ``docs/protocol.md`` gives every byte layout and size.

API
---
- Payload dataclasses (frozen), one per packet type; ``TYPE`` is the type byte:
  :class:`Sync`, :class:`Orientation` (``compact=True`` selects the 6-byte smallest-three quaternion and a 24-bit
  sample time; ``False`` the exact 8-byte int16 quaternion and a 32-bit time), :class:`ConfigGet`,
  :class:`ConfigSet`, :class:`ConfigValue`, :class:`CalibrationUpload`, :class:`RawCapture`, :class:`RawRead`,
  :class:`RawSamples` (raw ADC counts for calibration), :class:`SimOperator` (emulator only), :class:`StartCapture`,
  :class:`StopCapture`, :class:`KeepAlive` (host → basestation, the capture watchdog's keep-alive),
  :class:`GetStatus`, :class:`Status`, :class:`Sleep`, :class:`Wake`, :class:`PowerEvent` (battery low /
  brown-out), :class:`Ack`, :class:`Nack`, :class:`Discover`, :class:`Announce`, :class:`FrameSamples`
  (basestation → host, one TDMA frame: :class:`FrameEntry` per device heard plus the addresses missing; the host's
  decoded frame is ``host.network.Frame``).
- :class:`Packet` ``(payload, src=None, dst=None, seq=None, time_us=None, with_length=False)``: header + payload.
- ``encode(packet) -> bytes`` (raises :class:`ProtocolError` for out-of-range fields), ``decode(data) -> Packet``
  (raises :class:`ProtocolError` for anything malformed: bad CRC, unknown type, truncation, trailing bytes),
  ``encoded_size(packet) -> int`` (exact bytes of ``encode``; the radio uses it for airtime).
- Serial framing: ``encode_frame(packet) -> bytes`` is ``0x00 + COBS(encode(packet)) + 0x00``; the leading
  delimiter flushes any garbage before the packet, so a corrupted line loses at most the packet it hit.
  ``framed_size(packet)``. :class:`StreamDecoder` ``.feed(data) -> list[Packet]`` never raises on bad input; it
  counts and skips (``stats``: packets, crc_errors, malformed, overflows, discarded_bytes) and holds at most
  ``max_frame_bytes`` of buffered input.
- Quaternion codec: ``pack_smallest_three(q_int16) -> int`` / ``unpack_smallest_three(int) -> q_int16`` (one
  quaternion; worst angular error 0.01°), ``encode_smallest_three`` / ``decode_smallest_three`` over arrays.
  ``unwrap(value, bits, reference)`` turns a wrapped counter (24-bit sample time, 16-bit frame number) back into
  the full value nearest ``reference``.
- Wrapping fields: every time on the wire (header ``time_us``, sample times, ``frame_time_us``) and the
  FrameSamples frame number are sent modulo their field (``wrap32``: a µs clock's u32 wraps every 71.6 minutes),
  so encoding never fails on a long-running clock; a receiver restores the full value with :class:`Unwrapper`
  (a large backwards step is a wrap).
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Sequence
from dataclasses import astuple, dataclass, field
from typing import ClassVar

import numpy as np
from cobs import cobs
from numpy.typing import ArrayLike, NDArray

from orient2_core.errors import ProtocolError
from orient2_core.model import quat

__all__ = [
    "BROADCAST",
    "HOST_TIMEOUT_S",
    "KEEPALIVE_S",
    "MAX_PACKET_SIZE",
    "POWER_EVENTS",
    "RAW_SAMPLES_MAX",
    "SIM_STEP_KINDS",
    "Ack",
    "Announce",
    "CalibrationUpload",
    "ConfigGet",
    "ConfigSet",
    "ConfigValue",
    "Discover",
    "FrameEntry",
    "FrameSamples",
    "GetStatus",
    "KeepAlive",
    "Nack",
    "Orientation",
    "Packet",
    "Payload",
    "PowerEvent",
    "RawCapture",
    "RawRead",
    "RawSamples",
    "SimOperator",
    "Sleep",
    "StartCapture",
    "Status",
    "StopCapture",
    "StreamDecoder",
    "Sync",
    "Unwrapper",
    "Wake",
    "crc16",
    "decode",
    "decode_smallest_three",
    "encode",
    "encode_frame",
    "encode_frame_samples",
    "encode_orientation",
    "encode_smallest_three",
    "encoded_size",
    "framed_size",
    "pack_smallest_three",
    "unpack_smallest_three",
    "unwrap",
    "wrap32",
]

#: Destination address meaning "every device".
BROADCAST = 0xFF
#: A capture ends by itself after this long without any packet from the host (basestation watchdog).
HOST_TIMEOUT_S = 2.0
#: The host sends a :class:`KeepAlive` at least this often while it captures.
KEEPALIVE_S = 0.25
#: Largest encoded packet (header + payload + CRC) either side accepts. The radio further limits packets to 255.
MAX_PACKET_SIZE = 1024

_F_SRC, _F_DST, _F_SEQ, _F_TIME, _F_LEN = 0x01, 0x02, 0x04, 0x08, 0x10
_F_RESERVED = 0xE0
_CRC_BYTES = 2
_COMPACT_TIME_BITS = 24
_U32 = 0xFFFFFFFF
_SMALLEST_THREE_SCALE = 16383.0 * math.sqrt(2.0)  # components of the smallest three lie in [-1/√2, 1/√2]


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (the stdlib's ``binascii.crc_hqx`` with init 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


def unwrap(value: int, bits: int, reference: int) -> int:
    """The integer congruent to ``value`` modulo ``2**bits`` that is nearest to ``reference``."""
    span = 1 << bits
    return reference + ((value - reference + span // 2) % span) - span // 2


def wrap32(value: int) -> int:
    """A time or counter as its u32 wire field: ``value mod 2**32`` (the field wraps; negative values are refused
    by the packing)."""
    return value & _U32 if value >= 0 else value


class Unwrapper:
    """Turns a wrapping counter read in sequence (a u32 µs clock, a u32 frame number) back into the full,
    monotonically increasing value: each reading is taken as the value congruent to it nearest the previous full
    value, i.e. a step backwards by more than half the counter's span is a wrap (as every serial-time decoder reads
    it). The first reading is taken as it is, or nearest ``reference`` when given. Holds for readings less than half
    a span (35.8 minutes of a µs clock) apart."""

    def __init__(self, bits: int = 32, reference: int | None = None) -> None:
        self.bits = bits
        self.last = reference

    def __call__(self, value: int) -> int:
        full = value if self.last is None else unwrap(value, self.bits, self.last)
        self.last = full
        return full


# --------------------------------------------------------------------------------------------- quaternion codec


def pack_smallest_three(q_int16: tuple[int, int, int, int]) -> int:
    """One int16 wire quaternion as a 48-bit integer: the index of the largest |component| in bits 45-46 and the
    other three, sign-normalised so the dropped one is positive, as 15-bit two's-complement values in bits 30-44,
    15-29, 0-14. Scalar, pure Python: this runs once per packet, where numpy's per-call cost would dominate."""
    if len(q_int16) != 4:
        raise ProtocolError(f"not a quaternion: {q_int16!r}")
    s = quat.INT16_SCALE
    q = [q_int16[0] / s, q_int16[1] / s, q_int16[2] / s, q_int16[3] / s]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not norm > 0:
        raise ProtocolError(f"not a quaternion: {q_int16!r}")
    idx, big = 0, abs(q[0])  # the first largest |component|
    for i in (1, 2, 3):
        if abs(q[i]) > big:
            idx, big = i, abs(q[i])
    scale = (_SMALLEST_THREE_SCALE if q[idx] >= 0 else -_SMALLEST_THREE_SCALE) / norm
    packed = idx << 45
    shift = 30
    for i in (0, 1, 2, 3):
        if i != idx:
            v = round(q[i] * scale)
            packed |= ((16383 if v > 16383 else -16383 if v < -16383 else v) & 0x7FFF) << shift
            shift -= 15
    return packed


def unpack_smallest_three(packed: int) -> tuple[int, int, int, int]:
    """Inverse of :func:`pack_smallest_three`, back to an int16 wire quaternion by the rule of
    ``quat.encode_int16`` (unit norm, w >= 0, ``round(c · 32767)``)."""
    k = _SMALLEST_THREE_SCALE
    a = ((((packed >> 30) & 0x7FFF) ^ 0x4000) - 0x4000) / k
    b = ((((packed >> 15) & 0x7FFF) ^ 0x4000) - 0x4000) / k
    d = (((packed & 0x7FFF) ^ 0x4000) - 0x4000) / k
    c = [a, b, d]
    c.insert((packed >> 45) & 0x3, math.sqrt(max(0.0, 1.0 - (a * a + b * b + d * d))))
    top = quat.INT16_SCALE
    scale = (-top if c[0] < 0 else top) / math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3])
    w, x, y, z = (c[0] * scale, c[1] * scale, c[2] * scale, c[3] * scale)
    return (round(top if w > top else -top if w < -top else w), round(top if x > top else -top if x < -top else x),
            round(top if y > top else -top if y < -top else y), round(top if z > top else -top if z < -top else z))


def encode_smallest_three(q_int16: ArrayLike) -> NDArray[np.uint64]:
    """:func:`pack_smallest_three` over an array ``(..., 4)`` (bit-identical to the wire)."""
    q = np.asarray(q_int16)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions need a last axis of length 4, got shape {q.shape}")
    packed = [pack_smallest_three(tuple(row)) for row in q.reshape(-1, 4).tolist()]
    return np.array(packed, dtype=np.uint64).reshape(q.shape[:-1])


def decode_smallest_three(packed: ArrayLike) -> NDArray[np.int16]:
    """:func:`unpack_smallest_three` over an array of 48-bit integers, giving ``(..., 4)`` int16."""
    p = np.asarray(packed, dtype=np.uint64)
    rows = [unpack_smallest_three(v) for v in p.reshape(-1).tolist()]
    return np.array(rows, dtype=np.int16).reshape(*p.shape, 4)


# --------------------------------------------------------------------------------------------------- payloads


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ProtocolError(message)


def _pack_text(text: str, what: str) -> bytes:
    raw = text.encode("utf-8")
    _check(len(raw) <= 255, f"{what} is {len(raw)} bytes long, at most 255 fit")
    return bytes([len(raw)]) + raw


def _unpack_text(body: bytes, pos: int, what: str) -> tuple[str, int]:
    _check(pos < len(body), f"{what} length missing")
    n = body[pos]
    raw = body[pos + 1 : pos + 1 + n]
    _check(len(raw) == n, f"{what} truncated")
    try:
        return raw.decode("utf-8"), pos + 1 + n
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{what} is not UTF-8") from exc


def _struct(fmt: str, body: bytes, what: str) -> tuple:
    try:
        return struct.unpack(fmt, body)
    except struct.error as exc:
        raise ProtocolError(f"{what} payload must be {struct.calcsize(fmt)} bytes, got {len(body)}") from exc


def _pack_struct(fmt: str, *values: object) -> bytes:
    try:
        return struct.pack(fmt, *values)
    except struct.error as exc:
        raise ProtocolError(f"field out of range: {exc}") from exc


class Payload:
    """Base of the typed payloads. ``TYPE`` is the packet's type byte."""

    TYPE: ClassVar[int]

    def pack(self) -> bytes:
        """The payload bytes (raises :class:`ProtocolError` for out-of-range fields)."""
        raise NotImplementedError

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        """Parse ``body`` (raises :class:`ProtocolError` when malformed)."""
        raise NotImplementedError


class _Empty(Payload):
    """A payload with no fields."""

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        _check(not body, f"{cls.__name__} carries no payload, got {len(body)} bytes")
        return cls()


@dataclass(frozen=True)
class Sync(Payload):
    """Basestation → all, once per TDMA frame. ``frame`` is the frame number modulo 2**16; ``slot_count`` device
    slots follow the sync; ``stop`` ends the capture; ``slot_owner`` is the address owning slot
    ``frame % slot_count`` (the assignment is announced one slot per frame so a rejoining device learns its slot
    within ``slot_count`` frames; 0 = none)."""

    TYPE: ClassVar[int] = 0x01
    frame: int
    slot_count: int
    stop: bool = False
    slot_owner: int = 0

    def pack(self) -> bytes:
        return _pack_struct("<HBBB", self.frame, self.slot_count, int(self.stop), self.slot_owner)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        frame, slots, control, owner = _struct("<HBBB", body, "Sync")
        if control & ~1:
            raise ProtocolError(f"Sync control bits 0x{control:02x} undefined")
        return cls(frame, slots, bool(control & 1), owner)


@dataclass(frozen=True)
class Orientation(Payload):
    """Device → basestation: one orientation sample. ``q_int16`` is the (w, x, y, z) int16 wire quaternion
    (``quat.encode_int16``), ``sample_time_us`` the device clock at the sample instant.

    ``compact=True`` (type 0x03, 9 bytes): smallest-three quaternion (48 bits, ≤ 0.01° from ``q_int16``) and
    ``sample_time_us`` modulo 2**24 (decode yields the wrapped value; :func:`unwrap` restores it).
    ``compact=False`` (type 0x02, 12 bytes): the int16 quaternion exactly and the time modulo 2**32."""

    TYPE: ClassVar[int] = 0x02
    COMPACT_TYPE: ClassVar[int] = 0x03
    q_int16: tuple[int, int, int, int]
    sample_time_us: int
    compact: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_int16", tuple(map(int, self.q_int16)))
        _check(len(self.q_int16) == 4, "q_int16 needs 4 components")

    @property
    def type_byte(self) -> int:
        return self.COMPACT_TYPE if self.compact else self.TYPE

    def pack(self) -> bytes:
        if self.compact:
            return _compact_orientation(self.q_int16, self.sample_time_us)
        return _pack_struct("<4hI", *self.q_int16, wrap32(self.sample_time_us))

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        if type_byte == cls.COMPACT_TYPE:
            if len(body) != 9:
                raise ProtocolError(f"compact Orientation payload must be 9 bytes, got {len(body)}")
            packed = int.from_bytes(body[:6], "little")
            _check(packed >> 47 == 0, "compact Orientation spare bit set")
            return cls(unpack_smallest_three(packed), int.from_bytes(body[6:], "little"), True)
        *q, t = _struct("<4hI", body, "Orientation")
        return cls(tuple(q), t, False)


@dataclass(frozen=True)
class ConfigGet(Payload):
    """Host → device: read configuration ``key``, and the keys in ``more`` after it (one request for several
    values: the keys follow one another, each length-prefixed); the device answers with one :class:`ConfigValue`
    holding, in order, as many of them as fit its packet (at least the first), and the host asks again for the rest."""

    TYPE: ClassVar[int] = 0x10
    key: str
    more: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "more", tuple(self.more))

    @property
    def keys(self) -> tuple[str, ...]:
        return (self.key, *self.more)

    def pack(self) -> bytes:
        return b"".join(_pack_text(k, "config key") for k in self.keys)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        keys, pos = [], 0
        while pos < len(body) or not keys:
            key, pos = _unpack_text(body, pos, "config key")
            keys.append(key)
        return cls(keys[0], tuple(keys[1:]))


_VALUE_TAGS = {bool: b"?", int: b"i", float: b"f", str: b"s", bytes: b"b"}


def _pack_value(value: bool | int | float | str | bytes) -> bytes:
    if type(value) not in _VALUE_TAGS:
        raise ProtocolError(f"config values are bool, int, float, str or bytes, not {type(value).__name__}")
    if isinstance(value, bool):
        return b"?" + bytes([value])
    if isinstance(value, int):
        return b"i" + _pack_struct("<q", value)
    if isinstance(value, float):
        return b"f" + struct.pack("<d", value)
    raw = value.encode("utf-8") if isinstance(value, str) else value
    _check(len(raw) <= 255, f"config value is {len(raw)} bytes long, at most 255 fit")
    return _VALUE_TAGS[type(value)] + bytes([len(raw)]) + raw


def _value_end(body: bytes, pos: int) -> int:
    """Where the tagged value starting at ``body[pos]`` ends (values are self-delimiting)."""
    tag = body[pos : pos + 1]
    if tag == b"?":
        return pos + 2
    if tag in (b"i", b"f"):
        return pos + 9
    _check(tag in (b"s", b"b") and pos + 1 < len(body), f"unknown or truncated config value tag {tag!r}")
    return pos + 2 + body[pos + 1]


def _unpack_value(body: bytes, pos: int) -> bool | int | float | str | bytes:
    tag, rest = body[pos : pos + 1], body[pos + 1 :]
    if tag == b"?":
        _check(rest in (b"\x00", b"\x01"), "bool config value must be one byte 0 or 1")
        return rest == b"\x01"
    if tag == b"i":
        return _struct("<q", rest, "int config value")[0]
    if tag == b"f":
        return _struct("<d", rest, "float config value")[0]
    if tag == b"s":
        text, end = _unpack_text(rest, 0, "config value")
        _check(end == len(rest), "config value has trailing bytes")
        return text
    if tag == b"b":
        _check(len(rest) >= 1 and rest[0] == len(rest) - 1, "bytes config value length mismatch")
        return bytes(rest[1:])
    raise ProtocolError(f"unknown config value tag {tag!r}")


@dataclass(frozen=True)
class _KeyValue(Payload):
    """A configuration key and a typed value (bool, int, float, str or bytes)."""

    key: str
    value: bool | int | float | str | bytes

    def pack(self) -> bytes:
        return _pack_text(self.key, "config key") + _pack_value(self.value)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        key, pos = _unpack_text(body, 0, "config key")
        return cls(key, _unpack_value(body, pos))


@dataclass(frozen=True)
class ConfigSet(_KeyValue):
    """Host → device: set configuration ``key`` to ``value``; answered by Ack/Nack."""

    TYPE: ClassVar[int] = 0x11


@dataclass(frozen=True)
class ConfigValue(_KeyValue):
    """Device → host: the value of ``key`` (the answer to :class:`ConfigGet`); same layout as ConfigSet, followed by
    the further (key, value) pairs in ``more`` when several keys were asked for."""

    TYPE: ClassVar[int] = 0x12
    more: tuple[tuple[str, bool | int | float | str | bytes], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "more", tuple((k, v) for k, v in self.more))

    @classmethod
    def of(cls, items: Sequence[tuple[str, bool | int | float | str | bytes]]) -> ConfigValue:
        """The answer holding ``items`` (at least one (key, value) pair), in order."""
        _check(len(items) >= 1, "a ConfigValue holds at least one value")
        return cls(items[0][0], items[0][1], tuple(items[1:]))

    @property
    def items(self) -> tuple[tuple[str, bool | int | float | str | bytes], ...]:
        return ((self.key, self.value), *self.more)

    def pack(self) -> bytes:
        return b"".join(_pack_text(k, "config key") + _pack_value(v) for k, v in self.items)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        items, pos = [], 0
        while pos < len(body) or not items:
            key, pos = _unpack_text(body, pos, "config key")
            _check(pos < len(body), "config value missing")
            end = _value_end(body, pos)
            _check(end <= len(body), "config value truncated")
            items.append((key, _unpack_value(body[:end], pos)))
            pos = end
        return cls.of(items)


@dataclass(frozen=True)
class CalibrationUpload(Payload):
    """Host → device: bytes ``offset .. offset+len(data)`` of a calibration blob of ``total`` bytes."""

    TYPE: ClassVar[int] = 0x13
    offset: int
    total: int
    data: bytes

    def pack(self) -> bytes:
        _check(self.offset + len(self.data) <= self.total, "calibration chunk runs past the blob's end")
        return _pack_struct("<HH", self.offset, self.total) + bytes(self.data)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        offset, total = _struct("<HH", body[:4], "CalibrationUpload header")
        _check(offset + len(body) - 4 <= total, "calibration chunk runs past the blob's end")
        return cls(offset, total, bytes(body[4:]))


#: Raw samples per :class:`RawSamples` packet: the most that fit the radio's 255-byte packet with src, dst, seq.
RAW_SAMPLES_MAX = 13
_RAW_CHANNELS = 9
_RAW_MAX_COUNT = 0xFFF


class _Fixed(Payload):
    """A payload whose dataclass fields are packed in order with the struct format ``FORMAT``."""

    FORMAT: ClassVar[str]

    def pack(self) -> bytes:
        return _pack_struct(self.FORMAT, *astuple(self))  # type: ignore[call-overload]

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        return cls(*_struct(cls.FORMAT, body, cls.__name__))


@dataclass(frozen=True)
class RawCapture(_Fixed):
    """Host → device: record the raw ADC counts of the next ``samples`` samples (0: stop and discard a capture);
    answered by Ack. The samples are then read with :class:`RawRead`."""

    TYPE: ClassVar[int] = 0x14
    FORMAT: ClassVar[str] = "<I"
    samples: int


@dataclass(frozen=True)
class RawRead(_Fixed):
    """Host → device: the raw samples of the current capture from index ``first`` on (answered by
    :class:`RawSamples`); asking for ``first`` also releases every sample before it, so a repeated request (a lost
    answer) gets the same samples again."""

    TYPE: ClassVar[int] = 0x15
    FORMAT: ClassVar[str] = "<I"
    first: int


def _pack_12bit(values: NDArray[np.int64]) -> bytes:
    """12-bit values, two per three bytes (``a | b << 12`` little-endian); an odd count is padded with 0."""
    v = np.append(values, 0) if len(values) % 2 else values
    pairs = v[0::2] | (v[1::2] << 12)
    return np.stack([pairs & 0xFF, (pairs >> 8) & 0xFF, pairs >> 16], axis=1).astype(np.uint8).tobytes()


def _unpack_12bit(data: bytes, n: int) -> NDArray[np.int64]:
    b = np.frombuffer(data, dtype=np.uint8).reshape(-1, 3).astype(np.int64)
    pairs = b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16)
    return np.stack([pairs & 0xFFF, pairs >> 12], axis=1).reshape(-1)[:n]


@dataclass(frozen=True)
class RawSamples(Payload):
    """Device → host: raw samples ``first .. first + n − 1`` of the current capture (``n`` ≤
    :data:`RAW_SAMPLES_MAX`; 0 when none is ready yet); ``captured``: samples recorded so far. Per sample its
    device-clock ``time_us`` (u32) and 9 ADC counts (gyro x y z, accel x y z, mag x y z, 12 bits each)."""

    TYPE: ClassVar[int] = 0x16
    first: int
    captured: int
    time_us: tuple[int, ...]
    counts: tuple[tuple[int, ...], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_us", tuple(int(t) for t in self.time_us))
        object.__setattr__(self, "counts", tuple(tuple(int(c) for c in row) for row in self.counts))
        _check(len(self.time_us) == len(self.counts) <= RAW_SAMPLES_MAX,
               f"RawSamples carries 0..{RAW_SAMPLES_MAX} samples with one time each, got {len(self.time_us)} times "
               f"and {len(self.counts)} samples")
        _check(all(len(row) == _RAW_CHANNELS and all(0 <= c <= _RAW_MAX_COUNT for c in row) for row in self.counts),
               "RawSamples counts must be 9 values of 0..4095 per sample")

    def pack(self) -> bytes:
        n = len(self.time_us)
        counts = np.array(self.counts, dtype=np.int64).reshape(-1)
        return (_pack_struct("<IIB", self.first, self.captured, n) + _pack_struct(f"<{n}I", *map(wrap32, self.time_us))
                + _pack_12bit(counts))

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        first, captured, n = _struct("<IIB", body[:9], "RawSamples header")
        _check(n <= RAW_SAMPLES_MAX, f"RawSamples says {n} samples, at most {RAW_SAMPLES_MAX} fit")
        packed = (n * _RAW_CHANNELS + 1) // 2 * 3
        _check(len(body) == 9 + 4 * n + packed, f"RawSamples of {n} samples must be {9 + 4 * n + packed} bytes, "
                                                f"got {len(body)}")
        times = struct.unpack_from(f"<{n}I", body, 9)
        counts = _unpack_12bit(body[9 + 4 * n:], n * _RAW_CHANNELS).reshape(n, _RAW_CHANNELS)
        return cls(first, captured, times, tuple(map(tuple, counts.tolist())))


#: :class:`SimOperator` step kinds.
SIM_STEP_KINDS = ("static", "turn", "tumble")


@dataclass(frozen=True)
class SimOperator(Payload):
    """Host → basestation, **emulator only**: a scripted operator performs one calibration step on device ``dst``
    (``kind`` one of :data:`SIM_STEP_KINDS`, resting with sensor axis ``down_axis`` pointing ``down_sign``,
    ``duration_ms``); ``seed`` fixes the operator's imperfections for the whole procedure. Answered by Ack; real
    hardware has nobody to move the device and Nacks it."""

    TYPE: ClassVar[int] = 0x17
    kind: str
    down_axis: int
    down_sign: int
    duration_ms: int
    seed: int = 0

    def pack(self) -> bytes:
        _check(self.kind in SIM_STEP_KINDS, f"SimOperator kind must be one of {SIM_STEP_KINDS}, got {self.kind!r}")
        return _pack_struct("<BBbII", SIM_STEP_KINDS.index(self.kind), self.down_axis, self.down_sign,
                            self.duration_ms, self.seed)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        kind, axis, sign, duration_ms, seed = _struct("<BBbII", body, "SimOperator")
        _check(kind < len(SIM_STEP_KINDS), f"SimOperator kind {kind} undefined")
        _check(axis < 3 and sign in (-1, 1), f"SimOperator down axis {axis} sign {sign} undefined")
        return cls(SIM_STEP_KINDS[kind], axis, sign, duration_ms, seed)


@dataclass(frozen=True)
class StartCapture(Payload):
    """Host → basestation → devices: start TDMA capture at ``rate_hz`` (sent in millihertz) with ``devices`` in
    slot order; ``slot_us`` is the slot length (0 = the basestation's default)."""

    TYPE: ClassVar[int] = 0x20
    devices: tuple[int, ...]
    rate_hz: float
    slot_us: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "devices", tuple(int(d) for d in self.devices))

    def pack(self) -> bytes:
        _check(len(self.devices) <= 255, "at most 255 devices per capture")
        rate_mhz = round(self.rate_hz * 1000)
        return _pack_struct(f"<IHB{len(self.devices)}B", rate_mhz, self.slot_us, len(self.devices), *self.devices)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        rate_mhz, slot_us, n = _struct("<IHB", body[:7], "StartCapture header")
        _check(len(body) == 7 + n, f"StartCapture lists {n} devices but carries {len(body) - 7} bytes")
        return cls(tuple(body[7:]), rate_mhz / 1000.0, slot_us)


@dataclass(frozen=True)
class StopCapture(_Empty):
    """Host → basestation: stop the capture (the basestation sets the stop flag in its syncs)."""

    TYPE: ClassVar[int] = 0x21


@dataclass(frozen=True)
class KeepAlive(_Empty):
    """Host → basestation, at least every :data:`KEEPALIVE_S` while a capture runs: "the host is still there".
    A basestation that hears nothing from its host for :data:`HOST_TIMEOUT_S` during a capture stops it by
    itself. Answered by an :class:`Ack` whose ``time_us`` header field is the capture clock (µs since the capture
    start) while capturing, so the host can refine its clock mapping from the round trip (omitted when idle)."""

    TYPE: ClassVar[int] = 0x2A


@dataclass(frozen=True)
class GetStatus(_Empty):
    """Host → device: ask for a :class:`Status`."""

    TYPE: ClassVar[int] = 0x22


@dataclass(frozen=True)
class Status(Payload):
    """Device → host: ``battery_mv``, ``rssi_dbm`` of the last sync heard, ``link_quality`` 0-255 (CC1100 LQI
    style, higher is better), ``sync_misses`` since capture start (saturating at 65535). A device with a fuel gauge
    adds ``charge_permille`` (0-1000 of its cell's nominal capacity), ``time_left_s`` (to the cut-off at its present
    mode) and ``capture_left_s`` (if a TDMA capture ran from now), saturating at 2**32 - 1; without them the payload
    is the 6-byte original."""

    TYPE: ClassVar[int] = 0x23
    battery_mv: int
    rssi_dbm: int
    link_quality: int
    sync_misses: int = 0
    charge_permille: int | None = None
    time_left_s: int | None = None
    capture_left_s: int | None = None

    def pack(self) -> bytes:
        base = _pack_struct("<HbBH", self.battery_mv, self.rssi_dbm, self.link_quality, min(self.sync_misses, 65535))
        if self.charge_permille is None:
            return base
        cap = 0xFFFFFFFF
        return base + _pack_struct("<HII", self.charge_permille, min(int(self.time_left_s or 0), cap),
                                   min(int(self.capture_left_s or 0), cap))

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        if len(body) == 6:
            return cls(*_struct("<HbBH", body, "Status"))
        return cls(*_struct("<HbBHHII", body, "Status"))


@dataclass(frozen=True)
class Sleep(Payload):
    """Host → device: go to sleep (gyros, pump and sensors off) after the Ack, the radio polling for a
    :class:`Wake` every ``wor_interval_ms`` (the CC1100's wake-on-radio). A sleeping device answers nothing else."""

    TYPE: ClassVar[int] = 0x24
    wor_interval_ms: int = 500

    def pack(self) -> bytes:
        _check(self.wor_interval_ms > 0, "Sleep needs a positive wake-on-radio interval")
        return _pack_struct("<H", self.wor_interval_ms)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        return cls(*_struct("<H", body, "Sleep"))


@dataclass(frozen=True)
class Wake(_Empty):
    """Host → basestation → device ``dst``: wake up. The basestation repeats it for one wake-on-radio interval so a
    polling receiver hears it; the device answers Ack once awake (an awake device Acks at once)."""

    TYPE: ClassVar[int] = 0x25


#: :class:`PowerEvent` kinds.
POWER_EVENTS = ("low", "brownout", "reading")


@dataclass(frozen=True)
class PowerEvent(Payload):
    """Device → host, unsolicited (in the device's TDMA slot during a capture, by CSMA otherwise): ``kind`` "low"
    (time left at its mode under 10 minutes, or under 10 % charge; once per discharge), "brownout" (the cell
    reached the cut-off: the device shuts down right after sending) or "reading" (a capturing device's periodic
    battery reading, once a minute, in place of that frame's sample), with its ``battery_mv``, ``charge_permille``
    and ``time_left_s`` (at its present mode; sent in tenths of a second, u32)."""

    TYPE: ClassVar[int] = 0x26
    kind: str
    battery_mv: int
    charge_permille: int
    time_left_s: float = 0.0

    def pack(self) -> bytes:
        _check(self.kind in POWER_EVENTS, f"PowerEvent kind must be one of {POWER_EVENTS}, got {self.kind!r}")
        left_ds = max(0, min(round(float(self.time_left_s) * 10.0), 0xFFFFFFFF))
        return _pack_struct("<BHHI", POWER_EVENTS.index(self.kind), self.battery_mv, self.charge_permille, left_ds)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        kind, mv, permille, left_ds = _struct("<BHHI", body, "PowerEvent")
        _check(kind < len(POWER_EVENTS), f"PowerEvent kind {kind} undefined")
        return cls(POWER_EVENTS[kind], mv, permille, left_ds / 10.0)


@dataclass(frozen=True)
class Ack(Payload):
    """Positive answer to the packet of type ``of_type`` and sequence number ``of_seq`` (0 when it had none).
    ``count`` (optional third byte) says how many answers preceded this Ack: the Ack that ends a discovery
    carries the number of :class:`Announce` packets forwarded, so a host sees when line noise destroyed one."""

    TYPE: ClassVar[int] = 0x30
    of_type: int
    of_seq: int = 0
    count: int | None = None

    def pack(self) -> bytes:
        if self.count is None:
            return _pack_struct("<BB", self.of_type, self.of_seq)
        return _pack_struct("<BBB", self.of_type, self.of_seq, self.count)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        if len(body) == 3:
            return cls(*_struct("<BBB", body, "Ack"))
        return cls(*_struct("<BB", body, "Ack"))


@dataclass(frozen=True)
class Nack(Payload):
    """Negative answer to (``of_type``, ``of_seq``) with a ``reason`` text (e.g. ``"unknown key"``)."""

    TYPE: ClassVar[int] = 0x31
    of_type: int
    of_seq: int = 0
    reason: str = ""

    def pack(self) -> bytes:
        return _pack_struct("<BB", self.of_type, self.of_seq) + _pack_text(self.reason, "Nack reason")

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        of_type, of_seq = _struct("<BB", body[:2], "Nack header")
        reason, pos = _unpack_text(body, 2, "Nack reason")
        _check(pos == len(body), "Nack has trailing bytes")
        return cls(of_type, of_seq, reason)


@dataclass(frozen=True)
class Discover(Payload):
    """Basestation → all (or host → basestation): devices answer with :class:`Announce` at a random instant
    within ``window_ms`` (CSMA)."""

    TYPE: ClassVar[int] = 0x40
    window_ms: int = 100

    def pack(self) -> bytes:
        return _pack_struct("<H", self.window_ms)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        return cls(*_struct("<H", body, "Discover"))


@dataclass(frozen=True)
class Announce(Payload):
    """Device → all: "I am here" with its 32-bit ``serial`` and ``firmware_version``; its address is the
    packet's ``src``."""

    TYPE: ClassVar[int] = 0x41
    serial: int
    firmware_version: int

    def pack(self) -> bytes:
        return _pack_struct("<IH", self.serial, self.firmware_version)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        return cls(*_struct("<IH", body, "Announce"))


@dataclass(frozen=True)
class FrameEntry:
    """One device's sample in a :class:`FrameSamples`: ``address``, device-clock ``sample_time_us`` (sent modulo
    2**32), ``q_int16``."""

    address: int
    sample_time_us: int
    q_int16: tuple[int, int, int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_int16", tuple(map(int, self.q_int16)))


@dataclass(frozen=True)
class FrameSamples(Payload):
    """Basestation → host: TDMA frame ``frame`` (the unwrapped frame count, sent modulo 2**32) started at capture-clock
    time ``frame_time_us`` (sent modulo 2**32), with the samples heard (``entries``, 13 bytes each) and the
    addresses of devices that were not (``missing``). The host unwraps both (:class:`Unwrapper`)."""

    TYPE: ClassVar[int] = 0x50
    frame: int
    frame_time_us: int
    entries: tuple[FrameEntry, ...] = field(default=())
    missing: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "entries", tuple(self.entries))
        object.__setattr__(self, "missing", tuple(int(m) for m in self.missing))

    def pack(self) -> bytes:
        return _frame_samples_payload(self.frame, self.frame_time_us,
                                      [(e.address, e.sample_time_us, e.q_int16) for e in self.entries], self.missing)

    @classmethod
    def unpack(cls, type_byte: int, body: bytes) -> Payload:
        frame, t_us, n = _struct("<IIB", body[:9], "Frame header")
        end = 9 + 13 * n
        _check(len(body) >= end + 1, "Frame truncated")
        entries = []
        for pos in range(9, end, 13):
            address, sample_us, *q = struct.unpack_from("<BI4h", body, pos)
            entries.append(FrameEntry(address, sample_us, tuple(q)))
        n_missing = body[end]
        _check(len(body) == end + 1 + n_missing, "Frame missing-list length mismatch")
        return cls(frame, t_us, tuple(entries), tuple(body[end + 1 :]))


def _compact_orientation(q_int16: Sequence[int], sample_time_us: int) -> bytes:
    """The compact Orientation payload: the smallest-three quaternion (6 bytes), then the time modulo 2**24."""
    t = sample_time_us & ((1 << _COMPACT_TIME_BITS) - 1)
    return (pack_smallest_three(q_int16) | t << 48).to_bytes(9, "little")


def _frame_samples_payload(frame: int, frame_time_us: int, entries: Sequence[tuple[int, int, Sequence[int]]],
                           missing: Sequence[int]) -> bytes:
    """The FrameSamples payload from (address, sample_time_us, q_int16) entries and the missing addresses."""
    _check(len(entries) <= 255 and len(missing) <= 255, "at most 255 entries and 255 missing")
    values: list[int] = [wrap32(frame), wrap32(frame_time_us), len(entries)]
    for address, sample_time_us, q_int16 in entries:
        values += (address, wrap32(sample_time_us), *map(int, q_int16))
    values.append(len(missing))
    values += map(int, missing)
    return _pack_struct(f"<IIB{'BI4h' * len(entries)}B{len(missing)}B", *values)


_PAYLOAD_TYPES: dict[int, type[Payload]] = {
    t.TYPE: t
    for t in (Sync, Orientation, ConfigGet, ConfigSet, ConfigValue, CalibrationUpload, RawCapture, RawRead, RawSamples,
              SimOperator, StartCapture, StopCapture, KeepAlive, GetStatus, Status, Sleep, Wake, PowerEvent, Ack,
              Nack, Discover, Announce, FrameSamples)
}
_PAYLOAD_TYPES[Orientation.COMPACT_TYPE] = Orientation


def _type_byte(payload: Payload) -> int:
    return payload.type_byte if isinstance(payload, Orientation) else payload.TYPE


# ----------------------------------------------------------------------------------------------------- packets


@dataclass(frozen=True)
class Packet:
    """A header and a payload. Header fields left ``None`` are not sent; ``with_length`` adds the length byte."""

    payload: Payload
    src: int | None = None
    dst: int | None = None
    seq: int | None = None
    time_us: int | None = None
    with_length: bool = False

    @property
    def type_byte(self) -> int:
        return _type_byte(self.payload)


_HEADER_FIELDS = ((_F_SRC, "src", "B"), (_F_DST, "dst", "B"), (_F_SEQ, "seq", "B"), (_F_TIME, "time_us", "I"))
_HEADER_UNPACK = tuple((bit, name, "<" + code, struct.calcsize(code)) for bit, name, code in _HEADER_FIELDS)
#: the header's struct format for each combination of the src/dst/seq/time flags (flags and type byte first)
_HEADER_FORMATS = ["<BB" + "".join(code for bit, _, code in _HEADER_FIELDS if flags & bit) for flags in range(16)]


def encode(packet: Packet) -> bytes:
    """The packet's bytes: header, payload, CRC. Raises :class:`ProtocolError` for out-of-range fields."""
    if not isinstance(packet.payload, Payload):
        raise ProtocolError(f"payload must be a protocol Payload, not {type(packet.payload).__name__}")
    body = packet.payload.pack()
    flags, values = 0, []
    if packet.src is not None:
        flags, values = _F_SRC, [packet.src]
    if packet.dst is not None:
        flags |= _F_DST
        values.append(packet.dst)
    if packet.seq is not None:
        flags |= _F_SEQ
        values.append(packet.seq)
    if packet.time_us is not None:
        flags |= _F_TIME
        values.append(wrap32(packet.time_us))
    fmt = _HEADER_FORMATS[flags]
    if packet.with_length:
        _check(len(body) <= 255, f"payload of {len(body)} bytes does not fit the length byte")
        flags |= _F_LEN
        fmt += "B"
        values.append(len(body))
    data = _pack_struct(fmt, flags, packet.type_byte, *values) + body
    if len(data) + _CRC_BYTES > MAX_PACKET_SIZE:
        raise ProtocolError(f"packet of {len(data) + 2} bytes exceeds {MAX_PACKET_SIZE}")
    return data + crc16(data).to_bytes(2, "big")


def encode_orientation(src: int, q_int16: ArrayLike, sample_time_us: int, compact: bool = True) -> bytes:
    """``encode(Packet(Orientation(q_int16, sample_time_us, compact), src=src))``, the same bytes built directly
    (a device sends one every frame: no packet objects)."""
    q = q_int16.tolist() if isinstance(q_int16, np.ndarray) else [int(c) for c in q_int16]
    if not compact or len(q) != 4 or not 0 <= src <= 255:  # the general path, its checks and messages
        return encode(Packet(Orientation(tuple(q), sample_time_us, compact), src=src))
    data = bytes((_F_SRC, Orientation.COMPACT_TYPE, src)) + _compact_orientation(q, sample_time_us)
    return data + crc16(data).to_bytes(2, "big")


def _crc_ok(data: bytes) -> bool:
    return 4 <= len(data) <= MAX_PACKET_SIZE and crc16(data[:-2]) == int.from_bytes(data[-2:], "big")


def decode(data: bytes) -> Packet:
    """Parse one packet (header, payload, CRC). Raises :class:`ProtocolError` when anything is wrong."""
    if type(data) is not bytes:
        data = bytes(data)
    n = len(data)
    if not 4 <= n <= MAX_PACKET_SIZE:
        raise ProtocolError(f"a packet is 4 to {MAX_PACKET_SIZE} bytes, got {n}")
    _check(_crc_ok(data), "CRC mismatch")
    flags, type_byte = data[0], data[1]
    if flags & _F_RESERVED:
        raise ProtocolError(f"reserved flag bits set in 0x{flags:02x}")
    if n == 14 and flags == _F_SRC and type_byte == Orientation.COMPACT_TYPE:  # a device's sample: no header walk
        return Packet(Orientation.unpack(type_byte, data[3:12]), src=data[2])
    cls = _PAYLOAD_TYPES.get(type_byte)
    if cls is None:
        raise ProtocolError(f"unknown packet type 0x{type_byte:02x}")
    pos, header = 2, {}
    for bit, name, code, size in _HEADER_UNPACK:
        if flags & bit:
            if pos + size > n - 2:
                raise ProtocolError(f"header field {name} truncated")
            header[name] = struct.unpack_from(code, data, pos)[0]
            pos += size
    body = data[pos + (1 if flags & _F_LEN else 0) : -2]
    if flags & _F_LEN:
        _check(pos < len(data) - 2, "length byte truncated")
        _check(data[pos] == len(body), f"length byte says {data[pos]}, payload is {len(body)} bytes")
    return Packet(cls.unpack(type_byte, body), with_length=bool(flags & _F_LEN), **header)


def encoded_size(packet: Packet) -> int:
    """Exact length in bytes of ``encode(packet)``."""
    return len(encode(packet))


# ------------------------------------------------------------------------------------------------ serial framing


def encode_frame(packet: Packet) -> bytes:
    """The packet as sent on the serial line: ``0x00 + COBS(encode(packet)) + 0x00``."""
    return b"\x00" + cobs.encode(encode(packet)) + b"\x00"


def encode_frame_samples(frame: int, frame_time_us: int, entries: Sequence[tuple[int, int, Sequence[int]]],
                         missing: Sequence[int] = ()) -> bytes:
    """``encode_frame(Packet(FrameSamples(frame, frame_time_us, (FrameEntry(*e) for e in entries), missing)))``,
    the same bytes built directly (the basestation sends one every TDMA frame: no entry objects)."""
    data = bytes((0, FrameSamples.TYPE)) + _frame_samples_payload(frame, frame_time_us, entries, missing)
    if len(data) + _CRC_BYTES > MAX_PACKET_SIZE:
        raise ProtocolError(f"packet of {len(data) + 2} bytes exceeds {MAX_PACKET_SIZE}")
    return b"\x00" + cobs.encode(data + crc16(data).to_bytes(2, "big")) + b"\x00"


def framed_size(packet: Packet) -> int:
    """Exact length in bytes of ``encode_frame(packet)``."""
    return len(encode_frame(packet))


@dataclass
class StreamStats:
    """What a :class:`StreamDecoder` has seen."""

    packets: int = 0
    crc_errors: int = 0
    malformed: int = 0
    overflows: int = 0
    discarded_bytes: int = 0


class StreamDecoder:
    """Turns a serial byte stream into packets. ``feed(data)`` returns the complete packets it finished; bad CRC,
    COBS errors, malformed packets and garbage are counted in ``stats`` and skipped, never raised. A frame that
    grows past ``max_frame_bytes`` without a delimiter is dropped up to the next 0x00, so memory stays bounded."""

    def __init__(self, max_frame_bytes: int = MAX_PACKET_SIZE + MAX_PACKET_SIZE // 254 + 2) -> None:
        self.max_frame_bytes = max_frame_bytes
        self.stats = StreamStats()
        self._buffer = bytearray()
        self._overflowed = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet]:
        data = bytes(data)
        packets: list[Packet] = []
        start = 0
        while True:
            end = data.find(b"\x00", start)
            chunk = data[start:] if end < 0 else data[start:end]
            if not self._overflowed:
                self._buffer += chunk
                if len(self._buffer) > self.max_frame_bytes:
                    self.stats.overflows += 1
                    self.stats.discarded_bytes += len(self._buffer)
                    self._buffer.clear()
                    self._overflowed = True
            else:
                self.stats.discarded_bytes += len(chunk)
            if end < 0:
                return packets
            if self._buffer:
                packet = self._finish(bytes(self._buffer))
                if packet is not None:
                    packets.append(packet)
            self._buffer.clear()
            self._overflowed = False
            start = end + 1

    def _finish(self, frame: bytes) -> Packet | None:
        try:
            raw = cobs.decode(frame)
        except cobs.DecodeError:
            self.stats.malformed += 1
            self.stats.discarded_bytes += len(frame)
            return None
        if not _crc_ok(raw):
            self.stats.crc_errors += 1
            self.stats.discarded_bytes += len(frame)
            return None
        try:
            packet = decode(raw)
        except ProtocolError:
            self.stats.malformed += 1
            self.stats.discarded_bytes += len(frame)
            return None
        self.stats.packets += 1
        return packet
