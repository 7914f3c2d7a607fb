"""Link faults, each through the real emulator on a real pty and the real host API: garbage on the serial line,
independent and bursty radio loss, a device power-cycled mid-capture, sync loss beyond the tolerance, and the pty
closed under the host. Replay devices send known orientations, so "never wrong data" is checked exactly."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_basestation import assert_frames_exact

from orient2_core.errors import LinkError
from orient2_core.host.network import Network
from orient2_core.link.basestation import Basestation, simulated_network

RATE_HZ = 64.0
TOLERANCE = 8  # mac.TdmaConfig().sync_loss_tolerance


def capture(station: Basestation, seconds: float, ids=range(1, 7), during=None) -> tuple[list, object]:
    """Capture ``seconds``; ``during(net, t_s)`` is called once per frame with the time since start."""
    with Network.open(station.path) as net:
        net.start(ids, rate_hz=RATE_HZ)
        t0 = time.monotonic()
        frames = []
        for f in net.frames(seconds=seconds):
            frames.append(f)
            if during is not None:
                during(net, time.monotonic() - t0)
        stats = net.stop()
        frames += net.frames(seconds=0)  # the last frames a loaded host reads after the window: all the stats count
    return frames, stats


def runs_of_missing(frames, column: int) -> list[int]:
    """Lengths of the runs of consecutive frames in which device ``column`` is missing."""
    runs, n = [], 0
    for f in frames:
        if np.isnan(f.sample_time_s[column]):
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs + ([n] if n else [])


def test_garbage_on_the_serial_line_resyncs_within_one_frame():
    rng = np.random.default_rng(5)
    bursts = [rng.integers(0, 256, size=n, dtype=np.uint8).tobytes() for n in (1, 7, 64, 300, 2000)]
    bursts.append(b"\x00" * 50 + b"\xff" * 50)
    bursts = [b for b in bursts for _ in (0, 1)]  # each twice: between packets, then inside one
    spacing = 10  # frames read between two bursts
    frames: list = []
    with Basestation(simulated_network(6, seed=4)) as station, Network.open(station.path) as net:
        net.start(range(1, 7), rate_hz=RATE_HZ)
        injected, next_at = 0, spacing
        # Bursts are paced by frames read, not by the wall clock, and one into a packet waits for the one before it
        # to have gone out (else the second would replace the first unsent): which frame each hit the emulator says.
        for f in net.frames(seconds=60.0):  # a bound only: the capture ends once the last burst's frame is read
            frames.append(f)
            if len(frames) < next_at or len(station.noised_frames) < injected // 2:
                continue
            if injected == len(bursts):
                if len(frames) > station.noised_frames[-1] + 1:
                    break
                continue
            # toward the host, alternately between two packets and into the middle of one
            station.inject_garbage(bursts[injected], into_packet=injected % 2 == 1)
            if injected % 2 == 0:
                with net._write_lock:  # and toward the basestation, between the host's own packets
                    net._serial.write(bursts[injected])
            injected += 1
            next_at = len(frames) + spacing
        stats = net.stop()
        assert station._decoder.stats.discarded_bytes > 0  # the basestation skipped the garbage it got
    assert injected == len(bursts)
    numbers = [f.number for f in frames]
    assert numbers == list(range(len(frames)))  # every frame number once, in order (lost ones filled in)
    # garbage between packets costs nothing; garbage inside a packet costs that packet only (a frame marked lost)
    lost = [f for f in frames if not f.received]
    assert [f.number for f in lost] == station.noised_frames and len(lost) == len(bursts) // 2
    assert stats.frames_received == stats.frames_expected - len(lost)
    assert all(f.missing == f.devices and np.isnan(f.quat).all() for f in lost)
    # never wrong data, and nothing else missing (a device may miss the first frame or two while it syncs)
    assert assert_frames_exact(frames) >= 6 * (len(frames) - len(lost) - 2)
    assert stats.serial["discarded_bytes"] > 0
    # the line resynchronised: the frame right after every burst arrived
    assert all(frames[f.number + 1].received for f in lost)


@pytest.mark.parametrize("loss, burst_len, low, high", [(0.05, 1.0, 0.03, 0.09), (0.20, 8.0, 0.12, 0.40)],
                         ids=["independent-5%", "bursty-20%"])
def test_radio_loss_marks_frames_missing_and_never_sends_wrong_data(loss, burst_len, low, high):
    # Syncs are lost too: a burst longer than the sync-loss tolerance silences a device until it resyncs, so bursty
    # sample loss runs above the per-packet rate.
    with Basestation(simulated_network(6, loss=loss, burst_len=burst_len, seed=11)) as station:
        frames, stats = capture(station, 4.0)
    assert [f.number for f in frames] == list(range(len(frames)))
    assert all(f.received for f in frames)  # the serial line loses nothing; the radio does
    assert low <= stats.loss_fraction <= high, stats.loss_fraction
    checked = assert_frames_exact(frames)
    assert abs((1 - checked / (6 * len(frames))) - stats.loss_fraction) < 0.02  # the stats count what was marked
    runs = [r for c in range(6) for r in runs_of_missing(frames, c)]
    mean_run = float(np.mean(runs))
    if burst_len > 1:
        assert mean_run > 2.0  # bursts: several frames in a row
    else:
        assert mean_run < 1.6  # independent: mostly single frames


def test_power_cycled_device_rejoins_and_capture_continues():
    cycled_at = []
    with Basestation(simulated_network(6, seed=6)) as station:
        def during(net, t_s):
            if not cycled_at and t_s > 1.0:
                station.power_cycle(3, off_s=0.1)
                cycled_at.append(net.stats().frames_expected)

        frames, _ = capture(station, 3.0, during=during)
        assert station.net.devices[3].stats.power_cycles == 1
    column = frames[0].devices.index(3)
    present = np.array([f.present[column] for f in frames])
    start = cycled_at[0]
    gap = runs_of_missing(frames[start:], column)
    assert gap and gap[0] >= 0.1 * RATE_HZ - 1  # quiet while off
    # rejoins: it learns its slot from the syncs (one slot owner announced per frame, 6 slots)
    assert gap[0] <= 0.1 * RATE_HZ + 6 + 4
    assert present[-int(RATE_HZ):].all()  # and stays in
    others = [c for c in range(6) if c != column]
    assert all(f.present[others].all() for f in frames)  # nobody else noticed
    assert assert_frames_exact(frames) == int(sum(f.present.sum() for f in frames))


def test_sync_loss_beyond_tolerance_devices_go_quiet_then_resync():
    jam_s = 0.5  # 32 frames, well past the 8-frame tolerance
    jammed_at = []
    with Basestation(simulated_network(6, seed=8)) as station:
        def during(net, t_s):
            if not jammed_at and t_s > 1.0:
                station.jam(jam_s)
                jammed_at.append(net.stats().frames_expected)

        frames, stats = capture(station, 3.0, during=during)
        mac_stats = station.net.stats()["devices"]
    assert all(mac_stats[a]["went_quiet"] == 1 and mac_stats[a]["resyncs"] == 1 for a in range(1, 7))
    dark = [i for i, f in enumerate(frames) if not f.present.any()]
    assert len(dark) >= jam_s * RATE_HZ - 2  # nothing gets through the jam
    assert dark[0] >= jammed_at[0] - 1
    after = frames[dark[-1] + 1 :]
    assert len(after) > RATE_HZ and all(f.present.all() for f in after)  # back on the next sync heard
    assert stats.sync_misses is not None and all(v > TOLERANCE for v in stats.sync_misses_per_device.values())
    assert assert_frames_exact(frames) == int(sum(f.present.sum() for f in frames))


def test_pty_closed_under_the_host_raises_link_error_and_keeps_frames():
    station = Basestation(simulated_network(4, seed=9)).start()
    net = Network.open(station.path)
    net.start(range(1, 5), rate_hz=RATE_HZ)
    got = []
    with pytest.raises(LinkError, match=r"serial link to \S+ lost"):
        for f in net.frames():
            got.append(f)
            if len(got) == 40:
                station.close()  # the emulator goes away mid-capture
    assert len(got) >= 40
    assert [f.number for f in got] == list(range(len(got)))
    assert assert_frames_exact(got) == 4 * len(got)
    assert isinstance(net.error, LinkError)
    with pytest.raises(LinkError):
        net.stop()
    assert net.stats().frames_received == len(got)  # statistics of what did arrive stay readable
    net.close()
