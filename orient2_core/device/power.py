"""Power of one Orient-2 device: a current model per subsystem and mode, the LiPo cell it drains, and a fuel gauge.

Owns what a device draws and how long its cell lasts, as the paper describes it (section on power, Figure 4):
the three ADXRS300 gyros (6 mA each at 5 V) are fed by a charge pump from the 3.7 V cell at 50-60 % efficiency and
cannot be duty-cycled (35 ms start-up); a dsPIC silicon bug keeps the processor in idle instead of sleep between
samples (about 9 mA more on average); the other sensors and the radio are duty-cycled, and in TDMA the radio
sleeps between the sync and the device's slot; a device not in use sleeps and polls its receiver (the CC1100's
wake-on-radio) for a remote wake. Every parameter of :class:`PowerParams` is traced to the paper or a datasheet in
``docs/power.md`` (a table: parameter, value, source); nothing is fitted.

Modes (:data:`MODES`): ``"sleep"`` (gyros, pump, sensors off; processor asleep — or idle, with the bug; radio in
SLEEP waking every ``wor_interval_s`` for ``wor_rx_s``), ``"idle"`` (sampling and filtering at the configured
rate, radio listening continuously for CSMA commands), ``"capture"`` (sampling; radio on only for the duties the
MAC's TDMA schedule gives), ``"raw"`` (calibration: sampling, radio listening and sending raw blocks).

- :func:`subsystem_currents(mode, battery_v, params, duty) <subsystem_currents>` -> ``{subsystem: mA}`` drawn
  from the cell (:data:`SUBSYSTEMS` order); :func:`current_ma` their sum. ``duty`` is a :class:`RadioDuty` (the
  fraction of time the radio is in RX and in TX): the link layer computes it from its own frame layout.
- :class:`LipoCell` ``(params, charge=1.0)``: state of charge against the nominal capacity; ``voltage_v`` from the
  discharge curve under load (:data:`LIPO_CURVE`); ``drain(dt_s, current_ma)``; ``empty`` at ``cutoff_v``.
- :class:`PowerState`: what a device's firmware keeps: its cell, present mode, radio duty and sample rate;
  ``advance(dt_s)`` integrates the drain (the gyros' pump draws constant power, so its current rises as the cell
  sags: integrated in steps of at most 1 % of charge); ``time_left_s(mode=None)`` integrates the model forward
  from the present charge to the cut-off at a mode (the fuel gauge the device reports); ``to_dict`` /
  ``restore`` for the emulator's state file.
- :class:`PowerSupply`: a :class:`PowerState` as simulated time passes (``power_to(t_s)``, ``set_mode``), raising
  ``"low"`` / ``"brownout"`` to a listener and persisting to a JSON state file; what the firmware device and the
  emulator's replay devices drain through.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_CAPTURE_DUTY",
    "LIPO_CURVE",
    "LISTENING",
    "MODES",
    "SUBSYSTEMS",
    "LipoCell",
    "PowerParams",
    "PowerState",
    "PowerSupply",
    "RadioDuty",
    "SupplyMixin",
    "battery_life_s",
    "cell_voltage",
    "charge_at_voltage",
    "current_ma",
    "subsystem_currents",
]

MODES = ("sleep", "idle", "capture", "raw")
SUBSYSTEMS = ("gyros", "processor", "silicon bug", "radio", "accelerometer", "magnetometer")

#: State of charge (fraction of nominal capacity) against cell voltage under load, a typical single-cell LiPo
#: discharge through an LDO-regulated tracker (knees of SlimeVR-Tracker-ESP's measured curve, docs/power.md).
LIPO_CURVE = np.array([[0.00, 3.20], [0.05, 3.40], [0.30, 3.65], [0.95, 4.025], [1.00, 4.15]])


@dataclass(frozen=True)
class PowerParams:
    """Every figure of the current model (sources: docs/power.md). Currents in mA, times in s, volts in V."""

    # the cell (paper: 120 mAh lithium polymer; curve and cut-off: docs/power.md)
    capacity_mah: float = 120.0
    cutoff_v: float = 3.3
    # gyros (paper; ADXRS300 datasheet: 6 mA at 5 V), the charge pump making their 5 V (paper: 50-60 %)
    gyro_count: int = 3
    gyro_ma: float = 6.0
    gyro_supply_v: float = 5.0
    pump_efficiency: float = 0.55
    gyro_on_3v3: bool = False  # what-if: a 3.3 V gyro of the same current on the regulated rail, no pump
    # processor: dsPIC run / sleep currents, the time it runs per sample, and the silicon bug (paper: ~9 mA)
    cpu_run_ma: float = 18.0
    cpu_sleep_ma: float = 0.0003
    cpu_active_s: float = 200e-6
    silicon_bug: bool = True
    silicon_bug_ma: float = 9.0
    silicon_bug_rate_hz: float = 256.0  # the sampling rate the paper measured the bug's cost at
    # radio: CC1100 (datasheet) states, and its wake-on-radio polling
    radio_rx_ma: float = 15.6
    radio_tx_ma: float = 16.8
    radio_sleep_ma: float = 0.0004
    radio_wor_sleep_ma: float = 0.0009
    radio_wake_s: float = 225.2e-6
    wor_interval_s: float = 0.5
    wor_rx_s: float = 1.95e-3
    # accelerometer: MMA7260Q (datasheet), woken before each sample
    accel_ma: float = 0.5
    accel_sleep_ma: float = 0.003
    accel_enable_s: float = 0.5e-3
    # magnetometer: HMC1052 + one more axis (three bridges, datasheet), powered for each sample's conversion,
    # and its set/reset strap pulsed (set, then reset) before each sample
    mag_bridges: int = 3
    mag_bridge_ohm: float = 1100.0
    mag_on_s: float = 100e-6
    set_reset_a: float = 0.5
    set_reset_pulse_s: float = 2e-6
    rail_v: float = 3.3
    # the sampling the firmware is configured for (eeprom.DeviceConfig.sample_rate_hz default)
    sample_rate_hz: float = 256.0
    mag_set_reset: bool = True

    def replace(self, **fields: Any) -> PowerParams:
        return replace(self, **fields)


@dataclass(frozen=True)
class RadioDuty:
    """Fraction of time the radio receives and transmits (the rest it sleeps)."""

    rx: float = 0.0
    tx: float = 0.0


#: Idle (CSMA) and raw streaming: the receiver is on all the time it is not sending.
LISTENING = RadioDuty(rx=1.0, tx=0.0)

#: The TDMA radio duty a device assumes for its capture-mode time left until the MAC tells it its own: the default
#: 64 Hz layout's (``mac.tdma_radio_duty``: the sync's receive window and the device's slot; a test keeps them equal).
DEFAULT_CAPTURE_DUTY = RadioDuty(rx=0.0485408, tx=0.0574208)


def _cpu_duty(params: PowerParams) -> float:
    return min(1.0, params.cpu_active_s * params.sample_rate_hz)


def subsystem_currents(mode: str, battery_v: float | np.ndarray, params: PowerParams = PowerParams(),
                       duty: RadioDuty | None = None) -> dict[str, Any]:
    """Current drawn from the cell by each subsystem (mA) in ``mode`` at cell voltage ``battery_v`` (an array of
    voltages: the gyros' current per voltage, elementwise).

    Everything but the gyros runs from the 3.3 V rail through a linear regulator: its current is the cell current.
    The charge pump delivers ``gyro_count * gyro_ma`` at ``gyro_supply_v`` with ``pump_efficiency``, so it draws
    constant power from the cell. ``duty`` is the radio's (capture/raw); idle listens all the time."""
    processor, bug, radio, accel, mag = _rail_currents(mode, params, duty)
    return {"gyros": _gyro_current(mode, battery_v, params), "processor": processor, "silicon bug": bug,
            "radio": radio, "accelerometer": accel, "magnetometer": mag}


def _gyro_current(mode: str, battery_v: float | np.ndarray, p: PowerParams) -> Any:
    """The gyros' current from the cell (mA): through the charge pump it follows the cell voltage."""
    if mode == "sleep":
        return 0.0
    if p.gyro_on_3v3:
        return p.gyro_count * p.gyro_ma
    gyro_out_w = p.gyro_count * p.gyro_ma * 1e-3 * p.gyro_supply_v
    floor_v = np.maximum(battery_v, 1e-3) if isinstance(battery_v, np.ndarray) else max(battery_v, 1e-3)
    return gyro_out_w / (p.pump_efficiency * floor_v) * 1e3


def _rail_currents(mode: str, p: PowerParams, duty: RadioDuty | None) -> tuple[float, float, float, float, float]:
    """The other subsystems' currents (mA: processor, silicon bug, radio, accelerometer, magnetometer), which do not
    depend on the cell voltage."""
    if mode not in MODES:
        raise ValueError(f"unknown power mode {mode!r} (one of {MODES})")
    awake = mode != "sleep"
    cpu = _cpu_duty(p) if awake else 0.0
    processor = cpu * p.cpu_run_ma + (1.0 - cpu) * p.cpu_sleep_ma
    # the bug: where the firmware would put the processor to sleep it idles; the paper measured the cost averaged
    # over its sampling loop (idle a fraction 1 - d of the time at its rate), so idle costs silicon_bug_ma / (1 - d)
    # over sleep whenever the processor is not running
    bug = 0.0
    if p.silicon_bug:
        d_paper = min(p.cpu_active_s * p.silicon_bug_rate_hz, 1.0 - 1e-9)
        bug = p.silicon_bug_ma / (1.0 - d_paper) * (1.0 - cpu)
    if mode == "sleep":
        on_s = p.radio_wake_s + p.wor_rx_s
        radio = p.radio_wor_sleep_ma + p.radio_rx_ma * min(1.0, on_s / p.wor_interval_s)
    else:
        d = LISTENING if mode == "idle" else (duty or LISTENING)
        rx, tx = min(max(d.rx, 0.0), 1.0), min(max(d.tx, 0.0), 1.0)
        radio = rx * p.radio_rx_ma + tx * p.radio_tx_ma + max(0.0, 1.0 - rx - tx) * p.radio_sleep_ma
    if awake:
        a_duty = min(1.0, p.accel_enable_s * p.sample_rate_hz)
        accel = a_duty * p.accel_ma + (1.0 - a_duty) * p.accel_sleep_ma
        bridges_ma = p.mag_bridges * p.rail_v / p.mag_bridge_ohm * 1e3
        mag = min(1.0, p.mag_on_s * p.sample_rate_hz) * bridges_ma
        if p.mag_set_reset:  # a set and a reset pulse per sample, charge drawn from the rail
            mag += 2.0 * p.set_reset_a * p.set_reset_pulse_s * p.sample_rate_hz * 1e3
    else:
        accel, mag = p.accel_sleep_ma, 0.0
    return processor, bug, radio, accel, mag


def current_ma(mode: str, battery_v: float, params: PowerParams = PowerParams(),
               duty: RadioDuty | None = None) -> float:
    """Total current from the cell (mA): the sum of :func:`subsystem_currents`."""
    return float(sum(subsystem_currents(mode, battery_v, params, duty).values()))


_CURVE_Q, _CURVE_V = LIPO_CURVE[:, 0].tolist(), LIPO_CURVE[:, 1].tolist()


def _interp_float(x: float, xp: list[float], fp: list[float]) -> float:
    """``np.interp`` of one float on a strictly increasing ``xp``, with numpy's arithmetic (the drain integrates
    this once per step; numpy's call costs several microseconds for one value)."""
    if x != x:
        return x
    j = bisect.bisect_right(xp, x) - 1
    if j < 0:
        return fp[0]
    if j >= len(xp) - 1:
        return fp[-1]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    y = slope * (x - xp[j]) + fp[j]
    if y != y:  # numpy tries from the other end, then takes the flat value
        y = slope * (x - xp[j + 1]) + fp[j + 1]
        if y != y and fp[j] == fp[j + 1]:
            y = fp[j]
    return y


def cell_voltage(charge: float | np.ndarray) -> Any:
    """Cell voltage under load at state of charge ``charge`` (fraction of nominal capacity)."""
    if isinstance(charge, float):
        return _interp_float(min(max(charge, 0.0), 1.0), _CURVE_Q, _CURVE_V)
    return np.interp(np.clip(charge, 0.0, 1.0), LIPO_CURVE[:, 0], LIPO_CURVE[:, 1])


def charge_at_voltage(volts: float) -> float:
    """The state of charge at which the curve reaches ``volts`` (the curve rises monotonically)."""
    if isinstance(volts, float):
        return _interp_float(volts, _CURVE_V, _CURVE_Q)
    return float(np.interp(volts, LIPO_CURVE[:, 1], LIPO_CURVE[:, 0]))


def battery_life_s(mode: str, params: PowerParams = PowerParams(), duty: RadioDuty | None = None,
                   charge: float = 1.0) -> float:
    """Seconds from ``charge`` to the cut-off voltage at a constant mode (integrated along the curve)."""
    return PowerState(params=params, charge=charge, mode=mode, duty=duty or RadioDuty()).time_left_s()


class LipoCell:
    """A LiPo cell: charge (0..1 of nominal capacity), voltage under load from :data:`LIPO_CURVE`."""

    def __init__(self, params: PowerParams = PowerParams(), charge: float = 1.0) -> None:
        if not 0.0 <= charge <= 1.0:
            raise ValueError(f"charge must be in [0, 1], got {charge}")
        self.params = params
        self.charge = float(charge)

    @property
    def voltage_v(self) -> float:
        return float(cell_voltage(self.charge))

    @property
    def empty(self) -> bool:
        return self.voltage_v <= self.params.cutoff_v + 1e-12

    def drain(self, dt_s: float, current_ma: float) -> None:
        used = current_ma * dt_s / 3600.0 / self.params.capacity_mah
        self.charge = max(0.0, self.charge - used)


_STEP_CHARGE = 0.01  # integrate the drain in steps of at most 1 % of charge (the pump's current follows the cell)
_GAUGE_POINTS = 400


@dataclass
class PowerState:
    """A device's power state: cell charge, present mode, radio duty (capture/raw), parameters; drained by
    :meth:`advance`. ``events`` collects ``"low"`` once when the time left at the present mode first falls below
    ``low_s`` (or the charge below ``low_charge``), ``"brownout"`` when the cell reaches the cut-off."""

    params: PowerParams = field(default_factory=PowerParams)
    charge: float = 1.0
    mode: str = "idle"
    duty: RadioDuty = field(default_factory=RadioDuty)
    low_s: float = 600.0
    low_charge: float = 0.10
    low_warned: bool = False
    browned_out: bool = False
    used_mah: float = 0.0
    _gauge_at: tuple[float, Any, float] | None = field(default=None, repr=False, compare=False)
    #: (mode, params, duty, the voltage-independent currents) of the last drain step
    _rails: tuple[Any, ...] | None = field(default=None, repr=False, compare=False)
    #: (params, the charge at their cut-off voltage) of the last drain step
    _cutoff: tuple[PowerParams, float] | None = field(default=None, repr=False, compare=False)

    @property
    def cell(self) -> LipoCell:
        return LipoCell(self.params, self.charge)

    @property
    def voltage_v(self) -> float:
        return float(cell_voltage(self.charge))

    @property
    def current_ma(self) -> float:
        """:func:`current_ma` at the present charge (the same terms summed in the same order; the ones that do not
        follow the voltage kept while mode, parameters and duty stay)."""
        rails = self._rails
        if rails is None or rails[0] != self.mode or rails[1] is not self.params or rails[2] is not self.duty:
            rails = self._rails = (self.mode, self.params, self.duty,
                                   _rail_currents(self.mode, self.params, self.duty))
        return float(sum((_gyro_current(self.mode, self.voltage_v, self.params), *rails[3])))

    def subsystems(self) -> dict[str, float]:
        return subsystem_currents(self.mode, self.voltage_v, self.params, self.duty)

    def set_mode(self, mode: str, duty: RadioDuty | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown power mode {mode!r} (one of {MODES})")
        self.mode = mode
        if duty is not None:
            self.duty = duty

    def advance(self, dt_s: float) -> list[str]:
        """Drain the cell over ``dt_s`` seconds at the present mode; returns the events it raised."""
        events: list[str] = []
        if self.browned_out or dt_s <= 0.0:
            return events
        left = float(dt_s)
        cap_mas = self.params.capacity_mah * 3600.0
        cutoff = self._cutoff
        if cutoff is None or cutoff[0] is not self.params:
            cutoff = self._cutoff = (self.params, charge_at_voltage(self.params.cutoff_v))
        cutoff_charge = cutoff[1]
        while left > 0.0:
            i = self.current_ma
            step = min(left, _STEP_CHARGE * cap_mas / max(i, 1e-9))
            to_cutoff = (self.charge - cutoff_charge) * cap_mas / max(i, 1e-9)
            if to_cutoff <= step:
                step = max(to_cutoff, 0.0)
                self.charge = cutoff_charge
                self.used_mah += i * step / 3600.0
                self.browned_out = True
                if not self.low_warned:  # a step that jumped past the warning still warns first
                    self.low_warned = True
                    events.append("low")
                events.append("brownout")
                return events
            self.charge -= i * step / cap_mas
            self.used_mah += i * step / 3600.0
            left -= step
        if not self.low_warned and self._low_now():
            self.low_warned = True
            events.append("low")
        return events

    def _low_now(self) -> bool:
        """Low: charge under ``low_charge``, or time left at this mode under ``low_s`` (the gauge is integrated
        again only every 0.2 % of charge or mode change: it costs a few hundred model evaluations)."""
        if self.charge <= self.low_charge:
            return True
        key = (self.mode, self.duty)
        if self._gauge_at is None or self._gauge_at[1] != key or self._gauge_at[0] - self.charge >= 0.002:
            # far from low, a bound decides as the gauge would: at most the cut-off's current all the way (the
            # current only grows as the cell voltage falls), with a margin for the gauge's rounding
            bound = self._time_left_at_least()
            self._gauge_at = (self.charge, key, bound if bound > 1.01 * self.low_s else self.time_left_s())
        return self._gauge_at[2] <= self.low_s

    def _time_left_at_least(self) -> float:
        """A lower bound of :meth:`time_left_s` at the present mode, from one current evaluation."""
        lo = charge_at_voltage(self.params.cutoff_v)
        if self.browned_out or self.charge <= lo:
            return 0.0
        peak_ma = current_ma(self.mode, float(cell_voltage(lo)), self.params, self.duty)
        return self.params.capacity_mah * 3600.0 * (self.charge - lo) / peak_ma

    def time_left_s(self, mode: str | None = None, duty: RadioDuty | None = None) -> float:
        """Seconds until the cut-off if the device stayed in ``mode`` (default: the present one) from now:
        ``∫ capacity / I(V(q)) dq`` from the cut-off charge to the present charge, along the curve."""
        mode = self.mode if mode is None else mode
        duty = self.duty if duty is None else duty
        lo = charge_at_voltage(self.params.cutoff_v)
        if self.browned_out or self.charge <= lo:
            return 0.0
        q = np.linspace(lo, self.charge, _GAUGE_POINTS)
        v = cell_voltage(q)
        # current_ma at each voltage, elementwise (the same sum, in the same order, of the same terms)
        inv = 1.0 / np.broadcast_to(sum(subsystem_currents(mode, v, self.params, duty).values()), v.shape)
        cap_mas = self.params.capacity_mah * 3600.0
        return float(cap_mas * np.sum(0.5 * (inv[1:] + inv[:-1]) * np.diff(q)))

    # --- persistence (the emulator's state file) ----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"charge": self.charge, "mode": self.mode, "low_warned": self.low_warned,
                "browned_out": self.browned_out, "used_mah": self.used_mah, "capacity_mah": self.params.capacity_mah}

    def restore(self, state: dict[str, Any]) -> None:
        """Take the charge (and warning / brown-out flags) from a state file's dict; bad values raise ValueError."""
        charge = float(state["charge"])
        if not (math.isfinite(charge) and 0.0 <= charge <= 1.0):
            raise ValueError(f"battery charge {charge!r} outside [0, 1]")
        self.charge = charge
        self.low_warned = bool(state.get("low_warned", False))
        self.browned_out = bool(state.get("browned_out", False))
        self.used_mah = float(state.get("used_mah", 0.0))

    def as_params_dict(self) -> dict[str, Any]:
        return asdict(self.params)


class PowerSupply:
    """A device's cell as simulated time passes: drains at the mode the link layer sets, raises events to a
    listener, and (with ``path``) keeps its state in a JSON file written atomically on every 1 % of charge, mode
    change and brown-out. ``charge`` overrides the file's; a missing or unreadable file starts full (warned).
    The firmware device (``firmware.Device``) and the emulator's replay devices both drain through one."""

    SAVE_EVERY_CHARGE = 0.01

    def __init__(self, params: PowerParams | None = None, *, charge: float | None = None,
                 path: Any = None, start_s: float = 0.0, capture_duty: RadioDuty | None = None,
                 label: str = "device") -> None:
        from pathlib import Path

        self.path = None if path is None else Path(path)
        self.label = label
        self.capture_duty = capture_duty or DEFAULT_CAPTURE_DUTY
        self.state = PowerState(params=params or PowerParams(), duty=self.capture_duty)
        self.listener: Any = None
        self.t_s = float(start_s)
        self.load(charge)

    def load(self, charge: float | None = None) -> None:
        import json
        import warnings

        if self.path is not None and self.path.exists():
            try:
                self.state.restore(json.loads(self.path.read_text()))
            except (ValueError, KeyError, TypeError, OSError) as exc:
                warnings.warn(f"{self.label}: battery state {self.path} unreadable ({exc}); starting full",
                              UserWarning, stacklevel=3)
        if charge is not None:
            if not 0.0 <= float(charge) <= 1.0:
                raise ValueError(f"{self.label}: charge must be in [0, 1], got {charge}")
            self.state.charge = float(charge)
            self.state.low_warned = self.state.browned_out = False
        self._saved_charge = self.state.charge

    def save(self) -> None:
        import json

        from orient2_core.files import write_atomic

        if self.path is not None:
            write_atomic(self.path, json.dumps(self.state.to_dict()))
        self._saved_charge = self.state.charge

    def power_to(self, t_s: float) -> None:
        """Drain up to time ``t_s`` at the present mode; events go to ``listener(kind, t_s)``."""
        t_s = float(t_s)
        if t_s <= self.t_s:
            return
        dt, self.t_s = t_s - self.t_s, t_s
        for kind in self.state.advance(dt):
            if kind == "brownout":
                self.save()
            if self.listener is not None:
                self.listener(kind, t_s)
        if abs(self._saved_charge - self.state.charge) >= self.SAVE_EVERY_CHARGE:
            self.save()

    def set_mode(self, mode: str, t_s: float, rx_duty: float | None = None, tx_duty: float | None = None) -> None:
        self.power_to(t_s)
        duty = None
        if rx_duty is not None or tx_duty is not None:
            duty = RadioDuty(rx=float(rx_duty or 0.0), tx=float(tx_duty or 0.0))
            if mode == "capture":
                self.capture_duty = duty
        if mode == "raw" and duty is None:
            duty = LISTENING
        self.state.set_mode(mode, duty)
        self.save()

    @property
    def battery_mv(self) -> int:
        return round(self.state.voltage_v * 1000.0)

    @property
    def charge_permille(self) -> int:
        return round(self.state.charge * 1000.0)

    @property
    def time_left_s(self) -> float:
        return self.state.time_left_s()

    @property
    def capture_time_left_s(self) -> float:
        return self.state.time_left_s("capture", self.capture_duty)

    @property
    def browned_out(self) -> bool:
        return self.state.browned_out


class SupplyMixin:
    """The power interface the link layer drives (``mac.DeviceMac``), delegated to ``self.supply``
    (a :class:`PowerSupply`): what the firmware device and the emulator's replay devices share."""

    supply: PowerSupply

    def power_to(self, t_s: float) -> None:
        """Drain the cell up to time ``t_s`` at the present mode (events go to the power listener)."""
        self.supply.power_to(t_s)

    def set_power_listener(self, listener: Any) -> None:
        """``listener(kind, t_s)`` hears the cell's events ("low", "brownout"); the MAC sets it."""
        self.supply.listener = listener

    @property
    def battery_mv(self) -> int:
        return self.supply.battery_mv

    @property
    def charge_permille(self) -> int:
        return self.supply.charge_permille

    @property
    def time_left_s(self) -> float:
        """Time to the cut-off at the present mode (the fuel gauge)."""
        return self.supply.time_left_s

    @property
    def capture_time_left_s(self) -> float:
        """Time to the cut-off if a TDMA capture ran from now."""
        return self.supply.capture_time_left_s

    @property
    def browned_out(self) -> bool:
        return self.supply.browned_out
