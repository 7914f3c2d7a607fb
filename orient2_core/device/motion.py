"""Motion → sensor synthesis: what a device's gyros, accelerometer and magnetometer feel as it moves.

Owns :class:`MotionTrack`, a device's true motion in NED (X north, Y east, Z down): sensor-to-NED orientation and
position over time, made C² (:class:`~orient2_core.model.numerics.RotationSpline`, cubic splines of position) so
it can be evaluated at any times — the firmware samples it on its own drifting clock. :meth:`MotionTrack.evaluate`
gives, in the sensor frame, the angular rate (rad/s), the specific force ``a − g`` (m/s²; at rest 1 g pointing up,
−Z in NED) and the magnetic field (µT: :class:`EarthField` plus any :class:`Disturbance`). Outside its time span a
track holds its first/last pose at rest. Sources: a BVH clip's segment (:meth:`MotionTrack.from_animation`), the
paper's servo platform (:func:`servo_pitch_track`), a turn about a fixed axis (:func:`turn_track`), a still device
(:meth:`MotionTrack.static`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.device.sensors import GRAVITY_M_S2
from orient2_core.errors import DeviceError
from orient2_core.model import frames, quat
from orient2_core.model.numerics import CubicSpline, RotationSpline, butter_lowpass_sos, sosfiltfilt
from orient2_core.model.skeleton import Animation

__all__ = [
    "EarthField",
    "MagneticDipole",
    "MotionTrack",
    "SensorSignals",
    "min_jerk",
    "servo_pitch_track",
    "turn_track",
]

Array = NDArray[np.float64]

GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_M_S2])
#: Assumed subject height when a clip's length unit is not given.
SUBJECT_HEIGHT_M = 1.70
_MU0_OVER_4PI = 1e-7


@dataclass(frozen=True)
class EarthField:
    """The local geomagnetic field: total intensity (µT), dip (inclination, degrees down) and declination."""

    total_ut: float = 50.0
    dip_deg: float = 69.0
    declination_deg: float = 0.0

    def vector_ned(self) -> Array:
        """The field (3,) in NED, µT."""
        return self._vector_ned.copy()

    @functools.cached_property
    def _vector_ned(self) -> Array:  # (every motion evaluation asks; the fields are frozen)
        dip, dec = np.radians(self.dip_deg), np.radians(self.declination_deg)
        return self.total_ut * np.array([np.cos(dip) * np.cos(dec), np.cos(dip) * np.sin(dec), np.sin(dip)])


class Disturbance(Protocol):
    def field_ut(self, t_s: Array, pos_ned_m: Array) -> Array:
        """Extra field (N, 3) in NED, µT, at times (N,) and positions (N, 3)."""
        ...


@dataclass(frozen=True)
class MagneticDipole:
    """A magnetised object at a fixed place (a magnet, a steel frame): a point dipole of moment (A·m²)."""

    position_ned_m: Sequence[float]
    moment_a_m2: Sequence[float]

    def field_ut(self, t_s: Array, pos_ned_m: Array) -> Array:
        r = np.asarray(pos_ned_m, dtype=np.float64) - np.asarray(self.position_ned_m, dtype=np.float64)
        dist = np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-3)
        rhat = r / dist
        m = np.asarray(self.moment_a_m2, dtype=np.float64)
        b_t = _MU0_OVER_4PI * (3.0 * np.sum(m * rhat, axis=-1, keepdims=True) * rhat - m) / dist**3
        return 1e6 * b_t


@dataclass(frozen=True)
class SensorSignals:
    """True signals at times ``t_s`` (N,): orientation ``q`` (N, 4) sensor-to-NED, and in the sensor frame
    ``gyr_rad_s``, ``acc_m_s2`` (specific force) and ``mag_ut`` (N, 3); ``pos_ned_m`` (N, 3)."""

    t_s: Array
    q: Array
    gyr_rad_s: Array
    acc_m_s2: Array
    mag_ut: Array
    pos_ned_m: Array


@dataclass
class MotionTrack:
    """A device's true motion: ``times_s`` (N,) increasing, ``q`` (N, 4) sensor-to-NED, ``pos_ned_m`` (N, 3)."""

    times_s: Array
    q: Array
    pos_ned_m: Array | None = None
    earth: EarthField = field(default_factory=EarthField)
    disturbances: tuple[Disturbance, ...] = ()

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        self.q = quat.normalize(np.asarray(self.q, dtype=np.float64))
        n = self.times_s.shape[0]
        if self.q.shape != (n, 4):
            raise DeviceError(f"q must have shape ({n}, 4) to match times_s, got {self.q.shape}")
        if n == 0 or not np.all(np.isfinite(self.q)):
            raise DeviceError("a motion track needs at least one finite orientation")
        if np.any(np.diff(self.times_s) <= 0):
            raise DeviceError("times_s must be strictly increasing")
        pos = np.zeros((n, 3)) if self.pos_ned_m is None else np.asarray(self.pos_ned_m, dtype=np.float64)
        if pos.shape != (n, 3):
            raise DeviceError(f"pos_ned_m must have shape ({n}, 3), got {pos.shape}")
        self.pos_ned_m = pos
        self.disturbances = tuple(self.disturbances)
        if n >= 2:
            self._rot = RotationSpline(self.times_s, self.q)
            self._pos = CubicSpline(self.times_s, pos)

    @classmethod
    def static(cls, q: ArrayLike = (1.0, 0.0, 0.0, 0.0), pos_ned_m: ArrayLike = (0.0, 0.0, 0.0), *,
               earth: EarthField | None = None, disturbances: Sequence[Disturbance] = ()) -> MotionTrack:
        """A device lying still at orientation ``q`` (sensor-to-NED) forever."""
        return cls(np.zeros(1), np.asarray(q, dtype=np.float64)[None], np.asarray(pos_ned_m, dtype=np.float64)[None],
                   earth or EarthField(), tuple(disturbances))

    @classmethod
    def from_animation(cls, animation: Animation, joint: str | int, *, offset: ArrayLike = (0.0, 0.0, 0.0),
                       mount: ArrayLike = (1.0, 0.0, 0.0, 0.0), length_scale_m: float | None = None,
                       earth: EarthField | None = None, disturbances: Sequence[Disturbance] = (),
                       smooth_hz: float | None = 8.0,
                       kinematics: tuple[Array, Array] | None = None) -> MotionTrack:
        """The motion of a device strapped to ``joint`` of a Y-up clip (BVH), in NED.

        ``offset``: the device's position in the joint's local axes (clip units). ``mount``: sensor-to-joint
        rotation in the joint's local (Y-up) axes. ``length_scale_m``: metres per clip unit; None scales the
        skeleton to a 1.70 m subject (BVH units vary: centimetres, inches, CMU's 1/0.45 inch). The clip's forward
        (+Z) faces north. ``smooth_hz``: cut-off of a zero-phase low-pass (4th-order Butterworth, the usual
        treatment of marker data in biomechanics) applied to the segment's position and orientation before they are
        differentiated — mocap jitter of a millimetre at 120 Hz would otherwise read as tens of m/s²; None keeps
        the clip as it is. ``kinematics``: ``animation.forward_kinematics()`` when the caller has it already (one
        clip worn by many devices).
        """
        if length_scale_m is None:
            length_scale_m = SUBJECT_HEIGHT_M / animation.skeleton.height()
        j = animation.skeleton.index(joint) if isinstance(joint, str) else int(joint)
        if not 0 <= j < len(animation.skeleton):
            raise DeviceError(f"joint index {j} out of range for a {len(animation.skeleton)}-joint skeleton")
        if not length_scale_m > 0:
            raise DeviceError(f"length_scale_m must be positive, got {length_scale_m}")
        world_pos, world_rot = animation.forward_kinematics() if kinematics is None else kinematics
        rot = world_rot[:, j]
        pos_yup = world_pos[:, j] + quat.rotate(rot, np.asarray(offset, dtype=np.float64))
        q_yup = quat.multiply(rot, np.asarray(mount, dtype=np.float64))
        q_ned = quat.make_continuous(quat.multiply(frames.NED_FROM_YUP, q_yup))
        pos_ned = frames.convert_vectors(frames.NED_FROM_YUP, pos_yup) * length_scale_m
        if smooth_hz is not None and animation.n_frames > 12 and smooth_hz < animation.rate_hz / 2:
            sos = butter_lowpass_sos(4, smooth_hz, animation.rate_hz)
            pad = min(3 * (2 * len(sos) + 1), animation.n_frames - 1)
            pos_ned = sosfiltfilt(sos, pos_ned, pad)
            q_ned = quat.normalize(sosfiltfilt(sos, q_ned, pad))
        return cls(animation.times_s(), q_ned, pos_ned, earth or EarthField(), tuple(disturbances))

    @property
    def start_s(self) -> float:
        return float(self.times_s[0])

    @property
    def end_s(self) -> float:
        return float(self.times_s[-1])

    def evaluate(self, t_s: ArrayLike) -> SensorSignals:
        """True signals at times ``t_s`` (any, e.g. a 256 Hz grid or a drifting device clock)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        n = t.shape[0]
        if self.times_s.shape[0] == 1:
            q = np.broadcast_to(self.q[0], (n, 4)).copy()
            pos = np.broadcast_to(self.pos_ned_m[0], (n, 3)).copy()
            gyr = np.zeros((n, 3))
            acc_world = np.zeros((n, 3))
        else:
            tc = np.clip(t, self.times_s[0], self.times_s[-1])
            inside = ((t >= self.times_s[0]) & (t <= self.times_s[-1]))[:, None]
            q, rate = self._rot.evaluate(tc)
            gyr = np.where(inside, rate, 0.0)
            pos, acc = self._pos.evaluate(tc, (0, 2))
            acc_world = np.where(inside, acc, 0.0)
        world_to_sensor = quat.conjugate(q)
        mag_world = np.broadcast_to(self.earth.vector_ned(), (n, 3)).copy()
        for d in self.disturbances:
            mag_world = mag_world + d.field_ut(t, pos)
        # both vectors into the sensor frame in one go (the same arithmetic per vector)
        sensed = quat.rotate(world_to_sensor[:, None, :], np.stack([acc_world - GRAVITY_NED, mag_world], axis=1))
        return SensorSignals(t, q, gyr, sensed[:, 0], sensed[:, 1], pos)


def min_jerk(s: ArrayLike) -> Array:
    """The minimum-jerk profile 10s³ − 15s⁴ + 6s⁵ on [0, 1] (clamped outside): zero rate and acceleration at
    both ends, the way a servo or a hand moves between two poses."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def turn_track(q_start: ArrayLike, axis_ned: ArrayLike, angle_rad: float, duration_s: float, *,
               start_s: float = 0.0, pos_ned_m: ArrayLike = (0.0, 0.0, 0.0), rate_hz: float = 200.0,
               earth: EarthField | None = None) -> MotionTrack:
    """A smooth (minimum-jerk) rotation by ``angle_rad`` about a fixed world axis, from ``q_start``."""
    if not duration_s > 0:
        raise DeviceError(f"duration_s must be positive, got {duration_s}")
    n = max(int(np.ceil(duration_s * rate_hz)) + 1, 4)
    t = np.linspace(0.0, duration_s, n)
    axis = np.asarray(axis_ned, dtype=np.float64)
    q = quat.multiply(quat.from_axis_angle(axis, angle_rad * min_jerk(t / duration_s)), np.asarray(q_start))
    pos = np.broadcast_to(np.asarray(pos_ned_m, dtype=np.float64), (n, 3))
    return MotionTrack(start_s + t, q, pos, earth or EarthField())


def servo_pitch_track(duration_s: float = 11.0, *, amplitude_deg: float = 90.0, move_s: float = 0.5,
                      hold_s: float = 0.5, radius_m: float = 0.05, heading_deg: float = 0.0, lead_in_s: float = 1.0,
                      rate_hz: float = 512.0, earth: EarthField | None = None) -> MotionTrack:
    """The paper's servo platform (Figure 5): repeated pitch rotations 0 → ``amplitude_deg`` → 0.

    The device, level and facing ``heading_deg``, rests ``lead_in_s``, then the servo swings it nose-up and back
    in minimum-jerk moves of ``move_s`` with ``hold_s`` pauses, the device sitting ``radius_m`` above the servo's
    (east-pointing) axis so it also feels the arm's centripetal and tangential acceleration.
    """
    n = int(np.ceil(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    cycle = 2.0 * (move_s + hold_s)
    phase = np.mod(np.maximum(t - lead_in_s, 0.0), cycle)
    up = min_jerk(phase / move_s)
    down = min_jerk((phase - move_s - hold_s) / move_s)
    pitch = np.radians(amplitude_deg) * np.where(phase < move_s + hold_s, up, 1.0 - down)
    pitch = np.where(t < lead_in_s, 0.0, pitch)
    heading = quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(heading_deg))
    q = quat.multiply(heading, quat.from_axis_angle([0.0, 1.0, 0.0], pitch))
    pos = quat.rotate(q, np.array([0.0, 0.0, -radius_m]))
    return MotionTrack(t, q, pos, earth or EarthField())
