"""Root translation from the posed orientations alone: foot contacts pin the body, a floor holds it up, flights
are ballistic.

A take journals orientations only (no accelerations), so contacts come from the posed leg chains' kinematics:

- **Soles** (:func:`sole_points`): per foot (the layout's ``left_foot`` / ``right_foot``, ``suggest_layout``)
  the foot joint, its descendants (toes) and their end sites, each dropped to that foot's lowest rest point (the
  point below the ankle is the heel); each point rides rigidly on its joint.
- **Contact** per foot and frame: its lowest sole point is within ``contact_height_m`` of the lowest sole point of
  the body, *and* it moves (relative to the pelvis, horizontally) at minus the body's velocity within
  ``contact_speed_m_s`` — a planted foot is still on the ground, so seen from the pelvis it travels back at the body's
  speed, while a swinging foot close to the ground (toe clearance is 1–2 cm in walking) moves forward. The body's
  velocity for that test is the running median over ``speed_window_s`` of minus the lowest foot's relative velocity
  (robust to the flight phases where the lowest foot is not planted).
- **Pinning**: while a foot is in contact its lowest sole point stays put, so the root moves by minus that point's
  displacement relative to the root (two feet in contact: their mean, weighted toward the lower one).
- **Flight** (no foot in contact: running, jumps): horizontally the root's velocity is interpolated between the last
  contact frame's and the next one's (no horizontal force in the air); vertically it follows the parabola under
  gravity that joins take-off and landing heights.
- **Floor**: a horizontal plane at the height of the lowest sole point in the stance pose (the subject stands on
  the floor during calibration); in contact the lowest contacting point sits on it, and no sole point ever goes below.

:func:`root_trajectory` does this over a whole take (bake: centred median, flights bridged with the landing known);
:class:`RootMotion` is the streaming form for live use (causal median, or consistent with the last velocity on
the ground; a flight keeps the take-off velocity and falls under gravity until a foot is back on the floor); it
lags accelerations more than the batch form (bench/README.md). Both work in the skeleton's own axes (Y up, model units;
``metres_per_unit`` converts the thresholds, by default a 1.70 m subject as the simulator assumes).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body.mapping import suggest_layout
from orient2_core.errors import MappingError
from orient2_core.model import quat
from orient2_core.model.skeleton import Skeleton

__all__ = ["ASSUMED_HEIGHT_M", "RootMotion", "RootMotionParams", "RootTrack", "Soles", "root_trajectory",
           "sole_points", "sole_positions"]

Array = NDArray[np.float64]
#: Subject height assumed when the skeleton's unit is not known (the simulator's scaling).
ASSUMED_HEIGHT_M = 1.70
_MEDIAN_BLOCK = 1 << 14
#: the longest spacing (s) over which the reference fusion's noise model is fitted: about one gait cycle, so the
#: inertial path's per-step errors count as drift, not as the tracker's noise
_NOISE_SCALE_S = 1.0


@dataclass(frozen=True)
class RootMotionParams:
    """Thresholds of contact detection (metres, seconds) and the skeleton's unit."""

    contact_height_m: float = 0.03
    contact_speed_m_s: float = 0.6
    speed_window_s: float = 1.0
    gravity_m_s2: float = 9.81
    metres_per_unit: float | None = None

    def unit_m(self, skeleton: Skeleton) -> float:
        return self.metres_per_unit if self.metres_per_unit is not None else ASSUMED_HEIGHT_M / skeleton.height()


@dataclass(frozen=True, eq=False)
class Soles:
    """Sole points: ``joints`` (P,) the joint each rides on, ``offsets`` (P, 3) in that joint's local axes,
    ``foot`` (P,) which foot (index into ``feet``, the foot joints); ``chain`` the joints FK needs, parents first."""

    feet: tuple[int, ...]
    joints: NDArray[np.int64]
    offsets: Array
    foot: NDArray[np.int64]
    chain: NDArray[np.int64]


def sole_points(skeleton: Skeleton, feet: tuple[int, ...] | None = None) -> Soles:
    """The sole points of ``feet`` (joint indices; default the layout's left and right foot)."""
    if feet is None:
        layout = suggest_layout(skeleton)  # MappingError when the skeleton has no legs to find
        feet = (skeleton.index(layout["left_foot"]), skeleton.index(layout["right_foot"]))
    rest = skeleton.rest_positions()  # BVH rest: every joint's world rotation is the identity
    below = {f: [f] for f in feet}
    for j, p in enumerate(skeleton.parents):
        for f in feet:
            if p >= 0 and p in below[f]:
                below[f].append(j)
    joints, points, foot = [], [], []
    for k, f in enumerate(feet):
        for j in below[f]:
            tips = [rest[j]]
            if j in skeleton.end_sites and np.linalg.norm(skeleton.end_sites[j]) > 0:
                tips.append(rest[j] + skeleton.end_sites[j])
            for tip in tips:
                joints.append(j)
                points.append(tip)
                foot.append(k)
    pts = np.array(points)
    foot_of = np.array(foot)
    for k in range(len(feet)):  # each foot's points dropped to its own rest sole: heel under the ankle, ball under
        pts[foot_of == k, 1] = pts[foot_of == k, 1].min()  # the toes (rest poses are not always level)
    offsets = pts - rest[joints]
    chain: set[int] = set()
    for j in joints:
        while j >= 0 and j not in chain:
            chain.add(j)
            j = int(skeleton.parents[j])
    return Soles(tuple(feet), np.array(joints, np.int64), offsets, np.array(foot, np.int64),
                 np.array(sorted(chain), np.int64))


def sole_positions(skeleton: Skeleton, soles: Soles, rotations: Array, translations: Array) -> Array:
    """Sole point positions (..., P, 3) relative to the root joint's position, from local rotations (..., J, 4) and
    local translations (J, 3) or (..., J, 3) (the root's own translation is ignored)."""
    lead = rotations.shape[:-2]
    trans = np.broadcast_to(translations, (*lead, *translations.shape[-2:]))
    world_rot: dict[int, Array] = {}
    world_pos: dict[int, Array] = {}
    for j in soles.chain:
        p = int(skeleton.parents[j])
        if p < 0:
            world_rot[j] = rotations[..., j, :]
            world_pos[j] = np.zeros((*lead, 3))
        else:
            world_rot[j] = quat.multiply(world_rot[p], rotations[..., j, :])
            world_pos[j] = world_pos[p] + quat.rotate(world_rot[p], trans[..., j, :])
    out = np.empty((*lead, len(soles.joints), 3))
    for i, (j, off) in enumerate(zip(soles.joints, soles.offsets, strict=True)):
        out[..., i, :] = world_pos[int(j)] + quat.rotate(world_rot[int(j)], off)
    return out


@dataclass(eq=False)
class RootTrack:
    """Root positions (F, 3), per-foot contact flags (F, feet) and the floor height (model units)."""

    positions: Array
    contacts: NDArray[np.bool_]
    floor_y: float

    @property
    def flight(self) -> NDArray[np.bool_]:
        return ~self.contacts.any(axis=1)


def _lowest(rel_y: Array, foot: NDArray[np.int64], n_feet: int) -> tuple[NDArray[np.int64], Array]:
    """Per foot, the index of its lowest sole point (..., feet) and that point's height (..., feet)."""
    idx = np.empty((*rel_y.shape[:-1], n_feet), np.int64)
    h = np.empty((*rel_y.shape[:-1], n_feet))
    for k in range(n_feet):
        cols = np.flatnonzero(foot == k)
        sub = np.argmin(rel_y[..., cols], axis=-1)
        idx[..., k] = cols[sub]
        h[..., k] = np.take_along_axis(rel_y[..., cols], sub[..., None], axis=-1)[..., 0]
    return idx, h


def _contacts(h: Array, v: Array, v_body: Array, h_tol: float, v_tol: float) -> NDArray[np.bool_]:
    """(..., feet) contact flags from foot heights (..., feet), foot relative velocities (..., feet, 2) and the body
    velocity (..., 2): low enough and moving back at the body's speed (module docstring)."""
    low = h.min(axis=-1, keepdims=True)
    return (h - low < h_tol) & (np.linalg.norm(v + v_body[..., None, :], axis=-1) < v_tol)


def _pinned_velocity(h: Array, v: Array, contact: NDArray[np.bool_], h_tol: float) -> Array:
    """Root horizontal velocity (..., 2) from the contacting feet: minus their relative velocity, weighted toward
    the lower foot (NaN where none is in contact)."""
    low = h.min(axis=-1, keepdims=True)
    w = np.where(contact, 1.0 / (h - low + 0.1 * h_tol), 0.0)
    total = w.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return -np.sum(w[..., None] * v, axis=-2) / total[..., None]


def _running_median(x: Array, window: int) -> Array:
    """Centred running median of (F, C) along F over ``window`` frames (edges: the window shrinks)."""
    if window <= 1 or x.shape[0] < 2:
        return x.copy()
    half = window // 2
    pad = np.concatenate([np.full((half, x.shape[1]), np.nan), x, np.full((half, x.shape[1]), np.nan)])
    out = np.empty_like(x)
    for a in range(0, x.shape[0], _MEDIAN_BLOCK):
        b = min(a + _MEDIAN_BLOCK, x.shape[0])
        view = np.lib.stride_tricks.sliding_window_view(pad[a:b + 2 * half], 2 * half + 1, axis=0)
        out[a:b] = np.nanmedian(view, axis=-1)
    return out


def _floor_y(skeleton: Skeleton, soles: Soles, stance_rotations: Array, stance_translations: Array) -> float:
    """Floor height: the lowest sole point of the stance pose, with the root at its stance position."""
    rel = sole_positions(skeleton, soles, np.asarray(stance_rotations)[None], np.asarray(stance_translations))
    return float(stance_translations[0][1] + rel[0, :, 1].min())


def root_trajectory(skeleton: Skeleton, rotations: ArrayLike, rate_hz: float, stance_rotations: ArrayLike,
                    stance_translations: ArrayLike, *, soles: Soles | None = None,
                    params: RootMotionParams | None = None, start_xz: ArrayLike | None = None) -> RootTrack:
    """The root's path over a whole take from its posed local rotations (F, J, 4) at ``rate_hz`` (module
    docstring). The stance pose (local rotations and translations, (J, 4) and (J, 3)) places the floor; the path
    starts at ``start_xz`` (default the stance root's horizontal position)."""
    params = params or RootMotionParams()
    soles = soles or sole_points(skeleton)
    rot = np.asarray(rotations, np.float64)
    s_rot, s_trans = np.asarray(stance_rotations, np.float64), np.asarray(stance_translations, np.float64)
    n = rot.shape[0]
    if rot.ndim != 3 or rot.shape[1:] != (len(skeleton), 4) or n == 0:
        raise MappingError(f"root motion needs rotations of shape (frames, {len(skeleton)}, 4), got {rot.shape}")
    unit = params.unit_m(skeleton)
    h_tol, v_tol = params.contact_height_m / unit, params.contact_speed_m_s / unit
    g = params.gravity_m_s2 / unit
    dt = 1.0 / rate_hz
    floor = _floor_y(skeleton, soles, s_rot, s_trans)
    n_feet = len(soles.feet)
    rel = sole_positions(skeleton, soles, rot, s_trans)  # (F, P, 3)
    idx, h = _lowest(rel[..., 1], soles.foot, n_feet)  # (F, feet)
    nxt = np.concatenate([rel[1:], rel[-1:]])
    step = np.take_along_axis(nxt, idx[..., None], axis=1) - np.take_along_axis(rel, idx[..., None], axis=1)
    v = step[..., [0, 2]] / dt  # (F, feet, 2): each foot's lowest point relative to the root, to the next frame
    support = np.argmin(h, axis=1)
    v_body = _running_median(-v[np.arange(n), support], max(1, round(params.speed_window_s * rate_hz)))
    contact = _contacts(h, v, v_body, h_tol, v_tol)
    contact[-1] = contact[-2] if n > 1 else contact[-1]
    vel = _pinned_velocity(h, v, contact, h_tol)  # (F, 2), NaN in flight
    frames_ = np.arange(n)
    on = contact.any(axis=1)
    if on.any():
        for c in range(2):  # flights: velocity interpolated between take-off and landing
            vel[~on, c] = np.interp(frames_[~on], frames_[on], vel[on, c])
    else:
        vel = v_body
    start = s_trans[0][[0, 2]] if start_xz is None else np.asarray(start_xz, np.float64)
    pos = np.empty((n, 3))
    pos[0, [0, 2]] = start
    pos[1:, [0, 2]] = start + np.cumsum(vel[:-1], axis=0) * dt
    low = h.min(axis=1)
    y = floor - np.where(contact, h, np.inf).min(axis=1)
    y = np.where(on, y, np.nan)
    if on.any():
        edges = np.flatnonzero(np.diff(on.astype(np.int8)))
        for a in edges[on[edges]]:  # take-off frame a, landing at the next contact frame b
            later = np.flatnonzero(on[a + 1:])
            if later.size == 0:
                continue
            b = a + 1 + later[0]
            t = np.arange(a + 1, b)
            frac = (t - a) / (b - a)
            y[t] = y[a] + (y[b] - y[a]) * frac + 0.5 * g * (t - a) * dt * (b - t) * dt
    y = np.where(np.isnan(y), floor - low, y)
    pos[:, 1] = np.maximum(y, floor - low)  # no sole point below the floor
    return RootTrack(pos, contact, floor)


class RootMotion:
    """Streaming root motion for live use: :meth:`step` per posed frame, the root position out (module docstring).

    ``RootMotion(skeleton, calibration.stance_rotations, calibration.stance_translations, rate_hz)``, then for each
    frame ``root = rm.step(local_rotations)`` (J, 4) — e.g. the :class:`stance.Poser`'s ``pose_frame`` output — and
    write ``root`` into the root joint's translation. :meth:`reset` puts the root back at a position.
    """

    #: how far back (s) :meth:`anchor` can compare a late tracker sample with the root's own path
    HISTORY_S = 0.5

    def __init__(self, skeleton: Skeleton, stance_rotations: ArrayLike, stance_translations: ArrayLike,
                 rate_hz: float, *, params: RootMotionParams | None = None, soles: Soles | None = None) -> None:
        self.skeleton = skeleton
        self.params = params or RootMotionParams()
        self.soles = soles or sole_points(skeleton)
        self.rate_hz = float(rate_hz)
        self._trans = np.asarray(stance_translations, np.float64)
        unit = self.params.unit_m(skeleton)
        self._h_tol, self._v_tol = self.params.contact_height_m / unit, self.params.contact_speed_m_s / unit
        self._g = self.params.gravity_m_s2 / unit
        self.floor_y = _floor_y(skeleton, self.soles, np.asarray(stance_rotations, np.float64), self._trans)
        self._window: deque[Array] = deque(maxlen=max(1, round(self.params.speed_window_s * self.rate_hz)))
        self._history: deque[Array] = deque(maxlen=max(1, round(self.HISTORY_S * self.rate_hz)) + 1)
        self.reset(self._trans[0])

    def reset(self, position: ArrayLike) -> None:
        self.position = np.array(position, np.float64)
        self.contacts = np.zeros(len(self.soles.feet), bool)
        self._prev: Array | None = None
        self._prev_idx: NDArray[np.int64] | None = None
        self._vel = np.zeros(2)
        self._vy = 0.0
        self._window.clear()
        self._history.clear()

    def anchor(self, point_position: ArrayLike, point_offset: ArrayLike = (0.0, 0.0, 0.0), gain: float = 0.5,
               age_s: float = 0.0) -> None:
        """Live reference point: one sample of an external tracker for a body point (model axes and units, taken
        ``age_s`` before the last :meth:`step`'s instant — its capture stamp's age, e.g. the latency the tracker
        reports; up to ``HISTORY_S``; ``point_offset`` the point's position relative to the root then) pulls the
        root's horizontal position ``gain`` of the way toward it — a complementary filter: the feet give the
        detail, the tracker the place. The sample is compared with the root where it was at the capture instant
        (the filter keeps its recent path), so a late tracker does not drag the root back along its own path; the
        correction then moves the present root and the kept path alike. (Bake fuses the whole stream instead.)"""
        target = np.asarray(point_position, np.float64) - np.asarray(point_offset, np.float64)
        back = min(max(0, round(float(age_s) * self.rate_hz)), len(self._history) - 1)
        then = self._history[-1 - back] if self._history else self.position
        shift = float(gain) * (target[[0, 2]] - then[[0, 2]])
        self.position[[0, 2]] += shift
        for past in self._history:
            past[[0, 2]] += shift

    def step(self, rotations: ArrayLike) -> Array:
        """The root position (3,) for the next frame's local rotations (J, 4); :attr:`contacts` says which feet
        were found planted over the step."""
        rel = sole_positions(self.skeleton, self.soles, np.asarray(rotations, np.float64), self._trans)
        idx, h = _lowest(rel[:, 1], self.soles.foot, len(self.soles.feet))
        dt = 1.0 / self.rate_hz
        if self._prev is not None:
            rows = self._prev_idx
            v = (rel[rows, :] - self._prev[rows, :])[:, [0, 2]] / dt  # (feet, 2)
            h_prev = self._prev[rows, 1]
            self._window.append(-v[np.argmin(h_prev)])
            v_body = np.median(np.array(self._window), axis=0)
            # causal: the past window's median lags an acceleration, so a foot consistent with the last step's
            # velocity on the ground counts too (a landing matches the take-off velocity)
            self.contacts = (_contacts(h_prev, v, v_body, self._h_tol, self._v_tol)
                             | _contacts(h_prev, v, self._vel, self._h_tol, self._v_tol))
            if self.contacts.any():
                self._vel = _pinned_velocity(h_prev, v, self.contacts, self._h_tol)
            self.position[[0, 2]] += self._vel * dt
        lowest_now = self.floor_y - float(h.min())
        if self.contacts.any() or self._prev is None:
            y = self.floor_y - float(np.where(self.contacts, h, np.inf).min()) if self.contacts.any() else lowest_now
            self._vy = (y - self.position[1]) / dt if self._prev is not None else 0.0
        else:  # flight: ballistic from the take-off velocity
            self._vy -= self._g * dt
            y = self.position[1] + self._vy * dt
        if y < lowest_now:
            y, self._vy = lowest_now, max(self._vy, 0.0)
        self.position[1] = y
        self._prev, self._prev_idx = rel, idx
        self._history.append(self.position.copy())
        return self.position.copy()


def point_positions(skeleton: Skeleton, joint: int, rotations: Array, translations: Array) -> Array:
    """Positions (..., 3) of ``joint`` relative to the root joint's position (as :func:`sole_positions`)."""
    chain: list[int] = []
    j = int(joint)
    while j >= 0:
        chain.append(j)
        j = int(skeleton.parents[j])
    one = Soles((), np.array([joint], np.int64), np.zeros((1, 3)), np.zeros(1, np.int64), np.array(chain[::-1]))
    return sole_positions(skeleton, one, rotations, translations)[..., 0, :]


@dataclass(frozen=True)
class ReferenceFit:
    """The external reference point's fit: the stream's latency (s; the median of arrival minus capture where the
    tracker stamped its samples, else estimated), whether it was ``stamped``, the residual (model units) between
    the stream and the fused point (RMS), and the smoother's noise model (:func:`fuse_reference`): the inertial
    path's drift ``drift_per_s`` (model units² per second, per axis) and the stream's noise ``noise`` (model
    units, per axis), both estimated from the stream-minus-inertial residual."""

    lag_s: float
    rms_residual: float
    samples: int
    stamped: bool = False
    drift_per_s: tuple[float, float, float] = (float("nan"),) * 3
    noise: tuple[float, float, float] = (float("nan"),) * 3


def _interp_rows(t: Array, times_s: Array, values: Array) -> Array:
    """(n, C) values (F, C) at ``times_s`` linearly interpolated at ``t`` (n,), held past the ends."""
    return np.stack([np.interp(t, times_s, values[:, c]) for c in range(values.shape[1])], axis=-1)


def _estimate_lag(times_s: Array, point: Array, t_ref: Array, p_ref: Array, trust: NDArray[np.bool_],
                  max_lag_s: float) -> float:
    """The stream's latency (0 … ``max_lag_s``, 5 ms steps) that leaves the least fast wiggle (beyond a 1 s
    average) in the stream-minus-inertial residual: the inertial path drifts slowly, so the right lag leaves only
    drift (horizontally over the ``trust`` output frames, vertically everywhere)."""
    def averaged(t_cap: Array, values: Array, width_s: float) -> Array:
        cum = np.concatenate([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
        lo = np.searchsorted(t_cap, t_cap - width_s / 2, side="left")
        hi = np.searchsorted(t_cap, t_cap + width_s / 2, side="right")
        return (cum[hi] - cum[lo]) / (hi - lo)[:, None]

    best, best_cost = 0.0, np.inf
    for lag in np.arange(0.0, max_lag_s + 1e-9, 0.005):
        t_cap = t_ref - lag
        resid = p_ref - _interp_rows(t_cap, times_s, point)
        wiggle = resid - averaged(t_cap, resid, 1.0)
        ok = trust[np.clip(np.searchsorted(times_s, t_cap), 0, times_s.size - 1)]
        cost = float(np.sum(wiggle[ok][:, [0, 2]] ** 2) + np.sum(wiggle[:, 1] ** 2))
        if cost < best_cost - 1e-12:
            best, best_cost = float(lag), cost
    return best


def _noise_model(t: Array, z: Array) -> tuple[Array, Array]:
    """Per axis, the random-walk drift rate ``q`` (units²/s) and white noise ``r`` (units²) of a residual
    ``z`` (n, C) sampled at ``t`` (n,): increments over ``k`` = 1, 2, 4, … samples, up to ``_NOISE_SCALE_S``,
    have variance ``q·Δt_k + 2r`` (the Allan-variance idea), fitted by least squares weighted by each variance's
    own size (an estimated variance's spread is proportional to it)."""
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 and np.median(np.diff(t)) > 0 else 1.0
    rows, rhs = [], []
    k = 1
    while t.size > k + 1 and (k == 1 or k <= _NOISE_SCALE_S * rate):
        d = z[k:] - z[:-k]
        rows.append([float(np.median(t[k:] - t[:-k])), 2.0])
        rhs.append(np.mean((d - d.mean(axis=0)) ** 2, axis=0))
        k *= 2
    scale = float(np.mean(np.var(z, axis=0))) + 1e-18
    tiny = 1e-9 * scale
    if len(rows) < 2:
        return np.full(z.shape[1], scale), np.full(z.shape[1], scale)
    a, b = np.array(rows), np.maximum(np.array(rhs), tiny)  # (S, 2), (S, C)
    sol = np.array([np.linalg.lstsq(a / b[:, c:c + 1], np.ones(len(rows)), rcond=None)[0]
                    for c in range(z.shape[1])]).T  # (2, C)
    return np.maximum(sol[0], tiny), np.maximum(sol[1], tiny)


def _smooth_random_walk(t: Array, z: Array, q: Array, r: Array) -> Array:
    """The fixed-interval (Rauch–Tung–Striebel) smoothed estimate (n, C) of a random walk (drift ``q`` per axis,
    units²/s) seen through white noise (``r``) in samples ``z`` (n, C) at increasing times ``t`` (n,)."""
    n = t.size
    x_f, p_f, x_p, p_p = np.empty_like(z), np.empty_like(z), np.empty_like(z), np.empty_like(z)
    x, p = z[0].copy(), r.copy()  # the first sample alone: its own value, its noise
    x_f[0], p_f[0], x_p[0], p_p[0] = x, p, x, p
    for i in range(1, n):
        p = p + q * (t[i] - t[i - 1])
        x_p[i], p_p[i] = x, p
        k = p / (p + r)
        x = x + k * (z[i] - x)
        p = (1.0 - k) * p
        x_f[i], p_f[i] = x, p
    x_s = x_f.copy()
    for i in range(n - 2, -1, -1):
        g = p_f[i] / p_p[i + 1]
        x_s[i] = x_f[i] + g * (x_s[i + 1] - x_p[i + 1])
    return x_s


def fuse_reference(root: Array, times_s: Array, point_offset: Array, ref_times_s: Array, ref_pos: Array, *,
                   capture_times_s: Array | None = None, max_lag_s: float = 0.3,
                   trusted: NDArray[np.bool_] | None = None) -> tuple[Array, ReferenceFit]:
    """The root path ``root`` (F, 3) at ``times_s`` (F,) corrected by an external position stream of one body point
    (``ref_pos`` (n, 3) arriving at ``ref_times_s``, in the root's axes and units; ``point_offset`` (F, 3): the
    point's position relative to the root at each output time).

    **When** each sample was taken: ``capture_times_s`` (n,) where the tracker stamped them (NaN where not: those
    take the stamped samples' median latency); without any stamp, the latency is estimated (:func:`_estimate_lag`:
    the lag leaving the least fast wiggle in the residual, horizontally over the ``trusted`` output frames, e.g.
    those with a foot on the ground; vertically everywhere) — fragile where the inertial path itself is poor,
    so a tracker that stamps its samples is the reliable way.

    **Fusion** (complementary, the tracker for the low frequencies and the inertial path for the high ones): the
    residual ``z`` = stream minus inertial point at the capture instants is the inertial path's error (a random
    walk: it integrates velocity errors) plus the tracker's noise; a Rauch–Tung–Striebel smoother with both
    variances estimated from ``z`` itself (:func:`_noise_model`) gives the correction at the samples, linearly
    interpolated between them (a random walk's best estimate between two known points; dropouts and occlusions
    bridged so) and held past the ends; the crossover frequency follows from the data, not a constant."""
    t_ref = np.asarray(ref_times_s, np.float64)
    p_ref = np.asarray(ref_pos, np.float64)
    point = root + point_offset
    if t_ref.size < 2:
        return root.copy(), ReferenceFit(0.0, float("nan"), int(t_ref.size))
    stamps = np.full(t_ref.size, np.nan) if capture_times_s is None else np.asarray(capture_times_s, np.float64)
    stamped = np.isfinite(stamps)
    if stamped.any():
        lag = float(np.median(t_ref[stamped] - stamps[stamped]))
        t_cap = np.where(stamped, stamps, t_ref - lag)
    else:
        order = np.argsort(t_ref, kind="stable")
        trust = np.ones(times_s.size, bool) if trusted is None else np.asarray(trusted, bool)
        lag = _estimate_lag(times_s, point, t_ref[order], p_ref[order], trust, max_lag_s)
        t_cap = t_ref - lag
    order = np.argsort(t_cap, kind="stable")
    t_cap, p_ref = t_cap[order], p_ref[order]
    inertial = _interp_rows(t_cap, times_s, point)
    z = p_ref - inertial
    q, r = _noise_model(t_cap, z)
    smooth = _smooth_random_walk(t_cap, z, q, r)
    fused = root + _interp_rows(times_s, t_cap, smooth)
    rms = float(np.sqrt(np.mean(np.sum((z - smooth) ** 2, axis=-1))))
    return fused, ReferenceFit(lag, rms, int(t_ref.size), bool(stamped.any()),
                               tuple(float(x) for x in q), tuple(float(x) for x in np.sqrt(r)))
