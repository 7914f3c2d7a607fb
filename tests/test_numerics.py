"""The numpy numerics the core runs on (Blender's Python has no scipy) agree with scipy, the independent reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline as ScipyCubicSpline
from scipy.linalg import solve_banded, sqrtm
from scipy.optimize import least_squares as scipy_least_squares
from scipy.signal import butter, sosfilt_zi
from scipy.signal import sosfilt as scipy_sosfilt
from scipy.signal import sosfiltfilt as scipy_sosfiltfilt
from scipy.spatial.transform import Rotation
from scipy.spatial.transform import RotationSpline as ScipyRotationSpline

from orient2_core.device.sensors import SensorBoard
from orient2_core.model import numerics, quat
from orient2_core.model.calibration import nominal_calibration

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 8, 101, 1000])
def test_cubic_spline_is_scipys_not_a_knot_spline(n: int) -> None:
    x = np.cumsum(RNG.uniform(0.05, 1.0, n))
    y = RNG.normal(size=(n, 3))
    ours, ref = numerics.CubicSpline(x, y), ScipyCubicSpline(x, y, axis=0)
    t = np.linspace(x[0] - 0.3, x[-1] + 0.3, 901)  # inside and a little beyond the knots
    for order in (0, 1, 2):
        np.testing.assert_allclose(ours(t, order), ref(t, order), rtol=0, atol=1e-9 * (1 + np.abs(ref(t, order)).max()))
    np.testing.assert_allclose(ours(x), y, atol=1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 7, 300])
def test_rotation_spline_is_scipys_c2_spline(n: int) -> None:
    t = np.cumsum(RNG.uniform(0.002, 0.02, n))
    q = quat.make_continuous(quat.from_rotvec(np.cumsum(RNG.normal(0.0, 0.2, (n, 3)), axis=0)))
    ours, ref = numerics.RotationSpline(t, q), ScipyRotationSpline(t, Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    tt = np.linspace(t[0], t[-1], 1501)
    q_ref = ref(tt).as_quat()[:, [3, 0, 1, 2]]
    assert np.max(quat.angle_between(ours(tt), q_ref)) < 1e-9
    np.testing.assert_allclose(ours(tt, 1), ref(tt, 1), atol=1e-8)
    assert np.max(quat.angle_between(ours(t), q)) < 1e-9  # passes through the knots


def test_rotation_spline_rate_is_continuous_at_the_knots() -> None:
    t = np.arange(20) * 0.05
    q = quat.from_rotvec(np.cumsum(RNG.normal(0.0, 0.1, (20, 3)), axis=0))
    spline = numerics.RotationSpline(t, q)
    eps = 1e-8
    left, right = spline(t[1:-1] - eps, 1), spline(t[1:-1] + eps, 1)
    np.testing.assert_allclose(left, right, atol=1e-5)


@pytest.mark.parametrize(("cutoff_hz", "rate_hz", "order"), [(8.0, 120.0, 4), (8.0, 30.0, 4), (6.0, 512.0, 4),
                                                            (20.0, 100.0, 2), (5.0, 100.0, 3)])
def test_butterworth_filtfilt_is_scipys(cutoff_hz: float, rate_hz: float, order: int) -> None:
    ref_sos = butter(order, cutoff_hz, fs=rate_hz, output="sos")
    sos = numerics.butter_lowpass_sos(order, cutoff_hz, rate_hz)
    # same filter (the product of the sections), whatever the section order
    w = np.exp(1j * np.linspace(0, np.pi, 257))

    def response(s: np.ndarray) -> np.ndarray:
        return np.prod([(b0 + b1 / w + b2 / w**2) / (1 + a1 / w + a2 / w**2) for b0, b1, b2, _, a1, a2 in s], axis=0)

    np.testing.assert_allclose(response(sos), response(ref_sos), atol=1e-10)
    x = np.cumsum(RNG.normal(size=(400, 4)), axis=0)
    pad = min(3 * (2 * len(ref_sos) + 1), len(x) - 1)
    np.testing.assert_allclose(numerics.sosfiltfilt(sos, x, pad), scipy_sosfiltfilt(ref_sos, x, axis=0, padlen=pad),
                               atol=1e-9 * np.abs(x).max())
    with pytest.raises(ValueError):
        numerics.butter_lowpass_sos(4, rate_hz, rate_hz)
    # causal, from steady state at the first sample: scipy's sosfilt started at sosfilt_zi × x[0]
    zi = sosfilt_zi(sos)[:, :, None] * x[0]
    np.testing.assert_allclose(numerics.sosfilt_from_rest(sos, x), scipy_sosfilt(sos, x, axis=0, zi=zi)[0],
                               atol=1e-9 * np.abs(x).max())


def test_block_tridiagonal_solve_matches_a_banded_solve() -> None:
    for m in (1, 2, 3, 5, 64, 257):
        k = 3
        diag = RNG.normal(size=(m, k, k)) + 8 * np.eye(k)
        lower, upper = RNG.normal(size=(m - 1, k, k)), RNG.normal(size=(m - 1, k, k))
        rhs = RNG.normal(size=(m, k, 2))
        dense = np.zeros((m * k, m * k))
        for i in range(m):
            dense[i * k:(i + 1) * k, i * k:(i + 1) * k] = diag[i]
            if i:
                dense[i * k:(i + 1) * k, (i - 1) * k:i * k] = lower[i - 1]
                dense[(i - 1) * k:i * k, i * k:(i + 1) * k] = upper[i - 1]
        ab = np.zeros((2 * (2 * k - 1) + 1, m * k))
        u = 2 * k - 1
        for i in range(m * k):
            for j in range(max(0, i - u), min(m * k, i + u + 1)):
                ab[u + i - j, j] = dense[i, j]
        ref = solve_banded((u, u), ab, rhs.reshape(m * k, 2)).reshape(m, k, 2)
        np.testing.assert_allclose(numerics.solve_block_tridiagonal(lower, diag, upper, rhs), ref, atol=1e-10)
        # reduced once, solved for other right-hand sides in turn: each the same as its own one-off solve
        system = numerics.BlockTridiagonal(lower, diag, upper)
        for other in (rhs, RNG.normal(size=(m, k, 2)), RNG.normal(size=(m, k, 1))):
            x = system.solve(other)
            np.testing.assert_array_equal(x, numerics.solve_block_tridiagonal(lower, diag, upper, other))
            np.testing.assert_allclose(dense @ x.reshape(m * k, -1), other.reshape(m * k, -1), atol=1e-10)


def test_levenberg_marquardt_finds_scipys_minimum_of_an_ellipsoid_fit() -> None:
    centre, shape = np.array([100.0, -40.0, 25.0]), np.array([[1.1, 0.05, 0.0], [0.05, 0.9, 0.02], [0.0, 0.02, 1.0]])
    directions = RNG.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = centre + 50.0 * directions @ np.linalg.inv(shape).T + RNG.normal(0.0, 0.3, (2000, 3))

    def residual(p: np.ndarray) -> np.ndarray:
        m = np.zeros((3, 3))
        m[np.triu_indices(3)] = p[3:]
        m = m + np.triu(m, 1).T
        return np.linalg.norm((points - p[:3]) @ m.T, axis=1) - 50.0

    start = np.r_[points.mean(0), (np.eye(3) + 0.03)[np.triu_indices(3)]]  # as from an algebraic fit: near
    ours = numerics.least_squares(residual, start, x_scale=np.abs(start) + 1e-9)
    ref = scipy_least_squares(residual, start, x_scale=np.abs(start) + 1e-9)
    assert ours.converged
    np.testing.assert_allclose(ours.x, ref.x, atol=1e-5 * np.abs(ref.x).max())
    assert ours.cost == pytest.approx(ref.cost, rel=1e-8)


def test_sqrtm_and_trapezoid() -> None:
    a = RNG.normal(size=(3, 3))
    spd = a @ a.T + np.eye(3)
    np.testing.assert_allclose(numerics.sqrtm_spd(spd), np.real(sqrtm(spd)), atol=1e-12)
    x = np.sort(RNG.uniform(0, 3, 50))
    y = np.stack([np.sin(x), x**2], axis=1)
    np.testing.assert_allclose(numerics.trapezoid(y, x), np.trapz(y, x, axis=0), rtol=1e-13)  # noqa: NPY201


@pytest.mark.parametrize("gyro_range_dps", [300, 1200])
@pytest.mark.parametrize("accel_range_g", [1.5, 6.0])
def test_nominal_calibration_is_the_sensor_models_datasheet_one(gyro_range_dps: int, accel_range_g: float) -> None:
    model = SensorBoard.create(None, gyro_range_dps, accel_range_g, ideal=True).nominal_calibration()
    ours = nominal_calibration(gyro_range_dps, accel_range_g)
    for name in ("gyro", "accel", "mag"):
        a, b = getattr(ours, name), getattr(model, name)
        np.testing.assert_allclose(a.offset_counts, b.offset_counts)
        np.testing.assert_allclose(a.scale, b.scale, rtol=1e-15)
        np.testing.assert_allclose(a.misalignment, b.misalignment)
