"""Stay aligned: per-segment heading corrections from the body model, so a long take does not drift (issue 10).

Each device's heading (its orientation's rotation about the vertical) is anchored by its own magnetometer, with
two ways to go wrong that the body can see: a slow gyro-bias drift while the field is rejected, and a ferrous
object pulling the devices nearest it — each segment differently, as a dipole's field falls off with the cube of
the distance. The body constrains the *relative* heading of neighbouring segments where a joint cannot turn about
the vertical: the **knee** is a hinge (flexion about the thigh's lateral axis; axial rotation and varus/valgus
stay within a few degrees). A heading error ``δ`` on the shin rotates it about the world vertical,
which in the thigh's frame is a rotation about the vertical ``v`` seen there; while the shin is upright (stance,
walking, most dance) that is the shin's long axis, so ``δ`` appears as knee axial rotation the knee cannot make.
Per frame and joint, the relative heading ``Δ`` that best restores the constraint (the least-squares rotation about
``v`` of the joint's deviation from the stance, exact: a 2×2 eigenproblem) is a measurement of the child's heading
error minus the parent's, with variance ``σ² / g`` (``σ`` the joint's slack about its constrained axes, ``g`` how
much a heading change moves them: 1 upright, 0 when the constrained axes are horizontal — no information).

A small Kalman filter then estimates every mapped segment's heading error ``x`` (one state per device): the
device filter's error is an Ornstein–Uhlenbeck process — it reverts to 0 with the device filter's heading time
constant (``tau_mag_s``, the magnetometer's pull) and wanders by ``sigma_dev_deg`` — plus a random walk at the gyro
bias's rate (``drift_dps``) for spells when the field is rejected; the joints measure differences of ``x``. The
magnetometers keep the common heading (the body constrains only differences), and a segment whose heading
disagrees with its chain's is pulled to its neighbours' consensus. Measurements are pooled over blocks of
``block_s``, with the independent looks in a block limited by the time over which a joint's genuine slack
decorrelates (``slack_corr_s``: a step), and a measurement whose innovation is beyond ``gate_sigma`` standard
deviations (the joint really twisted, or a tracking glitch) is left out. The other joints turn about the vertical
within wide ranges — shoulder any, hip ±40°, spine ±35°, neck ±70°, and the foot on the shank through the ankle
and subtalar joints by tens of degrees (a planted foot stays put while the leg turns over it; bench/README.md, drift)
— so they constrain nothing a real performer would not do for a long time;
they are not used (a correction that drags a genuinely twisted segment is worse than drift) and their segments
keep the device filter's heading (``relaxed`` adds them as weak relaxed-posture pulls, off by default). The knee's
flexion axis is the stance's lateral axis until the knee has bent enough to learn it from its own motion
(``learn_axis_s``). The knee gives only the *difference* of thigh and shin: with nothing saying which of the two is
disturbed (the take holds no field magnitude or dip), the filter splits it by their uncertainties.

:class:`StayAligned` runs the same filter over a batch (:meth:`StayAligned.correct`, used at bake) or frame by
frame (:meth:`StayAligned.step`, live); both take and return device quaternions (sensor → NED, columns in
``calibration.device_ids`` order), corrected by ``Rz(−x)`` about NED down, so posing is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body.mapping import suggest_layout
from orient2_core.body.stance import Calibration
from orient2_core.errors import MappingError
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation, Skeleton

__all__ = ["AlignParams", "StayAligned"]

Array = NDArray[np.float64]
_DOWN = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class AlignParams:
    """The physical constants of :class:`StayAligned` (module docstring)."""

    #: knee slack about its constrained axes (axial rotation, varus/valgus), RMS degrees: a few degrees of axial
    #: rotation when flexed, ~0 extended ("screw-home"), varus/valgus within ±3°.
    knee_slack_deg: float = 5.0
    #: the device filter's heading time constant (its magnetometer pull; ``FilterParams.tau_mag_s``).
    tau_mag_s: float = 9.0
    #: the device filter's heading error wander with the field accepted, RMS degrees (its accuracy).
    sigma_dev_deg: float = 3.0
    #: the heading error's random walk while the field is rejected: a warm MEMS gyro's bias, deg/s.
    drift_dps: float = 0.5
    #: how long the field may stay rejected: the device filter adopts a steady new field after
    #: ``FilterParams.mag_new_s``; over such a spell the error grows by ``drift_dps`` × it (a random walk whose
    #: variance reaches that square over the spell), s
    drift_spell_s: float = 20.0
    #: measurements pooled per filter update, s.
    block_s: float = 0.25
    #: time over which a joint's genuine slack decorrelates (one step), s.
    slack_corr_s: float = 0.5
    #: innovations beyond this many standard deviations are not believed.
    gate_sigma: float = 4.0
    #: learn each knee's flexion axis from its motion (the dominant axis of its rotation from the stance) once it
    #: has bent this much — seconds of a 30° bend (a stride bends the knee 60°) — and flexion dominates its motion
    #: (4× the next axis); before, and when off, the stance's lateral axis. Skeletons' knee axes differ by degrees
    #: (CMU's tibia axes are tilted), which a fixed lateral axis reads as heading error.
    learn_axis_s: float | None = 1.0
    #: also pull hips, spine and ankles towards the stance's relative heading (a relaxed posture on average)
    relaxed: bool = False
    #: how long a genuine twist of those joints persists (a dance figure, a turn), s
    relaxed_corr_s: float = 5.0


#: relaxed-posture joints: (parent role, child role) → the genuine twist about the vertical, RMS degrees
_RELAXED = {("pelvis", "left_thigh"): 15.0, ("pelvis", "right_thigh"): 15.0, ("pelvis", "chest"): 20.0,
            ("left_shin", "left_foot"): 15.0, ("right_shin", "right_foot"): 15.0}

#: the hinge joints used: child role → parent role (the knee: shin on thigh)
_HINGES = {"left_shin": "left_thigh", "right_shin": "right_thigh"}


def _roles(skeleton: Skeleton, calibration: Calibration) -> dict[int, str]:
    """Device column → layout role (the mapping's, else the suggested layout's by joint)."""
    mapping = calibration.mapping
    if mapping.roles:
        return {k: mapping.roles.get(d, "") for k, d in enumerate(mapping.device_ids)}
    try:
        by_joint = {j: r for r, j in suggest_layout(skeleton).items()}
    except MappingError:
        return {}
    return {k: by_joint.get(mapping.joints[d], "") for k, d in enumerate(mapping.device_ids)}


class StayAligned:
    """The body-model heading correction for one skeleton and calibration (module docstring)."""

    def __init__(self, skeleton: Skeleton, calibration: Calibration, params: AlignParams | None = None) -> None:
        calibration.check(skeleton)
        self.params = p = params or AlignParams()
        self.calibration = calibration
        joints = calibration.mapping.joint_indices(skeleton)
        roles = _roles(skeleton, calibration)
        column = {r: k for k, r in roles.items() if r}
        _, fk = Animation(skeleton, np.asarray(calibration.stance_rotations, np.float64)[None],
                          np.asarray(calibration.stance_translations, np.float64)[None], 1.0).forward_kinematics()
        stance_world = fk[0]
        self._offsets = quat.conjugate(np.asarray(calibration.sensor_to_segment, np.float64))  # O*
        edges = []
        self._hinges: list[int] = []
        for role, parent_role in _HINGES.items():
            if role not in column or parent_role not in column:
                continue
            c, pa = column[role], column[parent_role]
            wc, wp = stance_world[joints[c]], stance_world[joints[pa]]
            r0 = quat.multiply(quat.conjugate(wp), wc)  # the stance's relative rotation (parent frame)
            h = quat.rotate(quat.conjugate(wp), [1.0, 0.0, 0.0])  # flexion axis: the stance's lateral axis (model +X)
            u = np.cross(h, [0.0, 0.0, 1.0] if abs(h[2]) < 0.9 else [1.0, 0.0, 0.0])
            u /= np.linalg.norm(u)
            axes = np.stack([u, np.cross(h, u)])  # the constrained axes: perpendicular to the hinge
            edges.append((pa, c, r0, axes, np.radians(p.knee_slack_deg), p.slack_corr_s))
            self._hinges.append(len(edges) - 1)
        if p.relaxed:
            for (parent_role, role), slack in _RELAXED.items():
                if role not in column or parent_role not in column:
                    continue
                c, pa = column[role], column[parent_role]
                wc, wp = stance_world[joints[c]], stance_world[joints[pa]]
                r0 = quat.multiply(quat.conjugate(wp), wc)
                axes = quat.rotate(quat.conjugate(wp), [0.0, 1.0, 0.0])[None]  # the stance's vertical
                edges.append((pa, c, r0, axes, np.radians(slack), p.relaxed_corr_s))
        self.edges = edges
        self._corr_s = np.array([e[5] for e in edges])
        self.axes = [e[3] for e in edges]  # each edge's constrained axes (parent frame), hinges' learnt as they go
        # each knee's deviation moments (Σ 1, Σ v, Σ v vᵀ): a heading error adds a slowly varying part along the
        # vertical, which the covariance leaves out while the flexion's swings stay in it
        self._moments = {e: [0.0, np.zeros(3), np.zeros((3, 3))] for e in self._hinges}
        self._pending = {e: [0.0, np.zeros(3), np.zeros((3, 3))] for e in self._hinges}
        n = len(joints)
        self.x = np.zeros(n)  # heading error estimate per device, rad
        self.cov = np.eye(n) * np.radians(p.sigma_dev_deg) ** 2
        self._acc_info = np.zeros(len(edges))
        self._acc_sum = np.zeros(len(edges))
        self._acc_n = 0

    @property
    def active(self) -> bool:
        """Whether the mapping has any constrained joint (else the correction does nothing)."""
        return bool(self.edges)

    # --------------------------------------------------------------------------------------------- measurement

    def _measure(self, q: Array) -> tuple[Array, Array]:
        """Per frame (N) and edge (E): the relative heading ``Δ`` (rad, child minus parent) that best restores the
        joint's constraint, and its precision (1/rad²). ``q``: (N, D, 4) device quaternions."""
        n = q.shape[0]
        delta = np.zeros((n, len(self.edges)))
        info = np.zeros((n, len(self.edges)))
        for e, (pa, c, r0, _axes, slack, _corr) in enumerate(self.edges):
            axes = self.axes[e]
            wp = quat.multiply(q[:, pa], self._offsets[pa])
            wc = quat.multiply(q[:, c], self._offsets[c])
            d = quat.multiply(quat.multiply(quat.conjugate(wp), wc), quat.conjugate(r0))  # deviation, parent frame
            v = quat.rotate(quat.conjugate(wp), _DOWN)  # the world vertical in the parent's frame
            w, vec = d[:, :1], d[:, 1:]
            if e in self._pending:
                sign = np.where(w < 0, -1.0, 1.0)  # q and −q: one rotation
                acc = self._pending[e]
                acc[0] += vec.shape[0]
                acc[1] += (sign * vec).sum(axis=0)
                acc[2] += vec.T @ vec
            turned = -(w * v + np.cross(v, vec))  # vector part of (−v) ⊗ d; its scalar part is free
            a, b = vec @ axes.T, turned @ axes.T
            m00, m01, m11 = np.sum(a * a, 1), np.sum(a * b, 1), np.sum(b * b, 1)
            # |cos φ a + sin φ b|² is least at the least eigenvector (cos φ, sin φ) of [[m00, m01], [m01, m11]]
            phi = 0.5 * np.arctan2(-2.0 * m01, m11 - m00)  # undoing an error Δ is exp(−Δ v / 2): φ = Δ / 2
            gap = np.hypot(m00 - m11, 2.0 * m01)  # λmax − λmin: the residual's curvature in φ
            delta[:, e] = 2.0 * phi
            info[:, e] = gap / slack ** 2
        return delta, info

    def _learn(self, dt: float) -> None:
        """At a block's end: fold its knee deviations into each knee's moments and re-derive the hinge's axes from
        their covariance (``learn_axis_s``)."""
        need = self.params.learn_axis_s
        for e, pending in self._pending.items():
            total = self._moments[e]
            for k in range(3):
                total[k] = total[k] + pending[k]
            pending[0], pending[1], pending[2] = 0.0, np.zeros(3), np.zeros((3, 3))
            if need is None or total[0] == 0:
                continue
            mean = total[1] / total[0]
            lam, vecs = np.linalg.eigh(total[2] / total[0] - np.outer(mean, mean))
            seconds_bent = total[0] * dt * lam[2] / np.sin(np.radians(15.0)) ** 2
            if seconds_bent >= need and lam[2] >= 4.0 * lam[1]:
                h = vecs[:, 2]
                u = np.cross(h, [0.0, 0.0, 1.0] if abs(h[2]) < 0.9 else [1.0, 0.0, 0.0])
                u /= np.linalg.norm(u)
                self.axes[e] = np.stack([u, np.cross(h, u)])

    # ------------------------------------------------------------------------------------------------- filter

    def _update(self, info: Array, mean_delta: Array, dt: float) -> None:
        """One block: predict ``dt``, then fuse each edge's pooled measurement (gated)."""
        p = self.params
        a = np.exp(-dt / p.tau_mag_s)
        sd = np.radians(p.sigma_dev_deg)
        q_var = sd ** 2 * (1.0 - a * a) + np.radians(p.drift_dps) ** 2 * p.drift_spell_s * dt
        self.x *= a
        self.cov = a * a * self.cov + q_var * np.eye(self.x.size)
        for e, (pa, c, *_rest) in enumerate(self.edges):
            if not info[e] > 0:
                continue
            r_var = 1.0 / info[e]
            innov = mean_delta[e] - (self.x[c] - self.x[pa])
            h_cov = self.cov[c] - self.cov[pa]  # H P with H = e_c − e_p
            s = h_cov[c] - h_cov[pa] + r_var
            if innov * innov > p.gate_sigma ** 2 * s:
                continue
            gain = h_cov / s
            self.x += gain * innov
            self.cov -= np.outer(gain, h_cov)

    def _pooled(self, info_sum: Array, weighted_sum: Array, seconds: float, n_frames: int) -> tuple[Array, Array]:
        """A block's pooled measurement per edge from its frames' summed information and information-weighted
        ``Δ``: the mean, and the information of the mean frame times the independent looks in the block."""
        mean = np.where(info_sum > 0, weighted_sum / np.where(info_sum > 0, info_sum, 1.0), 0.0)
        return info_sum / n_frames * (seconds / self._corr_s), mean

    def _apply(self, q: Array, x: Array) -> Array:
        """Device quaternions turned by ``−x`` (per device, or per frame and device) about NED down."""
        turn = quat.from_axis_angle(_DOWN, -x)
        return quat.multiply(turn, q)

    def correct(self, device_quats: ArrayLike, rate_hz: float) -> tuple[Array, Array]:
        """Corrected device quaternions (N, D, 4) and the heading corrections applied (N, D) in radians, for a batch
        of frames at ``rate_hz`` (continuing this object's state)."""
        q = quat.normalize(np.asarray(device_quats, np.float64))
        if not self.edges or q.shape[0] == 0:
            return q, np.zeros(q.shape[:2])
        dt = 1.0 / float(rate_hz)
        per = max(1, round(self.params.block_s * rate_hz))
        x_out = np.empty(q.shape[:2])
        for a in range(0, q.shape[0], per):
            b = min(a + per, q.shape[0])
            x_out[a:b] = self.x  # the frames of a block use the estimate before it (causal, as live)
            delta, info = self._measure(q[a:b])
            self._learn(dt)
            i, m = self._pooled(info.sum(axis=0), (info * delta).sum(axis=0), (b - a) * dt, b - a)
            self._update(i, m, (b - a) * dt)
        return self._apply(q, x_out), x_out

    def step(self, device_quats: ArrayLike, rate_hz: float) -> Array:
        """One frame (D, 4) → corrected (D, 4); the filter updates once per ``block_s``."""
        q = quat.normalize(np.asarray(device_quats, np.float64))
        out = self._apply(q, self.x)
        if not self.edges:
            return out
        delta, info = self._measure(q[None])
        self._acc_info += info[0]
        self._acc_sum += info[0] * delta[0]
        self._acc_n += 1
        per = max(1, round(self.params.block_s * rate_hz))
        if self._acc_n >= per:
            self._learn(1.0 / rate_hz)
            seconds = self._acc_n / rate_hz
            self._update(*self._pooled(self._acc_info, self._acc_sum, seconds, self._acc_n), seconds)
            self._acc_info[:] = 0.0
            self._acc_sum[:] = 0.0
            self._acc_n = 0
        return out
