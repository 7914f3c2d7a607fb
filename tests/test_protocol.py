"""Packet format, CRC, COBS framing and the stream decoder: round trips, corruption, resync, fuzz."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from orient2_core.errors import Orient2Error, ProtocolError
from orient2_core.link import protocol as P
from orient2_core.model import quat

Q = (23170, 0, -23170, 0)

EXAMPLES = [
    P.Sync(frame=65535, slot_count=21, stop=True, slot_owner=7),
    P.Sync(frame=0, slot_count=0),
    P.Orientation(Q, 4_000_000_000, compact=False),
    P.ConfigGet("filter.gain"),
    P.ConfigSet("filter.gain", 0.0125),
    P.ConfigSet("rate_hz", -64),
    P.ConfigValue("mag_set_reset", True),
    P.ConfigSet("name", "left forearm ✓"),
    P.ConfigValue("blob", b"\x00\x01\xff"),
    P.CalibrationUpload(offset=200, total=300, data=bytes(range(100))),
    P.StartCapture(devices=(3, 1, 2), rate_hz=64.0, slot_us=690),
    P.StartCapture(devices=(), rate_hz=180.5),
    P.StopCapture(),
    P.GetStatus(),
    P.Status(battery_mv=3700, rssi_dbm=-71, link_quality=200, sync_misses=3),
    P.Ack(of_type=0x11, of_seq=9),
    P.Nack(of_type=0x10, of_seq=4, reason="unknown key"),
    P.Discover(window_ms=250),
    P.Announce(serial=0xDEADBEEF, firmware_version=0x0102),
    P.FrameSamples(frame=2**32 - 1, frame_time_us=15625,
            entries=(P.FrameEntry(1, 99, Q), P.FrameEntry(2, 100, (32767, 0, 0, 0))), missing=(3, 4)),
    P.FrameSamples(frame=0, frame_time_us=0),
    P.RawCapture(samples=5120),
    P.RawRead(first=2**32 - 1),
    P.RawSamples(first=13, captured=40, time_us=(0, 3906, 2**32 - 1),
                 counts=((0, 1, 2, 3, 4, 5, 6, 7, 8), (4095,) * 9, (2048, 0, 4095, 1, 4094, 2, 4093, 3, 4092))),
    P.RawSamples(first=0, captured=0, time_us=(), counts=()),
    P.SimOperator("turn", down_axis=1, down_sign=-1, duration_ms=10000, seed=2**32 - 1),
]


@pytest.mark.parametrize("payload", EXAMPLES, ids=lambda p: type(p).__name__)
@pytest.mark.parametrize("header", [{}, {"src": 1, "dst": P.BROADCAST, "seq": 255, "time_us": 2**32 - 1,
                                         "with_length": True}, {"dst": 4, "with_length": True}])
def test_round_trip_every_type(payload, header):
    packet = P.Packet(payload, **header)
    raw = P.encode(packet)
    assert P.decode(raw) == packet
    assert P.encoded_size(packet) == len(raw)
    assert raw[1] == packet.type_byte
    framed = P.encode_frame(packet)
    assert P.framed_size(packet) == len(framed) and framed.count(0) == 2
    assert P.StreamDecoder().feed(framed) == [packet]


def test_exact_sizes_of_the_tdma_packets():
    # flags, type, [src], payload, CRC: the numbers docs/protocol.md and the radio budget rely on.
    assert P.encoded_size(P.Packet(P.Sync(1, 20, slot_owner=3))) == 2 + 5 + 2
    assert P.encoded_size(P.Packet(P.Orientation(Q, 1), src=3)) == 3 + 9 + 2
    assert P.encoded_size(P.Packet(P.Orientation(Q, 1, compact=False), src=3)) == 3 + 12 + 2
    entries = tuple(P.FrameEntry(i, i, Q) for i in range(15))
    assert P.encoded_size(P.Packet(P.FrameSamples(1, 2, entries, (20,)))) == 2 + 9 + 13 * 15 + 2 + 2


def test_crc_is_ccitt_false_and_catches_every_single_bit_flip():
    assert P.crc16(b"123456789") == 0x29B1
    raw = P.encode(P.Packet(P.Orientation(Q, 123, compact=False), src=5, seq=7))
    for bit in range(len(raw) * 8):
        bad = bytearray(raw)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError):
            P.decode(bytes(bad))


def test_compact_orientation_is_within_a_hundredth_of_a_degree():
    rng = np.random.default_rng(1)
    q = quat.encode_int16(rng.normal(size=(20000, 4)))
    back = P.decode_smallest_three(P.encode_smallest_three(q))
    err = np.degrees(quat.angle_between(quat.decode_int16(q), quat.decode_int16(back)))
    assert err.max() < 0.01
    assert np.all(back[:, 0] >= 0)
    sample = P.decode(P.encode(P.Packet(P.Orientation(tuple(q[0]), 2**24 + 5), src=1))).payload
    assert sample.sample_time_us == 5 and sample.compact
    assert P.unwrap(sample.sample_time_us, 24, 2**24 + 1000) == 2**24 + 5


def test_compact_codec_scalar_and_array_forms_agree_and_reject_a_zero_quaternion():
    q = quat.encode_int16(np.random.default_rng(5).normal(size=(500, 4)))
    packed = P.encode_smallest_three(q)
    assert packed.shape == (500,) and int(packed.max()) < 2**47
    assert [P.pack_smallest_three(tuple(r)) for r in q.tolist()] == packed.tolist()
    assert P.decode_smallest_three(packed[:7].reshape(7, 1)).shape == (7, 1, 4)
    assert P.unpack_smallest_three(P.pack_smallest_three((32767, 0, 0, 0))) == (32767, 0, 0, 0)
    assert P.unpack_smallest_three(P.pack_smallest_three((0, 0, -32767, 0))) == (0, 0, 32767, 0)
    with pytest.raises(ProtocolError, match="not a quaternion"):
        P.encode(P.Packet(P.Orientation((0, 0, 0, 0), 1)))


def test_a_devices_sample_encoded_and_decoded_directly_equals_the_general_codec():
    # encode_orientation (the MAC's per-frame path) gives encode()'s bytes; decode's shortcut for them gives the
    # payload's own unpack; both for arrays and tuples, compact or not, times past the 24/32-bit wrap
    rng = np.random.default_rng(9)
    q = quat.encode_int16(rng.normal(size=(3000, 4)))
    times = rng.integers(0, 2**40, 3000)
    for k, (row, t) in enumerate(zip(q, times.tolist(), strict=True)):
        compact, src = k % 3 != 0, 1 + k % 254
        packet = P.Packet(P.Orientation(tuple(row), t % 2**32 if not compact else t, compact), src=src)
        wire = P.encode(packet)
        assert P.encode_orientation(src, row if k % 2 else tuple(row.tolist()), packet.payload.sample_time_us,
                                    compact) == wire
        body = wire[3:-2]
        assert P.decode(wire) == P.Packet(P.Orientation.unpack(wire[1], body), src=src)
    with pytest.raises(ProtocolError, match="not a quaternion"):
        P.encode_orientation(1, (0, 0, 0, 0), 5)
    with pytest.raises(ProtocolError):
        P.encode_orientation(300, (32767, 0, 0, 0), 5)
    spare = bytearray(P.encode_orientation(1, (32767, 0, 0, 0), 5))
    spare[8] |= 0x80
    spare[-2:] = P.crc16(bytes(spare[:-2])).to_bytes(2, "big")
    with pytest.raises(ProtocolError, match="spare bit"):
        P.decode(bytes(spare))


def test_frame_samples_framed_directly_equal_the_general_codec():
    rng = np.random.default_rng(11)
    for n in (0, 1, 15, 40):
        addresses = sorted(rng.choice(np.arange(1, 255), size=n, replace=False).tolist())
        q = quat.encode_int16(rng.normal(size=(n, 4)))
        entries = [(a, int(t), tuple(row.tolist())) for a, t, row in zip(addresses, rng.integers(0, 2**32, n), q,
                                                                           strict=True)]
        missing = tuple(rng.choice(np.arange(1, 255), size=int(rng.integers(0, 5)), replace=False).tolist())
        frame, t_us = int(rng.integers(0, 2**33)), int(rng.integers(0, 2**33))
        general = P.encode_frame(P.Packet(P.FrameSamples(frame, t_us, tuple(P.FrameEntry(*e) for e in entries),
                                                         missing)))
        assert P.encode_frame_samples(frame, t_us, entries, missing) == general
    with pytest.raises(ProtocolError):
        P.encode_frame_samples(1, 2, [(300, 5, (32767, 0, 0, 0))])


def test_unwrap_picks_the_nearest_value():
    assert P.unwrap(3, 16, 65530) == 65539
    assert P.unwrap(65530, 16, 3) == -6
    assert P.unwrap(100, 16, 100 + 5 * 65536) == 100 + 5 * 65536


@pytest.mark.parametrize("payload", [P.Sync(70000, 1), P.Status(3700, -200, 1), P.ConfigSet("k", None),
                                     P.ConfigSet("x" * 256, 1), P.CalibrationUpload(10, 5, b"abc"),
                                     P.Ack(256)])
def test_out_of_range_fields_raise_protocol_error(payload):
    with pytest.raises(ProtocolError):
        P.encode(P.Packet(payload))


def test_protocol_error_is_an_orient2_error():
    assert issubclass(ProtocolError, Orient2Error)
    with pytest.raises(ProtocolError, match="unknown packet type"):
        data = bytes([0, 0x7F])
        P.decode(data + P.crc16(data).to_bytes(2, "big"))
    with pytest.raises(ProtocolError, match="length byte says"):
        data = bytes([P._F_LEN, P.StopCapture.TYPE, 3])
        P.decode(data + P.crc16(data).to_bytes(2, "big"))


def test_stream_resyncs_after_garbage_losing_at_most_the_packet_it_hit():
    packets = [P.Packet(P.Orientation(Q, t), src=1, seq=t) for t in range(6)]
    frames = [P.encode_frame(p) for p in packets]
    rng = np.random.default_rng(2)
    garbage = rng.integers(0, 256, 300, dtype=np.uint8).tobytes()
    # garbage between packets: nothing lost
    dec = P.StreamDecoder()
    assert dec.feed(frames[0] + garbage + frames[1] + frames[2]) == packets[:3]
    # garbage overwriting the middle of packet 4: only packet 4 lost
    hit = bytearray(frames[4])
    hit[3:6] = b"\x13\x37\x00"
    out = dec.feed(frames[3] + bytes(hit) + frames[5])
    assert out == [packets[3], packets[5]]
    assert dec.stats.packets == 5 and dec.stats.crc_errors + dec.stats.malformed >= 1


def test_stream_decoder_handles_byte_at_a_time_and_bounds_its_buffer():
    packets = [P.Packet(P.Status(3000 + i, -50, 100), src=i) for i in range(4)]
    data = b"".join(P.encode_frame(p) for p in packets)
    dec = P.StreamDecoder()
    out = [p for i in range(len(data)) for p in dec.feed(data[i : i + 1])]
    assert out == packets
    dec = P.StreamDecoder(max_frame_bytes=64)
    assert dec.feed(b"\x01" * 10_000) == []
    assert len(dec._buffer) <= 64 and dec.stats.overflows == 1
    assert dec.feed(P.encode_frame(packets[0])) == [packets[0]]


@st.composite
def packets(draw):
    payload = draw(st.sampled_from(EXAMPLES))
    opt = st.none() | st.integers(0, 255)
    return P.Packet(payload, src=draw(opt), dst=draw(opt), seq=draw(opt),
                    time_us=draw(st.none() | st.integers(0, 2**32 - 1)), with_length=draw(st.booleans()))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_fuzz_decode_raises_only_protocol_error(data):
    try:
        P.decode(data)
    except ProtocolError:
        pass


@settings(max_examples=300, deadline=None)
@given(packets(), st.integers(0, 10_000), st.binary(max_size=8))
def test_fuzz_decode_of_mutated_valid_packets(packet, where, patch):
    raw = bytearray(P.encode(packet))
    pos = where % len(raw)
    raw[pos : pos + len(patch)] = patch
    # re-seal the CRC so the parser itself, not just the CRC, meets the malformed bytes
    body = bytes(raw[:-2]) if len(raw) > 2 else b""
    for candidate in (bytes(raw), body + P.crc16(body).to_bytes(2, "big")):
        try:
            P.decode(candidate)
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(packets(), st.binary(max_size=80)), max_size=12), st.integers(1, 64))
def test_fuzz_stream_decoder_never_raises_and_keeps_every_intact_packet(items, step):
    # each framed packet is delimited on both sides, so garbage between packets must never cost one
    dec = P.StreamDecoder(max_frame_bytes=400)
    stream = b"".join(P.encode_frame(x) if isinstance(x, P.Packet) else x for x in items)
    out = []
    for i in range(0, len(stream), step):
        out += dec.feed(stream[i : i + step])
        assert len(dec._buffer) <= 400
    sent = [x for x in items if isinstance(x, P.Packet)]
    assert out == sent


def test_raw_samples_fill_a_radio_packet_and_reject_bad_counts():
    rng = np.random.default_rng(3)
    n = P.RAW_SAMPLES_MAX
    counts = rng.integers(0, 4096, (n, 9))
    full = P.Packet(P.RawSamples(7, 100, tuple(range(n)), tuple(map(tuple, counts))), src=3, dst=0, seq=1)
    data = P.encode(full)
    assert len(data) == 245 <= 255  # 9-byte header + 13 x (4-byte time + 13.5 bytes of 12-bit counts), + 7
    assert np.array_equal(np.array(P.decode(data).payload.counts), counts)
    with pytest.raises(ProtocolError, match=r"0\.\.13 samples"):
        P.RawSamples(0, 0, tuple(range(n + 1)), tuple(map(tuple, rng.integers(0, 4096, (n + 1, 9)))))
    with pytest.raises(ProtocolError, match=r"0\.\.4095"):
        P.RawSamples(0, 1, (0,), ((4096,) * 9,))
    with pytest.raises(ProtocolError, match="must be"):
        P.decode(data[:-5] + P.crc16(data[:-5]).to_bytes(2, "big"))
    with pytest.raises(ProtocolError, match="kind"):
        P.encode(P.Packet(P.SimOperator("juggle", 0, 1, 1000)))
