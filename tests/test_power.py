"""Power as the paper measured it: the current model, the LiPo cell and its fuel gauge, persistence, brown-out,
sleep and remote wake over a real pty, what users see (devices, take journal)."""

from __future__ import annotations

import random
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.take import TakeWriter, read_take
from orient2_core.device import eeprom
from orient2_core.device import power as pw
from orient2_core.device.firmware import Device
from orient2_core.host.network import Network
from orient2_core.link import mac
from orient2_core.link import protocol as P
from orient2_core.link.basestation import Basestation, simulated_network
from orient2_core.link.radio import PhyConfig

ROOT = Path(__file__).resolve().parents[1]
PAPER_TDMA_MIN = 140.0


def _capture_duty(n: int = 21, rate_hz: float = 64.0) -> pw.RadioDuty:
    layout = mac.FrameLayout.build(rate_hz, n, PhyConfig(), mac.TdmaConfig())
    return pw.RadioDuty(*mac.tdma_radio_duty(layout))


# ------------------------------------------------------------------------------------------------------ model


def test_tdma_battery_life_on_the_120_mah_cell():
    """The paper's parameters and the datasheets' give 125 min (docs/power.md); the paper measured 140 min, which
    the model reaches within its tolerance at the top of the paper's own charge-pump efficiency range."""
    life = pw.battery_life_s("capture", pw.PowerParams(), _capture_duty()) / 60.0
    assert 123.0 <= life <= 128.0
    low = pw.battery_life_s("capture", pw.PowerParams(pump_efficiency=0.50), _capture_duty()) / 60.0
    high = pw.battery_life_s("capture", pw.PowerParams(pump_efficiency=0.60), _capture_duty()) / 60.0
    assert low < life < high and PAPER_TDMA_MIN - 10.0 <= high <= PAPER_TDMA_MIN + 10.0
    # the gyros' pump draws constant power: a 5 % longer life at 60 % than 55 % needs the 1/V current, not a
    # constant one, and the bug fixed must save what the paper says (9 mA) out of ~57
    fixed = pw.battery_life_s("capture", pw.PowerParams(silicon_bug=False), _capture_duty()) / 60.0
    assert 1.15 < fixed / life < 1.22


def test_modes_in_figure_4_order_and_gyros_dominate():
    duties = {"sleep": pw.RadioDuty(), "idle": pw.LISTENING, "capture": _capture_duty(),
              "raw": pw.RadioDuty(*mac.raw_radio_duty(256.0))}
    total = {m: pw.current_ma(m, 3.7, duty=duties[m]) for m in pw.MODES}
    assert total["sleep"] < total["capture"] < total["idle"] < total["raw"]
    parts = pw.subsystem_currents("capture", 3.7, duty=duties["capture"])
    assert parts["gyros"] == pytest.approx(3 * 6.0 * 5.0 / (0.55 * 3.7), rel=1e-9)  # 44.2 mA
    assert parts["gyros"] > 0.7 * total["capture"] and parts["silicon bug"] == pytest.approx(9.0)
    # sleep: gyros and sensors off; what is left is the bug (the processor idles) and the radio's polling
    sleep = pw.subsystem_currents("sleep", 3.7)
    assert sleep["gyros"] == 0.0 and sleep["radio"] < 0.1
    assert pw.current_ma("sleep", 3.7, pw.PowerParams(silicon_bug=False)) < 0.1


def test_radio_duty_from_the_mac_schedule_matches_the_simulated_radio():
    net = mac.TdmaNetwork([mac.ReplayDevice(np.array([[32767, 0, 0, 0]]), 1000.0) for _ in range(21)], seed=2)
    net.start_capture(64.0)
    net.run_until(0.5)

    def on_s() -> np.ndarray:
        for d in net.devices.values():
            d.radio._account()
        return np.array([d.radio.rx_time_s + d.radio.tx_time_s for d in net.devices.values()])

    before = on_s()
    net.run_until(2.5)
    measured = (on_s() - before) / 2.0
    model = _capture_duty()
    assert model.rx + model.tx == pytest.approx(0.107, abs=0.002)  # the radio bench's 10.7 %
    assert (model.rx, model.tx) == pytest.approx((pw.DEFAULT_CAPTURE_DUTY.rx, pw.DEFAULT_CAPTURE_DUTY.tx), abs=1e-9)
    # slot 0 is too close to the sync to sleep in between (it stays in RX and turns around, no wake-ups): less
    assert np.all(np.abs(measured[1:] - (model.rx + model.tx)) < 0.001) and measured[0] < model.rx + model.tx


def test_every_parameter_is_traced_in_docs():
    text = (ROOT / "docs" / "power.md").read_text()
    rows = {m.group(1): m.group(3).strip() for m in re.finditer(r"^\| `(\w+)` \| ([^|]+) \| ([^|]+) \|$", text, re.M)}
    for name in pw.PowerParams.__dataclass_fields__:
        assert name in rows, f"PowerParams.{name} has no row in docs/power.md"
        assert len(rows[name]) > 5, f"PowerParams.{name} has no source in docs/power.md"


def test_lipo_cell_browns_out_at_the_cutoff_and_stops_draining():
    state = pw.PowerState(charge=0.2, mode="capture", duty=_capture_duty())
    volts = [state.voltage_v]
    events = []
    while not state.browned_out:
        events += state.advance(10.0)
        volts.append(state.voltage_v)
    assert np.all(np.diff(volts) <= 0) and volts[0] > 3.5
    assert state.voltage_v == pytest.approx(state.params.cutoff_v, abs=1e-6)
    assert events == ["low", "brownout"]
    charge = state.charge
    assert state.advance(600.0) == [] and state.charge == charge and state.time_left_s() == 0.0


def test_fuel_gauge_over_a_two_hour_capture_through_the_mac():
    """A full cell captured (TDMA at 8 Hz: accelerated simulated time, about 20 s of wall) to its brown-out: the
    reading the device sends every minute says the time left within 5 % of the actual time to empty from the
    30-minute mark on, the brown-out arrives as its own event and the device is silent afterwards."""
    net = simulated_network(1, charge=1.0, seed=5)
    net.start_capture(8.0)
    events, t = [], 0.0
    while not any(e[1].kind == "brownout" for e in events) and t < 4 * 3600:
        t += 600.0
        for e in net.run_until(t):
            if isinstance(e, mac.Received) and isinstance(e.packet.payload, P.PowerEvent):
                events.append((e.time_s, e.packet.payload))
    kinds = [p.kind for _, p in events]
    assert kinds.count("brownout") == 1 and kinds.count("low") == 1
    empty_s = next(ts for ts, p in events if p.kind == "brownout")
    assert 120 * 60 < empty_s < 135 * 60  # a 2-hour session
    readings = [(ts, p.time_left_s) for ts, p in events if p.kind == "reading"]
    assert len(readings) >= 120
    late = [(ts, left) for ts, left in readings if ts >= 1800.0]
    errors = [abs(left - (empty_s - ts)) / (empty_s - ts) for ts, left in late]
    assert max(errors) < 0.05
    frames = [e for e in net.run_until(t + 5.0) if isinstance(e, mac.FrameReport)]
    assert frames and all(1 in f.missing for f in frames)


# ------------------------------------------------------------------------------------------------- firmware


def test_firmware_battery_persists_across_power_cycles_and_runs(tmp_path):
    path = tmp_path / "device007.eeprom"
    eeprom.save(eeprom.EepromImage(eeprom.DeviceConfig(device_id=7)), path)
    dev = Device(7, path, seed=1, charge=0.8)
    dev.set_power_mode("capture", 0.0, rx_duty=0.05, tx_duty=0.06)
    dev.advance_to(60.0)
    expected = 0.8 - pw.current_ma("capture", dev.battery_v, duty=pw.RadioDuty(0.05, 0.06)) * 60 / 3600 / 120
    assert dev.power.charge == pytest.approx(expected, rel=1e-4)
    charge = dev.power.charge
    dev.power_cycle(60.0)
    assert dev.power.charge == charge and dev.status()["charge"] == charge
    again = Device(7, path, seed=1, start_s=60.0)  # a new emulator run: the cell is where it was
    assert again.power.charge == pytest.approx(charge, abs=1e-12)
    assert Device(7, path, seed=1, charge=0.25).power.charge == 0.25
    with pytest.raises(Exception, match="charge must be in"):
        Device(7, path, seed=1, charge=1.5)


def test_sleeping_firmware_device_samples_nothing_and_wakes_with_gyro_startup():
    dev = Device(3, eeprom.EepromImage(eeprom.DeviceConfig(device_id=3)), seed=2)
    dev.factory_calibrate()
    dev.advance_to(1.0)
    samples = dev.status()["samples"]
    dev.sleep(1.0)
    charge = dev.power.charge
    dev.advance_to(3601.0)  # an hour asleep
    assert dev.status()["samples"] == samples and dev.asleep
    slept_ma = (charge - dev.power.charge) * 120.0
    assert slept_ma == pytest.approx(pw.current_ma("sleep", dev.battery_v), rel=1e-3)
    dev.wake(3601.0)
    assert dev.status()["starting_up"] and not dev.asleep
    dev.advance_to(3602.0)  # sampling again (the counter restarted at the boot)
    assert dev.status()["samples"] == 257 and dev.latest_output()[0] > 3601.9


def test_firmware_device_browns_out_and_stays_off_until_recharged():
    dev = Device(4, eeprom.EepromImage(eeprom.DeviceConfig(device_id=4)), seed=3, charge=0.026)
    dev.factory_calibrate()
    heard = []
    dev.set_power_listener(lambda kind, t: heard.append((kind, round(t, 3))))
    dev.advance_to(30.0)
    assert [k for k, _ in heard] == ["low", "brownout"] and dev.browned_out
    assert dev.battery_v == pytest.approx(3.3, abs=1e-6)
    n = dev.status()["samples"]
    dev.advance_to(40.0)
    assert dev.status()["samples"] == n and dev.sample_at(40.5) is None
    dev.recharge(1.0, 41.0)
    dev.advance_to(42.0)
    assert not dev.browned_out and dev.status()["samples"] > n


# ------------------------------------------------------------------------------------------------- protocol


def test_power_packets_round_trip_and_old_status_still_decodes():
    for payload in (P.Status(3700, -60, 200, 3), P.Status(3950, -61, 190, 0, 812, 5400, 7300),
                    P.Sleep(250), P.Wake(), P.PowerEvent("low", 3500, 95, 580.3),
                    P.PowerEvent("brownout", 3300, 25, 0.0), P.PowerEvent("reading", 3900, 700, 4321.5)):
        packet = P.Packet(payload, src=3, seq=9)
        assert P.decode(P.encode(packet)) == packet
    assert len(P.Status(3700, -60, 200).pack()) == 6


# --------------------------------------------------------------------------------------- over a real pty


def test_sleep_and_wake_over_the_radio_through_a_pty():
    """A sleeping device ignores discovery; a wake reaches it within one polling interval (measured)."""
    wor_ms = 200
    net = simulated_network(3, seed=4)
    with Basestation(net) as station, Network.open(station.path) as host:
        assert [d.address for d in host.discover()] == [1, 2, 3]
        rng = random.Random(1)
        latencies = []
        for _ in range(6):
            host.sleep([2], wor_interval_ms=wor_ms)
            assert [d.address for d in host.discover(100)] == [1, 3]
            time.sleep(rng.uniform(0.0, wor_ms / 1e3))
            latencies.append(host.wake([2])[2])
        assert [d.address for d in host.discover(100)] == [1, 2, 3]
        status = host.status(2)
        assert status.charge is not None and 0.99 < status.charge <= 1.0
    lat = np.array(latencies)
    # latency = where the wake falls in the polling cycle (uniform over one interval) + the round trip
    assert lat.max() <= wor_ms / 1e3 + 0.08
    assert lat.max() - lat.min() > 0.25 * wor_ms / 1e3  # it does depend on the poll phase
    print(f"wake latency over {len(lat)} wakes at {wor_ms} ms polling: mean {lat.mean() * 1e3:.0f} ms, "
          f"min {lat.min() * 1e3:.0f}, max {lat.max() * 1e3:.0f}")


def test_brownout_is_reported_as_an_event_through_a_pty():
    net = simulated_network(2, seed=6)
    supply = net.devices[2].source.supply
    supply.state.charge = pw.charge_at_voltage(3.3) + 0.0004  # a few seconds of capture left
    with Basestation(net) as station, Network.open(station.path) as host:
        host.start([1, 2])
        frames = []
        deadline = time.monotonic() + 20.0
        brownout = None
        while brownout is None and time.monotonic() < deadline:
            frames += list(host.frames(seconds=0.5))
            while not host.power_events.empty():
                event = host.power_events.get()
                if event.kind == "brownout":
                    brownout = event
        frames += list(host.frames(seconds=0.5))
        stats = host.stop(read_status=False)
    assert brownout is not None and brownout.address == 2 and brownout.battery_mv == 3300
    assert "battery empty" in brownout.describe()
    assert any(e["kind"] == "brownout" and e["address"] == 2 for e in stats.power_events)
    after = [f for f in frames if f.host_time_s > brownout.host_time_s + 0.1]
    assert after and all(f.missing == (2,) for f in after)  # device 1 goes on, device 2 is gone
    assert stats.loss_per_device[1] == 0.0


def test_devices_sleep_wake_commands_and_charge_option(tmp_path):
    cli = [sys.executable, "-m", "orient2_core.cli"]
    emulator = subprocess.Popen([*cli, "basestation", "--simulate", "2", "--charge", "0.3,2=0.6", "--eeprom-dir",
                                 str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=ROOT)
    try:
        port = emulator.stdout.readline().strip()
        out = subprocess.run([*cli, "devices", "--port", port], capture_output=True, text=True, timeout=60,
                             cwd=ROOT, check=True).stdout
        lines = [ln for ln in out.splitlines() if re.match(r"\s+[12]\s", ln)]
        assert len(lines) == 2 and " 30% " in lines[0] and " 60% " in lines[1], out
        left = r"(\d+ min|\d+h\d\d)"
        assert all(re.search(left + r"\s+" + left, ln) for ln in lines), out  # time left idle, in a capture
        assert "1h11" in lines[1]  # 60 % of 120 mAh in a capture (~57 mA, rising as the cell sags)
        out = subprocess.run([*cli, "sleep", "--port", port, "--devices", "2", "--wor-ms", "300"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT, check=True).stdout
        assert "asleep: devices 2" in out
        out = subprocess.run([*cli, "wake", "--port", port, "--devices", "2"], capture_output=True, text=True,
                             timeout=60, cwd=ROOT, check=True).stdout
        ms = int(re.search(r"device 2: awake after (\d+) ms", out).group(1))
        # its polling interval plus a round trip through two processes, which a loaded machine stretches (the
        # interval itself is checked on the in-process pty above): a bound that catches a missed wake only
        assert 0 < ms <= 300 + 1000
    finally:
        emulator.terminate()
        emulator.wait(timeout=20)
    state = (tmp_path / "device001.battery.json").read_text()
    assert 0.29 < float(re.search(r'"charge": ([0-9.]+)', state).group(1)) < 0.3  # kept for the next run


def test_take_journal_keeps_battery_reports(tmp_path):
    path = tmp_path / "t.o2take"
    with TakeWriter(path, [1, 2], rate_hz=64.0) as w:
        w.add_battery(2, "reading", 3900, 0.7, 4300.5, 12.5)
        w.add_battery(2, "low", 3500, 0.09, 590.0, 80.0)
    take = read_take(path)
    assert [b["kind"] for b in take.battery] == ["reading", "low"]
    assert take.battery[0] == {"device": 2, "kind": "reading", "battery_mv": 3900, "charge": 0.7,
                               "time_left_s": 4300.5, "host_time_s": 12.5}


def test_addon_device_list_and_record_warn_when_a_battery_will_not_last(tmp_path, capfd):
    """The add-on (real bpy wheel) reads the devices' fuel gauge at connect and warns before Record when a device's
    capture time left is under the planned take."""
    bpy = pytest.importorskip("bpy")
    import blender_addon
    from blender_addon import live

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    net = simulated_network(3, seed=7)
    net.devices[3].source.supply.state.charge = 0.2  # about 20 minutes of capture
    try:
        with Basestation(net) as station:
            settings = bpy.context.scene.orient2
            bpy.ops.orient2.import_bvh(filepath=str(ROOT / "examples" / "data" / "cmu_02_01.bvh"), scale=0.01,
                                       with_motion=False)
            settings.source, settings.url, settings.take_dir = "URL", station.path, str(tmp_path)
            assert bpy.ops.orient2.connect() == {"FINISHED"}
            session = live.current()
            session.wait_connected()  # Connect returns at once; the timer finishes the connection
            left = {d.address: session.net.capture_left_s(d.address, session.statuses[d.address])
                    for d in session.devices}
            assert left[1] > 100 * 60 and 15 * 60 < left[3] < 30 * 60
            capfd.readouterr()
            assert bpy.ops.orient2.record(planned_s=3600.0) == {"FINISHED"}  # warned, still recording
            err = capfd.readouterr()
            assert re.search(r"will not last the planned 60 min take: device 3 \(\d+ min left\)", err.out + err.err)
            assert "device 1" not in (err.out + err.err).split("take:")[-1]
            assert session.recording
            bpy.ops.orient2.record()
            bpy.ops.orient2.disconnect()
    finally:
        blender_addon.unregister()


def test_record_says_a_low_battery_in_one_line_and_journals_it(tmp_path):
    from orient2_core.body.mapping import suggest_mapping
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.host.capture import Capture, record

    skeleton = read_bvh(ROOT / "examples" / "data" / "cmu_02_01.bvh").skeleton
    net = simulated_network(3, seed=8)
    # device 2 crosses 10 % about 2 s in (idle listening, ~66 mA): during the stance window
    net.devices[2].source.supply.state.charge = 0.10 + 2.0 * 66.0 / (120.0 * 3600.0)
    lines: list[str] = []
    with Basestation(net) as station, Network.open(station.path) as host:
        mapping = suggest_mapping(skeleton, [1, 2, 3])
        capture = Capture(sorted(mapping.device_ids), 64.0, skeleton=skeleton, mapping=mapping)
        try:
            summary = record(host, capture, tmp_path / "t.o2take", stance_s=3.0, seconds=1.0, say=lines.append)
        finally:
            capture.close()
    low = [ln for ln in lines if "battery low" in ln]
    assert len(low) == 1 and low[0].startswith("device 2: battery low, 10% (") and "min left" in low[0]
    take = read_take(summary.path)
    assert [(b["device"], b["kind"]) for b in take.battery] == [(2, "low")]
    assert 0.099 < take.battery[0]["charge"] <= 0.1


def test_idle_brownout_is_broadcast_then_the_device_is_gone():
    net = simulated_network(2, seed=9)
    supply = net.devices[1].source.supply
    supply.state.charge = pw.charge_at_voltage(3.3) + 3.0 * 66.0 / (120.0 * 3600.0)  # ~3 s of idle listening
    station = Basestation(net, paced=False)  # the basestation's idle loop advances the devices' clocks
    try:
        events = []
        for _ in range(200):  # ~5 simulated seconds, idle
            station._timers()
            events += [e for e in net.run_until(net.now + 0.025) if isinstance(e, mac.Received)]
        kinds = [(e.packet.src, e.packet.payload.kind) for e in events if isinstance(e.packet.payload, P.PowerEvent)]
        assert kinds == [(1, "low"), (1, "brownout")]
        assert net.devices[1].mode == "off" and net.devices[2].mode == "idle"
        net.discover(100)
        heard = [e.packet.src for e in net.run_until(net.now + 0.3) if isinstance(e.packet.payload, P.Announce)]
        assert heard == [2]
    finally:
        station.close()


def test_record_warns_before_a_take_a_battery_will_not_last():
    from orient2_core.cli import _warn_short_batteries

    net = simulated_network(3, seed=10, charge={0: 1.0, 2: 0.05})
    lines: list[str] = []
    with Basestation(net) as station, Network.open(station.path) as host:
        _warn_short_batteries(host, [1, 2, 3], 601.0, lines.append)  # `orient2 record --stance 1 --seconds 600`
    assert len(lines) == 1 and lines[0].startswith("device 2: battery will not last the planned 10.0 min take (")
