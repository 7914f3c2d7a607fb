"""Sensor models of the Orient-2 device: true physical signals in, raw 12-bit ADC counts out, and back.

The parts are the paper's: three Analog Devices ADXRS300 rate gyros, one Freescale MMA7260Q three-axis
accelerometer and two Honeywell HMC1052 two-axis magnetometers (three of their four axes used), each analogue
output read by the microcontroller's 12-bit ADC. Each sensor is a :class:`SensorModel`:

``true signal (N, 3)`` → per-axis misalignment (cross-axis sensitivity) → sensor saturation at ± full scale →
one-pole analogue low-pass at the part's bandwidth → white noise at the part's noise density → per-axis gain
error and null offset → 12-bit quantisation and clipping to 0…4095.

The nominal signal conditioning maps the selected range ``±full_scale`` onto the ADC's 4096 counts with the null
at mid-scale 2048, so one count is ``2·full_scale / 4096`` and saturation happens at the selected range. Each
device draws its own errors (:class:`AxisErrors`) from the datasheet tolerances, seeded, so a device is
reproducible. :meth:`SensorModel.true_calibration` is the perfect
:class:`~orient2_core.model.calibration.SensorCalibration` (counts back to units: rad/s, m/s², µT) for a device's
drawn errors, :meth:`SensorModel.nominal_calibration` the datasheet one that an uncalibrated device uses.

Datasheet figures (cited where used below; "typ" = typical):

- ADXRS300 (Analog Devices, Rev. B): ±300 °/s, sensitivity 5 mV/°/s typ (4.6–5.4), null 2.50 V typ (±0.3 V),
  rate noise density 0.1 °/s/√Hz typ, turn-on time 35 ms, bandwidth set by an external capacitor (40 Hz in the
  typical application), range extended with an external resistor (we offer ±300/600/900/1200 °/s); the null
  moves with temperature (the part has a temperature output for compensating it), modelled here as a per-device
  coefficient of up to ±0.3 °/s per kelvin away from the calibration temperature.
- MMA7260Q (Freescale, Rev. 5): g-select ±1.5/2/4/6 g with sensitivity 800/600/300/200 mV/g typ (±~7 %),
  0 g offset 1.65 V typ (±0.165 V at 3.3 V), noise density 350 µg/√Hz typ, cross-axis sensitivity ≤ 5 %,
  bandwidth 350 Hz (X, Y) and 150 Hz (Z).
- HMC1052 (Honeywell): sensitivity 1.0 mV/V/gauss typ (0.8–1.2), field range ±6 gauss, bridge offset
  ±1.25 mV/V max (i.e. up to ~±1.25 gauss equivalent, hence set/reset), noise density 50 nV/√Hz at 1 Hz;
  set/reset pulses flip the sensitivity's sign so ``(V_set − V_reset)/2`` cancels bridge and amplifier offset.
  The amplifier maps ±100 µT onto the ADC span (Earth's field is ~50 µT).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.errors import DeviceError
from orient2_core.jit import njit
from orient2_core.model.calibration import (
    ADC_BITS,
    ADC_COUNTS,
    ADC_MID,
    GRAVITY_M_S2,
    MAG_RANGE_UT,
    DeviceCalibration,
    SensorCalibration,
)

__all__ = [
    "ACCEL_RANGES_G",
    "ADC_BITS",
    "ADC_COUNTS",
    "GRAVITY_M_S2",
    "GYRO_RANGES_DPS",
    "GYRO_STARTUP_S",
    "MAG_RANGE_UT",
    "Accelerometer",
    "AxisErrors",
    "Gyroscope",
    "Magnetometer",
    "SensorBoard",
    "SensorModel",
    "TimedDisturbance",
]

Array = NDArray[np.float64]


#: ADXRS300 ranges: native ±300 °/s, extended by an external resistor.
GYRO_RANGES_DPS = (300, 600, 900, 1200)
#: ADXRS300 turn-on time: output not valid for this long after power-up.
GYRO_STARTUP_S = 0.035
#: MMA7260Q g-select ranges and their sensitivities (mV/g typ).
ACCEL_RANGES_G = (1.5, 2.0, 4.0, 6.0)
ACCEL_SENSITIVITY_MV_PER_G = {1.5: 800.0, 2.0: 600.0, 4.0: 300.0, 6.0: 200.0}


@njit(cache=True)
def _one_pole(x: Array, alpha: Array, y0: Array) -> Array:
    """y[k] = y[k−1] + α (x[k] − y[k−1]) per column, from y[−1] = ``y0``: the analogue one-pole low-pass."""
    out = np.empty_like(x)
    y = y0.copy()
    for k in range(x.shape[0]):
        for j in range(x.shape[1]):
            y[j] += alpha[j] * (x[k, j] - y[j])
            out[k, j] = y[j]
    return out


@dataclass(frozen=True)
class AxisErrors:
    """One device's deviations from the nominal signal chain of a three-axis sensor.

    ``gain`` (3,): multiplicative sensitivity error (1 = nominal). ``offset_counts`` (3,): null offset from
    mid-scale, in counts. ``misalignment`` (3, 3): sensing axes in device axes (identity = ideal).
    """

    gain: Array = field(default_factory=lambda: np.ones(3))
    offset_counts: Array = field(default_factory=lambda: np.zeros(3))
    misalignment: Array = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", np.asarray(self.gain, dtype=np.float64).reshape(3))
        object.__setattr__(self, "offset_counts", np.asarray(self.offset_counts, dtype=np.float64).reshape(3))
        object.__setattr__(self, "misalignment", np.asarray(self.misalignment, dtype=np.float64).reshape(3, 3))

    @classmethod
    def random(cls, rng: np.random.Generator, gain_tol: float, offset_tol_counts: float,
               cross_axis: float) -> AxisErrors:
        """Errors drawn uniformly within ± the given tolerances (cross-axis as a fraction, off-diagonal)."""
        gain = 1.0 + rng.uniform(-gain_tol, gain_tol, 3)
        offset = rng.uniform(-offset_tol_counts, offset_tol_counts, 3)
        mis = np.eye(3) + rng.uniform(-cross_axis, cross_axis, (3, 3)) * (1.0 - np.eye(3))
        return cls(gain, offset, mis)


@dataclass
class SensorModel:
    """A three-axis analogue sensor read by the 12-bit ADC (see the module docstring for the chain).

    ``full_scale``: the selected range in units (rad/s, m/s² or µT). ``noise_density``: units/√Hz.
    ``bandwidth_hz``: (3,) analogue one-pole bandwidth per axis. ``errors``: this device's deviations.
    The low-pass filter keeps its state between calls, so consecutive blocks join seamlessly; :meth:`reset`
    clears it (power-up).
    """

    full_scale: float
    noise_density: float
    bandwidth_hz: Array
    errors: AxisErrors = field(default_factory=AxisErrors)
    _lp_state: Array | None = field(default=None, init=False, repr=False)
    #: the low-pass filter's outputs over the last block sampled (its state after each of those samples)
    _lp_block: Array | None = field(default=None, init=False, repr=False)

    @property
    def counts_per_unit(self) -> float:
        """Nominal ADC counts per unit: the selected ± range spans the 4096 counts."""
        return ADC_COUNTS / (2.0 * self.full_scale)

    @property
    def lsb(self) -> float:
        """Nominal quantisation step in units: ``2·full_scale / 4096``."""
        return 1.0 / self.counts_per_unit

    def reset(self) -> None:
        """Forget the analogue filter's state (as at power-up)."""
        self._lp_state = self._lp_block = None

    def noise_sigma(self, rate_hz: float) -> Array:
        """Per-sample white-noise σ (3,) in units: density × √(noise bandwidth), the one-pole's π/2·f₋₃dB."""
        enbw = np.minimum(np.pi / 2.0 * np.asarray(self.bandwidth_hz, dtype=np.float64), rate_hz / 2.0)
        return self.noise_density * np.sqrt(enbw)

    def _lowpass(self, x: Array, rate_hz: float) -> Array:
        alpha = 1.0 - np.exp(-2.0 * np.pi * np.asarray(self.bandwidth_hz, dtype=np.float64) / rate_hz)
        if self._lp_state is None:
            self._lp_state = x[0].copy() if len(x) else np.zeros(3)
        out = _one_pole(np.ascontiguousarray(x), alpha, self._lp_state)
        self._lp_block = out
        if len(x):
            self._lp_state = out[-1].copy()
        return out

    def sample(self, signal: ArrayLike, rate_hz: float, rng: np.random.Generator,
               bias: ArrayLike = 0.0, extra_offset_counts: ArrayLike = 0.0) -> NDArray[np.uint16]:
        """Raw ADC counts (N, 3) uint16 for true ``signal`` (N, 3) in units sampled at ``rate_hz``.

        ``bias`` (broadcast to (N, 3), units on the sensing axes) is added before saturation (gyro drift, hard
        iron); ``extra_offset_counts`` is added at the ADC (offsets a calibration does not know about).
        """
        x = np.asarray(signal, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"signal must have shape (N, 3), got {x.shape}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        sensed = x @ self.errors.misalignment.T + bias
        sensed = np.clip(sensed, -self.full_scale, self.full_scale)
        sensed = self._lowpass(sensed, rate_hz)
        sensed = sensed + rng.standard_normal(sensed.shape) * self.noise_sigma(rate_hz)
        offset = ADC_MID + self.errors.offset_counts + extra_offset_counts
        counts = offset + self.errors.gain * self.counts_per_unit * sensed
        return np.clip(np.round(counts), 0, ADC_COUNTS - 1).astype(np.uint16)

    def nominal_calibration(self) -> SensorCalibration:
        """The datasheet calibration: null at mid-scale, nominal sensitivity, ideal axes."""
        return SensorCalibration(np.full(3, float(ADC_MID)), np.full(3, self.lsb), np.eye(3))

    def true_calibration(self) -> SensorCalibration:
        """The perfect calibration for this device's drawn errors (what an ideal procedure would find)."""
        e = self.errors
        return SensorCalibration(ADC_MID + e.offset_counts, self.lsb / e.gain, np.linalg.inv(e.misalignment))


@dataclass
class Gyroscope(SensorModel):
    """Three ADXRS300 rate gyros, in rad/s, with temperature-driven null drift and the 35 ms turn-on."""

    range_dps: int = 300
    #: Null drift per kelvin away from ``calibration_temp_c`` (rad/s/K), per axis.
    temp_coeff_rad_s_per_k: Array = field(default_factory=lambda: np.zeros(3))
    calibration_temp_c: float = 25.0
    #: Output error right at power-up (rad/s), decaying over the turn-on time.
    startup_error_rad_s: Array = field(default_factory=lambda: np.zeros(3))
    #: In-run bias instability as a rate random walk (rad/s per √s, per axis); 0 = none (:meth:`with_bias_drift`).
    bias_walk_rad_s_per_sqrt_s: float = 0.0
    #: The random walk's current value (rad/s) and its own noise stream (so blocks of any size agree).
    bias_walk_rad_s: Array = field(default_factory=lambda: np.zeros(3))
    walk_rng: np.random.Generator | None = None

    def with_bias_drift(self, walk_rad_s_per_sqrt_s: float, seed: int | None = 0) -> Gyroscope:
        """Give the gyros an in-run bias random walk of ``walk_rad_s_per_sqrt_s`` (e.g. 0.02 °/s/√s wanders
        about 0.5 °/s in 10 minutes), seeded; returns self."""
        self.bias_walk_rad_s_per_sqrt_s = float(walk_rad_s_per_sqrt_s)
        self.walk_rng = np.random.default_rng(seed)
        return self

    def _walk(self, n: int, rate_hz: float) -> Array:
        """The random-walk bias (n, 3) over the next ``n`` samples, continuing from the last call."""
        if self.bias_walk_rad_s_per_sqrt_s <= 0 or self.walk_rng is None or n == 0:
            return np.zeros((n, 3))
        steps = self.walk_rng.standard_normal((n, 3)) * self.bias_walk_rad_s_per_sqrt_s / np.sqrt(rate_hz)
        path = self.bias_walk_rad_s + np.cumsum(steps, axis=0)
        self.bias_walk_rad_s = path[-1].copy()
        return path

    @classmethod
    def create(cls, range_dps: int = 300, rng: np.random.Generator | None = None, *,
               bandwidth_hz: float = 40.0) -> Gyroscope:
        """A gyro triad at ``range_dps``; with ``rng``, this device's errors are drawn from the datasheet."""
        if range_dps not in GYRO_RANGES_DPS:
            raise DeviceError(f"gyro range must be one of {GYRO_RANGES_DPS} °/s, got {range_dps}")
        fs = np.radians(range_dps)
        # ADXRS300: 0.1 °/s/√Hz typ; the range resistor scales signal and noise together, so density in °/s holds.
        gyro = cls(full_scale=fs, noise_density=np.radians(0.1), bandwidth_hz=np.full(3, bandwidth_hz),
                   range_dps=range_dps)
        if rng is not None:
            # Sensitivity 4.6–5.4 mV/°/s (±8 %). The null is 2.50 V ±0.3 V (±60 °/s); the board's level shift
            # trims it to within ±10 % of full scale of mid-scale (an untrimmed ±20 % would clip the ADC early).
            # Cross-axis from package placement, ~±2 %.
            gyro.errors = AxisErrors.random(rng, 0.08, 0.10 * fs * gyro.counts_per_unit, 0.02)
            gyro.temp_coeff_rad_s_per_k = np.radians(rng.uniform(-0.3, 0.3, 3))
            gyro.startup_error_rad_s = np.radians(rng.uniform(-50.0, 50.0, 3))
        return gyro

    def drift(self, temperature_c: float) -> Array:
        """Null drift (3,) in rad/s at ``temperature_c``."""
        return self.temp_coeff_rad_s_per_k * (temperature_c - self.calibration_temp_c)

    def sample(self, signal: ArrayLike, rate_hz: float, rng: np.random.Generator, bias: ArrayLike = 0.0, *,
               temperature_c: float = 25.0, since_power_on_s: ArrayLike | None = None) -> NDArray[np.uint16]:
        """As :meth:`SensorModel.sample`, plus null drift at ``temperature_c`` and the turn-on transient.

        ``since_power_on_s`` (N,): time of each sample since power-up; within :data:`GYRO_STARTUP_S` the output
        carries a start-up error decaying with a time constant of a fifth of the turn-on time.
        """
        total = np.asarray(bias, dtype=np.float64) + self.drift(temperature_c)
        total = total + self._walk(np.asarray(signal).shape[0], rate_hz)
        if since_power_on_s is not None:
            t = np.asarray(since_power_on_s, dtype=np.float64)[:, None]
            total = total + self.startup_error_rad_s * np.exp(-np.maximum(t, 0.0) / (GYRO_STARTUP_S / 5.0))
        return super().sample(signal, rate_hz, rng, total)


@dataclass
class Accelerometer(SensorModel):
    """The MMA7260Q three-axis accelerometer, in m/s² of specific force."""

    range_g: float = 1.5

    @classmethod
    def create(cls, range_g: float = 1.5, rng: np.random.Generator | None = None) -> Accelerometer:
        """An accelerometer at g-select ``range_g``; with ``rng``, this device's errors are drawn."""
        if range_g not in ACCEL_RANGES_G:
            raise DeviceError(f"accelerometer range must be one of {ACCEL_RANGES_G} g, got {range_g}")
        # MMA7260Q: 350 µg/√Hz typ; bandwidth 350 Hz X/Y, 150 Hz Z.
        acc = cls(full_scale=range_g * GRAVITY_M_S2, noise_density=350e-6 * GRAVITY_M_S2,
                  bandwidth_hz=np.array([350.0, 350.0, 150.0]), range_g=range_g)
        if rng is not None:
            # 0 g offset ±0.165 V at the part's sensitivity; sensitivity ±7.5 %; cross-axis ≤ 5 % (draw ±2 %).
            offset_g = 165.0 / ACCEL_SENSITIVITY_MV_PER_G[range_g]
            acc.errors = AxisErrors.random(rng, 0.075, offset_g * GRAVITY_M_S2 * acc.counts_per_unit, 0.02)
        return acc


@dataclass
class Magnetometer(SensorModel):
    """Two HMC1052 bridges (three axes used) behind an amplifier, in µT, with set/reset offset cancelling.

    ``bridge_offset_counts`` (3,): bridge + amplifier offset, cancelled by set/reset (it does not flip sign with
    the sensitivity); without set/reset it adds to the reading. ``hard_iron_ut`` (3,): field from the device's
    own magnetised parts (battery, PCB), which set/reset cannot remove — calibration must.
    """

    bridge_offset_counts: Array = field(default_factory=lambda: np.zeros(3))
    hard_iron_ut: Array = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def create(cls, rng: np.random.Generator | None = None) -> Magnetometer:
        """The magnetometer triad; with ``rng``, this device's errors are drawn."""
        # 50 nV/√Hz over a 1 mV/V/gauss bridge at 5 V (5 mV per 100 µT) is 1e-3 µT/√Hz; the datasheet's
        # resolution of 120 µgauss (0.012 µT) includes its amplifier; with ours we use 0.01 µT/√Hz, below the
        # ADC's 0.05 µT step. Bandwidth set by the amplifier's filter, 50 Hz.
        mag = cls(full_scale=MAG_RANGE_UT, noise_density=0.01, bandwidth_hz=np.full(3, 50.0))
        if rng is not None:
            # Sensitivity 0.8–1.2 mV/V/gauss (±20 %, trimmed to ±10 % by the amplifier gain resistors); bridge
            # offset ±1.25 mV/V ≈ ±125 µT equivalent; residual hard iron a few µT; cross-axis ±2 %.
            mag.errors = AxisErrors.random(rng, 0.10, 0.0, 0.02)
            mag.bridge_offset_counts = rng.uniform(-125.0, 125.0, 3) * mag.counts_per_unit
            mag.hard_iron_ut = rng.uniform(-8.0, 8.0, 3)
        return mag

    def sample(self, signal: ArrayLike, rate_hz: float, rng: np.random.Generator, bias: ArrayLike = 0.0, *,
               set_reset: bool = True) -> NDArray[np.uint16]:
        """As :meth:`SensorModel.sample`; ``set_reset=False`` leaves the bridge offset in the reading."""
        extra = 0.0 if set_reset else self.bridge_offset_counts
        return super().sample(signal, rate_hz, rng, np.asarray(bias) + self.hard_iron_ut, extra_offset_counts=extra)

    def true_calibration(self) -> SensorCalibration:
        """The perfect calibration, hard iron included (it reads as an offset on the sensing axes)."""
        cal = super().true_calibration()
        hard_counts = self.errors.gain * self.counts_per_unit * self.hard_iron_ut
        return replace(cal, offset_counts=cal.offset_counts + hard_counts)


@dataclass(frozen=True)
class TimedDisturbance:
    """A magnetic disturbance (anything with ``field_ut(t_s, pos_ned_m)``, e.g. ``motion.MagneticDipole``) present
    only from ``start_s`` to ``end_s``: a steel trolley wheeled past, a ferrous chair sat on."""

    inner: object
    start_s: float
    end_s: float

    def field_ut(self, t_s: Array, pos_ned_m: Array) -> Array:
        on = ((np.asarray(t_s) >= self.start_s) & (np.asarray(t_s) < self.end_s))[:, None]
        return np.where(on, self.inner.field_ut(t_s, pos_ned_m), 0.0)  # type: ignore[attr-defined]


@dataclass
class SensorBoard:
    """One device's sensors: gyro triad, accelerometer and magnetometer, each with its own seeded noise stream
    (so sampling in blocks of any size gives the same counts as one long block)."""

    gyro: Gyroscope
    accel: Accelerometer
    mag: Magnetometer
    rngs: tuple[np.random.Generator, np.random.Generator, np.random.Generator]

    @classmethod
    def create(cls, seed: int | None, gyro_range_dps: int = 300, accel_range_g: float = 1.5, *,
               ideal: bool = False) -> SensorBoard:
        """A device's sensors; ``seed`` makes its errors and noise reproducible, ``ideal`` draws no errors."""
        rng = np.random.default_rng(seed)
        errors_rng = None if ideal else rng
        return cls(Gyroscope.create(gyro_range_dps, errors_rng), Accelerometer.create(accel_range_g, errors_rng),
                   Magnetometer.create(errors_rng), tuple(rng.spawn(3)))

    def reset(self) -> None:
        """Power-up: forget the analogue filters' states."""
        for s in (self.gyro, self.accel, self.mag):
            s.reset()

    def sample(self, gyr_rad_s: ArrayLike, acc_m_s2: ArrayLike, mag_ut: ArrayLike, rate_hz: float, *,
               temperature_c: float = 25.0, since_power_on_s: ArrayLike | None = None,
               set_reset: bool = True) -> tuple[NDArray[np.uint16], NDArray[np.uint16], NDArray[np.uint16]]:
        """Raw counts (gyro, accel, mag), each (N, 3) uint16, for true body-frame signals (N, 3)."""
        g = self.gyro.sample(gyr_rad_s, rate_hz, self.rngs[0], temperature_c=temperature_c,
                             since_power_on_s=since_power_on_s)
        a = self.accel.sample(acc_m_s2, rate_hz, self.rngs[1])
        m = self.mag.sample(mag_ut, rate_hz, self.rngs[2], set_reset=set_reset)
        return g, a, m

    def lowpassed(self) -> tuple[Array, Array, Array] | None:
        """The analogue filters' outputs (gyro, accel, mag) over the block :meth:`sample` took last, for
        :meth:`resume_within`; None before any."""
        blocks = (self.gyro._lp_block, self.accel._lp_block, self.mag._lp_block)
        return None if any(b is None for b in blocks) else blocks  # type: ignore[return-value]

    def resume_within(self, lowpassed: tuple[Array, Array, Array], n: int) -> bool:
        """Back at the state a block was sampled from, go where sampling only its first ``n`` samples would have
        left the sensors, without sampling again: each analogue filter at its output after sample ``n``
        (``lowpassed``: :meth:`lowpassed` after that block) and each noise stream ``n`` samples on (the same draws,
        discarded). False, having changed nothing, when a gyro bias random walk runs (its path is not kept)."""
        if self.gyro.bias_walk_rad_s_per_sqrt_s > 0 and self.gyro.walk_rng is not None:
            return False
        for model, out, rng in zip((self.gyro, self.accel, self.mag), lowpassed, self.rngs, strict=True):
            model._lp_state = out[n - 1].copy()
            rng.standard_normal((n, 3))
        return True

    def nominal_calibration(self) -> DeviceCalibration:
        return DeviceCalibration(self.gyro.nominal_calibration(), self.accel.nominal_calibration(),
                                 self.mag.nominal_calibration())

    def true_calibration(self) -> DeviceCalibration:
        """The perfect calibration of this device (at the gyro's calibration temperature)."""
        return DeviceCalibration(self.gyro.true_calibration(), self.accel.true_calibration(),
                                 self.mag.true_calibration())
