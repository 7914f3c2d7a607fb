"""The on-board orientation filter: Bachmann's complementary quaternion filter (as in Orient-2) and our improvements.

Owns :class:`FilterParams` (the switches and time constants: ``FilterParams.paper()`` is the plain filter,
``FilterParams()`` ours), :class:`OrientationFilter` (per-device state, stepped sample by sample or over a block, as
the firmware does at 256 Hz) and :func:`estimate_orientation` (a whole recording at once). Both run the same numba
kernel (:func:`_run`, plain Python without numba), so step-by-step and batch results are identical.

Contract: global frame NED (X north, Y east, Z down); output quaternions ``(w, x, y, z)`` float64,
sensor-to-global (``v_global = q ⊗ v_sensor ⊗ q*``). Inputs per sample: gyro rate (rad/s, sensor frame), specific
force (m/s²; at rest it points up, ``(0, 0, −g)`` in NED), magnetic field in any consistent unit (only its
direction, dip and norm relative to a learned reference are used; ``mag=None`` or zeros: no magnetometer, heading
from the gyro only). The first sample initialises from its absolute (TRIAD) estimate unless ``reset(q)`` gave one.
Bad input (shape, non-finite samples, rate, parameters) raises :class:`~orient2_core.errors.FilterError`. What each
improvement buys is measured in ``bench/filter_accuracy.py`` (bench/README.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.errors import FilterError
from orient2_core.jit import njit

__all__ = ["FilterParams", "OrientationFilter", "estimate_orientation"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FilterParams:
    """Tuning and switches of the orientation filter (our improved default; see ``paper()`` for the plain one).

    The paper's filter integrates ``q̇ = ½ q ⊗ ω`` and adds ``k (q_abs − q)``, ``q_abs`` from a TRIAD basis, only
    while ``| |a| − g | ≤ acc_tol_g · g``. Our switches, each on by default:

    - ``decouple``: inclination corrected from the accelerometer only, heading from the magnetometer only (a
      magnetic disturbance cannot tilt the estimate); ``gain_k`` then no longer acts, ``tau_acc_s``/``tau_mag_s`` do.
    - ``acc_lpf``: the accelerometer low-passed in the estimate's quasi-inertial frame (2nd-order Butterworth,
      VQF's idea): linear accelerations average out, gravity does not.
    - ``bias_est``: gyro bias from an integral of the corrections while turning slower than
      ``bias_motion_max_rad_s``, clipped to ``bias_max_rad_s``; ``rest``: at rest the bias is the low-passed gyro.
    - ``mag_gate``: a field whose norm or dip leaves the learned reference is not used for heading; a new steady
      field becomes the reference after ``mag_new_s``; every field is accepted for ``mag_first_s`` after start.
      ``mag_dip_acc``: the dip may also be judged against the accelerometer's down direction. ``mag_innov``: a field
      whose norm and dip match (seen through an estimate whose inclination it thereby confirms) but which would turn
      the heading by more than ``mag_innov_tol_rad`` is a disturbance that matched them by chance, not used; the
      tolerance widens by ``mag_innov_rate_rad_s`` per second since a field last agreed, so a heading that drifted
      while unaided is still corrected.
    - ``adaptive``: the heading gain starts as a running mean and decays to its steady value.
    - ``recover`` (needs ``decouple`` and ``gyro_range_rad_s``): after a saturated gyro, the field is judged by its
      norm only for ``recover_s``; once a detector low-pass shows the inclination ``recover_confirm_rad`` off,
      inclination and heading follow with ``recover_tau_s``; a quasi-static spell re-initialises from TRIAD (over
      the whole spell, up to ``recover_static_max_s``).
    - ``recover_axis``: first, for ``recover_axis_s`` after the gyro is back in range, the rotation it missed is
      measured by the magnetometer (which, unlike the accelerometer, the swing does not disturb): a railed gyro
      loses rotation about its railed axes only, so one angle about them is what turns the reference field, seen
      through the estimate, onto the measured one.
    """

    #: Bachmann gain k (1/s) of the paper's quaternion-error correction (used when ``decouple`` is off).
    gain_k: float = 0.5
    #: the accelerometer is trusted only when | |a| - g | <= acc_tol_g · g (inf: always).
    acc_tol_g: float = math.inf
    gravity_m_s2: float = 9.81
    decouple: bool = True
    #: inclination time constant (s) of the decoupled correction (the Butterworth's when ``acc_lpf`` is on).
    tau_acc_s: float = 3.0
    #: heading time constant (s) of the decoupled magnetometer correction.
    tau_mag_s: float = 9.0
    acc_lpf: bool = True
    bias_est: bool = True
    tau_bias_s: float = 20.0
    bias_max_rad_s: float = math.radians(2.0)
    #: the correction is attributed to bias only while the device turns slower than this (its lag would
    #: otherwise map the correction onto the wrong sensor axes).
    bias_motion_max_rad_s: float = math.radians(20.0)
    rest: bool = True
    rest_min_s: float = 1.5
    rest_tau_s: float = 0.5
    rest_gyr_th_rad_s: float = math.radians(2.0)
    rest_acc_th_m_s2: float = 0.5
    #: at rest, the bias follows the low-passed gyro with this time constant (s).
    rest_bias_tau_s: float = 1.0
    mag_gate: bool = True
    mag_norm_tol: float = 0.05
    mag_dip_tol_rad: float = math.radians(10.0)
    mag_ref_tau_s: float = 20.0
    mag_new_s: float = 20.0
    #: for this long after (re)initialisation every field is accepted and the reference is its running mean.
    mag_first_s: float = 5.0
    adaptive: bool = True
    #: the gyro's full scale (rad/s, e.g. ``math.radians(1200)``; the firmware passes its selected range): a sample
    #: with any axis beyond ``SATURATION_FRACTION`` of it is saturated. inf: unknown, saturation is never detected.
    gyro_range_rad_s: float = math.inf
    #: gross-error recovery after a saturated gyro (see the class docstring).
    recover: bool = True
    #: recovery lasts this long after the gyro is back in range, with the inclination and heading time constants
    #: shortened to ``recover_tau_s`` once a gross error is confirmed (``recover_confirm_rad``).
    recover_s: float = 4.0
    recover_tau_s: float = 0.75
    #: ... and ends at once with a TRIAD re-initialisation from accel and field when the device has been
    #: quasi-static (|a| within ``recover_static_tol_g`` of 1 g, turning slower than ``recover_static_rad_s``) for
    #: ``recover_static_s``.
    recover_static_s: float = 0.1
    #: ... and again on every quiet sample after it, over the spell so far, until the spell ends or lasts this long.
    recover_static_max_s: float = 1.0
    recover_static_tol_g: float = 0.1
    recover_static_rad_s: float = math.radians(30.0)
    #: the short time constants act only once a low-pass of ``recover_tau_s`` shows the inclination off by more
    #: than this (a brief saturation may have cost little; fast gains would only add the motion's accelerations).
    recover_confirm_rad: float = math.radians(20.0)
    #: the magnetometer gate also accepts a field whose dip, measured against the accelerometer's down direction
    #: (|a| within ``mag_dip_acc_tol_g`` of 1 g), matches the reference, so a wrong estimate cannot lock it out.
    mag_dip_acc: bool = True
    mag_dip_acc_tol_g: float = 0.05
    mag_innov: bool = True
    #: far beyond what a right estimate sees (a few degrees), and a partly disturbed field's heading (10-30°), which
    #: still helps a drifting gyro
    mag_innov_tol_rad: float = math.radians(45.0)
    #: how fast the heading may drift while no field agrees with it (a residual gyro bias, rad/s)
    mag_innov_rate_rad_s: float = math.radians(1.0)
    recover_axis: bool = True
    recover_axis_s: float = 0.25
    #: the missed angle is taken up with this time constant (s): the magnetometer's noise averaged over a few
    #: samples.
    recover_axis_tau_s: float = 0.05
    #: ... and when, at the end of ``recover_axis_s``, the field seen through the estimate is within this angle of
    #: the reference, the rest of the recovery goes without the short time constants (they are for a lost estimate,
    #: and a swinging limb's accelerations would only mislead them); the quasi-static re-initialisation stays.
    recover_axis_done_rad: float = math.radians(5.0)
    #: a rotation about the axis keeps the angle between it and the field: the fix acts only while the measured
    #: field makes the reference's angle with the axis within this (else the error is not about that axis alone).
    recover_axis_cone_rad: float = math.radians(5.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, (bool, np.bool_)):
                    raise FilterError(f"filter parameter {f.name} must be a bool, got {value!r}")
            elif not isinstance(value, (int, float)) or math.isnan(value) or value < 0.0 or (
                    math.isinf(value) and f.name not in ("acc_tol_g", "gyro_range_rad_s")):
                raise FilterError(f"filter parameter {f.name} must be a finite number >= 0, got {value!r}")
        if self.gravity_m_s2 <= 0.0:
            raise FilterError(f"gravity_m_s2 must be > 0, got {self.gravity_m_s2!r}")

    @classmethod
    def paper(cls, gain_k: float = 0.5, acc_tol_g: float = 0.1) -> FilterParams:
        """The plain Orient-2 / Bachmann filter: quaternion-error correction with gain k, |a| ≈ 1 g gate only."""
        return cls(gain_k=gain_k, acc_tol_g=acc_tol_g, decouple=False, acc_lpf=False, bias_est=False, rest=False,
                   mag_gate=False, adaptive=False, recover=False, mag_dip_acc=False, recover_axis=False)

    def replace(self, **changes: float | bool) -> FilterParams:
        """A copy with some fields changed (unknown names raise :class:`FilterError`)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise FilterError(f"unknown filter parameter(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)


# --- coefficient vector (derived once per rate and params; read by the kernel) -------------------------------------
(C_DT, C_K, C_ACC_TOL, C_G, C_DECOUPLE, C_ACC_LPF, C_K_ACC, C_B0, C_B1, C_B2, C_A1, C_A2, C_K_MAG, C_BIAS,
 C_K_BIAS, C_BIAS_MAX, C_REST, C_REST_N, C_K_REST, C_REST_GYR, C_REST_ACC, C_K_REST_BIAS, C_MAG_GATE, C_MAG_NORM,
 C_MAG_DIP, C_K_MAG_REF, C_MAG_NEW_N, C_ADAPTIVE, C_MAG_FIRST_N, C_BIAS_MOTION, C_SAT, C_REC_N,
 C_DIP_ACC, C_DIP_ACC_TOL, C_K_REC, C_RB0, C_RB1, C_RB2, C_RA1, C_RA2, C_QS_N, C_QS_ACC, C_QS_GYR,
 C_REC_CONF, C_AXIS, C_AXIS_N, C_K_AXIS, C_AXIS_DONE, C_AXIS_CONE, C_QS_MAX_N, C_INNOV, C_INNOV_TOL,
 C_INNOV_RATE) = range(53)
N_COEF = 53
#: a gyro axis reading beyond this fraction of the full scale counts as saturated (the ADC rails at the full scale
#: give the calibrated range within the per-axis scale errors, a few per cent).
SATURATION_FRACTION = 0.97
#: the railed-axis fix needs both fields at least this far (share of the norm) from the axis, about 17°
AXIS_MIN_PERP = 0.3

# --- state vector -------------------------------------------------------------------------------------------------
S_Q = 0  # 4: the estimate
S_BIAS = 4  # 3: gyro bias (rad/s)
S_LP1 = 7  # 3 + 3: Butterworth states of the quasi-inertial accel low-pass
S_LP2 = 10
S_GYR_LP = 13  # 3: rest detection low-passes
S_ACC_LP = 16  # 3
S_REST_N = 19  # samples the rest condition has held
S_MAG_NORM = 20  # learned reference norm and dip of the field
S_MAG_DIP = 21
S_CAND_NORM = 22  # a candidate new field while disturbed
S_CAND_DIP = 23
S_CAND_N = 24  # samples the candidate has stayed steady
S_INIT = 25  # 0: initialise from the next sample's absolute estimate; 1: q given, initialise the rest; 2: running
S_MAG_N = 26  # magnetometer samples accepted so far (adaptive heading gain)
S_AT_REST = 27
S_MAG_DIST = 28
S_N = 29  # samples since initialisation
S_REC_N = 30  # recovery: samples since the gyro was last saturated (>= C_REC_N: not recovering)
S_MAG_ADAPT = 31  # 1 while the start-up heading gain (a running mean) is above the steady one
S_QS_N = 32  # recovery: consecutive quasi-static samples, their mean specific force and field in the estimate's
S_QS_UP = 33  # frame (3 + 3), and how many of those fields had the reference norm
S_QS_MAG = 36
S_QS_MAG_N = 39
S_LPR = 40  # 3 + 3: the fast (recover_tau_s) quasi-inertial accel low-pass of a recovery
S_REC_CONF = 46  # 1 once the fast low-pass has confirmed a gross inclination error (> recover_confirm_rad)
S_RAIL = 47  # 3: the last saturation's railed axes (signed, global frame, summed): the missed rotation's axis
S_AXIS_OK = 50  # 1 once the railed-axis fix has brought the field into agreement (no fast gains this recovery)
S_AXIS_ANGLE = 51  # the railed-axis fix applied so far (rad about S_RAIL), kept only if the field then agrees
S_UNCONF_N = 52  # samples since a field last agreed with the estimate's heading (within mag_innov_tol_rad)
N_STATE = 53


def _gain(dt: float, tau: float) -> float:
    """Per-sample gain of a first-order low-pass with time constant tau (s); 1 for tau <= 0."""
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


def _butterworth(dt: float, tau: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of a 2nd-order Butterworth low-pass with cut-off sqrt(2)/(2π tau), bilinear transform
    (as VQF designs it)."""
    fc = math.sqrt(2.0) / (2.0 * math.pi * max(tau, 1e-9))
    cc = math.tan(math.pi * min(fc * dt, 0.499))
    d = cc * cc + math.sqrt(2.0) * cc + 1.0
    b0 = cc * cc / d
    return b0, 2.0 * b0, b0, 2.0 * (cc * cc - 1.0) / d, (1.0 - math.sqrt(2.0) * cc + cc * cc) / d


def _coefficients(params: FilterParams, rate_hz: float) -> Array:
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise FilterError(f"rate_hz must be a positive number, got {rate_hz!r}")
    dt = 1.0 / float(rate_hz)
    c = np.zeros(N_COEF)
    c[C_DT] = dt
    c[C_K] = params.gain_k
    c[C_ACC_TOL] = params.acc_tol_g
    c[C_G] = params.gravity_m_s2
    c[C_DECOUPLE] = params.decouple
    c[C_ACC_LPF] = params.acc_lpf
    c[C_K_ACC] = _gain(dt, params.tau_acc_s)
    c[C_B0:C_A2 + 1] = _butterworth(dt, params.tau_acc_s)
    c[C_RB0:C_RA2 + 1] = _butterworth(dt, params.recover_tau_s)
    c[C_K_MAG] = _gain(dt, params.tau_mag_s)
    c[C_BIAS] = params.bias_est
    c[C_K_BIAS] = 0.0 if params.tau_bias_s <= 0 else 1.0 / params.tau_bias_s
    c[C_BIAS_MAX] = params.bias_max_rad_s
    c[C_REST] = params.rest
    c[C_REST_N] = params.rest_min_s / dt
    c[C_K_REST] = _gain(dt, params.rest_tau_s)
    c[C_REST_GYR] = params.rest_gyr_th_rad_s
    c[C_REST_ACC] = params.rest_acc_th_m_s2
    c[C_K_REST_BIAS] = _gain(dt, params.rest_bias_tau_s)
    c[C_MAG_GATE] = params.mag_gate
    c[C_MAG_NORM] = params.mag_norm_tol
    c[C_MAG_DIP] = params.mag_dip_tol_rad
    c[C_K_MAG_REF] = _gain(dt, params.mag_ref_tau_s)
    c[C_MAG_NEW_N] = params.mag_new_s / dt
    c[C_ADAPTIVE] = params.adaptive
    c[C_MAG_FIRST_N] = params.mag_first_s / dt
    c[C_BIAS_MOTION] = params.bias_motion_max_rad_s
    c[C_SAT] = SATURATION_FRACTION * params.gyro_range_rad_s if params.recover and params.decouple else math.inf
    c[C_REC_N] = max(params.recover_s / dt, 1.0)
    c[C_K_REC] = _gain(dt, params.recover_tau_s)
    c[C_QS_N] = max(params.recover_static_s / dt, 1.0)
    c[C_QS_MAX_N] = max(params.recover_static_max_s / dt, c[C_QS_N])
    c[C_QS_ACC] = params.recover_static_tol_g
    c[C_QS_GYR] = params.recover_static_rad_s
    c[C_REC_CONF] = params.recover_confirm_rad
    c[C_DIP_ACC] = params.mag_dip_acc
    c[C_DIP_ACC_TOL] = params.mag_dip_acc_tol_g
    c[C_AXIS] = params.recover_axis
    c[C_AXIS_N] = math.ceil(params.recover_axis_s / dt)  # a whole number of samples: its last one is judged
    c[C_K_AXIS] = _gain(dt, params.recover_axis_tau_s)
    c[C_AXIS_DONE] = params.recover_axis_done_rad
    c[C_AXIS_CONE] = params.recover_axis_cone_rad
    c[C_INNOV] = params.mag_innov
    c[C_INNOV_TOL] = params.mag_innov_tol_rad
    c[C_INNOV_RATE] = params.mag_innov_rate_rad_s * dt
    return c


# --- numba kernel and its small quaternion helpers (model.quat is vectorised numpy, not callable here) -----
# Small vectors are tuples (no heap allocation in the loop); the state lives in one float64 array.

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@njit(cache=True, inline="always")
def _qmul(p: Quat, q: Quat) -> Quat:
    return (p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
            p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
            p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
            p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0])


@njit(cache=True, inline="always")
def _rot(q: Quat, v: Vec3) -> Vec3:
    """q ⊗ v ⊗ q* for a unit quaternion q."""
    w, x, y, z = q
    tx = 2.0 * (y * v[2] - z * v[1])
    ty = 2.0 * (z * v[0] - x * v[2])
    tz = 2.0 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz, v[2] + w * tz + x * ty - y * tx)


@njit(cache=True, inline="always")
def _conj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


@njit(cache=True, inline="always")
def _normalized(q: Quat) -> Quat:
    n = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)


@njit(cache=True, inline="always")
def _from_rotvec(r: Vec3) -> Quat:
    angle = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    s = 0.5 if angle < 1e-12 else math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), r[0] * s, r[1] * s, r[2] * s)


@njit(cache=True, inline="always")
def _to_rotvec(q: Quat) -> Vec3:
    sign = 1.0 if q[0] >= 0.0 else -1.0
    vn = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    k = 2.0 * sign if vn < 1e-12 else 2.0 * math.atan2(vn, abs(q[0])) / vn * sign
    return (k * q[1], k * q[2], k * q[3])


@njit(cache=True, inline="always")
def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _norm3(v: Vec3) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@njit(cache=True, inline="always")
def _axpy(k: float, x: Vec3, y: Vec3) -> Vec3:
    """k·x + y."""
    return (k * x[0] + y[0], k * x[1] + y[1], k * x[2] + y[2])


@njit(cache=True, inline="always")
def _get3(s: Array, i: int) -> Vec3:
    return (s[i], s[i + 1], s[i + 2])


@njit(cache=True, inline="always")
def _set3(s: Array, i: int, v: Vec3) -> None:
    s[i], s[i + 1], s[i + 2] = v[0], v[1], v[2]


@njit(cache=True)
def _triad(down_s: Vec3, mag_s: Vec3, north_fallback_s: Vec3) -> Quat:
    """Sensor-to-NED quaternion from the down direction and a field (north from its part orthogonal to down).

    ``north_fallback_s`` is used when the field is absent or parallel to down, and the sensor axis most orthogonal
    to down when that is parallel too. ``down_s`` must not be zero.
    """
    inv = 1.0 / _norm3(down_s)
    d = (down_s[0] * inv, down_s[1] * inv, down_s[2] * inv)
    n = _axpy(-_dot(mag_s, d), d, mag_s)
    if _norm3(n) <= 1e-9 * _norm3(mag_s) or _norm3(mag_s) == 0.0:
        n = _axpy(-_dot(north_fallback_s, d), d, north_fallback_s)
    if _norm3(n) <= 1e-9 * _norm3(north_fallback_s) or _norm3(north_fallback_s) == 0.0:
        ax, ay, az = abs(d[0]), abs(d[1]), abs(d[2])
        axis = (1.0, 0.0, 0.0) if ax <= ay and ax <= az else ((0.0, 1.0, 0.0) if ay <= az else (0.0, 0.0, 1.0))
        n = _axpy(-_dot(axis, d), d, axis)
    inv = 1.0 / _norm3(n)
    n = (n[0] * inv, n[1] * inv, n[2] * inv)
    e = (d[1] * n[2] - d[2] * n[1], d[2] * n[0] - d[0] * n[2], d[0] * n[1] - d[1] * n[0])
    # rows of the sensor-to-global matrix are the global axes (north, east, down) in sensor coordinates
    m00, m01, m02 = n
    m10, m11, m12 = e
    m20, m21, m22 = d
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return _normalized(q)


@njit(cache=True, inline="always")
def _get_q(s: Array) -> Quat:
    return (s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3])


@njit(cache=True)
def _lowpass(c: Array, s: Array, x: Vec3, b0: int, st: int) -> Vec3:
    """One step of a 2nd-order Butterworth (transposed direct form II) on the quasi-inertial accel: coefficients
    (b0, b1, b2, a1, a2) from index ``b0`` of ``c``, its two 3-vector states from index ``st`` of ``s``."""
    y = _axpy(c[b0], x, _get3(s, st))
    _set3(s, st, _axpy(c[b0 + 1], x, _axpy(-c[b0 + 3], y, _get3(s, st + 3))))
    _set3(s, st + 3, _axpy(c[b0 + 2], x, (-c[b0 + 4] * y[0], -c[b0 + 4] * y[1], -c[b0 + 4] * y[2])))
    return y


@njit(cache=True)
def _rotate_lpf(s: Array, r: Quat) -> None:
    """Carry the accel low-passes along a correction r of the estimate (so they stay in the estimate's frame)."""
    for st in (S_LP1, S_LP2, S_LPR, S_LPR + 3):
        _set3(s, st, _rot(r, _get3(s, st)))


@njit(cache=True)
def _lpf_steady(c: Array, s: Array, x: Vec3, b0: int, st: int) -> None:
    """Set a low-pass (as in :func:`_lowpass`) to its steady state for a constant input x."""
    k1 = 1.0 - c[b0]  # steady state of the transposed direct form at input x
    k2 = c[b0 + 2] - c[b0 + 4]
    _set3(s, st, (x[0] * k1, x[1] * k1, x[2] * k1))
    _set3(s, st + 3, (x[0] * k2, x[1] * k2, x[2] * k2))


@njit(cache=True)
def _field_dip(q: Quat, mag: Vec3) -> tuple[float, float]:
    mg = _rot(q, mag)
    norm = _norm3(mg)
    return norm, math.asin(max(-1.0, min(1.0, mg[2] / norm)))


@njit(cache=True)
def _initialise(c: Array, s: Array, acc: Vec3, mag: Vec3, has_mag: bool) -> None:
    if s[S_INIT] == 0.0 and _norm3(acc) > 0.0:  # no specific force (free fall): keep the given/identity start
        q = _triad((-acc[0], -acc[1], -acc[2]), mag if has_mag else (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q
    q = _get_q(s)
    _lpf_steady(c, s, _rot(q, acc), C_B0, S_LP1)
    _set3(s, S_GYR_LP, (0.0, 0.0, 0.0))
    _set3(s, S_ACC_LP, acc)
    s[S_REST_N] = 0.0
    s[S_MAG_N] = 0.0
    if has_mag:
        norm, dip = _field_dip(q, mag)
        s[S_MAG_NORM], s[S_MAG_DIP] = norm, dip
        s[S_CAND_NORM], s[S_CAND_DIP] = norm, dip
    else:
        s[S_MAG_NORM] = 0.0
    s[S_CAND_N] = 0.0
    s[S_UNCONF_N] = 0.0
    s[S_N] = 0.0
    s[S_REC_N] = c[C_REC_N]
    s[S_MAG_ADAPT] = c[C_ADAPTIVE]
    s[S_INIT] = 2.0


@njit(cache=True)
def _mag_usable(c: Array, s: Array, q: Quat, mag: Vec3, acc: Vec3, recovering: bool) -> bool:
    """Field gating on norm and dip against the learned reference; learns the reference and new fields."""
    norm, dip = _field_dip(q, mag)
    if s[S_MAG_NORM] <= 0.0:  # first field seen (the run started without one)
        s[S_MAG_NORM], s[S_MAG_DIP], s[S_CAND_NORM], s[S_CAND_DIP] = norm, dip, norm, dip
    if c[C_MAG_GATE] == 0.0:
        return True
    s[S_UNCONF_N] += 1.0
    norm_ok = abs(norm - s[S_MAG_NORM]) <= c[C_MAG_NORM] * s[S_MAG_NORM]
    if recovering:  # the estimate is known to be wrong, so is the dip seen through it: judge the norm, learn nothing
        return norm_ok
    if s[S_N] < c[C_MAG_FIRST_N]:  # start-up: the inclination may still be converging, so is the dip
        k = 1.0 / max(s[S_N], 1.0)
        s[S_MAG_NORM] += k * (norm - s[S_MAG_NORM])
        s[S_MAG_DIP] += k * (dip - s[S_MAG_DIP])
        s[S_UNCONF_N] = 0.0
        return True
    ok = norm_ok and abs(dip - s[S_MAG_DIP]) <= c[C_MAG_DIP]
    seen_ok = ok  # the dip seen through the estimate matches: its inclination is consistent with the field
    an = _norm3(acc)
    if norm_ok and not ok and c[C_DIP_ACC] != 0.0 and an > 0.0 and abs(an - c[C_G]) <= c[C_DIP_ACC_TOL] * c[C_G]:
        # the dip against the accelerometer's down (-acc): independent of the estimate, so a wrong inclination
        # cannot lock a clean field out
        dip = math.asin(max(-1.0, min(1.0, -_dot(mag, acc) / (norm * an))))
        ok = abs(dip - s[S_MAG_DIP]) <= c[C_MAG_DIP]
    if seen_ok and c[C_INNOV] != 0.0:  # ... and the heading it would give (FilterParams.mag_innov)
        mg = _rot(q, mag)
        innov = abs(math.atan2(mg[1], mg[0]))
        if innov <= c[C_INNOV_TOL]:
            s[S_UNCONF_N] = 0.0
        elif innov > c[C_INNOV_TOL] + c[C_INNOV_RATE] * s[S_UNCONF_N]:
            return False
    if ok:
        k = c[C_K_MAG_REF]
        s[S_MAG_NORM] += k * (norm - s[S_MAG_NORM])
        s[S_MAG_DIP] += k * (dip - s[S_MAG_DIP])
        s[S_CAND_N] = 0.0
        return True
    steady = abs(norm - s[S_CAND_NORM]) <= c[C_MAG_NORM] * s[S_CAND_NORM] and abs(dip - s[S_CAND_DIP]) <= c[C_MAG_DIP]
    if steady:
        s[S_CAND_N] += 1.0
        k = c[C_K_MAG_REF]
        s[S_CAND_NORM] += k * (norm - s[S_CAND_NORM])
        s[S_CAND_DIP] += k * (dip - s[S_CAND_DIP])
        if s[S_CAND_N] >= c[C_MAG_NEW_N]:
            s[S_MAG_NORM], s[S_MAG_DIP] = s[S_CAND_NORM], s[S_CAND_DIP]
            s[S_CAND_N] = 0.0
            return True
    else:
        s[S_CAND_NORM], s[S_CAND_DIP], s[S_CAND_N] = norm, dip, 0.0
    return False


@njit(cache=True, inline="always")
def _railed(rate: float, limit: float) -> float:
    """+1 / -1 for a gyro axis railed positive / negative, 0 in range."""
    return 0.0 if abs(rate) < limit else (1.0 if rate > 0.0 else -1.0)


@njit(cache=True)
def _field_angle(s: Array, q: Quat, mag: Vec3) -> float:
    """Angle (rad) between the reference field and the measured one seen through the estimate q."""
    seen = _rot(q, mag)
    ref = (math.cos(s[S_MAG_DIP]), 0.0, math.sin(s[S_MAG_DIP]))
    return math.acos(max(-1.0, min(1.0, _dot(seen, ref) / _norm3(seen))))


@njit(cache=True)
def _railed_axis_fix(c: Array, s: Array, q: Quat, mag: Vec3) -> tuple[Quat, bool]:
    """Recovery's first step: turn the estimate about the last saturation's railed axis by part of the angle that
    maps the reference field onto the measured field seen through the estimate. The axis is held in the global
    frame, where an error the gyro left stays put while the device goes on turning. The turn is summed in
    ``S_AXIS_ANGLE``, to be taken back if the field does not agree at the window's end (the error was then not about
    that axis). Nothing when the field's norm is off, when either field is too close to the axis to show an angle
    about it, or when the field's angle to the axis changed (a turn about the axis keeps it). Returns the estimate
    and whether it was turned."""
    u = _get3(s, S_RAIL)
    un = _norm3(u)
    ref = s[S_MAG_NORM]
    if un == 0.0 or ref <= 0.0 or abs(_norm3(mag) - ref) > c[C_MAG_NORM] * ref:
        return q, False
    u = (u[0] / un, u[1] / un, u[2] / un)
    seen = _rot(q, mag)
    ref_g = (ref * math.cos(s[S_MAG_DIP]), 0.0, ref * math.sin(s[S_MAG_DIP]))
    pu, mu = _dot(ref_g, u), _dot(seen, u)
    p = _axpy(-pu, u, ref_g)
    m = _axpy(-mu, u, seen)
    pn, mn = _norm3(p), _norm3(m)
    if min(pn, mn) < AXIS_MIN_PERP * ref or abs(math.atan2(pn, pu) - math.atan2(mn, mu)) > c[C_AXIS_CONE]:
        return q, False
    cross = (p[1] * m[2] - p[2] * m[1], p[2] * m[0] - p[0] * m[2], p[0] * m[1] - p[1] * m[0])
    angle = -math.atan2(_dot(u, cross), _dot(p, m)) * c[C_K_AXIS]
    s[S_AXIS_ANGLE] += angle
    return _about_rail(s, q, angle), True


@njit(cache=True)
def _about_rail(s: Array, q: Quat, angle: float) -> Quat:
    """The estimate q turned (globally) by ``angle`` about the last saturation's railed axis."""
    u = _get3(s, S_RAIL)
    f = angle / _norm3(u)
    return _normalized(_qmul(_from_rotvec((u[0] * f, u[1] * f, u[2] * f)), q))


@njit(cache=True)
def _quiet_update(c: Array, s: Array, q_gyro: Quat, q: Quat, acc: Vec3, mag: Vec3, quiet: bool,
                  field_ok: bool) -> tuple[Quat, bool]:
    """Recovery: average the specific force and field in the estimate's frame over a quasi-static spell; once it
    has lasted ``recover_static_s``, re-initialise the estimate from their TRIAD, and again on every further quiet
    sample (a longer average, a better estimate) until the spell ends or lasts ``recover_static_max_s``: then the
    recovery is over. Returns the estimate and whether it was re-initialised."""
    if not quiet:
        if s[S_QS_N] >= c[C_QS_N]:  # the spell that re-initialised the estimate is over
            s[S_REC_N] = c[C_REC_N]
        s[S_QS_N], s[S_QS_MAG_N] = 0.0, 0.0
        return q, False
    r = _qmul(q, _conj(q_gyro))  # this sample's correction of the estimate's frame
    n = s[S_QS_N] + 1.0
    s[S_QS_N] = n
    up = _rot(r, _get3(s, S_QS_UP))
    up = _axpy(1.0 / n, _axpy(-1.0, up, _rot(q, acc)), up)
    _set3(s, S_QS_UP, up)
    field = _rot(r, _get3(s, S_QS_MAG))
    if field_ok:
        s[S_QS_MAG_N] += 1.0
        field = _axpy(1.0 / s[S_QS_MAG_N], _axpy(-1.0, field, _rot(q, mag)), field)
    _set3(s, S_QS_MAG, field)
    if n < c[C_QS_N]:
        return q, False
    # TRIAD in the estimate's frame (heading kept when too few fields were clean) rotates it onto NED
    t = _triad((-up[0], -up[1], -up[2]), field if s[S_QS_MAG_N] >= 0.5 * n else (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    q = _normalized(_qmul(t, q))
    _set3(s, S_QS_UP, _rot(t, up))  # the averages follow the estimate's frame
    _set3(s, S_QS_MAG, _rot(t, field))
    _lpf_steady(c, s, (0.0, 0.0, -c[C_G]), C_B0, S_LP1)
    s[S_REC_CONF] = 0.0
    if n >= c[C_QS_MAX_N]:
        s[S_REC_N] = c[C_REC_N]
        s[S_QS_N], s[S_QS_MAG_N] = 0.0, 0.0
    return q, True


@njit(cache=True)
def _rest_update(c: Array, s: Array, gyr: Vec3, acc: Vec3) -> None:
    k = c[C_K_REST]
    glp = _get3(s, S_GYR_LP)
    alp = _get3(s, S_ACC_LP)
    glp = _axpy(k, _axpy(-1.0, glp, gyr), glp)
    alp = _axpy(k, _axpy(-1.0, alp, acc), alp)
    _set3(s, S_GYR_LP, glp)
    _set3(s, S_ACC_LP, alp)
    still = (_norm3(_axpy(-1.0, glp, gyr)) <= c[C_REST_GYR] and _norm3(_axpy(-1.0, alp, acc)) <= c[C_REST_ACC]
             and _norm3(glp) <= c[C_BIAS_MAX] + c[C_REST_GYR])
    s[S_REST_N] = s[S_REST_N] + 1.0 if still else 0.0
    s[S_AT_REST] = 1.0 if s[S_REST_N] >= c[C_REST_N] else 0.0
    if s[S_AT_REST] == 1.0:
        b = _get3(s, S_BIAS)
        _set3(s, S_BIAS, _axpy(c[C_K_REST_BIAS], _axpy(-1.0, b, glp), b))


@njit(cache=True)
def _run(gyr: Array, acc: Array, mag: Array, c: Array, s: Array, out: Array) -> None:
    """Advance the filter state ``s`` over n samples, writing each estimate to ``out`` (n, 4)."""
    dt = c[C_DT]
    g = c[C_G]
    lpf = c[C_ACC_LPF] != 0.0
    for i in range(gyr.shape[0]):
        a = (acc[i, 0], acc[i, 1], acc[i, 2])
        m = (mag[i, 0], mag[i, 1], mag[i, 2])
        has_mag = _norm3(m) > 0.0
        if s[S_INIT] < 2.0:
            _initialise(c, s, a, m, has_mag)
            out[i, 0], out[i, 1], out[i, 2], out[i, 3] = _get_q(s)
            continue
        s[S_N] += 1.0
        gi = (gyr[i, 0], gyr[i, 1], gyr[i, 2])
        sat = abs(gi[0]) >= c[C_SAT] or abs(gi[1]) >= c[C_SAT] or abs(gi[2]) >= c[C_SAT]
        if sat:  # the integrated rotation is wrong by an unknown amount: recover once the gyro is back in range
            if s[S_AXIS_ANGLE] != 0.0:  # railed again before the field confirmed the fix: take it back
                q_back = _about_rail(s, _get_q(s), -s[S_AXIS_ANGLE])
                s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q_back
                s[S_AXIS_ANGLE] = 0.0
            if s[S_REC_N] >= c[C_AXIS_N]:  # a new saturation, not the same one resumed
                _set3(s, S_RAIL, (0.0, 0.0, 0.0))
            s[S_AXIS_OK] = 0.0
            _set3(s, S_RAIL, _axpy(1.0, _rot(_get_q(s), (_railed(gi[0], c[C_SAT]), _railed(gi[1], c[C_SAT]),
                                                     _railed(gi[2], c[C_SAT]))), _get3(s, S_RAIL)))
            s[S_REC_N] = 0.0
            if s[S_REC_CONF] == 0.0:  # the detector starts from "the estimate is right"
                _lpf_steady(c, s, (0.0, 0.0, -g), C_RB0, S_LPR)
        recovering = s[S_REC_N] < c[C_REC_N]
        if c[C_REST] != 0.0:
            _rest_update(c, s, gi, a)
        # gyro integration, exact for a constant rate over the sample: q ⊗ exp(½ ω dt)
        q0 = _get_q(s)
        w = _axpy(-1.0, _get3(s, S_BIAS), gi)
        q_gyro = _qmul(q0, _from_rotvec((w[0] * dt, w[1] * dt, w[2] * dt)))
        q = q_gyro
        an = _norm3(a)
        acc_ok = an > 0.0 and abs(an - g) <= c[C_ACC_TOL] * g
        if recovering:  # every sample with the gyro in range (the low-pass averages linear accelerations out)
            acc_ok = not sat and an > 0.0
            s[S_REC_N] += 0.0 if sat else 1.0
        axis_fixed = False
        if recovering and not sat and c[C_AXIS] != 0.0 and s[S_REC_N] <= c[C_AXIS_N]:
            if has_mag:
                q, axis_fixed = _railed_axis_fix(c, s, q, m)
            if s[S_REC_N] == c[C_AXIS_N] and s[S_AXIS_ANGLE] != 0.0:  # the window's end: keep the fix or take it back
                ref = s[S_MAG_NORM]
                if (has_mag and abs(_norm3(m) - ref) <= c[C_MAG_NORM] * ref
                        and _field_angle(s, q, m) <= c[C_AXIS_DONE]):
                    s[S_AXIS_OK] = 1.0
                else:
                    q = _about_rail(s, q, -s[S_AXIS_ANGLE])
                s[S_AXIS_ANGLE] = 0.0
        mag_ok = has_mag and not sat and _mag_usable(c, s, q, m, a, recovering)
        s[S_MAG_DIST] = 0.0 if mag_ok or not has_mag else 1.0
        gross = axis_fixed  # this sample's correction fixes a (confirmed) gross error: not evidence of gyro bias
        if c[C_DECOUPLE] == 0.0:
            # the paper: q̇ += k (q_abs - q), with q_abs from TRIAD (current north when the field is unusable)
            down_s = (-a[0], -a[1], -a[2])
            if lpf:
                up_s = _rot(_conj(q), _lowpass(c, s, _rot(q, a), C_B0, S_LP1))
                down_s = (-up_s[0], -up_s[1], -up_s[2])
            if acc_ok:
                north_s = _rot(_conj(q), (1.0, 0.0, 0.0))
                q_abs = _triad(down_s, m if mag_ok else north_s, north_s)
                sign = 1.0 if q_abs[0] * q[0] + q_abs[1] * q[1] + q_abs[2] * q[2] + q_abs[3] * q[3] >= 0.0 else -1.0
                k = c[C_K] * dt
                q = _normalized((q[0] + k * (sign * q_abs[0] - q0[0]), q[1] + k * (sign * q_abs[1] - q0[1]),
                                 q[2] + k * (sign * q_abs[2] - q0[2]), q[3] + k * (sign * q_abs[3] - q0[3])))
        else:
            if acc_ok:
                if recovering:  # the fast low-pass: a detector until it confirms a gross error, then the correction
                    up_g = _lowpass(c, s, _rot(q, a), C_RB0, S_LPR)
                    if (s[S_REC_CONF] == 0.0 and not axis_fixed and s[S_AXIS_OK] == 0.0
                            and math.atan2(math.hypot(up_g[0], up_g[1]), -up_g[2]) > c[C_REC_CONF]):
                        s[S_REC_CONF] = 1.0
                confirmed = recovering and s[S_REC_CONF] != 0.0
                gross = confirmed
                if confirmed:
                    k_acc = 1.0
                elif lpf:
                    up_g = _lowpass(c, s, _rot(q, a), C_B0, S_LP1)
                    k_acc = 1.0
                else:
                    up_g = _rot(q, a)
                    k_acc = c[C_K_ACC]
                # rotate the estimated "up" towards (0, 0, -1): about up × (0, 0, -1), by k_acc of the angle
                un = _norm3(up_g)
                if un > 0.0:
                    ux, uy, uz = up_g[0] / un, up_g[1] / un, up_g[2] / un
                    sn = math.sqrt(ux * ux + uy * uy)
                    if sn > 1e-12:
                        f = k_acc * math.atan2(sn, -uz) / sn
                        r = _from_rotvec((-uy * f, ux * f, 0.0))
                        q = _qmul(r, q)
                        if lpf or recovering:
                            _rotate_lpf(s, r)
                if confirmed and s[S_REC_N] >= c[C_REC_N]:  # recovered: the slow low-pass starts from "up"
                    _lpf_steady(c, s, (0.0, 0.0, -g), C_B0, S_LP1)
                    s[S_REC_CONF] = 0.0
            if mag_ok:
                mg = _rot(q, m)
                heading_err = math.atan2(mg[1], mg[0])
                k_mag = c[C_K_MAG]
                s[S_MAG_N] += 1.0
                if s[S_MAG_ADAPT] != 0.0:  # running mean until its gain falls to the steady one
                    if 1.0 / s[S_MAG_N] > k_mag:
                        k_mag = 1.0 / s[S_MAG_N]
                    else:
                        s[S_MAG_ADAPT] = 0.0
                if recovering and s[S_REC_CONF] != 0.0:
                    k_mag = max(k_mag, c[C_K_REC])
                r = (math.cos(-0.5 * k_mag * heading_err), 0.0, 0.0, math.sin(-0.5 * k_mag * heading_err))
                q = _qmul(r, q)
                if lpf or recovering:
                    _rotate_lpf(s, r)
        q = _normalized(q)
        if recovering:
            quiet = not sat and abs(an - g) <= c[C_QS_ACC] * g and _norm3(gi) <= c[C_QS_GYR]
            field_ok = has_mag and (c[C_MAG_GATE] == 0.0
                                    or abs(_norm3(m) - s[S_MAG_NORM]) <= c[C_MAG_NORM] * s[S_MAG_NORM])
            q, snapped = _quiet_update(c, s, q_gyro, q, a, m, quiet, field_ok)
            gross = gross or snapped
        if c[C_BIAS] != 0.0 and s[S_AT_REST] == 0.0 and _norm3(w) <= c[C_BIAS_MOTION] and not gross:
            # integral term: the correction this sample, as a sensor-frame rotation, drives the bias
            b = _axpy(-c[C_K_BIAS], _to_rotvec(_qmul(_conj(q_gyro), q)), _get3(s, S_BIAS))
            bn = _norm3(b)
            if bn > c[C_BIAS_MAX]:
                f = c[C_BIAS_MAX] / bn
                b = (b[0] * f, b[1] * f, b[2] * f)
            _set3(s, S_BIAS, b)
        s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = q


def _as_samples(name: str, x: ArrayLike | None, n: int | None) -> Array:
    if x is None:
        if n is None:
            raise FilterError(f"{name} is required")
        return np.zeros((n, 3))
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise FilterError(f"{name} must have shape {want}, got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise FilterError(f"{name} has a non-finite value at sample {bad}")
    return arr


class OrientationFilter:
    """One device's filter state, advanced sample by sample (firmware loop) or in blocks.

    >>> f = OrientationFilter(256.0)
    >>> q = f.step([0.0, 0.0, 0.0], [0.0, 0.0, -9.81], [20.0, 0.0, 45.0])   # at rest, level, facing north
    """

    def __init__(self, rate_hz: float, params: FilterParams | None = None) -> None:
        self.params = params if params is not None else FilterParams()
        self.rate_hz = float(rate_hz)
        self._coef = _coefficients(self.params, rate_hz)
        self._state = np.zeros(N_STATE)
        self._out = np.zeros((1, 4))
        self.reset()

    def reset(self, q: ArrayLike | None = None) -> None:
        """Forget everything; start from ``q`` (sensor-to-NED) or, if None, from the next sample's absolute estimate.

        The learned bias is kept across a reset only if you pass it back via :attr:`bias_rad_s`.
        """
        self._state[:] = 0.0
        self._state[S_Q] = 1.0
        if q is not None:
            q = np.asarray(q, dtype=np.float64)
            if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) == 0.0:
                raise FilterError(f"reset quaternion must be 4 finite numbers, not all zero, got {q!r}")
            self._state[S_Q:S_Q + 4] = q / np.linalg.norm(q)
            self._state[S_INIT] = 1.0

    def step(self, gyr_rad_s: ArrayLike, acc_m_s2: ArrayLike, mag: ArrayLike) -> Array:
        """Advance one sample; returns the new estimate (4,) (a copy). ``mag`` all zeros: no magnetometer."""
        g = _as_samples("gyr_rad_s", gyr_rad_s, 1)
        a = _as_samples("acc_m_s2", acc_m_s2, 1)
        m = _as_samples("mag", mag, 1)
        _run(g, a, m, self._coef, self._state, self._out)
        return self._out[0].copy()

    def update(self, gyr_rad_s: ArrayLike, acc_m_s2: ArrayLike, mag: ArrayLike | None) -> Array:
        """Advance over a block of n samples; returns the n estimates (n, 4)."""
        g = _as_samples("gyr_rad_s", gyr_rad_s, None)
        a = _as_samples("acc_m_s2", acc_m_s2, g.shape[0])
        m = _as_samples("mag", mag, g.shape[0])
        out = np.empty((g.shape[0], 4))
        _run(g, a, m, self._coef, self._state, out)
        return out

    def snapshot(self) -> Array:
        """The whole state (a copy), for :meth:`restore`: the firmware goes back to a tick with it."""
        return self._state.copy()

    def restore(self, state: Array) -> None:
        """Return to a :meth:`snapshot` of this filter (same parameters and rate)."""
        self._state[:] = state

    @property
    def q(self) -> Array:
        """The current estimate (w, x, y, z), sensor-to-NED."""
        return self._state[S_Q:S_Q + 4].copy()

    @property
    def bias_rad_s(self) -> Array:
        """The current gyro-bias estimate (rad/s, sensor frame); zero unless bias estimation is on."""
        return self._state[S_BIAS:S_BIAS + 3].copy()

    @bias_rad_s.setter
    def bias_rad_s(self, bias: ArrayLike) -> None:
        self._state[S_BIAS:S_BIAS + 3] = _as_samples("bias_rad_s", bias, 1)[0]

    @property
    def at_rest(self) -> bool:
        """Whether rest detection currently holds."""
        return bool(self._state[S_AT_REST])

    @property
    def mag_disturbed(self) -> bool:
        """Whether the last magnetometer sample was rejected by the gating."""
        return bool(self._state[S_MAG_DIST])

    @property
    def recovering(self) -> bool:
        """Whether the filter is recovering from a saturated gyro (``FilterParams.recover``)."""
        return bool(self._state[S_INIT] == 2.0 and self._state[S_REC_N] < self._coef[C_REC_N])


def estimate_orientation(gyr_rad_s: ArrayLike, acc_m_s2: ArrayLike, mag: ArrayLike | None, rate_hz: float,
                         params: FilterParams | None = None, **changes: float | bool) -> Array:
    """Sensor-to-NED quaternions (N, 4) for N samples of gyro (rad/s), accel (m/s²) and field (any unit, or None).

    ``params`` defaults to :class:`FilterParams` (ours); keyword ``changes`` override single fields, e.g.
    ``estimate_orientation(g, a, m, 100.0, FilterParams.paper(), gain_k=1.0)``.
    """
    p = params if params is not None else FilterParams()
    if changes:
        p = p.replace(**changes)
    return OrientationFilter(rate_hz, p).update(gyr_rad_s, acc_m_s2, mag)
