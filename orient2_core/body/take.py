"""The take journal: an append-only, crash-safe file of everything a capture produced, so it can be re-baked.

A take holds the raw device quaternions with their device sample times and host arrival times, missing flags,
frame numbers, link statistics, the skeleton, the mapping, calibrations and time marks (stance window, capture
start). ``docs/take-format.md`` gives the byte layout. In short: an 8-byte magic, then records, each::

    tag (4 ASCII bytes) | payload length (u32 LE) | CRC-32 of tag + payload (u32 LE) | payload

``HEAD`` (JSON, first), ``FRMS`` (a block of frames as little-endian arrays), ``META`` (JSON: mapping,
calibration, mark, link statistics, battery reports, skeleton). Later ``META`` of a kind supersede earlier ones
(calibrations, link statistics and battery reports accumulate).

Crash safety: :class:`TakeWriter` writes every :meth:`~TakeWriter.append_frames` call straight to the OS
(unbuffered ``os.write``), so a ``kill -9`` loses nothing that was appended, and it ``fsync``\\ s at least every
``fsync_interval_s`` (0.1 s) of appending, so even a power cut loses at most that much. Memory stays flat: the
writer keeps no frames. :func:`read_take` keeps every complete record of a truncated or damaged journal and says
what it dropped in a :class:`TakeRecoveryWarning`.
"""

from __future__ import annotations

import functools
import json
import os
import struct
import time
import warnings
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body.mapping import Mapping
from orient2_core.body.stance import Calibration
from orient2_core.errors import TakeError
from orient2_core.model import quat
from orient2_core.model.skeleton import Skeleton

__all__ = ["MAGIC", "SUFFIX", "Take", "TakeRecoveryWarning", "TakeWriter", "position_record", "read_take",
           "skeleton_from_dict", "skeleton_to_dict"]

MAGIC = b"O2TAKE\r\n"
#: the file name suffix of take journals (the add-on's file browser and the batch tool look for it)
SUFFIX = ".o2take"
VERSION = 1
_RECORD = struct.Struct("<4sII")
_BLOCK = struct.Struct("<IHBB")  # frames, devices, quaternion dtype code, reserved
_QUAT_DTYPES = {1: np.dtype("<i2"), 2: np.dtype("<f8")}
_QUAT_CODES = {"int16": 1, "float64": 2}
_TAGS = (b"HEAD", b"FRMS", b"META")


def position_record(point: str, times_s: ArrayLike, pos_ned_m: ArrayLike, source: str = "tracker", *,
                    capture_times_s: ArrayLike | None = None, path: str | None = None) -> dict:
    """The ``position`` META value of a block of external position samples (checked: finite, (n, 3)); with the
    tracker's own ``capture_times_s`` (n,) when it stamps its samples."""
    t = np.asarray(times_s, np.float64).reshape(-1)
    p = np.asarray(pos_ned_m, np.float64)
    if p.shape != (t.size, 3) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise TakeError(f"position samples need finite times (n,) and positions (n, 3), got {t.shape} and {p.shape}",
                        path=path)
    value = {"point": str(point), "source": str(source), "times_s": t.tolist(), "pos_ned_m": p.tolist()}
    if capture_times_s is not None:
        c = np.asarray(capture_times_s, np.float64).reshape(-1)
        if c.shape != t.shape or not np.all(np.isfinite(c)):
            raise TakeError(f"position capture times need {t.size} finite values, got {c.shape}", path=path)
        value["capture_times_s"] = c.tolist()
    return value


def _checksum(tag: bytes, payload: bytes | memoryview) -> int:
    """A record's CRC-32: over its tag, then its payload."""
    return zlib.crc32(payload, zlib.crc32(tag))


def _record_bytes(tag: bytes, payload: bytes) -> bytes:
    """One record as written: tag, payload length, CRC-32, payload."""
    return _RECORD.pack(tag, len(payload), _checksum(tag, payload)) + payload


class TakeRecoveryWarning(UserWarning):
    """A take journal was truncated or damaged; every complete record was kept."""


def skeleton_to_dict(skeleton: Skeleton) -> dict:
    return {
        "names": list(skeleton.names),
        "parents": skeleton.parents.tolist(),
        "offsets": skeleton.offsets.tolist(),
        "end_sites": {str(k): v.tolist() for k, v in skeleton.end_sites.items()},
        "translated": skeleton.translated.tolist(),
    }


def skeleton_from_dict(d: dict) -> Skeleton:
    return Skeleton(tuple(d["names"]), np.asarray(d["parents"]), np.asarray(d["offsets"], np.float64),
                    {int(k): np.asarray(v) for k, v in d.get("end_sites", {}).items()}, d.get("translated"))


class TakeWriter:
    """Append-only writer of one take; use as a context manager.

    ``device_ids``: the column order of every frame block. ``quat_dtype``: "int16" keeps the wire quaternions
    exactly (pass them as int16); "float64" keeps float quaternions. Refuses to overwrite an existing file unless
    ``overwrite``.
    """

    def __init__(self, path: str | os.PathLike[str], device_ids: ArrayLike, *, rate_hz: float,
                 skeleton: Skeleton | None = None, mapping: Mapping | None = None, quat_dtype: str = "int16",
                 fsync_interval_s: float = 0.1, meta: dict | None = None, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.device_ids = tuple(int(d) for d in np.asarray(device_ids).ravel())
        if not self.device_ids or len(set(self.device_ids)) != len(self.device_ids):
            raise TakeError(f"a take needs distinct device ids, got {list(self.device_ids)}", path=str(path))
        if quat_dtype not in _QUAT_CODES:
            raise TakeError(f"quat_dtype must be one of {', '.join(_QUAT_CODES)}, got {quat_dtype!r}", path=str(path))
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise TakeError(f"rate_hz must be positive, got {rate_hz}", path=str(path))
        self.quat_dtype = quat_dtype
        self.fsync_interval_s = float(fsync_interval_s)
        self.n_frames = 0
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_BINARY", 0) | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd: int | None = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise TakeError("take file exists already (pass overwrite to replace it)", path=str(path)) from None
        self._last_sync = time.monotonic()
        os.write(self._fd, MAGIC)
        head = {"format": "orient2-take", "version": VERSION, "device_ids": list(self.device_ids),
                "rate_hz": float(rate_hz), "quat_dtype": quat_dtype, "created_unix_s": time.time(),
                "meta": meta or {}}
        self._record(b"HEAD", json.dumps(head).encode())
        if skeleton is not None:
            self.set_skeleton(skeleton)
        if mapping is not None:
            self.set_mapping(mapping)
        self.sync()

    @classmethod
    def reopen(cls, path: str | os.PathLike[str], *, fsync_interval_s: float = 0.1) -> TakeWriter:
        """Append more records to an existing take (e.g. a position stream that arrived after the capture);
        the header's device ids and storage apply."""
        try:
            with open(path, "rb") as f:
                start = f.read(len(MAGIC) + _RECORD.size)
                tag, length, _ = _RECORD.unpack(start[len(MAGIC):]) if len(start) == len(MAGIC) + _RECORD.size \
                    else (b"", 0, 0)
                head = json.loads(f.read(length)) if start.startswith(MAGIC) and tag == b"HEAD" else None
        except (OSError, ValueError) as exc:
            raise TakeError(f"cannot reopen take: {exc}", path=str(path)) from None
        if head is None:
            raise TakeError("not an orient2 take (bad magic or header)", path=str(path))
        self = cls.__new__(cls)
        self.path, self.device_ids = Path(path), tuple(int(d) for d in head["device_ids"])
        self.quat_dtype, self.fsync_interval_s, self.n_frames = head["quat_dtype"], float(fsync_interval_s), 0
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | getattr(os, "O_BINARY", 0))
        self._last_sync = time.monotonic()
        return self

    def __enter__(self) -> TakeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _record(self, tag: bytes, payload: bytes) -> None:
        self._write(_record_bytes(tag, payload))

    def _write(self, data: bytes) -> None:
        if self._fd is None:
            raise TakeError("the take is closed", path=str(self.path))
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def _meta(self, kind: str, value: Any) -> None:
        self._record(b"META", json.dumps({"kind": kind, "value": value}).encode())
        self.sync()

    def set_skeleton(self, skeleton: Skeleton) -> None:
        self._meta("skeleton", skeleton_to_dict(skeleton))

    def set_mapping(self, mapping: Mapping) -> None:
        self._meta("mapping", mapping.to_dict())

    def add_calibration(self, calibration: Calibration) -> None:
        """Record a calibration; it applies from its ``valid_from_s`` (or from the start of the take)."""
        self._meta("calibration", calibration.to_dict())

    def mark(self, name: str, time_s: float) -> None:
        """A named instant on the take's clock (:meth:`Take.times_s`): "stance_start", "stance_end",
        "capture_start", "capture_end", ..."""
        self._meta("mark", {"name": str(name), "time_s": float(time_s)})

    def add_link_stats(self, stats: dict) -> None:
        self._meta("link", {"host_time_s": time.time(), **stats})

    def append_positions(self, point: str, times_s: ArrayLike, pos_ned_m: ArrayLike, source: str = "tracker", *,
                         capture_times_s: ArrayLike | None = None) -> None:
        """Record samples of an external position stream for one body point (a joint name), e.g. a camera
        tracker: times (n,) on the take's clock (when they arrived), positions (n, 3) in NED metres, and, when the
        tracker stamps its samples, their capture instants (n,) on the take's clock (else bake estimates the
        stream's latency; ``docs/take-format.md``)."""
        self._meta("position", position_record(point, times_s, pos_ned_m, source, capture_times_s=capture_times_s,
                                               path=str(self.path)))
    def add_battery(self, device: int, kind: str, battery_mv: int, charge: float, time_left_s: float,
                    host_time_s: float) -> None:
        """A device's battery report (``kind`` "reading", "low" or "brownout"), at the recorder's clock."""
        self._meta("battery", {"device": int(device), "kind": str(kind), "battery_mv": int(battery_mv),
                               "charge": float(charge), "time_left_s": float(time_left_s),
                               "host_time_s": float(host_time_s)})

    def append_frames(self, frame_numbers: ArrayLike, host_time_s: ArrayLike, sample_time_s: ArrayLike,
                      quats: ArrayLike, missing: ArrayLike | None = None,
                      frame_time_s: ArrayLike | None = None) -> None:
        """Append ``n`` frames: frame numbers (n,), host arrival times (n,) s, device sample times (n, D) s (each
        device's clock), quaternions (n, D, 4) device → NED (int16 wire or float), missing flags (n, D) (default
        none missing; a missing slot may hold NaN), frame start times (n,) s on the capture clock common to all
        devices (default NaN: unknown)."""
        fn = np.asarray(frame_numbers, dtype="<i8").reshape(-1)
        n, d = fn.shape[0], len(self.device_ids)
        host = np.asarray(host_time_s, dtype="<f8").reshape(n)
        sample = np.asarray(sample_time_s, dtype="<f8").reshape(n, d)
        frame_t = np.full(n, np.nan) if frame_time_s is None else np.asarray(frame_time_s, dtype="<f8").reshape(n)
        q = np.asarray(quats)
        if q.shape != (n, d, 4):
            raise TakeError(f"quats must have shape ({n}, {d}, 4), got {q.shape}", path=str(self.path))
        miss = np.zeros((n, d), bool) if missing is None else np.asarray(missing, bool).reshape(n, d)
        if n == 0:
            return
        self._write_blocks(self._encode(fn, host, sample, q, miss, frame_t), [n])

    def _encode(self, fn: NDArray, host: NDArray, sample: NDArray, q: NDArray, miss: NDArray,
                frame_t: ArrayLike) -> NDArray:
        """The packed frame records (``_frame_dtype``) of checked arrays."""
        if q.dtype != np.int16:
            q = np.where(miss[..., None] | ~np.isfinite(q), quat.identity(), q)
            if self.quat_dtype == "int16":
                q = quat.encode_int16(q)
        rec = np.empty(fn.shape[0], _frame_dtype(len(self.device_ids), _QUAT_CODES[self.quat_dtype]))
        rec["frame"], rec["host_time_s"], rec["frame_time_s"] = fn, host, frame_t
        rec["sample_time_s"], rec["quat"], rec["missing"] = sample, q, miss
        return rec

    def _write_blocks(self, rec: NDArray, sizes: list[int]) -> None:
        """One ``FRMS`` record per block of ``sizes`` consecutive frames of ``rec``, handed to the OS in one write."""
        d, code = len(self.device_ids), _QUAT_CODES[self.quat_dtype]
        parts, start = [], 0
        for n in sizes:
            parts.append(_record_bytes(b"FRMS", _BLOCK.pack(n, d, code, 0) + rec[start:start + n].tobytes()))
            start += n
        self._write(b"".join(parts))
        self.n_frames += start
        if time.monotonic() - self._last_sync >= self.fsync_interval_s:
            self.sync()

    def append_network_frames(self, frames: Iterable[Any]) -> None:
        """Append :class:`orient2_core.host.network.Frame` objects (anything with ``number``, ``host_time_s``,
        ``frame_time_s``, ``devices``, ``sample_time_s``, ``quat`` and ``present``) as one block."""
        self.append_network_blocks([list(frames)])

    def append_network_blocks(self, blocks: Sequence[Sequence[Any]]) -> None:
        """Append several blocks of network frames (:meth:`append_network_frames`), one ``FRMS`` record each,
        the same bytes as one call per block; encoded together and written at once (a writer that fell behind)."""
        blocks = [b for b in blocks if len(b)]
        frames = [f for b in blocks for f in b]
        if not frames:
            return
        for f in frames:
            if tuple(f.devices) != self.device_ids:
                raise TakeError(f"frame {f.number} has devices {list(f.devices)}, the take {list(self.device_ids)}",
                                path=str(self.path))
        quats = [f.quat for f in frames]
        if len(blocks) > 1 and len({np.asarray(q).dtype for q in quats}) > 1:  # each block keeps its own dtype
            for b in blocks:
                self.append_network_blocks([b])
            return
        n, d = len(frames), len(self.device_ids)
        q = np.stack(quats)
        if q.shape != (n, d, 4):
            raise TakeError(f"quats must have shape ({n}, {d}, 4), got {q.shape}", path=str(self.path))
        sample = np.stack([f.sample_time_s for f in frames]).astype("<f8", copy=False).reshape(n, d)
        miss = ~np.stack([f.present for f in frames]).reshape(n, d)
        numbers = np.array([f.number for f in frames], "<i8")
        host = np.array([f.host_time_s for f in frames], "<f8")
        rec = self._encode(numbers, host, sample, q, miss, np.array([f.frame_time_s for f in frames], "<f8"))
        self._write_blocks(rec, [len(b) for b in blocks])

    def sync(self) -> None:
        """Force everything written so far to disk."""
        if self._fd is not None:
            os.fsync(self._fd)
            self._last_sync = time.monotonic()

    def close(self) -> None:
        if self._fd is not None:
            self.sync()
            os.close(self._fd)
            self._fd = None


@dataclass(eq=False)
class Take:
    """Everything :func:`read_take` found in a journal. ``quats_raw`` keeps the stored dtype; :meth:`quats` decodes
    to float64 unit quaternions."""

    path: str
    device_ids: tuple[int, ...]
    rate_hz: float
    frame_numbers: NDArray[np.int64]
    host_time_s: NDArray[np.float64]
    frame_time_s: NDArray[np.float64]
    sample_time_s: NDArray[np.float64]
    quats_raw: NDArray
    missing: NDArray[np.bool_]
    skeleton: Skeleton | None = None
    mapping: Mapping | None = None
    calibrations: list[Calibration] = field(default_factory=list)
    marks: dict[str, float] = field(default_factory=dict)
    link_stats: list[dict] = field(default_factory=list)
    battery: list[dict] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    recovered: bool = False
    #: external position streams: body point (joint name) → (times (n,) on the take's clock, NED metres (n, 3))
    positions: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    #: their capture instants (n,) on the take's clock where the tracker stamped them (NaN where it did not)
    position_capture_s: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.frame_numbers.shape[0]

    def times_s(self) -> NDArray[np.float64]:
        """(N, D) the time of every sample on the take's clock: the frame start on the capture clock, common to all
        devices, when every frame has one; else each device's own sample timestamp."""
        if self.n_frames and np.all(np.isfinite(self.frame_time_s)):
            return np.broadcast_to(self.frame_time_s[:, None], self.sample_time_s.shape)
        return self.sample_time_s

    def quats(self) -> NDArray[np.float64]:
        if self.quats_raw.dtype == np.int16:
            return quat.decode_int16(self.quats_raw)
        return quat.normalize(self.quats_raw.astype(np.float64))


def _read_records(blob: bytes) -> tuple[list[tuple[bytes, memoryview]], list[str]]:
    """Every record that checks out, and a note for each stretch of bytes that did not."""
    data = memoryview(blob)
    records: list[tuple[bytes, memoryview]] = []
    notes: list[str] = []
    pos, end = len(MAGIC), len(blob)
    while pos < end:
        if end - pos < _RECORD.size:
            notes.append(f"{end - pos} bytes of an incomplete record header at byte {pos}")
            break
        tag, length, crc = _RECORD.unpack_from(blob, pos)
        stop = pos + _RECORD.size + length
        if tag in _TAGS and stop <= end and _checksum(tag, data[pos + _RECORD.size:stop]) == crc:
            records.append((tag, data[pos + _RECORD.size:stop]))
            pos = stop
            continue
        if tag not in _TAGS:
            what = "unreadable bytes"
        elif stop > end:
            what = f"an incomplete {tag.decode()} record ({end - pos} of {stop - pos} bytes)"
        else:
            what = f"a {tag.decode()} record with a bad CRC"
        nxt = _resync(blob, pos + 1)
        notes.append(f"{what} at byte {pos} ({nxt - pos} bytes)")
        pos = nxt
    return records, notes


def _resync(blob: bytes, start: int) -> int:
    """The next position at or after ``start`` where a record with a good CRC begins, else the end."""
    end = len(blob)
    while start < end:
        hits = [i for i in (blob.find(t, start) for t in _TAGS) if i >= 0]
        if not hits:
            return end
        i = min(hits)
        if end - i >= _RECORD.size:
            tag, length, crc = _RECORD.unpack_from(blob, i)
            stop = i + _RECORD.size + length
            if stop <= end and _checksum(tag, blob[i + _RECORD.size:stop]) == crc:
                return i
        start = i + 1
    return end


def read_take(path: str | os.PathLike[str]) -> Take:
    """Read a take journal. A truncated or damaged one yields every complete record, with a
    :class:`TakeRecoveryWarning` saying what was dropped."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except OSError as exc:
        raise TakeError(f"cannot read take: {exc.strerror}", path=path) from None
    if not blob.startswith(MAGIC):
        raise TakeError("not an orient2 take (bad magic)", path=path)
    records, notes = _read_records(blob)
    if not records or records[0][0] != b"HEAD":
        raise TakeError("take has no readable header record", path=path)
    head = json.loads(bytes(records[0][1]))
    if head.get("format") != "orient2-take" or head.get("version") != VERSION:
        raise TakeError(f"unsupported take format {head.get('format')!r} version {head.get('version')!r}", path=path)
    if head.get("quat_dtype") not in _QUAT_CODES:
        raise TakeError(f"unknown quaternion storage {head.get('quat_dtype')!r}", path=path)
    device_ids = tuple(int(d) for d in head["device_ids"])
    d = len(device_ids)
    take = Take(path, device_ids, float(head["rate_hz"]), np.zeros(0, np.int64), np.zeros(0), np.zeros(0),
                np.zeros((0, d)),
                np.zeros((0, d, 4), _QUAT_DTYPES[_QUAT_CODES[head["quat_dtype"]]]), np.zeros((0, d), bool),
                meta=head.get("meta", {}))
    code = _QUAT_CODES[head["quat_dtype"]]
    blocks: list[memoryview] = []
    for tag, payload in records[1:]:
        if tag == b"FRMS":
            blocks.append(_frames(payload, d, code, path))
        elif tag == b"META":
            _apply_meta(take, json.loads(bytes(payload)))
        else:
            notes.append("a second HEAD record (ignored)")
    if blocks:
        rec = np.frombuffer(b"".join(blocks), _frame_dtype(d, code))
        take.frame_numbers = rec["frame"].astype(np.int64)
        take.host_time_s = rec["host_time_s"].astype(np.float64)
        take.frame_time_s = rec["frame_time_s"].astype(np.float64)
        take.sample_time_s = rec["sample_time_s"].astype(np.float64)
        take.quats_raw = np.ascontiguousarray(rec["quat"])
        take.missing = rec["missing"].astype(bool)
    if notes:
        take.recovered = True
        warnings.warn(f"{path}: recovered a damaged take, kept {len(records)} complete records "
                      f"({take.n_frames} frames); dropped {'; '.join(notes)}", TakeRecoveryWarning, stacklevel=2)
    return take


@functools.lru_cache(maxsize=16)
def _frame_dtype(n_devices: int, code: int) -> np.dtype:
    """One frame of a ``FRMS`` block, packed little-endian (docs/take-format.md)."""
    return np.dtype([("frame", "<i8"), ("host_time_s", "<f8"), ("frame_time_s", "<f8"),
                     ("sample_time_s", "<f8", (n_devices,)),
                     ("quat", _QUAT_DTYPES[code], (n_devices, 4)), ("missing", "u1", (n_devices,))])


def _frames(payload: memoryview, n_devices: int, code: int, path: str) -> memoryview:
    """The frame records of one ``FRMS`` payload, checked against the take's header."""
    n, d, block_code, _ = _BLOCK.unpack_from(payload, 0)
    if d != n_devices or block_code != code:
        raise TakeError(f"frame block with {d} devices / dtype code {block_code} in a take of {n_devices} devices / "
                        f"code {code}", path=path)
    size = n * _frame_dtype(d, code).itemsize
    if len(payload) != _BLOCK.size + size:
        raise TakeError(f"frame block of {len(payload)} bytes, expected {_BLOCK.size + size}", path=path)
    return payload[_BLOCK.size:]


def _apply_meta(take: Take, record: dict) -> None:
    kind, value = record.get("kind"), record.get("value")
    if kind == "skeleton":
        take.skeleton = skeleton_from_dict(value)
    elif kind == "mapping":
        take.mapping = Mapping.from_dict(value)
    elif kind == "calibration":
        take.calibrations.append(Calibration.from_dict(value))
    elif kind == "mark":
        take.marks[str(value["name"])] = float(value["time_s"])
    elif kind == "link":
        take.link_stats.append(value)
    elif kind == "position":
        t, p = np.asarray(value["times_s"], np.float64), np.asarray(value["pos_ned_m"], np.float64).reshape(-1, 3)
        old_t, old_p = take.positions.get(str(value["point"]), (np.zeros(0), np.zeros((0, 3))))
        take.positions[str(value["point"])] = (np.concatenate([old_t, t]), np.concatenate([old_p, p]))
        c = np.asarray(value.get("capture_times_s", np.full(t.size, np.nan)), np.float64).reshape(-1)
        old_c = take.position_capture_s.get(str(value["point"]), np.full(old_t.size, np.nan))
        take.position_capture_s[str(value["point"])] = np.concatenate([old_c, c])
    elif kind == "battery":
        take.battery.append(value)
    else:
        take.meta.setdefault("unknown_records", []).append(record)
