"""Quaternions and rotations: the one place orient2 does rotation maths (except the scalar copies of a few of
these that the filter's per-sample numba kernel inlines, in :mod:`orient2_core.device.filter`).

Every function is vectorised over arrays of any leading shape. Quaternions are
``(w, x, y, z)`` float64 arrays of shape ``(..., 4)``; they are Hamilton
quaternions, and ``rotate(q, v)`` computes ``q ⊗ v ⊗ q*``, i.e. ``q`` maps
vectors from the rotated (local, sensor, child) frame into the reference
(global, parent) frame. Matrices are ``(..., 3, 3)`` acting on column vectors.

Euler angles follow BVH: a channel list such as ``Zrotation Xrotation
Yrotation`` is the order string ``"ZXY"`` and means ``R = Rz(a0) @ Rx(a1) @
Ry(a2)`` with the angles in the listed order, in degrees.

The 16-bit fixed-point codec (``encode_int16`` / ``decode_int16``) is the wire
format used by the devices and the radio link.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.model import EULER_ORDERS

__all__ = [
    "EULER_ORDERS",
    "INT16_SCALE",
    "angle_between",
    "arc",
    "conjugate",
    "cross",
    "decode_int16",
    "encode_int16",
    "error_angles",
    "from_axis_angle",
    "from_euler",
    "from_matrix",
    "from_rotvec",
    "identity",
    "make_continuous",
    "mean",
    "multiply",
    "normalize",
    "resample",
    "rotate",
    "slerp",
    "to_euler",
    "to_matrix",
    "to_rotvec",
]

Array = NDArray[np.float64]

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}

#: Fixed-point scale of the wire codec: component = round(value * INT16_SCALE).
INT16_SCALE = 32767.0


def _as_quat(q: ArrayLike) -> Array:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions need a last axis of length 4, got shape {q.shape}")
    return q


def identity(shape: tuple[int, ...] = ()) -> Array:
    """Identity quaternions of the given leading shape."""
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def normalize(q: ArrayLike) -> Array:
    """Unit quaternions; a zero quaternion becomes the identity rather than NaN."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.divide(q, n, out=np.zeros_like(q), where=n > 0)
    out[..., 0] = np.where(n[..., 0] > 0, out[..., 0], 1.0)
    return out


def multiply(p: ArrayLike, q: ArrayLike) -> Array:
    """Hamilton product ``p ⊗ q`` (apply ``q`` first, then ``p``), broadcasting."""
    p = _as_quat(p)
    q = _as_quat(q)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: ArrayLike) -> Array:
    """Conjugate (the inverse of a unit quaternion)."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4): ``q ⊗ v ⊗ q*``."""
    q = _as_quat(q)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


_NEXT, _AFTER = [1, 2, 0], [2, 0, 1]


def cross(a: Array, b: Array) -> Array:
    """``np.cross`` of 3-vectors along the last axis (broadcasting), with its arithmetic (``a₁b₂ − a₂b₁``, …)
    in a few array operations instead of its general-purpose set-up (it runs for every block the sensors take)."""
    return a[..., _NEXT] * b[..., _AFTER] - a[..., _AFTER] * b[..., _NEXT]


def to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    q = _as_quat(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )  # fmt: skip
    return m.reshape(*q.shape[:-1], 3, 3)


def from_matrix(m: ArrayLike) -> Array:
    """Unit quaternions (w >= 0) of rotation matrices (..., 3, 3), numerically stable everywhere."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices need shape (..., 3, 3), got {m.shape}")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate solutions; pick per element the one with the largest pivot (Shepperd's method).
    cand = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2],
                      m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22,
                      m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], axis=-1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                      1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], axis=-1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                      m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )  # fmt: skip
    pivots = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def from_axis_angle(axis: ArrayLike, angle_rad: ArrayLike) -> Array:
    """Quaternions rotating by ``angle_rad`` about ``axis`` (normalised here)."""
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle_rad, dtype=np.float64)[..., None]
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.divide(axis, n, out=np.zeros_like(axis), where=n > 0)
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * unit], axis=-1)


def from_rotvec(rotvec: ArrayLike) -> Array:
    """Exponential map: rotation vectors (..., 3) in radians to unit quaternions."""
    rv = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * theta
    # sin(θ/2)/θ with its Taylor series near zero, so tiny rotations stay exact.
    small = theta < 1e-6
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def to_rotvec(q: ArrayLike) -> Array:
    """Logarithm map: unit quaternions to rotation vectors (..., 3) in radians, angle in [0, π]."""
    q = _as_quat(q)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    theta = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-9
    k = np.where(small, 2.0, theta / np.where(small, 1.0, s))
    return k * v


def angle_between(p: ArrayLike, q: ArrayLike) -> Array:
    """Angular distance in radians, in [0, π], between two rotations (sign-agnostic)."""
    d = multiply(conjugate(p), q)
    return 2.0 * np.arctan2(np.linalg.norm(d[..., 1:], axis=-1), np.abs(d[..., 0]))


def arc(a: ArrayLike, b: ArrayLike) -> Array:
    """Shortest rotations (..., 4) taking directions ``a`` onto ``b`` (..., 3), broadcasting; identity where either is
    zero (or they are opposite: no shortest one)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    q = np.concatenate([1.0 + np.sum(a * b, -1, keepdims=True), cross(a, b)], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(n > 1e-9, q / np.maximum(n, 1e-12), identity(q.shape[:-1]))


def error_angles(q_est: ArrayLike, q_ref: ArrayLike) -> tuple[Array, Array, Array]:
    """Total, heading and inclination error (radians) of estimates against references, BROAD's definitions.

    With the global-frame error ``e = q_est ⊗ q_ref*``: total ``2·acos|w|``, heading (about the global z axis,
    the vertical of NED and ENU) ``2·atan(|z|/|w|)``, inclination ``2·acos√(w² + z²)``.
    """
    e = multiply(q_est, conjugate(q_ref))
    w, z = np.abs(e[..., 0]), np.abs(e[..., 3])
    total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2.0 * np.arctan2(z, w)
    inclination = 2.0 * np.arccos(np.clip(np.hypot(w, z), 0.0, 1.0))
    return total, heading, inclination


def make_continuous(q: ArrayLike, axis: int = 0) -> Array:
    """Flip signs along ``axis`` so consecutive quaternions have a non-negative dot product.

    ``q`` and ``-q`` are the same rotation; interpolation and F-curves need the
    sign chosen continuously through time.
    """
    q = np.moveaxis(_as_quat(q), axis, 0)
    if q.shape[0] < 2:
        return np.moveaxis(q.copy(), 0, axis)
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([np.ones((1, *dots.shape[1:])), np.where(dots < 0, -1.0, 1.0)])
    out = q * np.cumprod(flips, axis=0)[..., None]
    return np.moveaxis(out, 0, axis)


def mean(q: ArrayLike, axis: int = 0) -> Array:
    """Markley's average rotation of quaternions along ``axis`` (sign-agnostic); w >= 0.

    The principal eigenvector of ``Σ q qᵀ``: scaling a quaternion weighs it (a zero one does not count).
    """
    q = np.moveaxis(_as_quat(q), axis, 0)
    m = np.einsum("n...a,n...b->...ab", q, q)
    _, vecs = np.linalg.eigh(m)
    avg = vecs[..., :, -1]
    return np.where(avg[..., :1] < 0, -avg, avg)


def slerp(p: ArrayLike, q: ArrayLike, t: ArrayLike) -> Array:
    """Spherical linear interpolation from ``p`` (t=0) to ``q`` (t=1) along the shorter arc."""
    p = _as_quat(p)
    q = _as_quat(q)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(p * q, axis=-1, keepdims=True)
    q = np.where(dot < 0, -q, q)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    a = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    b = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(a * p + b * q)


def resample(q: ArrayLike, times_s: ArrayLike, new_times_s: ArrayLike) -> Array:
    """Resample a quaternion track (N, ..., 4) sampled at increasing ``times_s`` by slerp.

    Times outside the source span hold the first/last sample.
    """
    q = _as_quat(q)
    times = np.asarray(times_s, dtype=np.float64)
    new_times = np.asarray(new_times_s, dtype=np.float64)
    if times.ndim != 1 or times.shape[0] != q.shape[0]:
        raise ValueError("times_s must be 1-D with one time per quaternion sample")
    if times.shape[0] == 1:
        return np.broadcast_to(q[:1], (new_times.shape[0], *q.shape[1:])).copy()
    if np.any(np.diff(times) <= 0):
        raise ValueError("times_s must be strictly increasing")
    idx = np.clip(np.searchsorted(times, new_times, side="right") - 1, 0, times.shape[0] - 2)
    t0, t1 = times[idx], times[idx + 1]
    frac = np.clip((new_times - t0) / (t1 - t0), 0.0, 1.0)
    frac = frac.reshape(frac.shape + (1,) * (q.ndim - 2))
    return slerp(q[idx], q[idx + 1], np.broadcast_to(frac, q[idx].shape[:-1]))


def _check_order(order: str) -> tuple[int, int, int]:
    order = order.upper()
    if order not in EULER_ORDERS:
        raise ValueError(f"unknown Euler order {order!r}; expected one of {', '.join(EULER_ORDERS)}")
    i, j, k = (_AXIS_INDEX[c] for c in order)
    return i, j, k


def from_euler(angles_deg: ArrayLike, order: str) -> Array:
    """Quaternions from Euler angles (..., 3) in degrees, BVH convention ``R = R_a0 R_a1 R_a2``."""
    i, j, k = _check_order(order)
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    if a.shape[-1:] != (3,):
        raise ValueError(f"Euler angles need a last axis of length 3, got shape {a.shape}")
    axes = np.eye(3)
    q = from_axis_angle(axes[i], a[..., 0])
    q = multiply(q, from_axis_angle(axes[j], a[..., 1]))
    return multiply(q, from_axis_angle(axes[k], a[..., 2]))


def to_euler(q: ArrayLike, order: str) -> Array:
    """Euler angles (..., 3) in degrees for ``order``, such that ``from_euler`` gives back ``q``.

    The middle angle lies in [-90°, 90°]; at gimbal lock the last angle is set to 0.
    """
    i, j, k = _check_order(order)
    m = to_matrix(normalize(q))
    # s = +1 for cyclic orders (XYZ, YZX, ZXY), -1 for the others.
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(s * m[..., i, k], -1.0, 1.0)
    cos_b = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(sin_b, cos_b)
    a = np.arctan2(-s * m[..., j, k], m[..., k, k])
    c = np.arctan2(-s * m[..., i, j], m[..., i, i])
    locked = cos_b < 1e-7
    if np.any(locked):
        # With c = 0, R @ R_j(b)^T is the pure rotation R_i(a); read a off it.
        rj = to_matrix(from_axis_angle(np.eye(3)[j], b))
        r_i = m @ np.swapaxes(rj, -1, -2)
        a_locked = np.arctan2(s * r_i[..., k, j], r_i[..., j, j])
        a = np.where(locked, a_locked, a)
        c = np.where(locked, 0.0, c)
    return np.degrees(np.stack([a, b, c], axis=-1))


def encode_int16(q: ArrayLike) -> NDArray[np.int16]:
    """Wire codec: unit quaternions to int16 components (scale ``INT16_SCALE``), sign chosen w >= 0."""
    q = normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    return np.round(np.clip(q, -1.0, 1.0) * INT16_SCALE).astype(np.int16)


def decode_int16(raw: ArrayLike) -> Array:
    """Wire codec: int16 components back to unit float64 quaternions."""
    raw = np.asarray(raw)
    if raw.shape[-1:] != (4,):
        raise ValueError(f"encoded quaternions need a last axis of length 4, got shape {raw.shape}")
    return normalize(raw.astype(np.float64) / INT16_SCALE)
