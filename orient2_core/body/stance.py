"""The calibration stance and posing: device NED orientations → the skeleton's joint rotations.

Frames. A device quaternion ``Q`` maps device axes to NED. The skeleton lives in its own Y-up axes (BVH), placed
as :mod:`orient2_core.model.frames` says (model +Z forward faces north), turned by the subject's heading ``ψ`` (compass
bearing the subject faces, radians, clockwise seen from above = about NED down). A segment's model-world
orientation ``W`` (forward kinematics) then relates to its device by::

    Q = H(ψ) ⊗ M ⊗ W ⊗ O          M = frames.NED_FROM_YUP,  O = the device's sensor-to-segment offset

**Calibration** (:func:`calibrate`): the subject stands in the stance pose (the rest pose or a chosen frame of a
reference animation, e.g. T- or N-pose); the devices' orientations are averaged over the window (Markley's
eigenvector mean) and ``O = (H M W_stance)* ⊗ Q_mean``. The heading ``ψ`` cannot be observed from one static
pose with unknown mounting offsets (it trades off against the offsets' yaw), so it is an input: 0 (the subject
faces north, the convention of :mod:`orient2_core.model.frames` and the simulator), a measured bearing, or
:func:`estimate_heading` from two stance poses held in turn (e.g. T-pose then N-pose: the arms' rotation between
them is about the subject's forward axis, which the devices see in NED whatever their mounting).
Quality per device: ``spread_deg`` (RMS angle of the window's samples about their mean: how still the subject
was) and ``stance_error_deg`` (inclination mismatch between the measured and the model gravity direction in the
segment frame, judged through a reference calibration's offsets, e.g. the previous one when re-calibrating; NaN
without one). Re-calibrating at any time is another call; ``valid_from_s`` says from when it applies.

**Posing** (:func:`pose`): ``W = M* ⊗ H(ψ)* ⊗ Q ⊗ O*`` for each mapped joint, then local rotations down the
hierarchy: a mapped joint's local rotation is ``W_parent* ⊗ W``; an **unmapped joint follows its parent**, keeping
its local rotation from the stance pose (identity when the stance is the rest pose) — except on the **trunk**:
the untracked joints between two tracked ones on the chains below the chest and head devices (lower back, spine,
neck) share the tracked joint's rotation relative to the one below it, as a real spine bends: the bone below each
turns by the part of that relative rotation's deviation from the stance that its middle's place along the chain
gives (``bend="length"``, the default; ``"uniform"``: equal shares; ``"stiff"``: no bending, the old rule;
``"anatomical"``: per axis — flexion/extension about the body's left-right axis, lateral bending about its forward
axis, axial twist about the chain's own direction — by the spine's cumulative range of motion per vertebral level
up to the bone's middle, the levels placed along the trunk by height from the pelvis joint (L5/S1) to the head
joint (C0/C1): twist goes mostly to the thoracic joints, flexion mostly to the lumbar ones; ``_SPINE_REGIONS``).
Missing device data holds the device's last valid sample (the first valid one before any arrives) and is flagged
per joint; a device never heard from leaves its joint following its parent like an unmapped one (flagged). The
root keeps the stance root position here; :mod:`orient2_core.body.root_motion` moves it by the feet.

**Fast path** (:class:`Poser`): everything constant for one skeleton and calibration is set up once — per device the
4×4 matrix of ``Q ↦ M* H* ⊗ Q ⊗ O*``, per mapped joint its nearest mapped ancestor and the stance locals of the
unmapped joints in between (the parent's world rotation is ``W_ancestor ⊗ P``, ``P`` constant) — and folded into
one bilinear map (:meth:`_Plan.bilinear`): a joint's local rotation, and each bending chain's deviation, are sums
of products of one component of the ancestor's device quaternion and one of the joint's, so a frame costs one
gather, one product and one small matrix product whatever the joint count, plus the bending chains' shares:
:meth:`Poser.pose_frame` for live use, :meth:`Poser.pose` (and :func:`pose`) the same maths over a frame axis. A
``Poser`` holds each device's last valid sample across calls.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body.mapping import Mapping, suggest_layout
from orient2_core.errors import MappingError
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation, Skeleton

__all__ = ["BEND_MODES", "Calibration", "Poser", "calibrate", "estimate_heading", "hold_missing", "pose",
           "second_stance", "stance_pose"]

Array = NDArray[np.float64]
_DOWN = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class Calibration:
    """The result of one stance calibration, for one mapping of one skeleton.

    ``sensor_to_segment``: (D, 4) offsets ``O`` in :attr:`device_ids` order. ``stance_rotations`` (J, 4) and
    ``stance_translations`` (J, 3): the stance pose's local transforms (unmapped joints and the root position keep
    them). ``spread_deg`` / ``stance_error_deg``: (D,) quality figures.
    """

    mapping: Mapping
    joint_names: tuple[str, ...]
    sensor_to_segment: Array
    heading_rad: float
    stance_rotations: Array
    stance_translations: Array
    spread_deg: Array
    stance_error_deg: Array
    n_samples: int = 0
    valid_from_s: float | None = None
    extra: dict = field(default_factory=dict)

    @property
    def device_ids(self) -> tuple[int, ...]:
        return self.mapping.device_ids

    def check(self, skeleton: Skeleton) -> None:
        if tuple(skeleton.names) != self.joint_names:
            raise MappingError("the calibration was made for another skeleton (joint names differ)")

    def to_dict(self) -> dict:
        return {
            "mapping": self.mapping.to_dict(),
            "joint_names": list(self.joint_names),
            "sensor_to_segment": self.sensor_to_segment.tolist(),
            "heading_rad": self.heading_rad,
            "stance_rotations": self.stance_rotations.tolist(),
            "stance_translations": self.stance_translations.tolist(),
            "spread_deg": [_json_float(x) for x in self.spread_deg],
            "stance_error_deg": [_json_float(x) for x in self.stance_error_deg],
            "n_samples": self.n_samples,
            "valid_from_s": self.valid_from_s,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        try:
            return cls(
                Mapping.from_dict(d["mapping"]),
                tuple(d["joint_names"]),
                np.asarray(d["sensor_to_segment"], np.float64).reshape(-1, 4),
                float(d["heading_rad"]),
                np.asarray(d["stance_rotations"], np.float64).reshape(-1, 4),
                np.asarray(d["stance_translations"], np.float64).reshape(-1, 3),
                np.array([math.nan if x is None else x for x in d["spread_deg"]], np.float64),
                np.array([math.nan if x is None else x for x in d["stance_error_deg"]], np.float64),
                int(d.get("n_samples", 0)),
                None if d.get("valid_from_s") is None else float(d["valid_from_s"]),
                dict(d.get("extra", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"malformed calibration record: {exc}") from None


def _json_float(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def stance_pose(skeleton: Skeleton, reference: Animation | None = None, frame: int = 0) -> tuple[Array, Array]:
    """Local rotations (J, 4) and translations (J, 3) of the stance: the rest pose, or ``reference[frame]``."""
    if reference is None:
        return quat.identity((len(skeleton),)), skeleton.offsets.copy()
    if tuple(reference.skeleton.names) != tuple(skeleton.names):
        raise MappingError("the stance reference animation has another skeleton (joint names differ)")
    if not -reference.n_frames <= frame < reference.n_frames:
        raise MappingError(f"stance frame {frame} is outside the reference animation's {reference.n_frames} frames")
    return reference.rotations[frame].copy(), reference.translations[frame].copy()


def second_stance(skeleton: Skeleton, stance: tuple[Array, Array], angle_deg: float = 60.0) -> tuple[Array, Array]:
    """The heading pose that follows ``stance`` (:func:`estimate_heading`): the same, with both upper arms (the
    layout's) turned ``angle_deg`` down about the subject's forward axis (+Z) — from a T-pose towards an N-pose.
    Rotations (J, 4) and translations (J, 3)."""
    layout = suggest_layout(skeleton)
    rot = np.array(stance[0], np.float64)
    world = _world(skeleton, rot)
    for side, sign in (("left", -1.0), ("right", 1.0)):  # model +X is the subject's left
        j = skeleton.index(layout[f"{side}_upper_arm"])
        p = int(skeleton.parents[j])
        turn = quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(sign * angle_deg))
        parent = world[p] if p >= 0 else quat.identity()
        rot[j] = quat.multiply(quat.multiply(quat.conjugate(parent), turn), world[j])
    return rot, np.array(stance[1], np.float64)


def _world(skeleton: Skeleton, rotations: Array) -> Array:
    """World rotations (J, 4) of one pose given its local rotations (J, 4)."""
    world = np.empty_like(rotations)
    for j, p in enumerate(skeleton.parents):
        world[j] = rotations[j] if p < 0 else quat.multiply(world[p], rotations[j])
    return world


def _heading(heading_rad: float) -> Array:
    return quat.from_axis_angle(_DOWN, heading_rad)


def hold_missing(quats: Array, missing: NDArray[np.bool_]) -> tuple[Array, NDArray[np.bool_]]:
    """Forward-fill missing samples (N, D, 4) along time with each device's last valid one (the first valid one
    before any arrives). Returns the filled quaternions and (D,) whether each device had any valid sample."""
    n = quats.shape[0]
    valid = ~np.asarray(missing, bool)
    idx = np.where(valid, np.arange(n)[:, None], -1)
    idx = np.maximum.accumulate(idx, axis=0)
    any_valid = valid.any(axis=0)
    first = np.argmax(valid, axis=0)
    idx = np.where(idx < 0, first[None, :], idx)
    filled = np.take_along_axis(quats, idx[..., None], axis=0)
    return filled, any_valid


def estimate_heading(skeleton: Skeleton, mapping: Mapping, mean_a: ArrayLike, mean_b: ArrayLike,
                     stance_a: tuple[Array, Array] | None, stance_b: tuple[Array, Array]) -> tuple[float, float]:
    """The subject's heading ψ (rad) from two stance poses held in turn (e.g. T-pose then N-pose), and the RMS
    residual (degrees) of the fit.

    ``mean_a`` / ``mean_b``: (D, 4) mean device orientations (:func:`quat.mean`) in each pose, columns in
    ``mapping.device_ids`` order; ``stance_a`` / ``stance_b``: the model poses (:func:`stance_pose`; None = rest).
    The mounting offsets cancel in each device's motion between the poses, ``Q_b Q_a* = H (M W_b W_a* M*) H*``, so
    the measured rotation axes are the model's turned by ``H(ψ)`` about down; ψ is the weighted 2-D Procrustes fit
    of their horizontal parts (devices that did not move between the poses carry no weight).
    """
    joints = mapping.joint_indices(skeleton)
    rest = stance_pose(skeleton)
    w_a = _world(skeleton, (stance_a or rest)[0])[joints]
    w_b = _world(skeleton, stance_b[0])[joints]
    m = frames.NED_FROM_YUP
    model = quat.multiply(quat.multiply(m, quat.multiply(w_b, quat.conjugate(w_a))), quat.conjugate(m))
    meas = quat.multiply(quat.normalize(mean_b), quat.conjugate(quat.normalize(mean_a)))
    model = np.where(model[..., :1] < 0, -model, model)
    meas = np.where(meas[..., :1] < 0, -meas, meas)
    a, b = model[:, 1:3], meas[:, 1:3]  # horizontal (north, east) parts of the axis × sin(angle / 2)
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = float(np.sum(a * b))
    if np.hypot(cross, dot) < 1e-6:
        raise MappingError("the two stance poses do not differ by a rotation about a horizontal axis (e.g. T-pose "
                           "and N-pose), so they cannot give the heading")
    psi = float(np.arctan2(cross, dot))
    fitted = quat.multiply(quat.multiply(_heading(psi), model), quat.conjugate(_heading(psi)))
    residual = float(np.degrees(np.sqrt(np.mean(quat.angle_between(fitted, meas) ** 2))))
    return psi, residual


def calibrate(
    skeleton: Skeleton,
    mapping: Mapping,
    device_quats: ArrayLike,
    *,
    stance: tuple[Array, Array] | None = None,
    heading_rad: float = 0.0,
    missing: ArrayLike | None = None,
    reference: Calibration | None = None,
    valid_from_s: float | None = None,
) -> Calibration:
    """Calibrate from a window of device orientations (N, D, 4) in NED, columns in ``mapping.device_ids`` order,
    taken while the subject holds ``stance`` (:func:`stance_pose`; default the rest pose)."""
    joints = mapping.joint_indices(skeleton)
    q = np.asarray(device_quats, np.float64)
    n_dev = len(joints)
    if q.ndim != 3 or q.shape[1:] != (n_dev, 4) or q.shape[0] == 0:
        raise MappingError(f"calibration needs device orientations of shape (samples, {n_dev}, 4), got {q.shape}")
    miss = np.zeros(q.shape[:2], bool) if missing is None else np.asarray(missing, bool)
    q = quat.normalize(np.where(miss[..., None], quat.identity(), q))  # missing samples may hold anything
    none = [d for d, ok in zip(mapping.device_ids, (~miss).any(axis=0), strict=True) if not ok]
    if none:
        raise MappingError(f"device(s) {none} sent no sample during the calibration window")
    rot, trans = stance_pose(skeleton) if stance is None else stance
    world = _world(skeleton, rot)[joints]  # (D, 4) model-world stance orientation of each mapped segment
    segment_ned = quat.multiply(_heading(heading_rad), quat.multiply(frames.NED_FROM_YUP, world))
    weights = (~miss)[..., None].astype(np.float64)
    mean = quat.mean(q * weights)  # missing samples weigh zero in Markley's sum
    spread = np.degrees(np.sqrt(np.sum(quat.angle_between(q, mean[None]) ** 2 * weights[..., 0], axis=0)
                                / weights[..., 0].sum(axis=0)))
    offsets = quat.multiply(quat.conjugate(segment_ned), mean)
    if reference is not None:
        ref = dict(zip(reference.device_ids, reference.sensor_to_segment, strict=True))
        ref_off = np.array([ref.get(d, [np.nan] * 4) for d in mapping.device_ids])
        measured = quat.multiply(mean, quat.conjugate(ref_off))  # segment → NED, through the old offsets
        g_meas = quat.rotate(quat.conjugate(measured), _DOWN)
        g_model = quat.rotate(quat.conjugate(segment_ned), _DOWN)
        error = np.degrees(np.arccos(np.clip(np.sum(g_meas * g_model, axis=-1), -1.0, 1.0)))
    else:
        error = np.full(n_dev, np.nan)
    return Calibration(mapping, tuple(skeleton.names), offsets, float(heading_rad), np.asarray(rot, np.float64),
                       np.asarray(trans, np.float64), spread, error, int(q.shape[0]), valid_from_s)


#: How the untracked trunk joints between two tracked ones share their relative rotation: per axis by the spine's
#: anatomical range of motion ("anatomical"), by bone length, uniformly, or not at all ("stiff": they keep their
#: stance rotations).
BEND_MODES = ("length", "uniform", "stiff", "anatomical")
#: The presacral spine's motion segments, bottom (L5/S1) to top (C0/C1), with their representative ranges of
#: motion in degrees — flexion + extension, lateral bending (one side), axial rotation (one side) — from White &
#: Panjabi, *Clinical Biomechanics of the Spine* (2nd ed., 1990), representative values per level; and the regions'
#: lengths (cm: lumbar 18, thoracic 28, cervical 12.5, Gray's Anatomy) that place the levels along the trunk.
_SPINE_REGIONS = (
    (18.0, ((17, 3, 1), (16, 6, 2), (15, 8, 2), (14, 6, 2), (12, 6, 2))),  # L5/S1 … L1/L2
    (28.0, ((12, 8, 2), (12, 9, 2), (9, 7, 2), (6, 6, 4), (6, 6, 7), (6, 6, 8), (5, 6, 8), (4, 6, 8),  # T12/L1 …
            (4, 6, 8), (4, 6, 8), (4, 6, 8), (4, 6, 9))),  # … T1/T2
    (12.5, ((9, 4, 2), (17, 7, 6), (20, 8, 7), (20, 11, 7), (15, 11, 7), (10, 10, 3), (20, 5, 40), (25, 5, 5))),
)  # C7/T1 … C1/C2, C0/C1


def _spine_cumulative() -> tuple[Array, Array]:
    """Cumulative range of motion (flexion, lateral bending, axial rotation) along the presacral spine: cell edges
    (E,) as fractions of its length from L5/S1 (0) to C0/C1 (1), and the cumulative degrees (E, 3) at them, each
    level's range spread over the cell halfway to its neighbours (a smooth, monotone profile)."""
    positions, rom, start = [], [], 0.0
    total = sum(length for length, _ in _SPINE_REGIONS)
    for length, levels in _SPINE_REGIONS:
        for i, level in enumerate(levels):  # the discs evenly spaced over the region, the first at its bottom
            positions.append((start + length * i / len(levels)) / total)
            rom.append(level)
        start += length
    positions[-1] = 1.0  # C0/C1 at the top (the skull)
    p = np.array(positions)
    edges = np.concatenate([[0.0], (p[1:] + p[:-1]) / 2, [1.0]])
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(np.array(rom, np.float64), axis=0)])
    return edges, cum


_SPINE_EDGES, _SPINE_CUM = _spine_cumulative()
#: The layout roles whose chain down to the tracked joint below bends (the spine below the chest, the neck below
#: the head); limbs' untracked joints (clavicles, toes) follow their parents.
BEND_ROLES = ("chest", "head")


def _trunk_ends(skeleton: Skeleton, mapping: Mapping) -> frozenset[int]:
    """Joints of the mapping's chest and head devices (by role; without roles, by the suggested layout)."""
    names = {mapping.joints[d] for d, r in mapping.roles.items() if r in BEND_ROLES}
    if not mapping.roles:
        try:
            layout = suggest_layout(skeleton)
        except MappingError:
            return frozenset()
        names = {layout[r] for r in BEND_ROLES} & set(mapping.joints.values())
    return frozenset(skeleton.index(n) for n in names)


def _trunk_span(skeleton: Skeleton) -> tuple[int, int] | None:
    """(pelvis, head) joints of the suggested layout when the head descends from the pelvis (the spine's ends for
    the anatomical bend), else None."""
    try:
        layout = suggest_layout(skeleton)
    except MappingError:
        return None
    pelvis, head = skeleton.index(layout["pelvis"]), skeleton.index(layout["head"])
    j = head
    while j >= 0 and j != pelvis:
        j = int(skeleton.parents[j])
    return (pelvis, head) if j == pelvis else None


def _anatomical_weights(skeleton: Skeleton, span: tuple[int, int] | None, anchor: int, chain: list[int],
                        length_c: Array) -> Array:
    """(k, 3, 3) matrices ``M_i`` sharing a rotation vector (anchor frame) among the bones below ``u_1 … u_k``
    (``chain[:-1]``) per anatomical axis: the bone's middle placed along the spine by its rest height between the
    span's pelvis (L5/S1) and head (C0/C1), and each axis (flexion about the body's left-right axis, lateral bending
    about its forward axis, axial rotation about the chain's own direction) turning by the spine's cumulative range
    of motion up to there, as a fraction of the whole chain's (``_SPINE_REGIONS``). Where the span is unknown or an
    axis has no range over the chain, the bone-length fractions ``length_c`` (k,)."""
    rest = skeleton.rest_positions()
    up = rest[chain[-1]] - rest[anchor]
    twist = up / np.linalg.norm(up) if np.linalg.norm(up) > 0 else np.array([0.0, 1.0, 0.0])
    lateral = np.array([1.0, 0.0, 0.0]) - twist[0] * twist  # model +X: the subject's left (frames.py)
    lateral = lateral / np.linalg.norm(lateral) if np.linalg.norm(lateral) > 1e-9 else np.array([0.0, 0.0, 1.0])
    basis = np.stack([lateral, np.cross(twist, lateral), twist], axis=1)  # columns: flexion, lateral bend, twist
    fractions = np.repeat(np.asarray(length_c, np.float64)[:, None], 3, axis=1)
    if span is not None:
        lo, hi = rest[span[0], 1], rest[span[1], 1]
        if hi - lo > 0:
            mids = [(rest[a, 1] + rest[b, 1]) / 2 for a, b in itertools.pairwise(chain)]
            at = np.clip((np.array([rest[anchor, 1], *mids, rest[chain[-1], 1]]) - lo) / (hi - lo), 0.0, 1.0)
            cum = np.stack([np.interp(at, _SPINE_EDGES, _SPINE_CUM[:, c]) for c in range(3)], axis=1)
            whole = cum[-1] - cum[0]
            ok = whole > 1e-9
            fractions[:, ok] = (cum[1:-1, ok] - cum[0, ok]) / whole[ok]
    return np.einsum("ia,ka,ja->kij", basis, fractions, basis)


def _share_per_axis(dev: Array, plan: _Plan) -> Array:
    """The bending rows' rotations (..., E, 4) for the anatomical bend: each chain's deviations ``D`` (..., E, 4)
    as rotation vectors, each row's cumulative part ``E_i = exp(M_i log D)``, and the row's own rotation
    ``E_(i-1)* ⊗ E_i`` (per-axis shares do not commute, so each bone turns by the difference of cumulative parts;
    the tracked joint's ``M`` is the identity, so it lands exactly on its device)."""
    cumulative = quat.from_rotvec(np.einsum("eab,...eb->...ea", plan.bend_axes, quat.to_rotvec(dev)))
    previous = np.where(plan.bend_prev[:, None] >= 0, cumulative[..., np.maximum(plan.bend_prev, 0), :],
                        quat.identity())
    return quat.multiply(quat.conjugate(previous), cumulative)


def _power(q: Array, t: Array) -> Array:
    """``q^t`` (..., E, 4) for unit quaternions (..., E, 4) and exponents (E,): the rotation by ``t`` times the
    angle about the same axis (shorter arc); :func:`_power_rows` for one frame's few rows, in plain floats."""
    flip = np.where(q[..., :1] < 0, -1.0, 1.0)  # the shorter arc: w ≥ 0
    w = q[..., :1] * flip
    v = q[..., 1:] * flip
    n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    th = t[:, None] * np.arctan2(n, w)
    small = n <= 1e-12  # no axis to speak of: the first-order limit, v t
    scale = np.where(small, t[:, None], np.sin(th) / np.where(small, 1.0, n))
    out = np.empty_like(q)
    out[..., :1] = np.cos(th)
    np.multiply(v, scale, out=out[..., 1:])
    return out


def _power_rows(q: list[list[float]], t: list[float]) -> list[tuple[float, float, float, float]]:
    """:func:`_power` of rows of plain floats (numpy's per-call overhead would dominate on a few rows)."""
    out = []
    for (w, x, y, z), e in zip(q, t, strict=True):
        if w < 0:  # the shorter arc
            w, x, y, z = -w, -x, -y, -z
        n = math.sqrt(x * x + y * y + z * z)
        th = e * math.atan2(n, w)
        scale = math.sin(th) / n if n > 1e-12 else e  # no axis to speak of: the first-order limit
        out.append((math.cos(th), x * scale, y * scale, z * scale))
    return out


class _Plan:
    """The constant part of posing for one set of heard devices (:meth:`Poser._plan`).

    ``joints`` (A,): the joints whose device has been heard, ``devices`` (A,) their device columns, ``anchors`` (A,)
    the column of each one's nearest ancestor with a heard device (``D``, an appended identity, when there is none),
    ``between`` (A, 4, 4): left-multiplication matrices of ``P*``, ``P`` = the stance locals from below that ancestor
    down to the joint's parent (the unmapped joints in between follow with their stance rotations), so the parent's
    world rotation is ``W_anchor ⊗ P``. ``unheard``: joints whose mapped device has never been heard (flagged).
    """

    def __init__(self, skeleton: Skeleton, joints: NDArray[np.int64], heard: NDArray[np.bool_],
                 stance: Array, bend_ends: frozenset[int] = frozenset(), bend: str = "length") -> None:
        n_dev = len(joints)
        device_of = {int(j): k for k, j in enumerate(joints) if heard[k]}
        anchor_of = np.full(len(skeleton), n_dev)  # nearest heard-mapped ancestor-or-self of each joint
        relative = quat.identity((len(skeleton),))  # each joint's world rotation relative to that anchor's
        for j, p in enumerate(skeleton.parents):  # parents come first
            k = device_of.get(j)
            if k is not None:
                anchor_of[j] = k
            elif p < 0:
                relative[j] = stance[j]
            else:
                anchor_of[j] = anchor_of[p]
                relative[j] = quat.multiply(relative[p], stance[j])
        self.joints = np.array(sorted(device_of), np.int64)
        self.devices = np.array([device_of[j] for j in self.joints], np.int64)
        parents = skeleton.parents[self.joints]
        self.anchors = np.where(parents < 0, n_dev, anchor_of[np.maximum(parents, 0)])
        between = np.where(parents[:, None] < 0, quat.identity(), relative[np.maximum(parents, 0)])
        self.between = _left_matrices(quat.conjugate(between))
        self.unheard = np.array([j for k, j in enumerate(joints) if not heard[k]], np.int64)
        self._bend_chains(skeleton, stance, device_of, bend_ends, bend)
        self._bilinear: _Bilinear | None = None

    def bilinear(self, to_segment: Array, stance: Array) -> _Bilinear:
        """The plan folded with the devices' segment matrices ``to_segment`` (D + 1, 4, 4) into one bilinear map
        (built once, then cached): a heard joint's local rotation ``B ⊗ W_anchor* ⊗ W`` with ``W = T Q`` is
        bilinear in the anchor's and the joint's device quaternions, and so is each bending chain's deviation
        ``X ⊗ Xs*`` (rows after the joints', in ``bend_joints`` order); the other joints' ``stance`` rotations
        are the constant term, through the identity row ``D`` of the quaternions (``1 · 1``)."""
        if self._bilinear is None:
            n_joints, n_dev = len(stance), len(to_segment) - 1
            basis = _left_matrices(quat.conjugate(np.eye(4)))  # L(conj(w)) = Σ_k w_k basis[k]
            rel = np.einsum("kib,rkm,rbn->rimn", basis, to_segment[self.anchors], to_segment[self.devices])
            tensor = np.zeros((n_joints + self.bend_column.size, 4, 4, 4))
            tensor[np.arange(n_joints), :, 0, 0] = stance
            tensor[self.joints] = np.einsum("rai,rimn->ramn", self.between, rel)
            tensor[n_joints:] = np.einsum("rai,rimn->ramn", self.bend_dev, rel[self.bend_column])
            left = np.full(len(tensor), n_dev)
            right = np.full(len(tensor), n_dev)
            left[self.joints], right[self.joints] = self.anchors, self.devices
            left[n_joints:], right[n_joints:] = self.anchors[self.bend_column], self.devices[self.bend_column]
            held = np.zeros(n_joints, bool)
            held[self.unheard] = True
            self._bilinear = _Bilinear(tensor.reshape(-1, 4, 16), (left[:, None] * 4 + np.arange(4).repeat(4)).ravel(),
                                       (right[:, None] * 4 + np.tile(np.arange(4), 4)).ravel(), n_joints, held,
                                       self.bend_weights.tolist(), self.bend_out.tolist())
        return self._bilinear

    def _bend_chains(self, skeleton: Skeleton, stance: Array,
                     device_of: dict[int, int], bend_ends: frozenset[int], bend: str) -> None:
        """The trunk chains that bend: for each heard joint ``j`` in ``bend_ends`` with unmapped joints
        ``u1 … uk`` between it and its anchor ``a``, the deviation ``D = X ⊗ Xs*`` of ``X = W_a* ⊗ W_j`` from its
        stance value ``Xs`` is shared along the chain: the bone below ``u_i`` turns by ``D^c_i`` (``c`` rising with
        the distance along the chain, by bone length or uniformly), so ``L_ui = P_(i-1)* ⊗ D^w_i ⊗ P_(i-1) ⊗ S_ui``
        (``w_i = c_i − c_(i−1)``, ``P`` the stance locals from ``a`` down) and ``j`` takes the rest, ``1 − c_k``.
        Stored per bending joint: its index (``bend_joints``), its chain's column in ``joints`` (``bend_column``),
        ``w`` (``bend_weights``), and the matrices of ``X ↦ D`` (``bend_dev``) and ``D^w ↦ L`` (``bend_out``)."""
        rows: list[tuple[int, int, float, Array, Array]] = []
        axes_rows: list[Array] = []
        prev_rows: list[int] = []
        column = {int(j): c for c, j in enumerate(self.joints)}
        taken: set[int] = set()
        for j in sorted(bend_ends):
            p = int(skeleton.parents[j])
            if j not in device_of or p < 0 or p in device_of:
                continue  # no device, no anchor above it, or nothing between them
            path = []
            while p >= 0 and p not in device_of:
                path.append(p)
                p = int(skeleton.parents[p])
            if p < 0 or taken & set(path):
                continue
            taken |= set(path)
            path.reverse()  # u1 … uk, anchor first
            chain = [*path, j]
            lengths = np.array([np.linalg.norm(skeleton.offsets[c]) for c in chain])  # a→u1, u1→u2, … uk→j
            if bend == "uniform" or lengths.sum() <= 0:
                c_at = np.arange(1, len(path) + 1) / (len(path) + 1)
            else:  # each bone below u_i turns as the chain's tangent at the bone's middle
                s_at = np.concatenate([[0.0], np.cumsum(lengths)])
                c_at = (s_at[1:-1] + s_at[2:]) / (2.0 * s_at[-1])
            weights = np.diff(np.concatenate([[0.0], c_at, [1.0]]))
            if bend == "anatomical":
                axes = _anatomical_weights(skeleton, _trunk_span(skeleton), p, chain, c_at)
                axes_rows.extend([*axes, np.eye(3)])
                prev_rows.extend(len(rows) + i - 1 if i else -1 for i in range(len(chain)))
            prefix = quat.identity()
            x_stance = quat.identity()
            for c in chain:
                x_stance = quat.multiply(x_stance, stance[c])
            dev = np.swapaxes(quat.multiply(np.eye(4), quat.conjugate(x_stance)), -1, -2)  # q ↦ q ⊗ Xs*
            for c, w in zip(chain, weights, strict=True):
                after = quat.multiply(prefix, stance[c])
                out = np.swapaxes(quat.multiply(quat.multiply(quat.conjugate(prefix), np.eye(4)), after), -1, -2)
                rows.append((c, column[j], float(w), dev, out))
                prefix = after
        self.bend_joints = np.array([r[0] for r in rows], np.int64)
        self.bend_column = np.array([r[1] for r in rows], np.int64)
        self.bend_weights = np.array([r[2] for r in rows])
        self.bend_dev = np.array([r[3] for r in rows]).reshape(-1, 4, 4)
        self.bend_out = np.array([r[4] for r in rows]).reshape(-1, 4, 4)
        # anatomical bend only: per row the cumulative per-axis share (3, 3) and the previous row of its chain
        self.bend_axes = np.array(axes_rows).reshape(-1, 3, 3) if bend == "anatomical" else None
        self.bend_prev = np.array(prev_rows, np.int64)


@dataclass(frozen=True)
class _Bilinear:
    """A plan's posing as one bilinear map of the device quaternions ``q`` (D + 1, 4), flattened (``f``): row
    ``r`` of the output is ``tensor[r] @ (f[left[r]] * f[right[r]])`` (``left``/``right``: (R, 16) flat indices,
    here raveled), the first ``n_joints`` rows the joints' local rotations, the rest the bending chains'
    deviations; ``held`` (J,) the flags of a frame with nothing missing (the joints never heard)."""

    tensor: Array
    left: NDArray[np.int64]
    right: NDArray[np.int64]
    n_joints: int
    held: NDArray[np.bool_]
    bend_weights: list[float]  # the plan's, as plain floats for one frame
    bend_out: list[list[list[float]]]


def _left_matrices(a: Array) -> Array:
    """(..., 4, 4) matrices ``L`` with ``L @ q = a ⊗ q`` for quaternions ``a`` (..., 4)."""
    return np.swapaxes(quat.multiply(a[..., None, :], np.eye(4)), -1, -2)


class Poser:
    """Posing for one skeleton and calibration, set up once: device orientations → joint local rotations.

    :meth:`pose` takes a batch of frames (N, D, 4), :meth:`pose_frame` one frame (D, 4) for live use (tens of µs);
    both run the same vectorised maths (:meth:`_locals`) over a leading frame axis, and both hold each device's
    last valid sample over missing ones, across calls (the state of this object). Columns are in
    ``calibration.device_ids`` order. See the module docstring for the rules.
    """

    def __init__(self, skeleton: Skeleton, calibration: Calibration, *, bend: str = "length") -> None:
        if bend not in BEND_MODES:
            raise MappingError(f"trunk bend must be one of {', '.join(BEND_MODES)}, got {bend!r}")
        calibration.check(skeleton)
        self.bend = bend
        self._bend_ends = frozenset() if bend == "stiff" else _trunk_ends(skeleton, calibration.mapping)
        self.skeleton = skeleton
        self.calibration = calibration
        self.joints = calibration.mapping.joint_indices(skeleton)
        n_dev = len(self.joints)
        left = quat.conjugate(quat.multiply(_heading(calibration.heading_rad), frames.NED_FROM_YUP))
        # Segment world W = left ⊗ Q ⊗ O* is linear in Q: one 4×4 matrix per device, (D + 1) with an identity row
        # standing for "no mapped ancestor".
        right = quat.conjugate(calibration.sensor_to_segment)[:, None]
        to_segment = np.swapaxes(quat.multiply(quat.multiply(left, np.eye(4)[None]), right), 1, 2)
        self._to_segment = np.concatenate([to_segment, np.eye(4)[None]])
        self._stance = np.asarray(calibration.stance_rotations, np.float64)
        self._plans: dict[bytes, _Plan] = {}
        self.last = quat.identity((n_dev,))  # each device's last valid sample (meaningful where heard)
        self.heard = np.zeros(n_dev, bool)  # devices heard from so far
        self._frame = quat.identity((n_dev + 1,))  # pose_frame's input buffer, identity last row

    def _plan(self, heard: NDArray[np.bool_]) -> _Plan:
        key = heard.tobytes()
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = _Plan(self.skeleton, self.joints, heard, self._stance, self._bend_ends,
                                            self.bend)
        return plan

    def _locals(self, q: Array, missing: NDArray[np.bool_], plan: _Plan) -> tuple[Array, NDArray[np.bool_]]:
        """Local rotations (N, J, 4) and held flags (N, J) from filled unit quaternions (N, D + 1, 4) whose
        last row is the identity (the world rotation above the topmost mapped joints)."""
        fast = plan.bilinear(self._to_segment, self._stance)
        flat = q.reshape(len(q), q.shape[1] * 4)
        products = flat.take(fast.left, axis=-1) * flat.take(fast.right, axis=-1)  # the q_left,m q_right,n needed
        out = np.matmul(fast.tensor, products.reshape(len(q), len(fast.tensor), 16, 1))[..., 0]
        local = np.ascontiguousarray(out[:, :fast.n_joints])  # unmapped joints: their stance rotation
        if plan.bend_joints.size:  # the trunk bends along its untracked joints (_Plan._bend_chains)
            dev = out[:, fast.n_joints:]
            bent = (_power(dev, plan.bend_weights) if plan.bend_axes is None else _share_per_axis(dev, plan))[..., None]
            local[:, plan.bend_joints] = np.matmul(plan.bend_out, bent)[..., 0]
        flags = np.empty(local.shape[:-1], bool)
        flags[...] = fast.held
        flags[:, plan.joints] = missing[:, plan.devices]
        return local, flags

    def _frame_locals(self, q: Array, missing: NDArray[np.bool_] | None, plan: _Plan
                      ) -> tuple[Array, NDArray[np.bool_]]:
        """:meth:`_locals` of one frame (D + 1, 4), in as few numpy calls as it takes (a live frame's cost is
        mostly the calls' overhead): the bending chains' shares in plain floats. ``missing`` None: none."""
        fast = plan.bilinear(self._to_segment, self._stance)
        flat = q.reshape(-1)
        out = np.matmul(fast.tensor, (flat[fast.left] * flat[fast.right]).reshape(-1, 16, 1)).reshape(-1, 4)
        local = out[:fast.n_joints]  # the first rows: contiguous
        if plan.bend_joints.size and plan.bend_axes is not None:  # the anatomical shares: per axis, in numpy
            shares = _share_per_axis(out[fast.n_joints:], plan)
            local[plan.bend_joints] = np.matmul(plan.bend_out, shares[:, :, None])[:, :, 0]
        elif plan.bend_joints.size:  # D^w for each share, then L = bend_out @ D^w
            shares = _power_rows(out[fast.n_joints:].tolist(), fast.bend_weights)
            local[plan.bend_joints] = [[m0[0] * w + m0[1] * x + m0[2] * y + m0[3] * z,
                                        m1[0] * w + m1[1] * x + m1[2] * y + m1[3] * z,
                                        m2[0] * w + m2[1] * x + m2[2] * y + m2[3] * z,
                                        m3[0] * w + m3[1] * x + m3[2] * y + m3[3] * z]
                                       for (m0, m1, m2, m3), (w, x, y, z) in zip(fast.bend_out, shares, strict=True)]
        flags = fast.held.copy()
        if missing is not None:
            flags[plan.joints] = missing[plan.devices]
        return local, flags

    def pose(self, device_quats: ArrayLike, missing: ArrayLike | None = None) -> tuple[Array, NDArray[np.bool_]]:
        """Joint local rotations (N, J, 4), sign-continuous along the frames, and (N, J) flags (True where a
        joint's device sample was missing and held, or its device was never heard). A device missing before its
        first valid sample takes that sample (or the last one of an earlier call)."""
        q = quat.normalize(np.asarray(device_quats, np.float64))
        n_dev = len(self.joints)
        if q.ndim != 3 or q.shape[1:] != (n_dev, 4):
            raise MappingError(f"posing needs device orientations of shape (frames, {n_dev}, 4), got {q.shape}")
        n = q.shape[0]
        miss = np.zeros((n, n_dev), bool) if missing is None else np.asarray(missing, bool)
        if miss.shape != (n, n_dev):
            raise MappingError(f"missing flags need shape ({n}, {n_dev}), got {miss.shape}")
        heard = np.ones(n_dev, bool) if n else self.heard
        if n and miss.any():
            if self.heard.any():  # the previous call's samples come first
                q, heard = hold_missing(np.concatenate([self.last[None], q]),
                                        np.concatenate([~self.heard[None], miss]))
                q = q[1:]
            else:
                q, heard = hold_missing(q, miss)
        if n:
            self.last = np.where(heard[:, None], q[-1], self.last)
            self.heard = heard
        q = np.concatenate([q, np.broadcast_to(quat.identity(), (n, 1, 4))], axis=1)
        local, flags = self._locals(q, miss, self._plan(heard))
        return quat.make_continuous(local, axis=0), flags

    def pose_frame(self, device_quats: ArrayLike, missing: ArrayLike | None = None) -> tuple[Array, NDArray[np.bool_]]:
        """One frame: local rotations (J, 4) and flags (J,) from device orientations (D, 4) (``missing`` (D,),
        default none). A missing device holds its last valid sample; one never heard yet follows its parent."""
        q = np.asarray(device_quats, np.float64)
        n_dev = len(self.joints)
        if q.shape != (n_dev, 4):
            raise MappingError(f"posing one frame needs device orientations of shape ({n_dev}, 4), got {q.shape}")
        norm2 = np.einsum("ij,ij->i", q, q)
        # all present and non-zero (NaN fails the test): unit length in two steps, else quat.normalize's rules
        q = q / np.sqrt(norm2)[:, None] if np.minimum.reduce(norm2) > 0 else quat.normalize(q)
        miss = None if missing is None else np.asarray(missing, bool)
        if miss is not None and miss.shape != (n_dev,):
            raise MappingError(f"missing flags need shape ({n_dev},), got {miss.shape}")
        if miss is not None and miss.any():
            q = np.where(miss[:, None], self.last, q)
            self.heard = self.heard | ~miss
        else:
            miss = None
            self.heard[:] = True
        self.last = q
        self._frame[:-1] = q
        return self._frame_locals(self._frame, miss, self._plan(self.heard))


def pose(skeleton: Skeleton, calibration: Calibration, device_quats: ArrayLike,
         missing: ArrayLike | None = None, *, bend: str = "length") -> tuple[Array, NDArray[np.bool_]]:
    """Joint local rotations (N, J, 4) from device orientations (N, D, 4) in NED (columns in
    ``calibration.device_ids`` order), and (N, J) flags: True where a joint's device sample was missing (held).
    A fresh :class:`Poser`'s :meth:`Poser.pose`; keep a :class:`Poser` to pose frame by frame."""
    return Poser(skeleton, calibration, bend=bend).pose(device_quats, missing)
