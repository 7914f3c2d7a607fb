"""Acceleration tilt: the lean the devices' filters take from the body's own speeding up, slowing down and turning,
predicted from the root's path and removed at bake.

An accelerometer cannot tell a sustained linear acceleration from a tilt. The on-board filter
(``orient2_core.device.filter``, its default ``FilterParams()``) takes inclination from the specific force low-passed
in its quasi-inertial frame (a 2nd-order Butterworth of time constant :data:`FILTER_ACC_TAU_S`, cut-off
√2 / (2π τ)): the gait's periodic accelerations average out, but a change of the body's velocity leaves every
estimate leaning by the direction of ``LP(a − g)`` from the vertical — the same for all devices, since each segment
moves with the body and its own motion about it has bounded velocity, which the low-pass averages out (a 3 m/s run
started in 1.2 s: up to 3.7°). Root motion knows the body's path from the foot contacts, without the
accelerometers; through the same low-pass its second derivative gives that lean (:func:`acceleration_tilt`), and
:func:`remove_acceleration_tilt` takes it off the whole body (the root's rotation), then root motion runs again on
the straightened legs. No threshold: the filter's own time constant and gravity.

The filter's state at the take's first frame: settled at rest when the take holds its stance window (the subject
stood still just before), else settled on the motion the take starts in (Record pressed mid-walk), taken as steady
at the path's mean velocity over its first second — a constant velocity leans nothing. Assumptions: the devices ran
the default filter
(a take's ``meta["device_filter"] == "ours"``, which ``bake`` checks by default) — not for the paper's preset
(``filter_preset="paper"``), other hardware, or orientations that are not low-passed accelerometer inclinations
(exact ones, the benches' gyro-only / accel-mag-only baselines). Measured in
``bench/e2e_fidelity.py`` (bench/README.md).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.model import quat
from orient2_core.model.numerics import butter_lowpass_sos, sosfilt_from_rest

__all__ = ["FILTER_ACC_TAU_S", "TILT_FILTER", "acceleration_tilt", "remove_acceleration_tilt"]

Array = NDArray[np.float64]
#: the device filter's accelerometer low-pass time constant (``FilterParams.tau_acc_s``; a test keeps them equal)
FILTER_ACC_TAU_S = 3.0
#: a take's ``meta["device_filter"]`` naming the filter this models (the firmware's default ``filter_preset``)
TILT_FILTER = "ours"
_UP = np.array([0.0, 1.0, 0.0])


def acceleration_tilt(root_m: ArrayLike, rate_hz: float, *, gravity_m_s2: float = 9.81,
                      tau_s: float = FILTER_ACC_TAU_S, at_rest: bool = True) -> Array:
    """(F, 4) the rotation (Y-up world frame) that takes the true orientations onto the devices' leaning estimates,
    for a root path ``root_m`` (F, 3) in metres (Y up) sampled at ``rate_hz``: at rest before its first frame, or
    (``at_rest=False``) moving steadily at its first second's mean velocity."""
    p = np.asarray(root_m, dtype=np.float64)
    n = p.shape[0]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"root path must have shape (frames, 3), got {p.shape}")
    cutoff_hz = math.sqrt(2.0) / (2.0 * math.pi * tau_s)
    if n < 3 or not rate_hz > 2.0 * cutoff_hz:
        return np.tile(quat.identity(), (n, 1))
    # LP(a) = d²/dt² LP(p) (linear filters commute with differentiation); LP from rest at the first position, or
    # from rest 6 τ before it on a straight line at the starting velocity (the transient then under 0.3 %)
    lead = 0
    if not at_rest:
        k = min(n, max(2, round(rate_hz)))
        t = np.arange(k) / rate_hz
        v0 = np.polyfit(t, p[:k], 1)[0]  # (3,) least-squares slope: a stride's swing averages out over a second
        lead = math.ceil(6.0 * tau_s * rate_hz)
        p = np.concatenate([p[0] + np.arange(-lead, 0)[:, None] / rate_hz * v0, p])
    lp = sosfilt_from_rest(butter_lowpass_sos(2, cutoff_hz, rate_hz), p)[lead:]
    acc = np.empty_like(lp)
    acc[1:-1] = (lp[2:] - 2.0 * lp[1:-1] + lp[:-2]) * rate_hz**2  # central second differences
    acc[0], acc[-1] = acc[1], acc[-2]
    force = acc + gravity_m_s2 * _UP  # the specific force the filter's low-pass holds as "up"
    # the estimate's world is turned so that it reads as up: estimate = E ⊗ truth, E taking it onto up
    return quat.arc(force, _UP)


def remove_acceleration_tilt(rotations: Array, translations: Array, rate_hz: float, metres_per_unit: float, *,
                             gravity_m_s2: float = 9.81, at_rest: bool = True) -> None:
    """Take the predicted lean (:func:`acceleration_tilt` of the root's path ``translations[:, 0]``) off the whole
    body: the root's rotation ``rotations[:, 0]`` (F, J, 4 local rotations, the root's being its world one), in
    place."""
    tilt = acceleration_tilt(translations[:, 0] * metres_per_unit, rate_hz, gravity_m_s2=gravity_m_s2,
                             at_rest=at_rest)
    rotations[:, 0] = quat.multiply(quat.conjugate(tilt), rotations[:, 0])
