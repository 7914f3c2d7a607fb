"""A capture of any length: every time on the wire is a u32 µs count that wraps after 71.6 minutes (and the compact
sample time a u24 one, every 16.78 s); the host unwraps them to ever-increasing times (docs/protocol.md, Clocks and
wraps). The emulator's ``clock_start_us`` test aid starts the clocks seconds before 2**32 µs, so a real-time
capture on the real pty crosses the wrap at once."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_basestation import REPO

from orient2_core.body.bake import bake
from orient2_core.body.take import read_take
from orient2_core.host.network import Network, _Capture
from orient2_core.link import protocol as P
from orient2_core.link.basestation import Basestation, replay_table, simulated_network
from orient2_core.link.mac import FrameReport, TdmaConfig
from orient2_core.model import quat

WRAP_US = 1 << 32
RATE_HZ = 64.0


def test_unwrapper_takes_a_large_backwards_step_as_a_wrap():
    unwrap = P.Unwrapper(32)
    raw = [WRAP_US - 20_000, WRAP_US - 4_375, 11_250, 26_875, 26_875, 20_000, 2 << 30, 3 << 30, 5]
    assert [unwrap(v) for v in raw] == [WRAP_US - 20_000, WRAP_US - 4_375, WRAP_US + 11_250, WRAP_US + 26_875,
                                        WRAP_US + 26_875, WRAP_US + 20_000,  # a small step back is no wrap
                                        WRAP_US + (2 << 30), WRAP_US + (3 << 30), 2 * WRAP_US + 5]
    assert P.Unwrapper(32, reference=20_000)(3 << 30) == (3 << 30) - WRAP_US  # readings over half a span apart
    # are ambiguous: a step forward by more than half the span reads as a step back (the documented limit)
    anchored = P.Unwrapper(32, reference=WRAP_US - 1_000)
    assert anchored(500) == WRAP_US + 500  # the first reading, nearest its reference


def test_time_fields_are_sent_modulo_2_32_and_never_fail_to_encode():
    late = 5 * WRAP_US + 123_456  # a clock that has run for six hours
    packet = P.Packet(P.Orientation((32767, 0, 0, 0), late, compact=False), src=3, time_us=late)
    back = P.decode(P.encode(packet))
    assert back.time_us == back.payload.sample_time_us == 123_456
    frame = P.FrameSamples(late, late, (P.FrameEntry(3, late, (32767, 0, 0, 0)),), ())
    got = P.decode(P.encode(P.Packet(frame))).payload
    assert (got.frame, got.frame_time_us, got.entries[0].sample_time_us) == (123_456, 123_456, 123_456)
    with pytest.raises(P.ProtocolError):
        P.encode(P.Packet(P.KeepAlive(), time_us=-1))  # a negative time is a bug, not a wrap


def test_host_frames_keep_increasing_through_the_wrap_and_lost_frames_are_timed_from_the_next():
    capture = _Capture((1,), RATE_HZ, 0.0)
    start_us = WRAP_US - 40_000
    capture.anchor(start_us)
    period_us = 15_625
    frames = []
    for n in (0, 1, 2, 5, 6):  # 3 and 4 never arrive; the wrap falls among them
        t_us = start_us + 17_000 + n * period_us
        entry = P.FrameEntry(1, P.wrap32(t_us + 300), (32767, 0, 0, 0))
        frames += capture.frames_from(P.FrameSamples(n, P.wrap32(t_us), (entry,), ()), 0.0)
    assert [f.number for f in frames] == list(range(7))
    assert [f.received for f in frames] == [True, True, True, False, False, True, True]
    t_us = np.array([f.frame_time_s for f in frames]) * 1e6
    np.testing.assert_allclose(np.diff(t_us), period_us, atol=1e-3)
    assert t_us[0] < WRAP_US < t_us[-1]
    sample_us = np.array([f.sample_time_s[0] for f in frames if f.received]) * 1e6
    np.testing.assert_allclose(sample_us, t_us[[0, 1, 2, 5, 6]] + 300, atol=1e-3)


def test_the_basestation_unwraps_compact_sample_times_across_a_silence_longer_than_their_wrap():
    """A device unheard for longer than the 16.78 s of the compact time's u24 (here: between two captures 10 s
    apart) must not come back 16.78 s off: the basestation unwraps nearest its last sample plus its own time since."""
    net = simulated_network(2, seed=1)

    def capture(t0_s: float) -> list[tuple[float, float]]:
        net.run_until(t0_s)
        net.start_capture(RATE_HZ)
        events = net.run_until(t0_s + 1.0)
        net.stop_capture()
        net.run_until(t0_s + 1.2)
        return [(e.frame_time_s, e.samples[1].sample_time_us * 1e-6) for e in events
                if isinstance(e, FrameReport) and 1 in e.samples]

    for t0_s in (0.5, 12.0, 40.0):
        pairs = np.array(capture(t0_s))
        offset_s = pairs[:, 1] - pairs[:, 0]  # the device clock against the basestation's: µs apart, not 16.78 s
        assert len(pairs) > 50 and np.all(np.abs(offset_s) < 2e-3), (t0_s, offset_s.min(), offset_s.max())


def _capture_across_the_wrap(compact: bool, seconds: float = 4.0):
    start_us = WRAP_US - 2_000_000  # both clocks wrap 2 s into the capture
    config = TdmaConfig(compact=compact)
    net = simulated_network(4, seed=5, config=config, clock_start_us=start_us)
    with Basestation(net, clock_start_us=start_us) as station, Network.open(station.path) as link:
        assert [d.address for d in link.discover()] == [1, 2, 3, 4]
        link.start([1, 2, 3, 4], RATE_HZ)
        frames = list(link.frames(seconds=seconds))
        stats = link.stop(read_status=False)
        frames += link.frames(seconds=0)  # the last frames a loaded host reads after the window
    return start_us, frames, stats


@pytest.mark.parametrize("compact", [False, True], ids=["int16", "compact"])
def test_a_real_time_capture_on_the_pty_crosses_the_u32_wrap_losing_and_reordering_nothing(compact):
    start_us, frames, stats = _capture_across_the_wrap(compact)
    numbers = [f.number for f in frames]
    assert numbers == list(range(len(frames))) and len(frames) >= 3.5 * RATE_HZ
    assert all(f.received and f.present.all() for f in frames)  # no frame and no sample lost
    frame_us = np.array([f.frame_time_s for f in frames]) * 1e6
    np.testing.assert_allclose(np.diff(frame_us), 1e6 / RATE_HZ, atol=1.0)  # strictly increasing, right step
    assert frame_us[0] < WRAP_US < frame_us[-1]  # the capture clock did wrap, mid-capture
    sample_us = np.stack([f.sample_time_s for f in frames]) * 1e6  # (F, D) each device's own clock
    step = np.diff(sample_us, axis=0)
    assert np.all(np.abs(step - 1e6 / RATE_HZ) < 10.0), (step.min(), step.max())  # 40 ppm drift, 4 µs jitter
    if not compact:  # the full u32 device time is on the air: the device clocks wrapped too, and every value is the
        assert np.all(sample_us[0] < WRAP_US) and np.all(sample_us[-1] > WRAP_US)  # one sent at that instant
        for i, address in enumerate(frames[0].devices):
            table = replay_table(address)
            t_us = np.round(sample_us[:, i]).astype(np.int64) - start_us  # the replay device's own time
            candidates = [quat.decode_int16(table[((t_us + d) * 1000 // 1_000_000) % len(table)]) for d in (-1, 0, 1)]
            got = np.stack([f.quat[i] for f in frames])
            assert np.all(np.any([np.all(c == got, axis=1) for c in candidates], axis=0))
    latency = stats.latency_ms
    assert stats.clock_sync_rtt_ms is not None and 0 <= stats.clock_sync_rtt_ms <= 20
    # the clock mapping held across the wrap (a wrap taken wrongly is 71.6 minutes off); no frame waits longer than
    # the host's silence the basestation tolerates (the reader thread that hands frames out also keeps it alive)
    assert 0 < latency["p50"] < 40 and latency["max"] < P.HOST_TIMEOUT_S * 1e3, latency
    assert stats.frames_expected == stats.frames_received == len(frames)


def test_a_take_recorded_across_the_wrap_bakes_with_the_right_duration(tmp_path):
    start_us = WRAP_US - 2_500_000  # the capture clock wraps 2.5 s in: 1.5 s into the take after a 1 s stance
    clip = REPO / "examples" / "data" / "cmu_02_01.bvh"
    out = tmp_path / "wrap.o2take"
    with Basestation(simulated_network(15, seed=7, clock_start_us=start_us), clock_start_us=start_us) as station:
        run = subprocess.run([sys.executable, "-m", "orient2_core.cli", "record", "--port", station.path,
                              "--skeleton", str(clip), "--out", str(out), "--seconds", "3", "--stance", "1"],
                             cwd=REPO, capture_output=True, text=True, timeout=90,
                             stdin=subprocess.DEVNULL)
    assert run.returncode == 0, run.stderr
    take = read_take(out)
    assert not take.recovered
    assert np.array_equal(take.frame_numbers, np.arange(take.frame_numbers[0], take.frame_numbers[-1] + 1))
    assert not take.missing.any()
    frame_us = take.frame_time_s * 1e6
    np.testing.assert_allclose(np.diff(frame_us), 1e6 / take.rate_hz, atol=1.0)
    assert frame_us[0] < WRAP_US < frame_us[-1]  # the journalled clock crossed the wrap and kept increasing
    start, end = take.marks["capture_start"], take.marks["capture_end"]
    assert start * 1e6 < WRAP_US < end * 1e6
    assert end - start == pytest.approx(3.0, abs=2.5 / take.rate_hz)
    baked = bake(take, fps=30.0)
    assert baked.animation.n_frames == pytest.approx(3.0 * 30 + 1, abs=1)
    assert baked.animation.duration_s == pytest.approx(3.0, abs=1 / 30)
    np.testing.assert_allclose(np.diff(baked.times_s), 1 / 30, atol=1e-9)


def test_the_emulator_cli_starts_its_clocks_where_asked_and_a_stream_crosses_the_wrap():
    import json
    import signal

    from test_basestation import start_cli

    base, path = start_cli("--simulate", "3", "--clock-start-us", str(WRAP_US - 1_500_000))
    try:
        run = subprocess.run([sys.executable, "-m", "orient2_core.cli", "stream", "--port", path, "--seconds", "3",
                              "--json", "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=60,
                             stdin=subprocess.DEVNULL)
    finally:
        base.send_signal(signal.SIGINT)
        base.wait(timeout=10)
    assert run.returncode == 0, run.stderr
    stats = json.loads(run.stdout)
    assert stats["frames_expected"] == stats["frames_received"] >= 2.5 * RATE_HZ and stats["loss_fraction"] == 0
    assert 0 < stats["latency_ms"]["p50"] < 40 and stats["latency_ms"]["max"] < P.HOST_TIMEOUT_S * 1e3, \
        stats["latency_ms"]
    bad = subprocess.run([sys.executable, "-m", "orient2_core.cli", "basestation", "--simulate", "1",
                          "--clock-start-us", str(WRAP_US)], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1  # past the u32: refused in one line


def test_raw_samples_read_across_the_device_clock_wrap_keep_increasing():
    clip = REPO / "examples" / "data" / "cmu_02_01.bvh"
    start_us = WRAP_US - 1_000_000  # the device clock wraps within the read (it starts as the emulator does)
    with Basestation(simulated_network(1, motion=clip, clock_start_us=start_us)) as station, \
            Network.open(station.path) as link:
        t_s, counts = link.read_raw(1, 2.0)
    rate_hz = 256.0
    assert len(t_s) == round(2.0 * rate_hz) and counts.shape == (len(t_s), 9)
    np.testing.assert_allclose(np.diff(t_s), 1 / rate_hz, atol=2e-6)
    assert t_s[0] * 1e6 < WRAP_US < t_s[-1] * 1e6
