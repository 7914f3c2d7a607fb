"""The few numerical tools the core needs beyond numpy, written in numpy so that Blender's Python (numpy, no scipy)
runs everything the add-on uses.

Each follows the textbook (or scipy's) algorithm and is checked against scipy in ``tests/test_numerics.py``:
:class:`CubicSpline` (not-a-knot, scipy's default), :class:`RotationSpline` (scipy's C² rotation spline: a cubic in
the rotation vector relative to each knot, angular rate and acceleration continuous), :func:`butter_lowpass_sos`,
:func:`sosfiltfilt` (zero-phase Butterworth low-pass, odd padding as scipy) and :func:`sosfilt_from_rest` (causal,
scipy's ``sosfilt`` from ``sosfilt_zi`` steady state), :func:`least_squares`
(Levenberg–Marquardt, numerical Jacobian), :func:`sqrtm_spd` and :func:`trapezoid`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.model import quat

__all__ = [
    "BlockTridiagonal",
    "CubicSpline",
    "LeastSquaresResult",
    "RotationSpline",
    "butter_lowpass_sos",
    "least_squares",
    "solve_block_tridiagonal",
    "sosfilt_from_rest",
    "sosfiltfilt",
    "sqrtm_spd",
    "trapezoid",
]

Array = NDArray[np.float64]


# --- linear algebra -----------------------------------------------------------------------------------------------

def solve_block_tridiagonal(lower: Array, diag: Array, upper: Array, rhs: Array) -> Array:
    """Solve ``lower[i-1] x[i-1] + diag[i] x[i] + upper[i] x[i+1] = rhs[i]`` for ``x`` (m, k, r).

    ``diag`` (m, k, k), ``lower`` and ``upper`` (m − 1, k, k), ``rhs`` (m, k, r). Block cyclic reduction: log₂ m
    vectorised levels (no loop over the m blocks), stable for the block diagonally dominant systems of splines.
    To solve one matrix for several right-hand sides in turn, keep its :class:`BlockTridiagonal`.
    """
    return BlockTridiagonal(lower, diag, upper).solve(rhs)


class BlockTridiagonal:
    """A block tridiagonal matrix (as :func:`solve_block_tridiagonal`) reduced once: every level's inverted odd
    blocks and elimination factors are kept, so :meth:`solve` only carries a right-hand side through them (the same
    arithmetic, in the same order, as the one-off solve)."""

    def __init__(self, lower: Array, diag: Array, upper: Array) -> None:
        m = diag.shape[0]
        self._diag = diag
        if m == 1:
            return
        k = diag.shape[1]
        zero = np.zeros((1, k, k))
        a = np.concatenate([zero, lower])  # a[i] multiplies x[i-1]
        c = np.concatenate([upper, zero])  # c[i] multiplies x[i+1]
        d = diag
        even, odd = slice(0, None, 2), slice(1, None, 2)
        self._d_odd_inv = d_odd_inv = np.linalg.inv(d[odd])
        # equation i (even) minus α_i × equation i−1 and β_i × equation i+1 (both odd) leaves only even unknowns
        alpha = np.zeros_like(d[even])
        beta = np.zeros_like(d[even])
        self._n_even = n_even = alpha.shape[0]
        alpha[1:] = -a[even][1:] @ d_odd_inv[: n_even - 1]
        self._n_beta = n_beta = min(n_even, d_odd_inv.shape[0])
        beta[:n_beta] = -c[even][:n_beta] @ d_odd_inv[:n_beta]
        self._alpha, self._beta = alpha, beta
        self._a_odd, self._c_odd = a_odd, c_odd = a[odd], c[odd]
        d2 = d[even].copy()
        a2 = np.zeros_like(d2)
        c2 = np.zeros_like(d2)
        d2[1:] += alpha[1:] @ c_odd[: n_even - 1]
        a2[1:] = alpha[1:] @ a_odd[: n_even - 1]
        d2[:n_beta] += beta[:n_beta] @ a_odd[:n_beta]
        c2[:n_beta] = beta[:n_beta] @ c_odd[:n_beta]
        self._even = BlockTridiagonal(a2[1:], d2, c2[:-1])

    def solve(self, rhs: Array) -> Array:
        """``x`` (m, k, r) for ``rhs`` (m, k, r)."""
        if self._diag.shape[0] == 1:
            return np.linalg.solve(self._diag[0], rhs[0])[None]
        even, odd = slice(0, None, 2), slice(1, None, 2)
        n_even, n_beta = self._n_even, self._n_beta
        b_odd = rhs[odd]
        b2 = rhs[even].copy()
        b2[1:] += self._alpha[1:] @ b_odd[: n_even - 1]
        b2[:n_beta] += self._beta[:n_beta] @ b_odd[:n_beta]
        x_even = self._even.solve(b2)
        x = np.empty_like(rhs)
        x[even] = x_even
        a_odd, c_odd = self._a_odd, self._c_odd
        n_odd = self._d_odd_inv.shape[0]
        right = np.zeros_like(b_odd)
        has_right = min(n_odd, n_even - 1)
        right[:has_right] = c_odd[:has_right] @ x_even[1:has_right + 1]
        x[odd] = self._d_odd_inv @ (b_odd - a_odd @ x_even[:n_odd] - right)
        return x


def sqrtm_spd(a: ArrayLike) -> Array:
    """The symmetric positive definite square root of a symmetric positive (semi)definite matrix."""
    w, v = np.linalg.eigh(np.asarray(a, dtype=np.float64))
    return (v * np.sqrt(np.maximum(w, 0.0))) @ v.T


def trapezoid(y: ArrayLike, x: ArrayLike, axis: int = 0) -> Array:
    """∫ y dx by the trapezoid rule along ``axis`` (numpy renamed ``trapz`` to ``trapezoid`` in 2.0)."""
    y = np.moveaxis(np.asarray(y, dtype=np.float64), axis, 0)
    dx = np.diff(np.asarray(x, dtype=np.float64)).reshape((-1,) + (1,) * (y.ndim - 1))
    return np.sum(0.5 * (y[1:] + y[:-1]) * dx, axis=0)


@dataclass(frozen=True)
class LeastSquaresResult:
    """``x``: the solution; ``cost``: ½ Σ residual²; ``iterations``; ``converged``."""

    x: Array
    cost: float
    iterations: int
    converged: bool


def least_squares(residual: Callable[[Array], Array], x0: ArrayLike, *, x_scale: ArrayLike | None = None,
                  ftol: float = 1e-8, xtol: float = 1e-8, gtol: float = 1e-8,
                  max_iterations: int = 200) -> LeastSquaresResult:
    """Minimise ½ Σ residual(x)² by Levenberg–Marquardt (Marquardt's diagonal scaling, Nielsen's damping update,
    a forward-difference Jacobian). ``x_scale``: the parameters' typical magnitudes (steps are taken in
    x / x_scale). Stops as scipy's ``least_squares`` does: a good step that lowers the cost by less than ``ftol``
    of it, a step shorter than ``xtol`` of x, or a gradient below ``gtol``."""
    x = np.asarray(x0, dtype=np.float64).copy()
    scale = np.ones_like(x) if x_scale is None else np.asarray(x_scale, dtype=np.float64)
    r = np.asarray(residual(x), dtype=np.float64)
    cost = 0.5 * float(r @ r)
    eps = np.sqrt(np.finfo(np.float64).eps)
    lam, nu = 1e-3, 2.0
    for it in range(1, max_iterations + 1):
        jac = np.empty((r.shape[0], x.shape[0]))
        for j in range(x.shape[0]):
            h = eps * max(abs(x[j]), 1.0) * (1.0 if x[j] >= 0 else -1.0)
            xh = x.copy()
            xh[j] += h
            jac[:, j] = (residual(xh) - r) / h
        js = jac * scale  # the Jacobian in scaled variables
        g = js.T @ r
        if np.max(np.abs(g)) < gtol:
            return LeastSquaresResult(x, cost, it, True)
        jtj = js.T @ js
        damp = np.diag(np.maximum(np.diag(jtj), 1e-12))
        while True:
            step_s = -np.linalg.solve(jtj + lam * damp, g)
            predicted = -(g @ step_s + 0.5 * step_s @ jtj @ step_s)
            x_new = x + step_s * scale
            r_new = np.asarray(residual(x_new), dtype=np.float64)
            cost_new = 0.5 * float(r_new @ r_new)
            actual = cost - cost_new
            rho = actual / predicted if predicted > 0 else -1.0
            if np.isfinite(cost_new) and rho > 0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            lam *= nu
            nu *= 2.0
            if lam > 1e30 or not np.isfinite(lam):
                return LeastSquaresResult(x, cost, it, False)
        small_step = np.linalg.norm(step_s) <= xtol * (xtol + np.linalg.norm(x / scale))
        x, r, cost = x_new, r_new, cost_new
        if (actual < ftol * cost and rho > 0.25) or small_step:
            return LeastSquaresResult(x, cost, it, True)
    return LeastSquaresResult(x, cost, max_iterations, False)


# --- cubic splines ------------------------------------------------------------------------------------------------

def _pieces(breaks: Array, t: Array) -> Array:
    """The piece of each time ``t``: the last break at or before it, the end pieces extending outside."""
    return np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(breaks) - 2)


def _ppoly_eval(breaks: Array, coeffs: Array, t: Array, order: int, i: Array | None = None) -> Array:
    """Evaluate the piecewise cubic ``coeffs`` (4, n − 1, ...) (highest power first, in t − breaks[i]) or its
    ``order``-th derivative at ``t``; outside the breaks the end pieces extend. ``i``: the pieces, if known."""
    return _ppoly_orders(breaks, coeffs, t, (order,), i)[0]


def _ppoly_orders(breaks: Array, coeffs: Array, t: Array, orders: tuple[int, ...],
                  i: Array | None = None) -> tuple[Array, ...]:
    """:func:`_ppoly_eval` for each of ``orders``, the pieces and their coefficients looked up once."""
    i = _pieces(breaks, t) if i is None else i
    h = (t - breaks[i]).reshape((-1,) + (1,) * (coeffs.ndim - 2))
    c3, c2, c1, c0 = coeffs[:, i]
    out = []
    for order in orders:
        if order == 0:
            out.append(((c3 * h + c2) * h + c1) * h + c0)
        elif order == 1:
            out.append((3.0 * c3 * h + 2.0 * c2) * h + c1)
        elif order == 2:
            out.append(6.0 * c3 * h + 2.0 * c2)
        else:
            raise ValueError(f"derivative order must be 0, 1 or 2, got {order}")
    return tuple(out)


def _hermite_coeffs(dx: Array, y: Array, slopes: Array) -> Array:
    """Piecewise cubic coefficients (4, n − 1, ...) from values and first derivatives at the knots."""
    dxr = dx.reshape((-1,) + (1,) * (y.ndim - 1))
    secant = np.diff(y, axis=0) / dxr
    t = (slopes[:-1] + slopes[1:] - 2.0 * secant) / dxr
    return np.stack([t / dxr, (secant - slopes[:-1]) / dxr - t, slopes[:-1], y[:-1]])


class CubicSpline:
    """The not-a-knot cubic spline through ``(x, y)`` along axis 0 (scipy's ``CubicSpline`` default): C², the
    first two and the last two pieces each one cubic; two points give the line, three the parabola."""

    def __init__(self, x: ArrayLike, y: ArrayLike) -> None:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        n = x.shape[0]
        if n < 2 or y.shape[0] != n:
            raise ValueError(f"a cubic spline needs at least 2 points and as many values, got {n} and {y.shape[0]}")
        dx = np.diff(x)
        if np.any(dx <= 0):
            raise ValueError("spline knots must be strictly increasing")
        flat = y.reshape(n, -1)
        secant = np.diff(flat, axis=0) / dx[:, None]
        if n == 2:
            slopes = np.concatenate([secant, secant])
        elif n == 3:  # not-a-knot at both ends: the parabola through the three points
            a = np.array([[1.0, 1.0, 0.0], [dx[1], 2.0 * (dx[0] + dx[1]), dx[0]], [0.0, 1.0, 1.0]])
            b = np.stack([2.0 * secant[0], 3.0 * (dx[0] * secant[1] + dx[1] * secant[0]), 2.0 * secant[1]])
            slopes = np.linalg.solve(a, b)
        else:
            diag = np.empty(n)
            upper = np.empty(n - 1)
            lower = np.empty(n - 1)
            b = np.empty_like(flat)
            diag[1:-1] = 2.0 * (dx[:-1] + dx[1:])
            upper[1:] = dx[:-1]
            lower[:-1] = dx[1:]
            b[1:-1] = 3.0 * (dx[1:, None] * secant[:-1] + dx[:-1, None] * secant[1:])
            d0 = x[2] - x[0]
            diag[0], upper[0] = dx[1], d0
            b[0] = ((dx[0] + 2.0 * d0) * dx[1] * secant[0] + dx[0] ** 2 * secant[1]) / d0
            d1 = x[-1] - x[-3]
            diag[-1], lower[-1] = dx[-2], d1
            b[-1] = (dx[-1] ** 2 * secant[-2] + (2.0 * d1 + dx[-1]) * dx[-2] * secant[-1]) / d1
            slopes = solve_block_tridiagonal(lower[:, None, None], diag[:, None, None], upper[:, None, None],
                                             b[:, None, :])[:, 0, :]
        self.x = x
        self.coeffs = _hermite_coeffs(dx, y, slopes.reshape(y.shape))

    def __call__(self, t: ArrayLike, order: int = 0) -> Array:
        """Values (``order`` 0) or first/second derivatives at ``t`` (1-D); the end pieces extend outside."""
        return _ppoly_eval(self.x, self.coeffs, np.asarray(t, dtype=np.float64).reshape(-1), order)

    def evaluate(self, t: ArrayLike, orders: tuple[int, ...]) -> tuple[Array, ...]:
        """``self(t, order)`` for each of ``orders``, the pieces looked up once."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        return _ppoly_orders(self.x, self.coeffs, t, orders)


def _skew(v: Array) -> Array:
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _rate_to_rotvec_dot(rv: Array) -> Array:
    """The matrices (N, 3, 3) taking body angular rate to the rotation vector's derivative."""
    n = np.linalg.norm(rv, axis=1)
    big = n > 1e-4
    nb = np.where(big, n, 1.0)
    k = np.where(big, (1.0 - 0.5 * nb / np.tan(0.5 * nb)) / nb**2, 1.0 / 12.0 + n**2 / 720.0)
    s = _skew(rv)
    return np.eye(3) + 0.5 * s + k[:, None, None] * (s @ s)


def _rotvec_dot_to_rate(rv: Array) -> Array:
    """The matrices (N, 3, 3) taking the rotation vector's derivative to body angular rate."""
    n = np.linalg.norm(rv, axis=1)
    big = n > 1e-4
    nb = np.where(big, n, 1.0)
    k1 = np.where(big, (1.0 - np.cos(nb)) / nb**2, 0.5 - n**2 / 24.0)
    k2 = np.where(big, (nb - np.sin(nb)) / nb**3, 1.0 / 6.0 - n**2 / 120.0)
    s = _skew(rv)
    return np.eye(3) - k1[:, None, None] * s + k2[:, None, None] * (s @ s)


def _acceleration_nonlinear_term(rv: Array, rv_dot: Array) -> Array:
    """The part of the angular acceleration that the rotation vector's first derivative alone contributes."""
    n = np.linalg.norm(rv, axis=1)
    dp = np.sum(rv * rv_dot, axis=1)[:, None]
    cp = quat.cross(rv, rv_dot)
    ccp = quat.cross(rv, cp)
    dccp = quat.cross(rv_dot, cp)
    big = n > 1e-4
    nb = np.where(big, n, 1.0)
    k1 = np.where(big, (-nb * np.sin(nb) - 2.0 * (np.cos(nb) - 1.0)) / nb**4, 1.0 / 12.0 - n**2 / 180.0)
    k2 = np.where(big, (-2.0 * nb + 3.0 * np.sin(nb) - nb * np.cos(nb)) / nb**5, -1.0 / 60.0 + n**2 / 12604.0)
    k3 = np.where(big, (nb - np.sin(nb)) / nb**3, 1.0 / 6.0 - n**2 / 120.0)
    return dp * (k1[:, None] * cp + k2[:, None] * ccp) + k3[:, None] * dccp


class RotationSpline:
    """The C² rotation spline through unit quaternions ``q`` (N, 4) at ``times_s`` (N,), N ≥ 2: between knots i and
    i + 1 the rotation is ``q[i] · exp(θ(t))`` with θ a cubic rotation vector, angular rate and acceleration
    continuous at the knots (scipy's ``RotationSpline``, its fixed-point iteration and end conditions).
    ``__call__(t, 0)`` gives quaternions, ``(t, 1)`` the body-frame angular rate (rad/s)."""

    MAX_ITERATIONS = 10
    TOL = 1e-9

    def __init__(self, times_s: ArrayLike, q: ArrayLike) -> None:
        times = np.asarray(times_s, dtype=np.float64)
        q = quat.normalize(np.asarray(q, dtype=np.float64))
        if times.ndim != 1 or len(times) < 2 or q.shape != (len(times), 4):
            raise ValueError("a rotation spline needs N ≥ 2 times and (N, 4) quaternions")
        dt = np.diff(times)
        if np.any(dt <= 0):
            raise ValueError("spline knots must be strictly increasing")
        rotvecs = quat.to_rotvec(quat.multiply(quat.conjugate(q[:-1]), q[1:]))
        rates = rotvecs / dt[:, None]
        if len(times) == 2:
            rotvecs_dot = rates
        else:
            rates, rotvecs_dot = self._solve_rates(dt, rates, rotvecs)
        d = dt[:, None]
        self.coeffs = np.stack([(-2.0 * rotvecs + d * rates + d * rotvecs_dot) / d**3,
                                (3.0 * rotvecs - 2.0 * d * rates - d * rotvecs_dot) / d**2,
                                rates, np.zeros_like(rates)])
        self.times_s = times
        self.q = q

    def _solve_rates(self, dt: Array, rates: Array, rotvecs: Array) -> tuple[Array, Array]:
        first = rates[0].copy()
        a = _rate_to_rotvec_dot(rotvecs)
        a_inv = _rotvec_dot_to_rate(rotvecs)
        lower = 2.0 * a_inv[1:-1] / dt[1:-1, None, None]
        upper = 2.0 * a[1:-1] / dt[1:-1, None, None]
        diag = (4.0 * (1.0 / dt[:-1] + 1.0 / dt[1:]))[:, None, None] * np.eye(3)
        b0 = 6.0 * (rotvecs[:-1] * dt[:-1, None] ** -2 + rotvecs[1:] * dt[1:, None] ** -2)
        b0[0] -= 2.0 / dt[0] * a_inv[0] @ first
        b0[-1] -= 2.0 / dt[-1] * a[-1] @ rates[-1]
        rates = rates.copy()
        system = BlockTridiagonal(lower, diag, upper)  # the same matrix every iteration: reduced once
        for _ in range(self.MAX_ITERATIONS):
            rotvecs_dot = np.einsum("ijk,ik->ij", a, rates)
            b = b0 - _acceleration_nonlinear_term(rotvecs[:-1], rotvecs_dot[:-1])
            new = system.solve(b[:, :, None])[:, :, 0]
            delta = np.abs(new - rates[:-1])
            rates[:-1] = new
            if np.all(delta < self.TOL * (1.0 + np.abs(new))):
                break
        rotvecs_dot = np.einsum("ijk,ik->ij", a, rates)
        return np.vstack([first, rates[:-1]]), rotvecs_dot

    def __call__(self, t: ArrayLike, order: int = 0) -> Array:
        if order not in (0, 1):
            raise ValueError(f"rotation spline order must be 0 or 1, got {order}")
        return self.evaluate(t, rate=order == 1)[order]

    def evaluate(self, t: ArrayLike, rate: bool = True) -> tuple[Array, Array | None]:
        """The quaternions and (``rate``) the body-frame angular rates (rad/s) at ``t``, from one evaluation of the
        rotation vector: ``(self(t, 0), self(t, 1))``."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        i = _pieces(self.times_s, t)
        rv, *rv_dot = _ppoly_orders(self.times_s, self.coeffs, t, (0, 1) if rate else (0,), i)
        q = quat.multiply(self.q[i], quat.from_rotvec(rv))
        if not rate:
            return q, None
        return q, np.einsum("ijk,ik->ij", _rotvec_dot_to_rate(rv), rv_dot[0])


# --- Butterworth low-pass: causal and zero-phase --------------------------------------------------------------------

def butter_lowpass_sos(order: int, cutoff_hz: float, rate_hz: float) -> Array:
    """A digital Butterworth low-pass (bilinear transform, pre-warped cut-off) as second-order sections (n, 6)
    ``[b0, b1, b2, 1, a1, a2]``, the overall gain in the first section (scipy's ``butter(..., output="sos")``)."""
    if not 0 < cutoff_hz < rate_hz / 2:
        raise ValueError(f"cut-off must be between 0 and Nyquist ({rate_hz / 2:g} Hz), got {cutoff_hz:g}")
    fs2 = 2.0 * rate_hz
    warped = fs2 * np.tan(np.pi * cutoff_hz / rate_hz)
    k = np.arange(1, order + 1)
    poles_s = warped * np.exp(1j * np.pi * (2 * k + order - 1) / (2 * order))
    poles_z = (fs2 + poles_s) / (fs2 - poles_s)
    gain = float(np.real(np.prod(-poles_s) / np.prod(fs2 - poles_s)))
    upper = poles_z[poles_z.imag > 1e-12]
    upper = upper[np.argsort(np.abs(1.0 - np.abs(upper)))[::-1]]  # farthest from the unit circle first
    sections = [[1.0, 2.0, 1.0, 1.0, -2.0 * p.real, abs(p) ** 2] for p in upper]
    real = np.real(poles_z[np.abs(poles_z.imag) <= 1e-12])
    if len(real):
        sections.insert(0, [1.0, 1.0, 0.0, 1.0, -float(real[0]), 0.0])
    sos = np.array(sections, dtype=np.float64)
    sos[0, :3] *= gain
    return sos


def _sosfilt_loop(sos: Array, x: Array, zi: Array) -> Array:
    """Direct form II transposed biquads over axis 0 of ``x`` (n, c), from states ``zi`` (sections, 2, c)."""
    y = x.copy()
    z = zi.copy()
    for s in range(sos.shape[0]):
        b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
        for k in range(y.shape[0]):
            for j in range(y.shape[1]):
                xk = y[k, j]
                yk = b0 * xk + z[s, 0, j]
                z[s, 0, j] = b1 * xk - a1 * yk + z[s, 1, j]
                z[s, 1, j] = b2 * xk - a2 * yk
                y[k, j] = yk
    return y


@functools.cache
def _sosfilt() -> Callable[[Array, Array, Array], Array]:
    """The biquad loop, compiled with numba where installed (imported on first use: the calibration fit, which
    needs no filtering, stays free of numba's start-up)."""
    from orient2_core.jit import njit

    return njit(cache=True)(_sosfilt_loop)


def _sos_step_state(sos: Array) -> Array:
    """Each section's state (sections, 2) at steady state for a unit step input (scipy's ``sosfilt_zi``)."""
    zi = np.empty((sos.shape[0], 2))
    scale = 1.0
    for s, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        i_minus_a = np.array([[1.0 + a1, -1.0], [a2, 1.0]])
        zi[s] = scale * np.linalg.solve(i_minus_a, np.array([b1 - a1 * b0, b2 - a2 * b0]))
        scale *= (b0 + b1 + b2) / (1.0 + a1 + a2)
    return zi


def sosfilt_from_rest(sos: Array, x: ArrayLike) -> Array:
    """Causal filtering along axis 0 through ``sos``, started at steady state for the first sample (as if ``x``
    had held its first value forever before)."""
    x = np.asarray(x, dtype=np.float64)
    shape = x.shape
    flat = np.ascontiguousarray(x.reshape(shape[0], -1))
    if shape[0] == 0:
        return x.copy()
    y = _sosfilt()(sos, flat, _sos_step_state(sos)[:, :, None] * flat[0])
    return y.reshape(shape)


def sosfiltfilt(sos: Array, x: ArrayLike, padlen: int) -> Array:
    """Zero-phase filtering along axis 0: forward then backward through ``sos``, the signal extended by
    ``padlen`` samples of odd reflection at each end and each pass started at steady state (scipy's defaults)."""
    x = np.asarray(x, dtype=np.float64)
    shape = x.shape
    flat = x.reshape(shape[0], -1)
    if not 0 <= padlen < shape[0]:
        raise ValueError(f"padlen must be in [0, {shape[0] - 1}], got {padlen}")
    if padlen:
        left = 2.0 * flat[0] - flat[padlen:0:-1]
        right = 2.0 * flat[-1] - flat[-2:-(padlen + 2):-1]
        flat = np.concatenate([left, flat, right])
    y = sosfilt_from_rest(sos, sosfilt_from_rest(sos, flat)[::-1])[::-1]
    if padlen:
        y = y[padlen:-padlen]
    return np.ascontiguousarray(y).reshape(shape)
