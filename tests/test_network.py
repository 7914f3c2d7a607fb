"""The host network API against the emulator on a real pty: configuration, calibration upload, capture control,
frame delivery to the queue and callbacks, statistics, and clear errors. Plus the devices/stream CLI."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_basestation import REPO, assert_frames_exact, start_cli

from orient2_core.device import eeprom
from orient2_core.errors import LinkError
from orient2_core.host.network import Network
from orient2_core.link.basestation import Basestation, simulated_network
from orient2_core.model.calibration import SensorCalibration, encode_calibration

CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
P_HOST_TIMEOUT_S = 2.0  # protocol.HOST_TIMEOUT_S, the documented watchdog time


@pytest.fixture
def station():
    with Basestation(simulated_network(5, seed=21)) as bs:
        yield bs


def test_open_missing_port_is_a_link_error():
    with pytest.raises(LinkError, match="cannot open /dev/does-not-exist"):
        Network.open("/dev/does-not-exist")


def test_config_read_write_and_refusals(station):
    with Network.open(station.path) as net:
        assert net.config(2) == {"rate_hz": 64, "device_id": 2}
        net.set_config(2, "rate_hz", 32)
        assert net.get_config(2, "rate_hz") == 32
        assert net.get_config(3, "rate_hz") == 64  # only the addressed device changed
        with pytest.raises(LinkError, match="device 2 refused ConfigGet: cannot read nope"):
            net.get_config(2, "nope")
        with pytest.raises(LinkError, match="no device 42"):
            net.get_config(42, "rate_hz")
        with pytest.raises(LinkError, match="refused CalibrationUpload: device takes no calibration"):
            net.upload_calibration(1, b"\x01" * 10)
        status = net.status(4)
        assert status.address == 4 and status.sync_misses == 0
        # the emulated cell: full (the discharge curve's 4.15 V) after the few seconds of this test
        assert 4100 <= status.battery_mv <= 4150 and status.charge is not None and status.charge > 0.99


def test_capture_arguments_are_checked(station):
    with Network.open(station.path) as net:
        with pytest.raises(LinkError, match="distinct"):
            net.start([1, 1], 64.0)
        with pytest.raises(LinkError, match="rate_hz"):
            net.start([1], 0.0)
        with pytest.raises(LinkError, match="do not fit"):  # the basestation refuses what the frame cannot hold
            net.start(range(1, 31), 64.0)
        assert not net.capturing
        assert net.stop().frames_expected == 0  # harmless without a capture
        net.start([1, 2], 64.0)
        with pytest.raises(LinkError, match="already running"):
            net.start([3], 64.0)
        with pytest.raises(LinkError, match="capture is running"):  # the air is TDMA now
            net.get_config(3, "rate_hz")
        net.stop(read_status=False)


def test_queue_and_callbacks_see_every_frame_in_order(station):
    called: list = []
    threads: set[str] = set()

    def callback(frame):
        called.append(frame)
        threads.add(threading.current_thread().name)

    def broken(frame):
        raise RuntimeError(f"consumer bug at frame {frame.number}")

    with Network.open(station.path) as net:
        net.add_callback(broken)
        net.add_callback(callback)
        net.start([5, 3, 1], rate_hz=64.0)  # slot order is the caller's
        frames = list(net.frames(seconds=1.0))
        stats = net.stop()
        rest = []
        while not net.queue.empty():
            rest.append(net.queue.get_nowait())
    assert threads == {"orient2-network-reader"}
    assert isinstance(net.callback_error, RuntimeError)  # kept, and the link carried on
    assert [f.number for f in frames + rest] == list(range(len(frames) + len(rest)))
    assert [f.number for f in called] == [f.number for f in frames + rest]
    assert all(f.devices == (5, 3, 1) for f in frames)
    assert assert_frames_exact(frames) == 3 * len(frames)
    times = np.array([f.frame_time_s for f in frames])
    np.testing.assert_allclose(np.diff(times), 1 / 64.0, atol=2e-6)  # the basestation's capture clock
    host = np.array([f.host_time_s for f in frames])
    assert np.all(np.diff(host) >= 0)
    assert stats.frames_received == len(called) and stats.loss_fraction == 0.0
    assert stats.sync_misses == 0 and set(stats.sync_misses_per_device) == {5, 3, 1}
    assert 0 < stats.latency_ms["p50"] <= stats.latency_ms["p99"] <= stats.latency_ms["max"]
    assert 0 < stats.clock_sync_rtt_ms < 1000


def start_and_vanish(path: str, devices=(1, 2)) -> float:
    """A host that starts a capture and disappears without a word (killed): raw bytes, no Network. Returns once
    the start is acknowledged (the capture runs), with the host time just before the start was sent."""
    import serial

    from orient2_core.link import protocol as P

    decoder, acked = P.StreamDecoder(), False
    with serial.Serial(path, timeout=0.05) as port:
        sent_s = time.monotonic()
        port.write(P.encode_frame(P.Packet(P.StartCapture(devices, 64.0), seq=77)))
        deadline = sent_s + 30.0  # a bound only
        while not acked and time.monotonic() < deadline:
            acked = any(isinstance(p.payload, P.Ack) and p.seq == 77 for p in decoder.feed(port.read(64)))
    assert acked, "the basestation did not acknowledge the start"
    return sent_s


def wait_until(condition, timeout_s: float = 30.0) -> bool:
    """Poll ``condition()`` until it holds (True) or ``timeout_s`` passed (False): a bound, not a pace."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_new_host_stops_a_capture_left_running_and_discovers(station):
    start_and_vanish(station.path)
    assert station.net.base.capturing
    t0 = time.monotonic()
    with Network.open(station.path) as second:  # within the watchdog's time: discovery stops the stale capture
        assert [d.address for d in second.discover()] == [1, 2, 3, 4, 5]
        assert second.stale_capture_stopped
    assert time.monotonic() - t0 < P_HOST_TIMEOUT_S  # it did not wait for the watchdog
    assert station.stats["host_timeouts"] == 0


def test_the_basestation_watchdog_ends_a_capture_whose_host_fell_silent(station):
    sent_s = start_and_vanish(station.path)
    assert station.net.base.capturing
    assert wait_until(lambda: not station.net.base.capturing)
    assert time.monotonic() - sent_s >= P_HOST_TIMEOUT_S  # not before the host was silent that long
    assert station.stats["host_timeouts"] == 1


def test_keepalives_hold_a_quiet_capture_and_closing_stops_it(station):
    with Network.open(station.path) as net:
        net.start([1, 2], 64.0)
        time.sleep(P_HOST_TIMEOUT_S + 0.5)  # nobody reads the frames, but the reader thread keeps the link alive
        assert station.net.base.capturing and station.stats["host_timeouts"] == 0
        stats = net.stats()
        assert stats.clock_sync_rtt_ms is not None and 0 <= stats.clock_sync_rtt_ms < 20
    assert wait_until(lambda: not station.net.base.capturing)
    assert station.stats["host_timeouts"] == 0  # close() told the basestation to stop, not its watchdog


def test_a_second_capture_after_stop_starts_clean(station):
    with Network.open(station.path) as net:
        for ids in ([1, 2], [4]):
            net.start(ids, 64.0)
            frames = list(net.frames(seconds=0.4))
            stats = net.stop()  # reads statuses while the stop syncs still go out: the basestation holds them
            assert frames[0].number == 0 and frames[0].devices == tuple(ids)
            assert all(f.present.all() for f in frames[2:])
            # a loaded host reads the capture's last frames after the window: they wait in the queue, and only them
            frames += net.frames(seconds=0)
            assert [f.number for f in frames] == list(range(stats.frames_expected))
            assert {f.devices for f in frames} == {tuple(ids)}


def test_start_discards_the_unread_frames_of_the_capture_before(station):
    with Network.open(station.path) as net:
        six_frames = threading.Event()
        net.add_callback(lambda f: f.number >= 5 and six_frames.set())
        net.start([1, 2], 64.0)
        assert six_frames.wait(timeout=30)
        net.stop(read_status=False)
        assert net.queue.qsize() >= 6  # nobody read them
        net.start([4], 64.0)
        first = next(net.frames())
        net.stop(read_status=False)
    assert first.number == 0 and first.devices == (4,)


def test_calibration_upload_reaches_a_firmware_device(tmp_path: Path):
    net_sim = simulated_network(2, motion=CLIP, eeprom_dir=tmp_path)  # fresh images, factory-calibrated
    cal = net_sim.devices[2].source.calibration
    gyro = SensorCalibration((2040.0, 2050.0, 2060.0), cal.gyro.scale, cal.gyro.misalignment)
    blob = encode_calibration(dataclasses.replace(cal, gyro=gyro))
    before = eeprom.load(tmp_path / "device002.eeprom").calibration.gyro.offset_counts
    assert not np.allclose(before, (2040.0, 2050.0, 2060.0), atol=0.5)
    with Basestation(net_sim) as bs, Network.open(bs.path) as net:
        net.upload_calibration(2, blob)  # 180 bytes in acknowledged chunks
    stored = eeprom.load(tmp_path / "device002.eeprom")
    assert stored.calibrated
    np.testing.assert_allclose(stored.calibration.gyro.offset_counts, (2040.0, 2050.0, 2060.0), rtol=1e-6)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orient2_core.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_devices_and_stream_cli():
    proc, path = start_cli("--simulate", "4", "--seed", "3")
    try:
        out = run_cli("devices", "--port", path)
        assert out.returncode == 0, out.stderr
        rows = out.stdout.strip().splitlines()
        assert rows[0].split()[:4] == ["id", "serial", "firmware", "battery"]
        assert [r.split()[0] for r in rows[1:]] == ["1", "2", "3", "4"]
        assert all("4.15V" in r and " 100% " in r and "rate_hz=64" in r for r in rows[1:])  # full emulated cells

        out = run_cli("stream", "--port", path, "--seconds", "2", "--json", "--devices", "2", "4")
        assert out.returncode == 0, out.stderr
        report = json.loads(out.stdout)
        assert report["devices"] == [2, 4] and report["rate_hz"] == 64.0
        assert report["frames_received"] == report["frames_expected"] >= 120
        assert report["loss_fraction"] == 0.0 and report["sync_misses"] == 0
        assert set(report["latency_ms"]) == {"p50", "p99", "max"} and report["latency_ms"]["p50"] > 0
        assert "frames" in out.stderr  # the live status line
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    out = run_cli("stream", "--port", "/dev/no-such-basestation", "--seconds", "1")
    assert out.returncode == 1 and out.stderr.startswith("orient2: error: cannot open /dev/no-such-basestation")


def test_stats_are_safe_to_read_from_another_thread_while_frames_stream(station):
    with Network.open(station.path) as net:
        net.start(range(1, 6), 64.0)
        deadline = time.monotonic() + 1.5
        reads = 0
        while time.monotonic() < deadline:  # hammer stats() while the reader thread appends latencies
            s = net.stats()
            reads += 1
        frames = list(net.frames(seconds=0.1))
        final = net.stop(read_status=False)
        assert net.error is None and frames  # the reader thread survived
    assert reads > 100 and s.frames_received <= final.frames_received
    assert final.frames_received >= 64 * 1.5 and final.loss_fraction == 0.0


def test_commands_from_several_threads_each_get_their_own_answer(station):
    results: dict[int, list] = {}
    with Network.open(station.path) as net:
        def ask(device: int) -> None:
            results[device] = [net.get_config(device, "device_id") for _ in range(15)]

        threads = [threading.Thread(target=ask, args=(d,)) for d in (1, 2, 3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
    assert results == {d: [d] * 15 for d in (1, 2, 3)}


def stream_cli(path: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "orient2_core.cli", "stream", "--port", path, "--seconds", "60",
                             "--json", "--quiet"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)


def test_stream_cli_ctrl_c_stops_the_capture_and_still_reports():
    with Basestation(simulated_network(2)) as station:
        stream = stream_cli(station.path)
        try:  # however long the interpreter takes to start: interrupted once its capture is under way
            assert wait_until(lambda: station.stats["frames_sent"] > 64, timeout_s=60.0), "no capture"
            stream.send_signal(signal.SIGINT)
            out, err = stream.communicate(timeout=30)
        finally:
            if stream.poll() is None:
                stream.kill()
        assert stream.returncode == 130, err
        report = json.loads(out)
        assert report["frames_received"] == report["frames_expected"] > 20
        with Network.open(station.path) as net:  # the capture was stopped: the network answers discovery again
            assert [d.address for d in net.discover()] == [1, 2]


def test_stream_cli_reports_what_arrived_when_the_basestation_vanishes():
    with Basestation(simulated_network(2)) as station:
        stream = stream_cli(station.path)
        try:
            assert wait_until(lambda: station.stats["frames_sent"] > 64, timeout_s=60.0), "no capture"
            station.close()  # the emulator goes away under the host
            out, err = stream.communicate(timeout=30)
        finally:
            if stream.poll() is None:
                stream.kill()
    assert stream.returncode == 1
    assert err.strip().splitlines()[-1].startswith("orient2: error: serial link to")
    assert json.loads(out)["frames_received"] > 20  # the frames that did arrive are reported


def test_raw_samples_and_the_emulators_scripted_operator(station):
    """read_raw streams a firmware device's raw ADC counts (RawCapture/RawRead/RawSamples); SimOperator puts the
    emulated device on a face, and the counts say so through the device's true calibration."""
    with Basestation(simulated_network(1, motion=CLIP, seed=4)) as bs, Network.open(bs.path) as net:
        net.simulate_operator(1, "static", 2, -1, 1.0, seed=1)  # rest on the -Z face
        t_s, counts = net.read_raw(1, 0.5)
        truth = bs.net.devices[1].source.sensors.true_calibration()
    assert counts.shape == (128, 9) and counts.dtype == np.uint16 and len(t_s) == 128
    np.testing.assert_allclose(np.diff(t_s), 1 / 256, atol=2e-6)  # µs timestamps of the device's 256 Hz clock
    acc = truth.accel.to_units(counts[:, 3:6]).mean(axis=0)
    np.testing.assert_allclose(acc, [0.0, 0.0, 9.81], atol=0.25)  # -Z down: specific force = +g along Z
    gyro = truth.gyro.to_units(counts[:, 0:3]).mean(axis=0)
    assert np.degrees(np.abs(gyro)).max() < 1.0
    with Network.open(station.path) as net:  # replay devices: no sensors, nobody to move them
        with pytest.raises(LinkError, match="device 2 refused ConfigGet: cannot read sample_rate_hz"):
            net.read_raw(2, 0.5)
        with pytest.raises(LinkError, match="no firmware device 2"):
            net.simulate_operator(2, "static", 0, 1, 1.0)
        net.start([1, 2], 64.0)
        with pytest.raises(LinkError, match="stop the capture first"):
            net.read_raw(1, 0.5)
        net.stop()


def test_clock_sync_rejects_implausible_round_trips_and_latency_is_never_negative(station):
    from orient2_core.host.network import MAX_SYNC_RTT_S, _Capture

    capture = _Capture((1,), 64.0, 100.0)
    assert not capture.clock_sample(10.0, 10.0478, 0)  # a 47.8 ms round trip: not used
    assert not capture.clock_sample(10.0, 9.999, 0)  # negative: not used
    assert capture.clock_sync_rejected == 2 and capture.clock_sync_rtt_s == float("inf")
    assert capture.clock_sample(10.0, 10.0004, 1_000_000)
    assert capture.host_offset_s == pytest.approx(10.0002 - 1.0, abs=1e-9)  # midpoint − the capture clock
    assert not capture.clock_sample(20.0, 20.001, 11_000_000)  # longer than the best one: kept the best
    assert capture.clock_sync_rtt_s < MAX_SYNC_RTT_S
    with Network.open(station.path) as net:
        with pytest.raises(LinkError, match="refused StartCapture"):
            net.start(range(1, 6), rate_hz=5000.0)  # more than the TDMA frame holds: the basestation refuses
        net.start(range(1, 6), rate_hz=64.0)
        list(net.frames(seconds=1.0))
        stats = net.stop(read_status=False)
        capture = net._last
        latency_s = np.array(capture.out_minus_frame_s) - capture.host_offset_s
    assert len(latency_s) > 50 and latency_s.min() > 0
    assert 0 < stats.latency_ms["p50"] < 50 and 0 <= stats.clock_sync_rtt_ms < MAX_SYNC_RTT_S * 1e3
