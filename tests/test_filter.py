"""Tests of device.filter: physics on synthetic sensors, each improvement's behaviour, step == batch, BROAD."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from orient2_core.device.filter import FilterParams, OrientationFilter, estimate_orientation
from orient2_core.errors import FilterError
from orient2_core.model import quat
from orient2_core.model.frames import ENU_FROM_NED

G = 9.81
#: Earth's field in NED (µT): north and (northern hemisphere) down components, dip ≈ 66°.
FIELD_NED = np.array([19.0, 0.0, 44.0])
UP_NED = np.array([0.0, 0.0, -G])


def at_rest(q_true: np.ndarray, n: int, field: np.ndarray = FIELD_NED) -> tuple[np.ndarray, ...]:
    """Sensor readings (n, 3) of a motionless device with orientation q_true (sensor-to-NED)."""
    q_inv = quat.conjugate(q_true)
    acc = np.tile(quat.rotate(q_inv, UP_NED), (n, 1))
    mag = np.tile(quat.rotate(q_inv, field), (n, 1))
    return np.zeros((n, 3)), acc, mag


def rotating(q0: np.ndarray, omega_s: np.ndarray, rate_hz: float, n: int) -> tuple[np.ndarray, ...]:
    """A device spinning at a constant sensor-frame rate from q0: truth (n, 4) and noise-free readings."""
    t = np.arange(n) / rate_hz
    q_true = quat.multiply(q0, quat.from_rotvec(t[:, None] * omega_s[None, :]))
    q_inv = quat.conjugate(q_true)
    gyr = np.tile(omega_s, (n, 1))
    return q_true, gyr, quat.rotate(q_inv, UP_NED), quat.rotate(q_inv, FIELD_NED)


def angle_deg(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.degrees(quat.angle_between(p, q))


Q_TILTED = quat.from_euler([40.0, -25.0, 130.0], "ZYX")


@pytest.mark.parametrize("params", [FilterParams(), FilterParams.paper()], ids=["ours", "paper"])
def test_rest_converges_to_true_orientation(params: FilterParams) -> None:
    gyr, acc, mag = at_rest(Q_TILTED, 256 * 30)
    f = OrientationFilter(256.0, params)
    f.reset(quat.identity())  # start far from the truth so the correction has to do the work
    q = f.update(gyr, acc, mag)
    assert angle_deg(q[0], quat.identity()) < 1.0
    assert angle_deg(q[-1], Q_TILTED) < 0.5


def test_first_sample_initialises_from_absolute_estimate() -> None:
    gyr, acc, mag = at_rest(Q_TILTED, 1)
    q = OrientationFilter(100.0).step(gyr[0], acc[0], mag[0])
    assert angle_deg(q, Q_TILTED) < 1e-6


def test_level_north_facing_device_is_identity() -> None:
    q = OrientationFilter(256.0).step([0, 0, 0], [0.0, 0.0, -G], [20.0, 0.0, 45.0])
    assert angle_deg(q, quat.identity()) < 1e-9


def test_constant_rotation_integrates_exactly_with_gyro_only() -> None:
    rate = 200.0
    omega = np.radians([30.0, -50.0, 90.0])
    q_true, gyr, acc, mag = rotating(Q_TILTED, omega, rate, int(rate * 4))
    f = OrientationFilter(rate, FilterParams.paper(gain_k=0.0))
    f.reset(Q_TILTED)
    q = f.update(gyr, acc, mag)
    # the estimate at sample i has integrated i samples of rotation
    assert np.max(angle_deg(q, q_true)) < 1e-6
    total_deg = np.degrees(np.linalg.norm(omega)) * (q.shape[0] - 1) / rate
    assert total_deg > 400.0  # more than a full turn, so the test sees wrapping too


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 256.0, 285.714, 1000.0])
def test_any_rate_tracks_rotation_with_gyro_bias(rate_hz: float) -> None:
    omega = np.radians([0.0, 4.0, 6.0])  # slow enough (< bias_motion_max_rad_s) for motion bias estimation
    q_true, gyr, acc, mag = rotating(Q_TILTED, omega, rate_hz, int(rate_hz * 90))
    bias = np.radians([0.5, -0.4, 0.3])
    q = estimate_orientation(gyr + bias, acc, mag, rate_hz)
    err = angle_deg(q, q_true)
    assert np.max(err[-int(rate_hz * 5):]) < 0.5


def test_bias_estimation_removes_injected_constant_bias() -> None:
    rate = 256.0
    bias = np.radians([0.8, -0.6, 0.5])
    gyr, acc, mag = at_rest(Q_TILTED, int(rate * 30))
    # moving slowly (so rest detection is off but the bias is observable), and separately at rest
    q_true, gyr_m, acc_m, mag_m = rotating(Q_TILTED, np.radians([3.0, 0.0, 5.0]), rate, int(rate * 120))
    f = OrientationFilter(rate, FilterParams(rest=False))
    f.update(gyr_m + bias, acc_m, mag_m)
    assert np.linalg.norm(f.bias_rad_s - bias) < 0.05 * np.linalg.norm(bias)
    f_rest = OrientationFilter(rate)
    f_rest.update(gyr + bias, acc, mag)
    assert f_rest.at_rest
    assert np.linalg.norm(f_rest.bias_rad_s - bias) < 0.02 * np.linalg.norm(bias)
    # and without bias estimation the same motion drifts
    q_plain = estimate_orientation(gyr_m + bias, acc_m, mag_m, rate, bias_est=False, rest=False)
    q_ours = f.q
    assert angle_deg(q_ours, q_true[-1]) < 0.5 * angle_deg(q_plain[-1], q_true[-1])


def test_mag_gating_rejects_a_disturbance() -> None:
    rate = 256.0
    n = int(rate * 10)
    gyr, acc, mag = at_rest(Q_TILTED, 3 * n)
    # a magnet nearby for 10 s: adds a strong field along sensor x
    mag[n:2 * n] += np.array([60.0, 10.0, 0.0])
    gated = OrientationFilter(rate)
    q = gated.update(gyr[:2 * n], acc[:2 * n], mag[:2 * n])
    assert gated.mag_disturbed
    assert np.max(angle_deg(q, Q_TILTED)) < 0.2
    q_rest = gated.update(gyr[2 * n:], acc[2 * n:], mag[2 * n:])
    assert not gated.mag_disturbed
    assert np.max(angle_deg(q_rest, Q_TILTED)) < 0.2
    ungated = estimate_orientation(gyr[:2 * n], acc[:2 * n], mag[:2 * n], rate, mag_gate=False)
    assert np.max(angle_deg(ungated, Q_TILTED)) > 10.0


def test_a_field_that_turns_the_heading_grossly_is_not_used_even_with_the_right_norm_and_dip() -> None:
    # a disturbance that happens to keep the field's norm and dip but turns it 90° about the vertical (as a steel
    # object's field, added to the earth's, can at some points): the heading gate keeps the estimate; without it
    # the heading follows the wrong field. A turning device, so the gyro keeps the heading meanwhile.
    rate, n = 256.0, 2560
    q_true, gyr, acc, mag = rotating(Q_TILTED, np.radians([0.0, 0.0, 15.0]), rate, 3 * n)
    turned = quat.rotate(quat.conjugate(q_true[n:2 * n]), quat.rotate(quat.from_rotvec([0.0, 0.0, np.pi / 2]),
                                                                       FIELD_NED))
    mag[n:2 * n] = turned
    gated = angle_deg(estimate_orientation(gyr, acc, mag, rate), q_true)
    ungated = angle_deg(estimate_orientation(gyr, acc, mag, rate, mag_innov=False), q_true)
    assert np.max(gated) < 1.0 and np.max(ungated[n:2 * n]) > 40.0  # measured 0.0° and ~60°


def test_the_heading_gate_widens_so_a_drifted_heading_is_corrected() -> None:
    # 60 s with the field rejected (a magnet: norm off) and a gyro bias the filter has not learnt: the heading
    # drifts 60°; once the clean field is back, the gate has widened by 1 °/s and lets it correct the heading
    rate, n = 256.0, 2560
    gyr, acc, mag = at_rest(Q_TILTED, 10 * n)
    gyr += quat.rotate(quat.conjugate(Q_TILTED), np.radians([0.0, 0.0, 1.0]))  # 1 °/s about the vertical
    t = np.arange(6 * n) / rate
    mag[n:7 * n] *= (1.5 + 0.3 * np.sin(2 * np.pi * 0.5 * t))[:, None]  # never steady: no new reference adopted
    f = OrientationFilter(rate, FilterParams(bias_est=False, rest=False))
    err = angle_deg(f.update(gyr, acc, mag), Q_TILTED)
    ungated = angle_deg(estimate_orientation(gyr, acc, mag, rate, bias_est=False, rest=False, mag_innov=False),
                        Q_TILTED)
    assert err[7 * n - 1] > 60.0  # drifted 65° while the field was off
    # back at once, as without the gate: 27° after 10 s, then the bias's steady 9° (1 °/s times tau_mag)
    assert not f.mag_disturbed and np.max(np.abs(err[7 * n:] - ungated[7 * n:])) < 0.1 and err[-1] < 12.0


def test_decoupling_keeps_inclination_under_magnetic_disturbance() -> None:
    rate = 256.0
    gyr, acc, mag = at_rest(Q_TILTED, int(rate * 20))
    mag = mag + np.array([30.0, -40.0, 20.0])  # a sensor-fixed offset: heading goes wrong, inclination must not
    q = estimate_orientation(gyr, acc, mag, rate, mag_gate=False)
    e = quat.multiply(q[-1], quat.conjugate(Q_TILTED))
    inclination = 2 * math.degrees(math.acos(min(1.0, math.hypot(e[0], e[3]))))
    assert inclination < 0.05


def test_step_and_batch_are_identical() -> None:
    rng = np.random.default_rng(3)
    rate = 256.0
    _, gyr, acc, mag = rotating(Q_TILTED, np.radians([5.0, 40.0, -20.0]), rate, 700)
    gyr = gyr + rng.normal(0, 0.01, gyr.shape)
    acc = acc + rng.normal(0, 0.3, acc.shape)
    mag = mag + rng.normal(0, 0.5, mag.shape)
    mag[300:400] *= 2.0  # make the gating switch too
    batch = estimate_orientation(gyr, acc, mag, rate)
    f = OrientationFilter(rate)
    stepped = np.array([f.step(g, a, m) for g, a, m in zip(gyr, acc, mag, strict=True)])
    np.testing.assert_array_equal(stepped, batch)
    np.testing.assert_array_equal(f.q, batch[-1])


def test_without_magnetometer_heading_follows_gyro() -> None:
    gyr, acc, _ = at_rest(Q_TILTED, 2000)
    f = OrientationFilter(256.0)
    f.reset(Q_TILTED)
    q = f.update(gyr, acc, None)
    assert np.max(angle_deg(q, Q_TILTED)) < 1e-6


def test_paper_gate_ignores_accelerometer_away_from_one_g() -> None:
    rate = 256.0
    n = int(rate * 5)
    gyr, acc, mag = at_rest(Q_TILTED, n)
    acc = acc + quat.rotate(quat.conjugate(Q_TILTED), [0.5 * G, 0.0, 0.0])  # |a| ≈ 1.12 g: a sustained push north
    f = OrientationFilter(rate, FilterParams.paper(acc_tol_g=0.1))
    f.reset(Q_TILTED)
    assert angle_deg(f.update(gyr, acc, mag)[-1], Q_TILTED) < 1e-6
    ungated = OrientationFilter(rate, FilterParams.paper(acc_tol_g=math.inf))
    ungated.reset(Q_TILTED)
    assert angle_deg(ungated.update(gyr, acc, mag)[-1], Q_TILTED) > 10.0


def test_degenerate_readings_give_a_valid_estimate() -> None:
    # field parallel to gravity (at a magnetic pole), sensor x vertical, and a free-fall first sample
    for acc, mag in (([0.0, 0.0, -G], [0.0, 0.0, 50.0]), ([-G, 0.0, 0.0], [0.0, 0.0, 0.0]),
                     ([0.0, 0.0, 0.0], [20.0, 0.0, 45.0])):
        q = OrientationFilter(100.0).step([0.0, 0.0, 0.0], acc, mag)
        assert np.all(np.isfinite(q))
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        if np.linalg.norm(acc) > 0:
            np.testing.assert_allclose(quat.rotate(q, acc), UP_NED, atol=1e-9)


def test_bad_input_raises_filter_error() -> None:
    with pytest.raises(FilterError, match="shape"):
        estimate_orientation(np.zeros((5, 3)), np.zeros((4, 3)), None, 100.0)
    with pytest.raises(FilterError, match="sample 2"):
        estimate_orientation(np.zeros((5, 3)), np.array([[0, 0, -G]] * 2 + [[np.nan, 0, 0]] * 3), None, 100.0)
    with pytest.raises(FilterError, match="rate_hz"):
        OrientationFilter(0.0)
    with pytest.raises(FilterError, match="unknown"):
        FilterParams().replace(gain=1.0)
    with pytest.raises(FilterError, match="tau_acc_s"):
        FilterParams(tau_acc_s=-1.0)
    with pytest.raises(FilterError, match="tau_mag_s"):
        FilterParams(tau_mag_s=math.nan)
    with pytest.raises(FilterError, match="rest"):
        FilterParams(rest="yes")  # type: ignore[arg-type]


# --- BROAD regression -----------------------------------------------------------------------------------------
#: (trial, our bound on total RMSE in degrees, allowed ratio to VQF) — bounds measured with margin.
BROAD_CASES = [
    ("01_undisturbed_slow_rotation_A", 1.8, 1.0),  # measured 1.35 (VQF 1.99)
    ("15_undisturbed_fast_translation_A", 1.6, 1.0),  # 1.09 (VQF 2.31): accel low-pass in the quasi-inertial frame
    ("26_disturbed_phone_vibration_A", 2.3, 1.25),  # 1.83 (VQF 1.75)
    ("32_disturbed_attached_magnet_1cm", 2.3, 0.5),  # 1.73 (VQF 7.67): magnetic gating
    ("33_disturbed_attached_magnet_2cm", 4.2, 1.25),  # 3.42 (VQF 3.75)
]


def _broad_total_rmse_deg(q_enu: np.ndarray, q_ref: np.ndarray, movement: np.ndarray) -> float:
    use = movement & np.all(np.isfinite(q_ref), axis=1)
    total, _, _ = quat.error_angles(q_enu[use], q_ref[use])
    return float(np.degrees(np.sqrt(np.mean(total**2))))


@pytest.mark.parametrize(("trial", "bound_deg", "ratio"), BROAD_CASES)
def test_broad_regression(broad_dir: Path, trial: str, bound_deg: float, ratio: float) -> None:
    scipy_io = pytest.importorskip("scipy.io")
    vqf = pytest.importorskip("vqf")
    path = broad_dir / f"{trial}.mat"
    if not path.exists():
        pytest.skip(f"BROAD trial {path} not present")
    assert trial in json.loads((broad_dir / "trials.json").read_text())["trials"]
    d = scipy_io.loadmat(path, squeeze_me=True)
    gyr, acc, mag = (np.ascontiguousarray(d[k], dtype=np.float64) for k in ("imu_gyr", "imu_acc", "imu_mag"))
    rate = float(d["sampling_rate"])
    ours = _broad_total_rmse_deg(quat.multiply(ENU_FROM_NED, estimate_orientation(gyr, acc, mag, rate)),
                                 d["opt_quat"], d["movement"].astype(bool))
    q_vqf = vqf.VQF(1.0 / rate).updateBatch(gyr, acc, mag)["quat9D"]
    theirs = _broad_total_rmse_deg(q_vqf, d["opt_quat"], d["movement"].astype(bool))
    assert ours < bound_deg
    assert ours <= ratio * theirs


# --- gross errors: a saturated gyro and the magnetometer gate ------------------------------------------------------
GYRO_RANGE = math.radians(1200.0)


def spike_then_turn(rate_hz: float, *, flip_deg: float = 180.0, after_dps: float = 20.0) -> tuple[np.ndarray, ...]:
    """8 s at rest, a flip of ``flip_deg`` within 20 ms (9000 °/s, far beyond the gyro range: the reading rails at
    ±1200 °/s per axis), then 6 s of a slow turn. Returns truth (n, 4), the railed gyro, accel, field and the index
    of the first sample after the flip."""
    n_rest, n_flip, n_after = int(8 * rate_hz), round(0.02 * rate_hz), int(6 * rate_hz)
    axis = np.array([0.6, -0.48, 0.64])
    flip = np.radians(flip_deg) / (n_flip / rate_hz) * axis
    omega = np.concatenate([np.zeros((n_rest, 3)), np.tile(flip, (n_flip, 1)),
                            np.tile(np.radians([after_dps, 0.0, 0.5 * after_dps]), (n_after, 1))])
    steps = quat.from_rotvec(omega / rate_hz)
    q_true = np.empty((omega.shape[0], 4))
    q = Q_TILTED
    for i in range(omega.shape[0]):  # the estimate at sample i has integrated samples 1..i
        q = quat.multiply(q, steps[i]) if i else q
        q_true[i] = q
    q_inv = quat.conjugate(q_true)
    gyr = np.clip(omega, -GYRO_RANGE * 1.01, GYRO_RANGE * 1.01)  # rails a little beyond the nominal range
    return q_true, gyr, quat.rotate(q_inv, UP_NED), quat.rotate(q_inv, FIELD_NED), n_rest + n_flip


@pytest.mark.parametrize("after_dps", [0.0, 20.0])
def test_recovers_quickly_from_a_saturating_flip(after_dps: float) -> None:
    rate = 256.0
    q_true, gyr, acc, mag, k = spike_then_turn(rate, after_dps=after_dps)
    f = OrientationFilter(rate, FilterParams(gyro_range_rad_s=GYRO_RANGE))
    q = f.update(gyr[:k], acc[:k], mag[:k])
    assert f.recovering and np.max(angle_deg(q[:k - 10], q_true[:k - 10])) < 0.5
    q = np.concatenate([q, f.update(gyr[k:], acc[k:], mag[k:])])
    err = angle_deg(q, q_true)
    assert err[k - 1] > 90.0  # the railed gyro integrated only a fraction of the flip
    recovered = k + int(np.argmax(err[k:] < 2.0))
    assert (recovered - k) / rate < 0.5  # quasi-static after the flip: re-initialised from TRIAD
    assert np.max(err[recovered:]) < 2.0 and not f.recovering
    assert np.linalg.norm(f.bias_rad_s) < math.radians(0.05)  # the gross correction did not leak into the bias
    # without recovery (or with the range unknown) the same flip is still far off seconds later
    for params in (FilterParams(gyro_range_rad_s=GYRO_RANGE, recover=False), FilterParams()):
        late = angle_deg(estimate_orientation(gyr, acc, mag, rate, params), q_true)
        assert late[k + int(2 * rate)] > 20.0


def railed_spin_then_swing(rate_hz: float) -> tuple[np.ndarray, ...]:
    """8 s at rest, 0.1 s spinning at 1500 °/s about the sensor's x axis (the gyro rails at 1200 °/s and misses
    ~29°), then 4 s of a limb swinging at up to 200 °/s about y with ±2 g along north: never quasi-static, and the
    accelerometer far from gravity. Returns truth, gyro, accel, field and the first sample after the spin."""
    n_rest, n_spin, n_after = int(8 * rate_hz), round(0.1 * rate_hz), int(4 * rate_hz)
    t_after = np.arange(n_after) / rate_hz
    swing = np.zeros((n_after, 3))
    swing[:, 1] = np.radians(200.0) * np.sin(2 * np.pi * 1.5 * t_after)
    omega = np.concatenate([np.zeros((n_rest, 3)), np.tile(np.radians([1500.0, 0.0, 0.0]), (n_spin, 1)), swing])
    steps = quat.from_rotvec(omega / rate_hz)
    q_true = np.empty((omega.shape[0], 4))
    q = Q_TILTED
    for i in range(omega.shape[0]):
        q = quat.multiply(q, steps[i]) if i else q
        q_true[i] = q
    k = n_rest + n_spin
    lin = np.zeros((omega.shape[0], 3))
    lin[k:, 0] = 2.0 * G * np.sin(2 * np.pi * 3.0 * t_after)
    q_inv = quat.conjugate(q_true)
    gyr = np.clip(omega, -GYRO_RANGE * 1.01, GYRO_RANGE * 1.01)
    return q_true, gyr, quat.rotate(q_inv, UP_NED + lin), quat.rotate(q_inv, FIELD_NED), k


def test_the_railed_axis_fix_takes_the_missed_turn_from_the_field() -> None:
    rate = 256.0
    q_true, gyr, acc, mag, k = railed_spin_then_swing(rate)
    fixed = angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE), q_true)
    old = angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE, recover_axis=False),
                    q_true)
    assert 25.0 < fixed[k - 1] == old[k - 1] < 35.0  # what the railed gyro missed (measured 29.2°)
    assert fixed[k + round(0.1 * rate)] < 6.0 and np.max(fixed[k + round(0.3 * rate):]) < 3.0  # 4.0°, then < 1.6°
    assert old[k + round(1.0 * rate)] > 20.0  # the accelerometer alone, swinging: still ~30° off after 1 s
    # the fix is kept only if the field agrees at the window's end (0.25 s): disturbed from 0.15 s on, it cannot
    # confirm, so the turn is taken back and the estimate is where the recovery without the fix had it
    late = mag.copy()
    late[k + round(0.15 * rate):k + int(2 * rate)] *= 1.2
    with_fix, without = (angle_deg(estimate_orientation(gyr, acc, late, rate, gyro_range_rad_s=GYRO_RANGE,
                                                        recover_axis=on), q_true) for on in (True, False))
    end = k + round(0.25 * rate)
    assert with_fix[end - 30] < 5.0 < 25.0 < without[end - 30]  # measured 1.7° against 29.6°
    assert np.max(np.abs(with_fix[end:end + 25] - without[end:end + 25])) < 0.5  # measured 0.33°
    # a field whose norm is off (a disturbance) is not used: the recovery is exactly the one without the fix
    bad = mag.copy()
    bad[k:] *= 1.2
    np.testing.assert_array_equal(
        estimate_orientation(gyr, acc, bad, rate, gyro_range_rad_s=GYRO_RANGE),
        estimate_orientation(gyr, acc, bad, rate, gyro_range_rad_s=GYRO_RANGE, recover_axis=False))


def test_recovery_averages_linear_acceleration_when_never_quasi_static() -> None:
    rate = 256.0
    q_true, gyr, acc, mag, k = spike_then_turn(rate, after_dps=150.0)  # too fast to count as quasi-static
    # a body swinging: ±0.3 g of linear acceleration at 1.5 Hz along global north after the flip
    t = np.arange(gyr.shape[0]) / rate
    lin = np.zeros_like(acc)
    lin[k:, 0] = 0.3 * G * np.sin(2 * np.pi * 1.5 * t[k:])
    acc = acc + quat.rotate(quat.conjugate(q_true), lin)
    err = angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE), q_true)
    err_off = angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE, recover=False), q_true)
    after_3s = slice(k + int(3 * rate), k + int(4 * rate))
    assert np.max(err[after_3s]) < 10.0
    assert np.max(err_off[after_3s]) > 3.0 * np.max(err[after_3s])


def test_saturation_is_not_detected_within_range() -> None:
    rate = 256.0
    omega = np.radians([0.0, 1100.0, 0.0])  # fast, but inside the 1200 °/s range: plain gyro integration
    _, gyr, acc, mag = rotating(Q_TILTED, omega, rate, int(rate))
    f = OrientationFilter(rate, FilterParams(gyro_range_rad_s=GYRO_RANGE))
    f.reset(Q_TILTED)
    q = f.update(gyr, acc, mag)
    assert not f.recovering
    ref = OrientationFilter(rate, FilterParams())
    ref.reset(Q_TILTED)
    np.testing.assert_array_equal(q, ref.update(gyr, acc, mag))


def test_mag_gate_does_not_lock_out_a_clean_field_after_a_gross_error() -> None:
    # the range unknown (no recovery): after the flip the dip seen through the wrong estimate is far off; the dip
    # against the accelerometer's down is right, so the clean field is accepted at once
    rate = 256.0
    _, gyr, acc, mag, k = spike_then_turn(rate, after_dps=0.0)
    for dip_acc, disturbed in ((True, False), (False, True)):
        f = OrientationFilter(rate, FilterParams(mag_dip_acc=dip_acc))
        f.update(gyr[:k + int(0.5 * rate)], acc[:k + int(0.5 * rate)], mag[:k + int(0.5 * rate)])
        assert f.mag_disturbed is disturbed
    # and with recovery the gate judges the field by its norm: accepted from the first sample after the flip
    f = OrientationFilter(rate, FilterParams(gyro_range_rad_s=GYRO_RANGE, mag_dip_acc=False))
    f.update(gyr[:k + 1], acc[:k + 1], mag[:k + 1])
    assert f.recovering and not f.mag_disturbed


def test_firmware_passes_its_gyro_range() -> None:
    from orient2_core.device.eeprom import DeviceConfig
    from orient2_core.device.firmware import filter_params

    assert filter_params(DeviceConfig(gyro_range_dps=600)).gyro_range_rad_s == pytest.approx(math.radians(600.0))
    assert not filter_params(DeviceConfig(filter_preset="paper")).recover


def test_a_brief_mild_saturation_does_not_unsettle_a_good_estimate() -> None:
    # 2000 °/s for 20 ms rails one axis only a little: the estimate is ~2° off, and the fast recovery gains
    # (which would feel the violently swinging body's accelerations) stay off: the detector sees no gross error
    rate = 256.0
    q_true, gyr, acc, mag, k = spike_then_turn(rate, flip_deg=40.0, after_dps=150.0)
    t = np.arange(gyr.shape[0]) / rate
    lin = np.zeros_like(acc)
    lin[k:, 0] = 1.0 * G * np.sin(2 * np.pi * 1.5 * t[k:])  # ±1 g along north at 1.5 Hz
    acc = acc + quat.rotate(quat.conjugate(q_true), lin)
    err = {conf: angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE, recover_axis=False,
                                                recover_confirm_rad=conf), q_true)[k:] for conf in (0.0, 0.35)}
    assert 1.0 < err[0.35][0] < 3.0
    assert np.max(err[0.35]) < 3.0  # measured 2.2°
    assert np.max(err[0.0]) > 2.5 * np.max(err[0.35])  # fast gains on every saturation: 8.0°
    # the railed-axis fix (default) takes the missed turn from the field, which then agrees: no fast gains either way
    for conf in (0.0, 0.35):
        fixed = angle_deg(estimate_orientation(gyr, acc, mag, rate, gyro_range_rad_s=GYRO_RANGE,
                                               recover_confirm_rad=conf), q_true)[k:]
        assert np.max(fixed) < 2.5 and fixed[round(0.3 * rate)] < 0.8 * err[0.35][round(0.3 * rate)]  # 1.4 vs 2.0°
