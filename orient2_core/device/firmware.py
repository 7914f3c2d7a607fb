"""The device firmware loop, simulated: sample the sensors at 256 Hz on the device's own drifting clock, run the
orientation filter on every sample, emit 16-bit quaternions at the output rate; configuration and calibration
persisted in the EEPROM image.

Owns :class:`Device`. Every method takes *true (simulation) time*; the device converts it to its own
:class:`~orient2_core.device.clock.Clock`, and its sample ticks and output timestamps are on that clock (the
timestamps travel with the data, as on the real device). It is a ``link.mac.LinkDevice``: the MAC drives it on the
TDMA frame (:meth:`Device.sample_at`), answers the link's configuration keys (:meth:`Device.config_get`, the
:class:`~orient2_core.device.eeprom.DeviceConfig` field names plus ``rate_hz`` = the output rate) and hands it the
host's calibration and raw captures. When the link layer models the clocks itself (the MAC does), leave
``clock_ppm`` at 0 so the device's clock is the time it is given.

A device whose EEPROM holds no calibration uses the datasheet one, whose uncorrected null offsets make its
orientation useless: emulated devices are factory-calibrated (:meth:`Device.factory_calibrate`) or calibrated
by the procedure (``host.calibration``).
Power (:mod:`~orient2_core.device.power`): the cell drains through :attr:`Device.supply` as simulated time
passes, at the mode the link layer sets; a device can sleep and be woken, and browns out at the cut-off voltage
(then it stops sampling and answering until recharged). The charge persists beside an EEPROM file.

The loop computes sample ticks a chunk at a time ahead of the clock (motion, sensors and filter vectorised over
the chunk) and hands them out as time reaches them; anything that changes what the next ticks would be first rolls
the sensors and filter back to the last tick reached, so outputs and raw counts are exactly those of a device
stepped tick by tick. A chunk reaches as far as the sample clock is expected to keep its phase (as long as the last
phase lasted, a quarter more; or half as long again as the present one has), from ``CHUNK`` to ``MAX_CHUNK`` ticks:
on the TDMA link the clock is re-phased whenever the drift moved it off the sync, and a call costs about the same
for few ticks or many, so the chunk size only sets the speed, never a value.
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from orient2_core.device import eeprom
from orient2_core.device.clock import Clock
from orient2_core.device.eeprom import DeviceConfig, EepromImage
from orient2_core.device.filter import FilterParams, OrientationFilter
from orient2_core.device.motion import MotionTrack, SensorSignals
from orient2_core.device.power import PowerParams, PowerState, PowerSupply, SupplyMixin
from orient2_core.device.sensors import GYRO_STARTUP_S, SensorBoard
from orient2_core.errors import DeviceError
from orient2_core.model import quat
from orient2_core.model.calibration import DeviceCalibration, RawBlock

__all__ = ["OUTPUT_QUEUE", "Device", "MotionSource", "filter_params"]

OUTPUT_QUEUE = 4096
#: Sample ticks computed ahead at a time, at least and at most (motion, sensors and filter vectorised over them: a
#: chunk of 64 costs little more than one tick).
CHUNK = 64
MAX_CHUNK = 1024


class MotionSource(Protocol):
    def evaluate(self, t_s: NDArray[np.float64]) -> SensorSignals: ...


@dataclass(eq=False)
class _Chunk:
    """Sample ticks computed ahead: counter of the first, device-clock times, time since power-on, true signals,
    the sensors' and filter's state before the first tick (:func:`_snapshot`), raw counts and int16 outputs;
    ``done`` ticks reached, ``raw_from`` the first reached tick not yet in the raw capture. ``times`` (the
    device-clock times as floats), ``valid`` (past the gyros' turn-on) and ``emit`` (an output: valid and on the
    output divisor's grid) are per tick, as Python lists: the ticks are handed out a few at a time."""

    first: int
    local: NDArray[np.float64]
    since_power_on_s: NDArray[np.float64]
    signals: tuple[Any, Any, Any]
    state: Any
    raw: tuple[Any, Any, Any] = ()
    q_int16: NDArray[np.int16] = field(default_factory=lambda: np.zeros((0, 4), np.int16))
    #: the sensors' analogue filter outputs over the chunk (``SensorBoard.lowpassed``), for :meth:`Device._settle`
    lowpassed: tuple[Any, Any, Any] | None = None
    done: int = 0
    raw_from: int = 0
    times: list[float] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    emit: list[bool] = field(default_factory=list)


def _snapshot(sensors: SensorBoard, filt: OrientationFilter) -> tuple[Any, ...]:
    """The state the sensors and the filter carry from one tick to the next, to go back to (:func:`_restore`):
    each sensor model's attributes (the sampling code replaces its state arrays, never writes into them) and
    noise-stream positions, and the filter's state vector."""
    models = (sensors.gyro, sensors.accel, sensors.mag)
    streams = tuple(r.bit_generator.state for r in sensors.rngs)
    walk = sensors.gyro.walk_rng
    return (tuple(vars(m).copy() for m in models), streams,
            None if walk is None else walk.bit_generator.state, filt.snapshot())


def _restore(sensors: SensorBoard, filt: OrientationFilter, state: tuple[Any, ...]) -> None:
    """Put the sensors and the filter back to a :func:`_snapshot` (in place)."""
    attrs, streams, walk, filter_state = state
    for m, a in zip((sensors.gyro, sensors.accel, sensors.mag), attrs, strict=True):
        vars(m).update(a)
    for r, st in zip(sensors.rngs, streams, strict=True):
        r.bit_generator.state = st
    if walk is not None and sensors.gyro.walk_rng is not None:
        sensors.gyro.walk_rng.bit_generator.state = walk
    filt.restore(filter_state)


def filter_params(config: DeviceConfig) -> FilterParams:
    """The filter the configuration asks for: the paper's (gain k, |a| ≈ 1 g gate) or ours with gain k and the
    selected gyro range (so it detects a saturated gyro and recovers)."""
    if config.filter_preset == "paper":
        return FilterParams.paper(gain_k=config.filter_gain_k, acc_tol_g=config.acc_tol_g)
    return FilterParams(gain_k=config.filter_gain_k, gyro_range_rad_s=float(np.radians(config.gyro_range_dps)))


class Device(SupplyMixin):
    """One simulated Orient-2 device (see the module docstring for the interface)."""

    def __init__(self, device_id: int, eeprom_source: str | os.PathLike[str] | EepromImage,
                 motion: MotionSource | None = None, seed: int | None = None, *, clock_ppm: float = 0.0,
                 clock_offset_s: float = 0.0, temperature_c: float = 25.0, start_s: float = 0.0,
                 charge: float | None = None, power_params: PowerParams | None = None) -> None:
        self.device_id = int(device_id)
        self._path = None if isinstance(eeprom_source, EepromImage) else Path(eeprom_source)
        self._image = eeprom_source if isinstance(eeprom_source, EepromImage) else None
        self.seed = seed
        self.clock = Clock(clock_ppm, clock_offset_s)
        self._chunk: _Chunk | None = None
        self._ranges: tuple[int, float] | None = None
        self.temperature_c = temperature_c
        self.motion: MotionSource = motion if motion is not None else MotionTrack.static()
        self._outputs: deque[tuple[float, NDArray[np.int16]]] = deque(maxlen=OUTPUT_QUEUE)
        self._raw: list[RawBlock] | None = None
        self._power_params = power_params or PowerParams()
        path = None if self._path is None else self._path.with_name(self._path.name + ".battery.json")
        self.supply = PowerSupply(self._power_params, charge=charge, path=path, start_s=start_s,
                                  label=f"device {self.device_id}")
        self._asleep = False
        self.now_s = float(start_s)
        self._power_on_s = self.now_s
        self._dropped = self._samples = self._counter = 0
        self._phase_local = 0.0
        self._phase_ticks = 0  # how many ticks the last phase of the sample clock lasted (sizes the chunks)
        self._last_sample: tuple[float, NDArray[np.int16]] | None = None
        self.power_cycle(start_s)

    # --- configuration ------------------------------------------------------------------------------------------
    def _load_image(self) -> EepromImage:
        if self._path is None:
            assert self._image is not None
            return self._image
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", eeprom.EepromWarning)
            image = eeprom.load(self._path, DeviceConfig(device_id=self.device_id))
        for w in caught:
            warnings.warn(f"device {self.device_id}: {w.message}", eeprom.EepromWarning, stacklevel=3)
        if image.defaulted:
            if self._path.exists():  # keep the unreadable image for inspection before formatting over it
                self._path.replace(self._path.with_name(self._path.name + ".corrupt"))
            eeprom.save(image, self._path)  # the device formats its EEPROM, as firmware would
        return image

    def _persist(self) -> None:
        if self._path is not None:
            eeprom.save(self._image, self._path)

    def _apply(self) -> None:
        cfg = self._image.config
        if hasattr(self, "supply"):  # the sampling the current model follows: the configured rate and set/reset
            self.supply.state.params = self._power_params.replace(sample_rate_hz=float(cfg.sample_rate_hz),
                                                           mag_set_reset=bool(cfg.mag_set_reset))
        ranges = (cfg.gyro_range_dps, cfg.accel_range_g)
        if self._ranges != ranges:
            self.sensors = SensorBoard.create(self.seed, *ranges)
            self._ranges = ranges
        self.filter = OrientationFilter(cfg.sample_rate_hz, filter_params(cfg))

    @property
    def config(self) -> DeviceConfig:
        return self._image.config

    def set_config(self, **fields: Any) -> DeviceConfig:
        """Change configuration fields (validated), persist them and apply them; the filter restarts.

        A new gyro or accelerometer range rescales that sensor's stored calibration by the ratio of the ranges
        (the conditioning gain changes by exactly that; offsets in counts stay).
        """
        old = self._image.config
        new = old.replace(**fields)
        self._settle()
        cal = self._image.calibration
        gyro_ratio = new.gyro_range_dps / old.gyro_range_dps
        accel_ratio = new.accel_range_g / old.accel_range_g
        cal = DeviceCalibration(replace(cal.gyro, scale=cal.gyro.scale * gyro_ratio),
                                replace(cal.accel, scale=cal.accel.scale * accel_ratio), cal.mag)
        self._image = EepromImage(new, cal, self._image.calibrated)
        self._persist()
        self._apply()
        if new.sample_rate_hz != old.sample_rate_hz:  # a new tick grid from the next tick on
            self._set_phase(self.now_s + 1.0 / new.sample_rate_hz)
        return new

    @property
    def calibration(self) -> DeviceCalibration:
        return self._image.calibration

    def write_calibration(self, calibration: DeviceCalibration) -> None:
        """Store a measured calibration in the EEPROM and use it from the next sample on."""
        if not isinstance(calibration, DeviceCalibration):
            raise DeviceError(f"expected a DeviceCalibration, got {type(calibration).__name__}")
        self._settle()
        self._image = EepromImage(self._image.config, calibration, calibrated=True)
        self._persist()

    def modify_sensors(self, change: Callable[[SensorBoard], None]) -> None:
        """Change the simulated sensors (tests, emulators: e.g. inject errors with
        ``sensor_calibration.miscalibrate``): ``change(sensors)`` takes effect from the next tick on."""
        self._settle()
        change(self.sensors)

    def factory_calibrate(self) -> None:
        """Store this device's perfect calibration, as if it had left the factory calibrated (emulators, tests)."""
        self.write_calibration(self.sensors.true_calibration())

    def set_motion(self, motion: MotionSource) -> None:
        self._settle()
        self.motion = motion

    @property
    def temperature_c(self) -> float:
        return self._temperature_c

    @temperature_c.setter
    def temperature_c(self, value: float) -> None:
        self._settle()
        self._temperature_c = float(value)

    # --- power --------------------------------------------------------------------------------------------------
    def power_cycle(self, t_s: float | None = None) -> None:
        """Power off and on at ``t_s`` (default: now): EEPROM reloaded, filter and queues reset, gyro start-up."""
        now = self.now_s if t_s is None else float(t_s)
        if hasattr(self, "now_s"):
            self.power_to(now)
        self._settle()
        self._asleep = False
        self._image = self._load_image()
        self._apply()
        self.sensors.reset()
        self.now_s = now
        self._power_on_s = now
        self._set_phase(now)
        self._outputs.clear()
        self._dropped = 0
        self._samples = 0
        self.save_power()

    @property
    def battery_v(self) -> float:
        """Cell voltage under load, from the LiPo discharge curve at the present charge."""
        return self.power.voltage_v

    # --- the cell (power.PowerSupply: drained with time, persisted beside the EEPROM) ---------------------------
    @property
    def power(self) -> PowerState:
        return self.supply.state

    def save_power(self) -> None:
        """Write the cell's state beside the EEPROM file (nothing for an in-memory EEPROM)."""
        self.supply.save()

    def recharge(self, charge: float = 1.0, t_s: float | None = None) -> None:
        """Put the device on the charger: the cell is at ``charge``, the device boots (tests, demos)."""
        self.supply.load(charge)
        self.power_cycle(t_s)

    def set_power_mode(self, mode: str, t_s: float | None = None, *, rx_duty: float | None = None,
                       tx_duty: float | None = None) -> None:
        """The link layer says what the radio does from ``t_s`` on (``"idle"``, ``"capture"`` with the TDMA duties
        of its layout, ``"raw"`` with the share of time spent sending raw blocks)."""
        self.supply.set_mode(mode, self.now_s if t_s is None else t_s, rx_duty, tx_duty)

    def sleep(self, t_s: float | None = None) -> None:
        """Remote sleep: gyros, pump and sensors off, the radio polling for a wake (no sample is taken)."""
        t = self.now_s if t_s is None else float(t_s)
        self._run(max(t, self.now_s), inclusive=True)
        self._asleep = True
        self.set_power_mode("sleep", t)

    def wake(self, t_s: float | None = None) -> None:
        """Remote wake: the device boots into idle (gyro start-up included)."""
        t = self.now_s if t_s is None else float(t_s)
        self.supply.set_mode("idle", t)
        self.power_cycle(t)

    @property
    def asleep(self) -> bool:
        return self._asleep

    def status(self) -> dict[str, Any]:
        self._settle()  # the filter's state at now, not at the end of the chunk computed ahead
        return {
            "device_id": self.device_id,
            "time_s": self.now_s,
            "local_time_s": float(self.clock.local(self.now_s)),
            "battery_v": self.battery_v,
            "charge": self.power.charge,
            "power_mode": self.power.mode,
            "asleep": self._asleep,
            "browned_out": self.power.browned_out,
            "temperature_c": self.temperature_c,
            "calibrated": self._image.calibrated,
            "eeprom_defaulted": self._image.defaulted,
            "samples": self._samples,
            "outputs_pending": len(self._outputs),
            "outputs_dropped": self._dropped,
            "at_rest": self.filter.at_rest,
            "starting_up": self.now_s - self._power_on_s < GYRO_STARTUP_S,
        }

    # --- the loop -----------------------------------------------------------------------------------------------
    def advance_to(self, t_s: float) -> None:
        """Run every sample tick up to and including simulation time ``t_s``."""
        self._run(float(t_s), inclusive=True)

    def align_to(self, frame_start_s: float) -> None:
        """Re-phase the sample clock so a sample (and an output) lands on ``frame_start_s``."""
        self._run(float(frame_start_s), inclusive=False)
        self._set_phase(frame_start_s)

    def sample_at(self, t_s: float, tolerance_s: float = 0.0) -> tuple[float, NDArray[np.int16]] | None:
        """The sample taken at simulation time ``t_s`` (a TDMA frame's sample instant): ``(sample_time_s,
        q_int16)`` of the tick of the sample clock within ``tolerance_s`` (device clock) of ``t_s``, or, when no
        tick is that close, of a tick put exactly on ``t_s`` by re-phasing the sample clock there (as
        :meth:`align_to`, so the output grid restarts on it too). Ticks up to that one are run; it is that sample's
        filter output whether or not the output divisor emits it. None while the gyros start up. An instant the
        device has already run past is taken as now (no sample can be taken in the past)."""
        t_s = max(float(t_s), self.now_s)
        self.power_to(t_s)
        if self._asleep or self.power.browned_out:
            self.now_s = t_s
            return None
        rate = float(self._image.config.sample_rate_hz)
        local = float(self.clock.local(t_s))
        k = round((local - self._phase_local) * rate)
        early = local - (self._phase_local + k / rate)  # how far the nearest tick lies before t_s
        if k < self._counter - 1 or abs(early) > tolerance_s:
            if k >= self._counter - 1 and 0.0 < early <= 2.0 * tolerance_s:  # drifted just past: _keep_as_tick
                if k >= self._counter:
                    self._run_ticks(k + 1)
                if self._last_sample is not None:
                    return self._keep_as_tick(t_s)
            self.align_to(t_s)
            k = 0
        if k >= self._counter:
            self._run_ticks(k + 1)
            self.now_s = max(self.now_s, float(self.clock.global_time(self._phase_local + k / rate)))
        return self._last_sample

    def _keep_as_tick(self, t_s: float) -> tuple[float, NDArray[np.int16]]:
        """Re-phase onto ``t_s`` when the nearest tick, just taken, lies a little before it: this device's clock
        runs fast and has drifted just past the tolerance. That tick is the frame's sample and the grid's new tick 0,
        and the next tick comes one period after ``t_s``. Putting a tick on ``t_s`` instead would take a second sample
        microseconds after it, which the filter, at its fixed sample period, integrates as a whole period of rotation:
        at every such re-phase a fast-turning segment lost about a degree."""
        kept = self._last_sample
        assert kept is not None
        self._set_phase(t_s)
        self._counter, self._last_sample = 1, kept
        self.now_s = max(self.now_s, t_s)
        if not self._outputs or self._outputs[-1][0] != kept[0]:  # tick 0 of the output grid, as align_to emits it
            self._emit(kept)
        return kept

    def _set_phase(self, t_s: float) -> None:
        """Sample ticks from now on fall at ``local(t_s) + k / rate``; ``_counter`` is the next ``k``."""
        self._settle()
        self._phase_local = float(self.clock.local(t_s))
        self._phase_ticks = self._counter
        self._counter = 0
        self._last_sample = None

    def _run(self, t_s: float, inclusive: bool) -> None:
        if t_s < self.now_s - 1e-12:
            raise DeviceError(f"device {self.device_id}: cannot go back in time from {self.now_s} to {t_s} s")
        self.power_to(t_s)
        if self._asleep or self.power.browned_out:  # nothing samples: the clock only runs on
            self.now_s = max(self.now_s, t_s)
            return
        rate = float(self._image.config.sample_rate_hz)
        span = (float(self.clock.local(t_s)) - self._phase_local) * rate - self._counter
        n = int(np.floor(span + 1e-9)) + 1 if inclusive else int(np.ceil(span - 1e-9))
        self.now_s = max(self.now_s, t_s)
        if n > 0:
            self._run_ticks(self._counter + n)

    def _run_ticks(self, end: int) -> None:
        """Reach tick ``end`` (exclusive): hand out the ticks of the chunk computed ahead, computing the next chunk
        when it runs out."""
        while self._counter < end:
            chunk = self._chunk
            if chunk is None or chunk.done == len(chunk.local):
                self._flush_raw()
                chunk = self._chunk = self._compute(self._counter, max(end - self._counter, self._chunk_ticks()))
            lo, hi = chunk.done, min(len(chunk.local), end - chunk.first)
            self._release(chunk, lo, hi)
            chunk.done = hi
            self._counter = chunk.first + hi

    def _chunk_ticks(self) -> int:
        """How many ticks to compute ahead from ``_counter``: up to where the phase is expected to end (module
        docstring), within ``CHUNK`` … ``MAX_CHUNK``."""
        counter, expected = self._counter, self._phase_ticks * 5 // 4 + 8
        ahead = expected - counter if counter < expected else counter // 2
        return min(max(ahead, CHUNK), MAX_CHUNK)

    def _compute(self, first: int, n: int) -> _Chunk:
        """Ticks ``first … first + n − 1`` of the current sample clock, ahead of time: motion, sensors and filter,
        each vectorised over the chunk; the sensors' and filter's state before it is kept for :meth:`_settle`."""
        rate = float(self._image.config.sample_rate_hz)
        local = self._phase_local + (first + np.arange(n)) / rate
        world = self.clock.global_time(local)
        sig = self.motion.evaluate(world)
        chunk = _Chunk(first, local, world - self._power_on_s, (sig.gyr_rad_s, sig.acc_m_s2, sig.mag_ut),
                       _snapshot(self.sensors, self.filter))
        chunk.raw, chunk.q_int16 = self._sense(chunk, n)
        chunk.lowpassed = self.sensors.lowpassed()
        valid = chunk.since_power_on_s >= GYRO_STARTUP_S
        chunk.times, chunk.valid = local.tolist(), valid.tolist()
        chunk.emit = (valid & ((first + np.arange(n)) % self._image.config.output_divisor == 0)).tolist()
        return chunk

    def _sense(self, chunk: _Chunk, n: int) -> tuple[tuple[Any, Any, Any], NDArray[np.int16]]:
        """Sample the sensors and run the filter over the chunk's first ``n`` ticks (raw counts, int16 outputs;
        the gyros' 35 ms turn-on samples are not used and hold zeros)."""
        cfg = self._image.config
        since = chunk.since_power_on_s[:n]
        g, a, m = self.sensors.sample(*(x[:n] for x in chunk.signals), float(cfg.sample_rate_hz),
                                      temperature_c=self.temperature_c, since_power_on_s=since,
                                      set_reset=cfg.mag_set_reset)
        q_int16 = np.zeros((n, 4), np.int16)
        valid = since >= GYRO_STARTUP_S
        q = self._filter_counts((g, a, m), valid)
        if q is not None:
            q_int16[valid] = quat.encode_int16(q)
        return (g, a, m), q_int16

    def _filter_counts(self, raw: tuple[Any, Any, Any], valid: NDArray[np.bool_]) -> NDArray[np.float64] | None:
        """Run the filter over the ``valid`` ticks' raw counts (gyro, accel, mag), calibrated; their estimates, or
        None when no tick is valid."""
        if not valid.any():
            return None
        cal = self._image.calibration
        g, a, m = (x[valid] for x in raw)
        return self.filter.update(cal.gyro.to_units(g), cal.accel.to_units(a), cal.mag.to_units(m))

    def _release(self, chunk: _Chunk, lo: int, hi: int) -> None:
        """The device reaches ticks ``lo … hi − 1`` of ``chunk``: outputs become visible (raw samples too, through
        :meth:`_flush_raw`)."""
        if hi <= lo:
            return
        self._samples += hi - lo
        last = hi - 1
        self._last_sample = (chunk.times[last], chunk.q_int16[last]) if chunk.valid[last] else None
        emit = chunk.emit
        for i in range(lo, hi):
            if emit[i]:
                self._emit((chunk.times[i], chunk.q_int16[i]))

    def _emit(self, output: tuple[float, NDArray[np.int16]]) -> None:
        """Queue an output; a full queue drops its oldest (counted)."""
        if len(self._outputs) == self._outputs.maxlen:
            self._dropped += 1
        self._outputs.append(output)

    def _flush_raw(self) -> None:
        """Put the current chunk's reached ticks not yet kept into the raw capture (before the chunk is dropped or
        replaced, the configuration changes, or the capture is read)."""
        chunk = self._chunk
        if chunk is None or self._raw is None or chunk.done <= chunk.raw_from:
            return
        lo, hi = chunk.raw_from, chunk.done
        self._raw.append(RawBlock(chunk.local[lo:hi], *(x[lo:hi] for x in chunk.raw),
                                  float(self._image.config.sample_rate_hz)))
        chunk.raw_from = hi

    def _settle(self) -> None:
        """Drop the ticks computed ahead that the device has not reached: the sensors and filter go back to their
        state at the last tick reached (the chunk's start state, re-run over the reached ticks: each sensor's own
        noise stream gives the same counts in blocks of any size). Called before anything that changes what the
        next ticks would be (phase, configuration, calibration, motion, power, temperature)."""
        self._flush_raw()
        chunk, self._chunk = self._chunk, None
        if chunk is None or chunk.done == len(chunk.local):
            return
        _restore(self.sensors, self.filter, chunk.state)
        if chunk.done:
            self._resume(chunk, chunk.done)

    def _resume(self, chunk: _Chunk, n: int) -> None:
        """From the chunk's start state, the sensors and the filter where its first ``n`` ticks left them: the
        sensors from what the chunk kept (``SensorBoard.resume_within``: no sampling again), the filter run again
        over those ticks' raw counts, as :meth:`_sense` fed it; else :meth:`_sense` over them again."""
        if chunk.lowpassed is None or not self.sensors.resume_within(chunk.lowpassed, n):
            self._sense(chunk, n)
            return
        self._filter_counts(tuple(x[:n] for x in chunk.raw), chunk.since_power_on_s[:n] >= GYRO_STARTUP_S)

    # --- link-layer adapters (mac.TdmaNetwork) -------------------------------------------------------------------
    firmware_version = 0x0100
    has_sensors = True

    @property
    def serial(self) -> int:
        return self.device_id

    def config_get(self, key: str) -> Any:
        """The value of a link configuration key: a :class:`DeviceConfig` field, or ``rate_hz`` (the output rate);
        an unknown key raises :class:`DeviceError`."""
        cfg = self._image.config
        if key == "rate_hz":
            return cfg.output_rate_hz
        if key not in DeviceConfig.__dataclass_fields__:
            raise DeviceError(f"unknown config key {key!r}")
        return getattr(cfg, key)

    def config_set(self, key: str, value: Any) -> None:
        """Set a link configuration key (as :meth:`config_get`; ``rate_hz`` must divide the sample rate) through
        :meth:`set_config`; a bad key or value raises :class:`DeviceError`."""
        cfg = self._image.config
        if key == "rate_hz":
            divisor = cfg.sample_rate_hz / float(value) if value else 0.0
            if divisor != int(divisor):
                raise DeviceError(f"output rate must divide the sample rate {cfg.sample_rate_hz} Hz")
            key, value = "output_divisor", int(divisor)
        if key not in DeviceConfig.__dataclass_fields__:
            raise DeviceError(f"unknown config key {key!r}")
        try:
            self.set_config(**{key: value})
        except (TypeError, ValueError) as exc:  # a value of the wrong type for the field
            raise DeviceError(f"bad value {value!r} for {key}: {exc}") from None

    # --- outputs ------------------------------------------------------------------------------------------------
    def latest_output(self) -> tuple[float, NDArray[np.int16]] | None:
        """The newest output (device-clock time, int16 quaternion), without draining the queue; None if none yet."""
        return self._outputs[-1] if self._outputs else None

    def outputs(self) -> list[tuple[float, NDArray[np.int16]]]:
        """Every output since the last call, oldest first."""
        out = list(self._outputs)
        self._outputs.clear()
        return out

    def capture_raw(self, enabled: bool = True) -> None:
        """Start (or stop) keeping the raw ADC counts of every sample for :meth:`raw_samples`."""
        self._raw = [] if enabled else None
        if self._chunk is not None:  # from the next tick reached on
            self._chunk.raw_from = self._chunk.done

    def raw_samples(self) -> RawBlock:
        """The raw counts sampled since capture started or since the last call."""
        if self._raw is None:
            raise DeviceError(f"device {self.device_id}: raw capture is off (call capture_raw(True) first)")
        self._flush_raw()
        block = RawBlock.concatenate(self._raw, float(self._image.config.sample_rate_hz))
        self._raw = []
        return block
