"""The firmware loop: output rate and timestamps, TDMA alignment, clock drift, start-up, EEPROM persistence."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from orient2_core.device import eeprom, firmware
from orient2_core.device.eeprom import EepromImage, EepromWarning
from orient2_core.device.firmware import Device
from orient2_core.device.motion import MotionTrack, servo_pitch_track
from orient2_core.device.sensors import GYRO_STARTUP_S
from orient2_core.errors import DeviceError
from orient2_core.model import quat


def _calibrated(seed: int = 1, motion=None, **kw) -> Device:
    d = Device(seed, EepromImage(), motion, seed=seed, **kw)
    d.factory_calibrate()
    return d


@pytest.mark.parametrize("divisor", [1, 4, 8])
def test_outputs_at_sample_rate_over_divisor(divisor: int) -> None:
    d = _calibrated()
    d.set_config(output_divisor=divisor)
    for k in range(1, 41):
        d.advance_to(k * 0.05)
    t = np.array([o[0] for o in d.outputs()])
    np.testing.assert_allclose(np.diff(t), divisor / 256.0, atol=1e-9)
    # first output is the first on-grid sample after the gyros' 35 ms turn-on
    assert GYRO_STARTUP_S <= t[0] < GYRO_STARTUP_S + divisor / 256.0
    assert len(t) == pytest.approx((2.0 - t[0]) * 256 / divisor + 1, abs=1)
    assert d.outputs() == []


def test_static_device_reports_its_true_orientation() -> None:
    q_true = quat.from_euler([40.0, 10.0, -5.0], "ZYX")
    d = _calibrated(3, MotionTrack.static(q_true))
    d.advance_to(3.0)
    _, qi = d.latest_output()
    assert qi.dtype == np.int16 and qi.shape == (4,)
    assert np.degrees(quat.angle_between(quat.decode_int16(qi), q_true)) < 1.5


def test_chunking_does_not_change_the_outputs() -> None:
    a, b = _calibrated(5, servo_pitch_track(3.0)), _calibrated(5, servo_pitch_track(3.0))
    a.advance_to(3.0)
    for t in np.sort(np.random.default_rng(0).uniform(0, 3.0, 57)):
        b.advance_to(t)
    b.advance_to(3.0)
    oa, ob = a.outputs(), b.outputs()
    assert len(oa) == len(ob) > 150
    for (ta, qa), (tb, qb) in zip(oa, ob, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(qa, qb)


def test_changes_mid_chunk_act_from_the_next_tick_as_if_run_tick_by_tick() -> None:
    # the device computes ticks ahead in chunks; a re-phase, a config change or a new calibration in the middle
    # of a chunk rolls the sensors and filter back, so raw counts and outputs equal a device stepped tick by tick
    def run(step_s: float) -> tuple[list, object]:
        d = _calibrated(6, servo_pitch_track(2.0))
        d.capture_raw(True)
        t = 0.0
        for until, change in ((0.61, lambda: d.align_to(0.6137)), (1.0, lambda: d.set_config(output_divisor=2)),
                              (1.3, lambda: d.write_calibration(d.sensors.nominal_calibration())), (2.0, None)):
            while t + step_s < until:
                t += step_s
                d.advance_to(t)
            d.advance_to(until)
            t = until
            if change is not None:
                change()
        return d.outputs(), d.raw_samples()

    (oa, ra), (ob, rb) = run(1.0), run(1 / 256.0)
    assert len(oa) == len(ob) > 150
    for (ta, qa), (tb, qb) in zip(oa, ob, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(ra.t_s, rb.t_s)
    for k in ("gyro", "accel", "mag"):
        np.testing.assert_array_equal(getattr(ra, k), getattr(rb, k))


def test_sample_at_gives_the_sample_taken_at_the_instant() -> None:
    d = _calibrated(7, servo_pitch_track(2.0))
    d.advance_to(1.0)
    twin = _calibrated(7, servo_pitch_track(2.0))
    twin.set_config(output_divisor=1)  # every tick an output: the reference for each tick's estimate
    twin.advance_to(1.5)
    ref = dict((t, q) for t, q in twin.outputs())
    # a tick (not on the 64 Hz output grid) within the tolerance: that very sample, no re-phase
    tick = 1.0 + 3 / 256.0
    t, q = d.sample_at(tick + 10e-6, tolerance_s=20e-6)
    assert t == pytest.approx(tick, abs=1e-12) and d.now_s == pytest.approx(tick, abs=1e-12)
    np.testing.assert_array_equal(q, ref[min(ref, key=lambda k: abs(k - tick))])
    # no tick that close: the sample clock is re-phased onto the instant, and the output grid with it
    t, _ = d.sample_at(1.1003, tolerance_s=20e-6)
    assert t == pytest.approx(1.1003, abs=1e-12)
    d.outputs()
    d.advance_to(1.2)
    np.testing.assert_allclose([o[0] for o in d.outputs()], 1.1003 + np.arange(1, 7) * 4 / 256.0, atol=1e-9)


def test_align_to_puts_a_sample_and_output_on_the_frame_start() -> None:
    d = _calibrated(clock_ppm=80.0)
    d.advance_to(1.0)
    d.outputs()
    frame = 1.0 + 0.0037  # off the old sample grid
    d.align_to(frame)
    d.advance_to(1.5)
    t = np.array([o[0] for o in d.outputs()])
    assert t[0] == pytest.approx(float(d.clock.local(frame)), abs=1e-12)
    np.testing.assert_allclose(np.diff(t), 4 / 256.0, atol=1e-9)


def test_clock_drift_shows_in_sample_count_and_timestamps() -> None:
    fast = _calibrated(clock_ppm=500.0)
    fast.set_config(output_divisor=1)
    fast.advance_to(20.0)
    t = np.array([o[0] for o in fast.outputs()])
    assert fast.status()["samples"] == int(np.floor(20.0 * 1.0005 * 256)) + 1
    assert t[-1] == pytest.approx(20.0 * 1.0005, abs=1 / 256)
    with pytest.raises(DeviceError):
        fast.advance_to(10.0)


def test_eeprom_file_defaults_persistence_and_power_cycle(tmp_path: Path) -> None:
    path = tmp_path / "dev9.eeprom"
    with pytest.warns(EepromWarning):
        d = Device(9, path, seed=9)
    assert d.status()["eeprom_defaulted"] and path.stat().st_size == 1024
    assert d.config.device_id == 9
    d.set_config(radio_slot=5, gyro_range_dps=600)
    cal = d.sensors.true_calibration()
    d.write_calibration(cal)
    with pytest.raises(DeviceError):
        d.set_config(output_divisor=5)
    img = eeprom.load(path)
    assert img.config.radio_slot == 5 and img.config.gyro_range_dps == 600 and img.calibrated
    np.testing.assert_allclose(img.calibration.gyro.scale, cal.gyro.scale, rtol=1e-6)
    # another tool rewrites the EEPROM; a power cycle picks it up and restarts the gyros
    d.advance_to(2.0)
    eeprom.save(EepromImage(img.config.replace(output_divisor=2), img.calibration, True), path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d.power_cycle()
    assert d.config.output_divisor == 2 and d.latest_output() is None
    d.advance_to(2.0 + GYRO_STARTUP_S - 0.005)
    assert d.latest_output() is None and d.status()["starting_up"]
    d.advance_to(2.5)
    assert d.latest_output()[0] >= 2.0 + GYRO_STARTUP_S
    assert 3.4 < d.battery_v <= 4.15


def test_raw_capture() -> None:
    d = _calibrated(2)
    with pytest.raises(DeviceError):
        d.raw_samples()
    d.capture_raw(True)
    d.advance_to(1.0)
    raw = d.raw_samples()
    assert raw.gyro.shape == (257, 3) and raw.gyro.dtype == np.uint16
    acc = d.calibration.accel.to_units(raw.accel).mean(0)
    assert np.linalg.norm(acc) == pytest.approx(9.80665, rel=3e-3)
    assert d.raw_samples().gyro.shape == (0, 3)


def test_link_layer_adapters() -> None:
    d = _calibrated(4)
    assert d.config_get("rate_hz") == 64.0
    d.config_set("rate_hz", 32)
    assert d.config.output_divisor == 8
    d.config_set("radio_slot", 3)
    assert d.config_get("radio_slot") == 3
    for bad in (lambda: d.config_get("colour"), lambda: d.config_set("rate_hz", 100),
                lambda: d.config_set("gyro_range_dps", 500), lambda: d.config_set("radio_slot", "three")):
        with pytest.raises(DeviceError):
            bad()
    assert d.config.radio_slot == 3 and d.config.output_divisor == 8  # a refused change changes nothing
    assert 3400 <= d.battery_mv <= 4150 and d.serial == 4


def test_range_change_keeps_the_calibration_valid() -> None:
    q_true = quat.from_euler([-70.0, 20.0, 30.0], "ZYX")
    d = _calibrated(6, MotionTrack.static(q_true))
    d.set_config(gyro_range_dps=1200, accel_range_g=6.0)
    np.testing.assert_allclose(d.calibration.gyro.scale, d.sensors.true_calibration().gyro.scale, rtol=1e-9)
    np.testing.assert_allclose(d.calibration.accel.scale, d.sensors.true_calibration().accel.scale, rtol=1e-9)
    d.advance_to(3.0)
    assert np.degrees(quat.angle_between(quat.decode_int16(d.latest_output()[1]), q_true)) < 2.0
    fresh = Device(6, EepromImage(), MotionTrack.static(q_true), seed=6)
    fresh.advance_to(3.0)  # datasheet calibration only: far off
    assert np.degrees(quat.angle_between(quat.decode_int16(fresh.latest_output()[1]), q_true)) > 5.0
    fresh.factory_calibrate()
    fresh.power_cycle()
    fresh.advance_to(6.0)
    assert np.degrees(quat.angle_between(quat.decode_int16(fresh.latest_output()[1]), q_true)) < 2.0


def test_corrupt_eeprom_is_kept_aside_and_reformatted(tmp_path: Path) -> None:
    path = tmp_path / "dev3.eeprom"
    path.write_bytes(b"\x00" * 1024)
    with pytest.warns(EepromWarning, match="CRC"):
        d = Device(3, path, seed=3)
    assert d.status()["eeprom_defaulted"]
    assert (tmp_path / "dev3.eeprom.corrupt").read_bytes() == b"\x00" * 1024
    assert eeprom.load(path).config.device_id == 3


@pytest.mark.parametrize("bias_walk", [0.0, 0.02])
def test_chunk_sizes_and_rollbacks_on_a_drifting_frame_grid_do_not_change_a_sample(monkeypatch,
                                                                                   bias_walk: float) -> None:
    # the TDMA pattern: a sample per 64 Hz frame on a clock 40 ppm off, the sample clock re-phased whenever it drifted
    # 20 µs off the sync; the chunks computed ahead (sized to the expected phase, rolled back at each re-phase: the
    # sensors resumed from what the chunk kept, or, with a gyro bias random walk, sampled again) must give exactly
    # what one tick at a time gives
    def run() -> tuple[list, list, object]:
        d = _calibrated(8, servo_pitch_track(4.5))
        if bias_walk:
            d.sensors.gyro.with_bias_drift(np.radians(bias_walk), seed=3)
        d.capture_raw(True)
        taken = [d.sample_at(k / 64.0 * (1.0 + 40e-6) + (k % 5) * 0.7e-6, 20e-6) for k in range(1, 260)]
        return taken, d.outputs(), d.raw_samples()

    (sa, oa, ra) = run()
    monkeypatch.setattr(firmware, "CHUNK", 1)
    monkeypatch.setattr(firmware, "MAX_CHUNK", 1)
    (sb, ob, rb) = run()
    times = np.array([s[0] for s in sa if s is not None])
    grid = np.round(np.mod((times - times[0]) * 256.0, 1.0), 6)
    assert len(np.unique(np.minimum(grid, 1.0 - grid))) > 3  # re-phased several times
    assert len(sa) == len(sb) and len(oa) == len(ob) > 200
    for x, y in zip(sa + oa, sb + ob, strict=True):
        assert (x is None) == (y is None)
        if x is not None:
            assert x[0] == y[0]
            np.testing.assert_array_equal(x[1], y[1])
    for k in ("t_s", "gyro", "accel", "mag"):
        np.testing.assert_array_equal(getattr(ra, k), getattr(rb, k))


def test_a_fast_clock_re_phases_without_a_second_sample_right_after_the_first() -> None:
    # the device's clock runs 40 ppm fast against the 64 Hz frame grid, so its ticks drift early and pass the 20 µs
    # tolerance about every 0.5 s. The nearest tick, just before the frame, is kept as the frame's sample and the
    # grid moves by one longer period. A tick inserted on the frame instead would come 20 µs after the last, and the
    # filter, at its fixed period, would integrate it as 3.9 ms of rotation (a degree at a dance's wrist speeds)
    d = _calibrated(8, servo_pitch_track(4.5))
    d.capture_raw(True)
    frames = np.arange(1, 280) / 64.0 * (1.0 + 40e-6)
    taken = [d.sample_at(t, 20e-6) for t in frames]
    spacing = np.diff(d.raw_samples().t_s)
    assert spacing.min() > 0.999 / 256.0 and np.sum(spacing > 1.001 / 256.0) >= 5  # re-phased, each a long period
    late = [t - s[0] for t, s in zip(frames, taken, strict=True) if s is not None]  # device clock = true time here
    assert 0.0 <= max(late) <= 40e-6  # each frame's sample at most twice the tolerance before it, never after
